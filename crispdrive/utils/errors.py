"""Failures a stage anticipates that are not a bad input: a training that diverged, workers that keep crashing, a
dataset with no readable episode left. `StageFailed` is a RuntimeError (callers that caught RuntimeError still do);
the CLI's error boundary prints it as one line with what to do, exit code 2, like a bad input (`--debug`: the
traceback)."""

from __future__ import annotations

__all__ = ["StageFailed"]


class StageFailed(RuntimeError):
    """A stage gave up for a reason its message names, having kept what it finished (checkpoints, episodes)."""
