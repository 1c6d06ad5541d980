"""`crispdrive report`: one self-contained offline HTML report (and Markdown) of runs, evaluations and experiment
tables — our numbers beside the paper's, training curves, per-ability bars, real-vs-imagined camera strips,
relevance weights over the BEV and the styles' BEV trajectories. See docs/report.md."""

from .build import build_report

__all__ = ["build_report"]
