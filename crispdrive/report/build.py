"""`build_report`: read the inputs, make every table and picture they allow, and write OUT/report.html (one
self-contained file), OUT/report.md with OUT/images/*.png, and OUT/report.json (what went in, what was left out and
why, how long each part took).

Why one module of this length: one function per report section, in the order the report shows them, over the
inputs `sources.py` reads; what the sections share (tables, figures, HTML) lives in `tables.py`, `figures.py` and
`html.py`.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import time
from pathlib import Path

import numpy as np

from . import figures
from .html import Bullets, FigureBlock, Heading, Para, Report, TableBlock, slug, write
from .sources import (STAGE_TITLES, EvalInfo, PathNamer, RunInfo, check_dataset, load_eval, load_experiments, load_run,
                      per_seed_stats)
from ..core.style import NAMED_STYLES as STYLE_VALUES
from .tables import (ABILITY_COLUMNS, ABILITY_KEYS, METRIC_COLUMNS, PAPER_METHOD, PAPER_SOURCE, Cell, Row, Table,
                     paper_rows_table1, paper_rows_table2, paper_table1_row, paper_table2_row, paper_table8_row,
                     paper_table10_style)

DEFAULT_TITLE = "Crisp-Drive report"
NAMED_STYLES = tuple(STYLE_VALUES)  # the style names, in order (crispdrive.core.style)
MAX_TRAJECTORY_ROUTES = 3


class _Timer:
    def __init__(self, progress: bool):
        self.times: dict[str, float] = {}
        self.progress = progress

    def __call__(self, name: str):
        timer = self

        class _T:
            def __enter__(self):
                self.t = time.time()
                if timer.progress:
                    print(f"report: {name} ...", flush=True)

            def __exit__(self, *exc):
                timer.times[name] = round(time.time() - self.t, 3)
                return False

        return _T()


def _stat_cell(stat: dict | None, mean: float | None = None, scale: float = 1.0) -> Cell | None:
    """A Cell from per-seed stats; `mean` (the summary's own aggregate) wins over the per-seed mean when given."""
    if stat is None and mean is None:
        return None
    m = mean if mean is not None else stat["mean"]
    return Cell(m, None if stat is None else stat["std"], None if stat is None else stat["n"], scale=scale)


def _seeds_text(seeds: list[str]) -> str:
    if not seeds:
        return "seeds unknown"
    if len(seeds) > 6:
        return f"{len(seeds)} seeds ({seeds[0]} … {seeds[-1]})"
    return f"{len(seeds)} seed{'s' if len(seeds) != 1 else ''} ({', '.join(seeds)})"


def _run_scale(agent: str) -> str:
    """How much training the agent's run had, when the run directory is on this machine."""
    base = Path(agent.split("#", 1)[0])
    if not base.is_dir():
        return "training scale unknown (its run directory is not on this machine)"
    parts = []
    for stage, key, what in (("world_model", "steps", "world-model steps"), ("policy", "updates", "PPO updates"),
                             ("grpo", "updates", "GRPO updates")):
        try:
            m = json.loads((base / stage / "metrics.json").read_text())
            parts.append(f"{m.get(key)} {what}")
        except (OSError, json.JSONDecodeError):
            continue
    return "trained with " + ", ".join(parts) if parts else "training scale unknown (no metrics.json in its run)"


# ------------------------------------------------------------------------------------------------- evaluations


def _block_name(ev: EvalInfo, style: str | None) -> str:
    return f"{ev.label} ({style})" if style else ev.label


def _sources_table(evals: list[EvalInfo], stats: dict) -> Table:
    """Where the evaluation numbers come from: one row per evaluation directory."""
    rows = []
    for ev in evals:
        s = ev.summary
        seeds = sorted({x for b in ev.blocks for x in stats[(id(ev), b.style)].get("seeds", [])})
        styles = ", ".join(b.style for b in ev.blocks if b.style) or "–"
        rows.append(Row(ev.label, {
            "directory": str(ev.path), "agent": ev.agent,
            "bench": f"{s.get('bench', '?')} v{s.get('bench_version', '?')}",
            "routes": f"{len(ev.records)} records / {s.get('num_routes', '?')} routes",
            "seeds": _seeds_text(seeds), "styles": styles, "comfort mode": ev.mode,
            "eval seeds only": str(s.get("uses_eval_seeds_only")),
            "training": _run_scale(ev.agent) if ev.learned else "baseline (not trained)"}))
    return Table("eval-sources", "Evaluation sources", ["directory", "agent", "bench", "routes", "seeds", "styles",
                                                        "comfort mode", "eval seeds only", "training"], rows,
                 provenance=["summary.json and results.json of each directory (crispdrive evaluate)"])


OURS_PROVENANCE = ("ours: crisp-bench in the crispdrive simulator (sources in the table above); mean = the "
                   "summary.json aggregate, ± = std (ddof 0) of the per-seed means, n = seeds. Scores of simulated "
                   "routes: they do not depend on the machine's speed.")


def _ours_rows(evals, stats, cells_of, group: str) -> list[Row]:
    return [Row(_block_name(ev, b.style), cells_of(stats[(id(ev), b.style)], b.summary), group=group)
            for ev in evals for b in ev.blocks]


def _closed_loop_table(evals: list[EvalInfo], stats: dict) -> Table:
    def cells_of(st, s):
        return {"DS": _stat_cell(st.get("driving_score"), s.get("driving_score")),
                "SR (%)": _stat_cell(st.get("success_rate"), s.get("success_rate")),
                "DE": _stat_cell(st.get("efficiency"), s.get("efficiency")),
                "Comf. (%)": _stat_cell(st.get("comfort"), s.get("comfort"), scale=100.0)}

    rows = _ours_rows(evals, stats, cells_of, "ours — crisp-bench closed loop (crispdrive simulator)")
    rows.append(Row(f"{PAPER_METHOD} — RL, C", {}, paper_table1_row(), paper_only=True,
                    group="paper Table 1 — Bench2Drive closed loop in CARLA (mean ± std over the paper's seeds)"))
    return Table("closed-loop", "Closed-loop driving: DS, SR, driving efficiency, comfort (paper Table 1 analog)",
                 list(METRIC_COLUMNS), rows, paper_label="Table 1",
                 provenance=[OURS_PROVENANCE, f"paper: {PAPER_SOURCE} Table 1, Bench2Drive closed loop in CARLA — "
                             "the same metrics on another benchmark, not the same experiment."],
                 notes=["Comf. = share of comfortable 2-s chunks × 100 (Bench2Drive's driving smoothness; ours is "
                        "stored as a fraction in summary.json); DE = Bench2Drive's driving efficiency."])


def _ability_cells(st: dict, s: dict) -> dict[str, Cell | None]:
    ab_sum = s.get("abilities") or {}
    ab_st = st.get("abilities") or {}
    return {col: _stat_cell(ab_st.get(key), ab_sum.get(key)) for col, key in zip(ABILITY_COLUMNS, ABILITY_KEYS)}


def _abilities_table(evals: list[EvalInfo], stats: dict) -> Table:
    rows = _ours_rows(evals, stats, _ability_cells, "ours — crisp-bench abilities (crispdrive simulator)")
    rows.append(Row(f"{PAPER_METHOD} (Table 2)", {}, paper_table2_row(), paper_only=True,
                    group="paper Tables 2 and 8 — Bench2Drive multi-ability in CARLA"))
    for st in NAMED_STYLES:
        rows.append(Row(f"Crisp-Drive {st} (Table 8)", {}, paper_table8_row(st), paper_only=True,
                        group="paper Tables 2 and 8 — Bench2Drive multi-ability in CARLA"))
    return Table("abilities", "Multi-ability results (paper Tables 2 and 8 analog)", list(ABILITY_COLUMNS), rows,
                 paper_label="Tables 2/8",
                 provenance=[OURS_PROVENANCE, f"paper: {PAPER_SOURCE} Table 2 (Crisp-Drive's row) and Table 8 (its "
                             "three styles; the moderate row equals Table 2's)."],
                 notes=["ability score = % of the routes with that ability that succeeded (Bench2Drive's "
                        "ability_benchmark, traffic-sign partial credit included); Mean = mean of the scored "
                        "abilities."])


def _style_table(evals: list[EvalInfo]) -> Table | None:
    from ..eval.criteria import from_leaderboard_dict, is_success

    rows = []
    for ev in evals:
        if not ev.styled:
            continue
        for b in ev.blocks:
            recs = b.records
            if not recs:
                continue
            n = len(recs)
            succ = 100.0 * np.mean([is_success(from_leaderboard_dict(r)) for r in recs])
            coll = 100.0 * np.mean([any(r.get("infractions", {}).get(k) for k in
                                        ("collisions_pedestrian", "collisions_vehicle", "collisions_layout"))
                                    for r in recs])

            def mstd(key):
                v = [r["meta"][key] for r in recs if isinstance(r["meta"].get(key), (int, float))]
                return Cell(float(np.mean(v)), float(np.std(v)), len(v)) if v else None

            cells = {"success (%)": Cell(float(succ), n=n), "collisions (%)": Cell(float(coll), n=n),
                     "min clearance (m)": mstd("min_clearance_m"), "|jerk| (m/s³)": mstd("mean_abs_jerk"),
                     "mean speed (m/s)": mstd("mean_speed")}
            rows.append(Row(_block_name(ev, b.style), cells,
                            group="ours — per-style quantities over crisp-bench routes (crispdrive simulator)"))
    if not rows:
        return None
    for st in NAMED_STYLES:
        rows.append(Row(f"Crisp-Drive {st}", {}, paper_table10_style(st), paper_only=True,
                        group="paper Table 10 — real-world AGV, 3 scenarios × 20 trials per style"))
    return Table("styles", "Driving styles: success, collisions, clearance, jerk (paper Table 10 analog)",
                 ["success (%)", "collisions (%)", "min clearance (m)", "|jerk| (m/s³)", "mean speed (m/s)"], rows,
                 paper_label="Table 10",
                 provenance=["ours: per route, min clearance = smallest centre distance to another road user, |jerk| = "
                             "mean absolute longitudinal jerk, mean speed (eval/runner.py); mean ± std over routes, "
                             "n = routes (routes without another road user are left out of the clearance); success as "
                             "Bench2Drive counts it, collisions = routes with any collision infraction.",
                             f"paper: {PAPER_SOURCE} Table 10, a low-speed vehicle in the real world; success and "
                             "collision rates over the 60 trials, clearance and jerk = mean ± std of the 3 "
                             "per-scenario means. Compare the ordering of the styles, not the values."])


def _diversity_lines(evals: list[EvalInfo]) -> list[str]:
    lines = []
    try:
        from ..eval.diversity import style_diversity
    except ImportError:  # pragma: no cover - the module arrives with the runner's trajectories
        return ["style diversity: eval/diversity.py is not available in this checkout"]
    for ev in evals:
        if not ev.styled:
            continue
        d = style_diversity(ev.records)
        if d.get("diversity") is None:
            lines.append(f"{ev.label}: style diversity not available — its records carry no trajectories "
                         "(evaluated before the runner recorded meta.trajectory; re-run crispdrive evaluate).")
        else:
            pairs = ", ".join(f"{k} {v:.3f}" for k, v in d.get("pairs", {}).items())
            lines.append(f"{ev.label}: style diversity D = {d['diversity']:.3f} over {d['routes']} routes "
                         f"(L = {d.get('scale_m', 10.0):g} m, eval/diversity.py; pairs: {pairs}). "
                         "The paper reports Diversity 0.524 for full Crisp-Drive (Tables 3 and 6) without defining "
                         "it: not the same quantity.")
    return lines


def _ability_figure(evals: list[EvalInfo], stats: dict) -> bytes:
    ours = []
    for ev in evals:
        for b in ev.blocks:
            st = (stats[(id(ev), b.style)].get("abilities") or {})
            summ = b.summary.get("abilities") or {}
            vals = []
            for key in ABILITY_KEYS:
                m = summ.get(key)
                s = st.get(key)
                vals.append((m if m is not None else (s or {}).get("mean"), (s or {}).get("std")))
            ours.append((_block_name(ev, b.style), str(ev.path), vals))
    styled = any(ev.styled and ev.learned for ev in evals)
    paper = []
    if styled:
        for st in NAMED_STYLES:
            row = paper_table8_row(st)
            paper.append((f"Crisp-Drive Table 8 ({st})", [(row[c].mean, row[c].std) for c in ABILITY_COLUMNS]))
    else:
        row = paper_table2_row()
        paper.append(("Crisp-Drive Table 2", [(row[c].mean, row[c].std) for c in ABILITY_COLUMNS]))
    return figures.abilities_figure(list(ABILITY_COLUMNS), ours[:12], paper)


def _trajectory_panels(evals: list[EvalInfo]) -> tuple[list[dict], str | None]:
    """The routes (of one styled evaluation) whose style trajectories differ most; (panels, reason when none)."""
    from .wm import road_map

    candidates = []
    have_styles = False
    for ev in evals:
        if not ev.styled:
            continue
        have_styles = True
        by_route: dict[str, dict[str, dict]] = {}
        for r in ev.records:
            traj = r["meta"].get("trajectory")
            style = r["meta"].get("style")
            if style is None or not traj:
                continue
            by_route.setdefault(r["route_id"], {})[str(style)] = r
        for rid, styles in by_route.items():
            if len(styles) < 2:
                continue
            xs = [np.asarray(s["meta"]["trajectory"], float).reshape(-1, 2) for s in styles.values()]
            n = max(len(x) for x in xs)
            pad = [np.concatenate([x, np.repeat(x[-1:], n - len(x), 0)]) for x in xs]
            spread = float(np.mean([np.linalg.norm(a - b, axis=1).mean() for i, a in enumerate(pad)
                                    for b in pad[i + 1:]]))
            candidates.append((spread, ev, rid, styles))
    if not candidates:
        if not have_styles:
            return [], "no evaluation in several styles (crispdrive evaluate --style conservative,moderate,aggressive)"
        return [], ("the evaluation records carry no meta.trajectory (evaluated before the runner recorded ego "
                    "positions); re-run crispdrive evaluate to draw the styles' trajectories")
    candidates.sort(key=lambda c: -c[0])
    panels, seen = [], set()
    for spread, ev, rid, styles in candidates:
        any_rec = next(iter(styles.values()))
        scen, seed = any_rec["meta"].get("scenario"), any_rec["meta"].get("seed")
        if scen is None or seed is None:
            parts = rid.split("/")
            scen, seed = parts[-2], int(parts[-1])
        if scen in seen:
            continue
        seen.add(scen)
        allxy = np.concatenate([np.asarray(s["meta"]["trajectory"], float).reshape(-1, 2) for s in styles.values()])
        lo, hi = allxy.min(0), allxy.max(0)
        center = (lo + hi) / 2
        extent = float(max((hi - lo).max() / 2 + 15.0, 30.0))
        try:
            bev, route = road_map(scen, int(seed), (float(center[0]), float(center[1])), extent)
        except Exception as e:  # an unknown scenario name etc.: plot without the road
            bev, route = np.full((8, 8, 3), 235, np.uint8), None
            scen = f"{scen} (road map unavailable: {e})"
        order = sorted(styles, key=lambda s: (NAMED_STYLES.index(s) if s in NAMED_STYLES else 9, s))
        tracks = []
        for st in order:
            r = styles[st]
            sc = r["scores"]
            tracks.append({"label": f"{st}: DS {sc.get('score_composed', float('nan')):.1f}, {r.get('status', '')}",
                           "style": st, "xy": r["meta"]["trajectory"],
                           "dt": r["meta"].get("trajectory_dt", 0.5)})
        panels.append({"title": f"{ev.label} — {scen} seed {seed}\nmean distance between styles {spread:.1f} m",
                       "bev": bev, "center": (float(center[0]), float(center[1])), "extent": extent,
                       "tracks": tracks, "route": route})
        if len(panels) >= MAX_TRAJECTORY_ROUTES:
            break
    return panels, None


def eval_section(rep: Report, evals: list[EvalInfo], timer: _Timer, skipped: list[str]) -> None:
    rep.add(Heading("Closed-loop evaluation", key="evaluation"))
    stats = {}
    with timer("evaluation tables"):
        for ev in evals:
            for b in ev.blocks:
                stats[(id(ev), b.style)] = per_seed_stats(b.records, ev.mode)
        rep.add(Para("Each row is one evaluation directory of `crispdrive evaluate` (one row per style for "
                     "style-conditioned agents). Our numbers are in plain type, the paper's in grey italics.",
                     "lead"))
        rep.add(TableBlock(_sources_table(evals, stats)))
        rep.add(TableBlock(_closed_loop_table(evals, stats)))
        rep.add(TableBlock(Table("paper-table1", f"The paper's Table 1 in full ({PAPER_SOURCE})",
                                 list(METRIC_COLUMNS), paper_rows_table1(),
                                 provenance=["paper: Bench2Drive closed loop in CARLA; mean ± std over the paper's "
                                             "random seeds; † = reproduced by the paper's authors"]),
                           collapsed=True))
        rep.add(TableBlock(_abilities_table(evals, stats)))
        rep.add(TableBlock(Table("paper-table2", f"The paper's Table 2 in full ({PAPER_SOURCE})",
                                 list(ABILITY_COLUMNS), paper_rows_table2(),
                                 provenance=["paper: Bench2Drive multi-ability results in CARLA"]), collapsed=True))
    with timer("ability bars"):
        rep.add(FigureBlock("abilities", _ability_figure(evals, stats),
                            "Per-ability scores of our agents (solid; error bars = std over the per-seed scores) "
                            "beside the paper's Crisp-Drive (hatched grey; Bench2Drive in CARLA).",
                            provenance="ours: crisp-bench, summary.json abilities; paper: " + PAPER_SOURCE))
    with timer("style table"):
        ts = _style_table(evals)
        if ts is not None:
            rep.add(Heading("Driving styles", level=3, key="styles"))
            rep.add(TableBlock(ts))
            for line in _diversity_lines(evals):
                rep.add(Para(line, "provenance"))
    with timer("style trajectories"):
        rep.add(Heading("BEV trajectories of the three styles on one route (paper Fig. 5 analog)", level=3,
                        key="trajectories"))
        panels, reason = _trajectory_panels(evals)
        if panels:
            rep.add(FigureBlock("style-trajectories", figures.trajectories_figure(panels),
                                "The ego's path in each style on the same route (same route id and seed), over the "
                                "route's road layout drawn by the simulator (world frame, +x up). Circle = start, "
                                "square = end, dots = one second apart; dotted cyan = the route. Routes where the "
                                "styles' paths differ most.",
                                provenance="ours: meta.trajectory of results.json (ego positions from the evaluation "
                                           "runner); road map re-built from the route's scenario and seed"))
        else:
            rep.add(Para(f"Not drawn: {reason}.", "skip"))
            skipped.append(f"style trajectories: {reason}")


# ------------------------------------------------------------------------------------------------- experiments


def _experiment_table(path: Path, d: dict) -> Table:
    cols = list(d["columns"])
    rows = []
    for r in d["rows"]:
        cells = {}
        for c in cols:
            v = (r.get("values") or {}).get(c)
            cells[c] = None if v is None else Cell(v.get("mean"), v.get("std"), v.get("n"))
        paper_raw = r.get("paper") or {}
        paper = None
        if any(v is not None for v in paper_raw.values()):
            paper = {}
            for c in cols:
                v = paper_raw.get(c)
                if isinstance(v, dict):
                    paper[c] = Cell(v.get("mean"), v.get("std"))
                else:
                    paper[c] = None if v is None else Cell(float(v))
        extras = []
        for k, v in r.items():
            if k not in ("name", "values", "paper") and v not in (None, "", [], {}):
                extras.append(f"{k}: {v if not isinstance(v, (dict, list)) else json.dumps(v)}")
        for c in cols:  # per-value extras, e.g. an FID extractor label
            v = (r.get("values") or {}).get(c) or {}
            for k, x in v.items():
                if k not in ("mean", "std", "n") and x not in (None, ""):
                    extras.append(f"{c} {k}: {x}")
        rows.append(Row(r["name"], cells, paper, note="; ".join(extras)))
    prov = [f"ours: {path.name} written by `crispdrive experiment`"
            + (f"; command: `{d['command']}`" if d.get("command") else "")]
    prov.append(f"scale: {d.get('scale') or 'not stated'}; mean ± std over n runs (seeds) per cell, as the experiment "
                "file gives them")
    skip = {"table", "title", "paper_label", "columns", "rows", "notes", "command", "scale"}
    for k, v in d.items():
        if k not in skip and v not in (None, "", [], {}):
            prov.append(f"{k}: {v if not isinstance(v, (dict, list)) else json.dumps(v)}")
    if d.get("paper_label"):
        prov.append(f"paper: {d['paper_label']} of {PAPER_SOURCE} (Bench2Drive in CARLA unless the table says "
                    "otherwise)")
    title = d.get("title") or d["table"]
    if d.get("paper_label"):
        title = f"{title} (paper {d['paper_label']} analog)"
    return Table(f"exp-{d['table']}", title, cols, rows, provenance=prov,
                 notes=[str(n) for n in d.get("notes") or []], paper_label=d.get("paper_label"))


def _table_order(item):
    d = item[1]
    key = str(d.get("table", ""))
    digits = "".join(ch for ch in key if ch.isdigit())
    return (int(digits) if digits else 10**6, key)


def experiments_section(rep: Report, exps: list[tuple[Path, dict]], exp_dir: Path, timer: _Timer) -> None:
    rep.add(Heading("Experiments", key="experiments"))
    rep.add(Para(f"Tables of `crispdrive experiment` from {exp_dir}: our mean ± std (n) beside the paper's number "
                 "for the same row and column.", "lead"))
    with timer("experiment tables"):
        for path, d in sorted(exps, key=_table_order):
            rep.add(TableBlock(_experiment_table(path, d)))


# ------------------------------------------------------------------------------------------------- training


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def training_section(rep: Report, runs: list[RunInfo], timer: _Timer, skipped: list[str]) -> None:
    rep.add(Heading("Training", key="training"))
    for run in runs:
        rep.add(Heading(f"Run {run.label}", level=3, key=slug(f"run-{run.label}")))
        facts = []
        for name, st in run.stages.items():
            m = st.metrics or {}
            bits = [f"{k} {_fmt(m[k])}" for k in ("steps", "updates", "skipped_steps", "restarts", "zero_var_groups")
                    if k in m]
            rate = [f"{k.replace('_', ' ')} {_fmt(m[k])}" for k in ("sequence_steps_per_s", "imagined_steps_per_s",
                                                                       "rollouts_per_s") if k in m]
            secs = f", {m['seconds']:.0f} s wall-clock" if isinstance(m.get("seconds"), (int, float)) else ""
            facts.append(f"{STAGE_TITLES[name]}: " + (", ".join(bits) or "no metrics.json") + secs +
                         (f" ({', '.join(rate)})" if rate else "") + f" — curves from {st.scalars_source}")
        rep.add(Bullets(facts))
        rep.add(Para(f"{run.path}. Step counts are machine-independent; wall-clock seconds and rates are of the "
                     "machine that trained the run (machine-dependent).", "provenance"))
        for name, st in run.stages.items():
            if not st.scalars:
                skipped.append(f"{run.label} {name}: no TensorBoard scalars or metrics history")
                rep.add(Para(f"{STAGE_TITLES[name]}: no curves (no TensorBoard scalars in {st.path / 'tb'} and no "
                             "history in metrics.json).", "skip"))
                continue
            with timer(f"curves {run.label}/{name}"):
                png = figures.curves_figure(f"{run.label}: {STAGE_TITLES[name]}", st.scalars)
            n = max(len(v[0]) for v in st.scalars.values())
            rep.add(FigureBlock(f"curves-{run.label}-{name}", png,
                                f"Training curves of the {STAGE_TITLES[name]}: every scalar logged (thin: raw, "
                                "thick: exponential moving average).",
                                provenance=f"{st.scalars_source} logs of {st.path} ({len(st.scalars)} tags, up to {n} "
                                           "points each)"))


# ------------------------------------------------------------------------------------------------- world model


def world_model_section(rep: Report, runs: list[RunInfo], data: Path | None, out: Path, timer: _Timer,
                        skipped: list[str], horizon_s: float, max_relevance: int) -> None:
    from .wm import Skip, camera_strip, relevance_scenes

    rep.add(Heading("World model", key="world-model"))
    for run in runs:
        if "world_model" not in run.stages:
            continue
        rep.add(Heading(f"Imagined rollouts of {run.label} out to {horizon_s:g} s", level=3,
                        key=slug(f"strip-{run.label}")))
        try:
            with timer(f"camera strip {run.label}"):
                work = out / ".work"
                work.mkdir(parents=True, exist_ok=True)
                s = camera_strip(run.path, data, work / f"strip-{slug(run.label)}.png", horizon_s=horizon_s)
                import imageio.v3 as iio

                img = iio.imread(s["png"])
                secs = s["horizon_steps"] / s["hz"]
                fn_name = "pixels.pixel_rollout_strip" if s["path"] == "pixels" else "visualize.rollout_strip"
                short = "" if s["horizon_steps"] >= s["requested_steps"] else \
                    f" (the longest episode, {s['length']} steps, allows only {secs:.1f} s)"
                png = figures.strip_figure(img, s["steps"], s["context"], 1.0 / s["hz"], s["row_labels"],
                                           f"{s['scenario']} seed {s['seed']}: {s['context']} observed steps, then "
                                           f"{s['horizon_steps']} imagined ({secs:.1f} s)")
            rep.add(FigureBlock(
                f"strip-{run.label}", png,
                f"Every camera: the real frames (\"real\") above the model's frames (\"model\": posterior "
                f"reconstructions for the first {s['context']} steps, then imagined with the prior only under the "
                f"logged actions, red bar), one column per {s['every'] / s['hz']:g} s, out to {secs:.1f} s"
                f"{short}.",
                provenance=f"world_model/{fn_name} on {s['episode']} of --data {data} (the longest episode: a "
                           f"training episode, not held out); newest checkpoint of {run.path / 'world_model'}; "
                           "posterior and prior samples drawn with torch seed 0"))
        except Skip as e:
            old = run.path / "world_model" / "images" / "rollout.png"
            skipped.append(f"{run.label} camera strip: {e}")
            if old.is_file():
                rep.add(FigureBlock(f"strip-{run.label}-training", old.read_bytes(),
                                    "The rollout picture written at the end of training (front and back cameras; "
                                    "real above model; 5 observed steps then 30 imagined, one column per 0.3 s).",
                                    provenance=f"{old} — not re-rendered: {e}"))
            else:
                rep.add(Para(f"Not drawn: {e}.", "skip"))
        rep.add(Heading(f"Relevance weights over the BEV, {run.label} (paper Fig. S1 analog)", level=3,
                        key=slug(f"relevance-{run.label}")))
        try:
            with timer(f"relevance {run.label}"):
                scenes = relevance_scenes(run.path, data, max_scenes=max_relevance)
                blocks = []
                for sc in scenes:
                    n_reg = sc.maps["attention"].size
                    maps = [(r"attention $A_t$ (× N_reg; 1 = uniform)", sc.maps["attention"] * n_reg, "inferno", 0.0,
                             max(2.0, float(sc.maps["attention"].max() * n_reg)), None)]
                    if "rho" in sc.maps:
                        maps.append((r"soft relevance $\rho_t$", sc.maps["rho"], "viridis", 0.0, 1.0, None))
                    if "w_r" in sc.maps:
                        maps.append((r"$\hat{A}^r_t$ = A$\rho$ normalised (× N_reg)", sc.maps["w_r"] * n_reg,
                                     "inferno", 0.0, max(2.0, float(sc.maps["w_r"].max() * n_reg)), None))
                    png = figures.relevance_figure(sc.bev, maps, sc.labels_dist, sc.labels_ttc,
                                                   f"{sc.scenario} seed {sc.seed}, step {sc.step} "
                                                   f"(t = {sc.step / sc.hz:.1f} s)")
                    st = sc.stats
                    q = (f"Over the episode's {st['steps']} steps with labelled regions: attention on labelled regions "
                         f"{st['attention_lift']:.2f}× their area share" if st.get("steps") else "")
                    if "rho_labelled" in st:
                        q += f"; mean ρ {st['rho_labelled']:.2f} on labelled vs {st['rho_unlabelled']:.2f} elsewhere"
                    blocks.append(FigureBlock(
                        f"relevance-{run.label}-{sc.scenario}", png,
                        f"{sc.scenario}: the model's relevance weights over the {int(round(math.sqrt(n_reg)))}×"
                        f"{int(round(math.sqrt(n_reg)))} regions of its interactive latent map, each drawn on the "
                        f"ground it stands for (ego-up BEV, ±{sc.extent:g} m; ego green, route cyan). Outlined cells: "
                        "the simulator's relevance labels (magenta = TTC, yellow dashed = distance). "
                        + (q + "." if q else ""),
                        provenance=f"posterior of {run.path / 'world_model'} ({sc.kind} relevance) over {sc.episode}, "
                                   f"torch seed 0; BEV re-simulated from the episode's scenario, seed and recorded "
                                   f"actions (ego {sc.replay_error_m:.2f} m from the recorded position)"))
            for b in blocks:
                rep.add(b)
        except Skip as e:
            skipped.append(f"{run.label} relevance: {e}")
            rep.add(Para(f"Not drawn: {e}.", "skip"))


# ------------------------------------------------------------------------------------------------- entry point


def _remove_previous_images(out: Path) -> None:
    """A rerun into the same --out replaces the pictures of the previous report (only those it listed)."""
    try:
        old = json.loads((out / "report.json").read_text())
    except (OSError, json.JSONDecodeError):
        return
    for p in old.get("images", []) if isinstance(old, dict) else []:
        f = Path(p)
        if f.parent == out / "images" and f.suffix == ".png" and f.is_file():
            f.unlink()


def build_report(runs=(), evals=(), experiments=None, data=None, out="report", title: str | None = None,
                 horizon_s: float = 10.0, world_model: bool = True, max_relevance: int = 2,
                 progress: bool = True) -> dict:
    """Write OUT/report.html, OUT/report.md (+ OUT/images/) and OUT/report.json; returns the manifest."""
    t0 = time.time()
    runs, evals = list(runs or ()), list(evals or ())
    if not runs and not evals and not experiments:
        raise ValueError("nothing to report: give at least one RUN, --eval DIR or --experiments DIR")
    if not (isinstance(horizon_s, (int, float)) and math.isfinite(horizon_s) and horizon_s > 0):
        raise ValueError(f"--horizon {horizon_s!r}: must be a positive number of seconds")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a directory")
    # read and validate every input before any heavy work
    run_infos = [load_run(r) for r in runs]
    eval_infos = [load_eval(e) for e in evals]
    exps = load_experiments(experiments) if experiments else []
    data_p = None
    if data is not None:
        data_p = Path(data)
        check_dataset(data_p)
    timer = _Timer(progress)
    skipped: list[str] = []
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    rep = Report(title or DEFAULT_TITLE,
                 subtitle=f"Written by `crispdrive report` on {now}. Inputs: "
                          + "; ".join([f"runs {', '.join(str(r.path) for r in run_infos)}"] * bool(run_infos)
                                      + [f"evaluations {', '.join(str(e.path) for e in eval_infos)}"] * bool(eval_infos)
                                      + [f"experiments {experiments}"] * bool(exps)
                                      + [f"dataset {data_p}"] * bool(data_p)) + ".")
    rep.add(Para("How to read the numbers: every table and figure names its source. \"Ours\" comes from this "
                 "project's simulator and its crisp-bench routes; \"paper\" is transcribed from the Crisp-Drive paper "
                 f"({PAPER_SOURCE}), measured on Bench2Drive in CARLA (or, for Table 10, on a real vehicle). They "
                 "share metric definitions, not the benchmark, so a gap between them is not a reproduction error by "
                 "itself. Scores of simulated routes do not depend on the machine; timings do and say so.",
                 "provenance"))
    if eval_infos:
        eval_section(rep, eval_infos, timer, skipped)
    if exps:
        experiments_section(rep, exps, Path(experiments), timer)
    if run_infos:
        training_section(rep, run_infos, timer, skipped)
        if world_model:
            world_model_section(rep, run_infos, data_p, out, timer, skipped, horizon_s, max_relevance)
        else:
            skipped.append("world-model pictures: --no-world-model")
    if skipped:
        rep.add(Heading("Left out", key="left-out"))
        rep.add(Bullets(skipped))
    # the report names its sources relative to the repository, or by run name — never as this machine's scratch
    # paths (sources.PathNamer)
    namer = PathNamer([*(r.path for r in run_infos), *(e.path for e in eval_infos), experiments, data_p])
    rep = namer.apply(rep)
    skipped = namer.apply(skipped)
    with timer("write"):
        _remove_previous_images(out)
        paths = write(rep, out)
    work = out / ".work"
    if work.is_dir():
        for f in work.iterdir():
            f.unlink()
        work.rmdir()
    manifest = {"html": str(paths["html"]), "markdown": str(paths["markdown"]),
                "images": sorted(str(p) for p in paths["images"].glob("*.png")) if paths["images"].is_dir() else [],
                "figures": len(rep.figures), "skipped": skipped, "seconds": timer.times,
                "total_seconds": round(time.time() - t0, 3),
                "inputs": namer.apply({"runs": [str(r.path) for r in run_infos],
                                       "evals": [str(e.path) for e in eval_infos],
                                       "experiments": str(experiments) if experiments else None,
                                       "data": str(data_p) if data_p else None})}
    (out / "report.json").write_text(json.dumps(manifest, indent=1))
    return manifest
