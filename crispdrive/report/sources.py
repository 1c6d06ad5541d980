"""The report's inputs, read and validated: run directories (configs, metrics, TensorBoard scalars), evaluation
directories (summary.json / results.json of `crispdrive evaluate`), experiment tables (`crispdrive experiment`) and
a dataset directory. Every error names the command-line argument it came from."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

STAGES = ("world_model", "policy", "grpo")
STAGE_TITLES = {"world_model": "world model (stage 1)", "policy": "PPO in imagination (stage 2a)",
                "grpo": "GRPO in closed loop (stage 2b)"}
BASELINE_AGENTS = ("expert", "random", "constant", "lane-keep")
MAX_CURVE_POINTS = 4000


GENERIC_NAMES = {"run", "runs", "out", "output", "eval", "demo_out", ""}


def short_path(p: Path) -> str:
    """A short label: the directory's name, with its parent's when the name alone says little ("run")."""
    p = Path(p)
    if p.name in GENERIC_NAMES and p.parent.name:
        return f"{p.parent.name}/{p.name}"
    return p.name or str(p)


# An absolute path inside a sentence: a "/" that does not follow a word character, ".", "~", ":", "/" or "<" (so
# km/h, 3/4, ./x, URLs and closing tags are left alone), then two or more parts of path characters.
_ABS_PATH = re.compile(r"(?<![\w.~:/<])/[\w.+#@=-]+(?:/[\w.+#@=-]+)+/?")


class PathNamer:
    """Absolute paths in the report's text as any reader can use them, not as the machine that made it spelled them
    (issue 24: a committed report named /tmp/demo3/run, /tmp/full_grpo, ...): a path under `root` (the working
    directory: the repository, when run from it) becomes relative to it; one elsewhere becomes relative to the deepest
    directory that holds the parents of every input outside the root — /tmp/demo3/run and /tmp/full_grpo read
    demo3/run and full_grpo, their run names; anything else keeps only its last two parts."""

    def __init__(self, inputs, root: str | Path | None = None):
        self.root = Path(root if root is not None else Path.cwd()).resolve()
        outside = [Path(p).resolve() for p in inputs if p is not None]
        outside = [p for p in outside if not p.is_relative_to(self.root)]
        self.base = Path(os.path.commonpath([str(p.parent) for p in outside])) if outside else None

    def path(self, p: str) -> str:
        q = Path(os.path.normpath(p))
        for base in (self.root, self.base):
            if base is not None and q.is_relative_to(base) and q != base:
                return str(q.relative_to(base))
        return "/".join(q.parts[-2:]) if len(q.parts) > 2 else q.name or str(q)

    def text(self, s: str) -> str:
        def sub(m: re.Match) -> str:
            whole = m.group(0)
            core = whole.rstrip(".")  # a path that ends a sentence
            return self.path(core) + whole[len(core):]
        return _ABS_PATH.sub(sub, s)

    def apply(self, obj):
        """`obj` with every string inside it (dataclass fields, lists, tuples, dict keys and values) passed through
        `text`; bytes (the figures' PNGs) and numbers untouched."""
        if isinstance(obj, str):
            return self.text(obj)
        if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
            return dataclasses.replace(obj, **{f.name: self.apply(getattr(obj, f.name))
                                               for f in dataclasses.fields(obj) if f.init})
        if isinstance(obj, list):
            return [self.apply(x) for x in obj]
        if isinstance(obj, tuple):
            return tuple(self.apply(x) for x in obj)
        if isinstance(obj, dict):
            return {self.apply(k): self.apply(v) for k, v in obj.items()}
        return obj


def _read_json(path: Path, arg: str):
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{arg}: {path} is not valid JSON ({e})") from None
    except OSError as e:
        raise ValueError(f"{arg}: cannot read {path} ({e.strerror})") from None


# ------------------------------------------------------------------------------------------------- runs


@dataclass
class Stage:
    name: str
    path: Path
    config: dict | None
    metrics: dict | None
    scalars: dict[str, tuple[np.ndarray, np.ndarray]]  # tag -> (steps, values)
    scalars_source: str  # "tensorboard", "metrics.json" or "none"


@dataclass
class RunInfo:
    path: Path
    stages: dict[str, Stage]

    @property
    def label(self) -> str:
        return short_path(self.path)


def read_tensorboard(tb_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every scalar tag of the event files under `tb_dir` -> (steps, values), sorted by step, the last value kept
    where a step repeats (a resumed run rewrites the steps after its checkpoint)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    merged: dict[str, dict[int, float]] = defaultdict(dict)
    files = sorted(p for p in tb_dir.rglob("events.out.tfevents.*") if p.is_file())
    for f in files:  # one accumulator per file, in file (creation) order: later files win on repeated steps
        ea = EventAccumulator(str(f), size_guidance={"scalars": 0})
        ea.Reload()
        for tag in ea.Tags().get("scalars", []):
            for ev in ea.Scalars(tag):
                merged[tag][int(ev.step)] = float(ev.value)
    for tag, d in merged.items():
        steps = np.array(sorted(d), dtype=np.int64)
        out[tag] = (steps, np.array([d[s] for s in steps], dtype=np.float64))
    return out


def _history_scalars(metrics: dict) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Curves from a metrics.json `history` list of {step, key: value} dicts, when a stage writes one."""
    hist = metrics.get("history") if isinstance(metrics, dict) else None
    if not isinstance(hist, list) or not hist:
        return {}
    cols: dict[str, list[tuple[int, float]]] = defaultdict(list)
    for i, h in enumerate(hist):
        if not isinstance(h, dict):
            continue
        step = int(h.get("step", i + 1))
        for k, v in h.items():
            if k != "step" and isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                cols[k].append((step, float(v)))
    return {k: (np.array([s for s, _ in v]), np.array([x for _, x in v])) for k, v in cols.items()}


def load_run(path: str | Path) -> RunInfo:
    p = Path(path)
    arg = f"RUN {p}"
    if not p.is_dir():
        raise FileNotFoundError(f"{arg}: no such run directory")
    stages = {}
    for name in STAGES:
        d = p / name
        if not d.is_dir():
            continue
        config = _read_json(d / "config.json", arg) if (d / "config.json").is_file() else None
        metrics = _read_json(d / "metrics.json", arg) if (d / "metrics.json").is_file() else None
        scalars, src = {}, "none"
        if (d / "tb").is_dir():
            try:
                scalars = read_tensorboard(d / "tb")
            except Exception as e:  # a corrupt event file: fall back to metrics.json
                raise ValueError(f"{arg}: cannot read the TensorBoard logs in {d / 'tb'} ({e})") from None
            src = "tensorboard" if scalars else "none"
        if not scalars and metrics:
            scalars = _history_scalars(metrics)
            src = "metrics.json" if scalars else "none"
        stages[name] = Stage(name, d, config, metrics, scalars, src)
    if not stages:
        raise ValueError(f"{arg}: not a run directory (none of {', '.join(s + '/' for s in STAGES)} in it; "
                         "make one with crispdrive train-world-model --run RUN)")
    return RunInfo(p, stages)


# ------------------------------------------------------------------------------------------------- evaluations


@dataclass
class StyleBlock:
    """One agent in one style (or the agent's only block): the summary's aggregates and its records."""

    style: str | None
    summary: dict
    records: list[dict]


@dataclass
class EvalInfo:
    path: Path
    summary: dict
    records: list[dict]
    blocks: list[StyleBlock] = field(default_factory=list)

    @property
    def agent(self) -> str:
        return str(self.summary.get("agent") or self.path.name)

    @property
    def label(self) -> str:
        a = self.agent
        if a in BASELINE_AGENTS:
            return a
        base, _, which = a.partition("#")
        name = short_path(Path(base))
        return f"{name}#{which}" if which else name

    @property
    def learned(self) -> bool:
        return self.agent not in BASELINE_AGENTS

    @property
    def styled(self) -> bool:
        return any(b.style is not None for b in self.blocks)

    @property
    def mode(self) -> str:
        return str(self.summary.get("mode", "bench2drive"))


def load_eval(path: str | Path) -> EvalInfo:
    p = Path(path)
    arg = f"--eval {p}"
    if not p.is_dir():
        raise FileNotFoundError(f"{arg}: no such evaluation directory")
    summ_path, res_path = p / "summary.json", p / "results.json"
    if not summ_path.is_file():
        raise ValueError(f"{arg}: no summary.json (an output directory of crispdrive evaluate holds summary.json, "
                         "results.json and routes.csv)")
    summary = _read_json(summ_path, arg)
    if not isinstance(summary, dict) or "driving_score" not in summary:
        raise ValueError(f"{arg}: {summ_path} is not a summary of crispdrive evaluate (no driving_score)")
    records: list[dict] = []
    if res_path.is_file():
        res = _read_json(res_path, arg)
        try:
            records = list(res["_checkpoint"]["records"])
        except (KeyError, TypeError):
            raise ValueError(f"{arg}: {res_path} is not a leaderboard checkpoint (no _checkpoint.records)") from None
        for i, r in enumerate(records):
            if not isinstance(r, dict) or "route_id" not in r or "scores" not in r:
                raise ValueError(f"{arg}: {res_path}: record {i} lacks route_id or scores")
            r.setdefault("meta", {})
    info = EvalInfo(p, summary, records)
    styles = summary.get("styles_results")
    if isinstance(styles, dict) and styles:
        for label, block in styles.items():
            recs = [r for r in records if r["meta"].get("style") == label]
            info.blocks.append(StyleBlock(label, block, recs))
    else:
        info.blocks.append(StyleBlock(None, summary, records))
    return info


def per_seed_stats(records: list[dict], mode: str) -> dict:
    """Means over the routes of each seed, then mean ± std (ddof 0) over the seeds — the convention of BENCHMARKS.md
    ("DS ± the standard deviation of the per-seed DS means"). Keys: driving_score, success_rate, efficiency, comfort
    (fraction) and abilities (ability -> stats); each {mean, std, n} or None; plus `seeds`."""
    from ..eval.criteria import from_leaderboard_dict, is_success
    from ..eval.metrics import ABILITIES, ability_success

    by_seed: dict = defaultdict(list)
    for r in records:
        seed = r["meta"].get("seed")
        if seed is None:  # route ids end with the seed: crisp-bench-v1/<scenario>/<seed>
            seed = str(r["route_id"]).rsplit("/", 1)[-1]
        by_seed[seed].append(r)
    if not by_seed:
        return {"seeds": []}

    def stat(per_seed_values):
        vals = [v for v in per_seed_values if v is not None]
        if not vals:
            return None
        return {"mean": float(np.mean(vals)), "std": float(np.std(vals)), "n": len(vals)}

    ds, sr, eff, comf = [], [], [], []
    abil: dict[str, list] = {a: [] for a in ABILITIES}
    abil["mean"] = []
    for seed, recs in by_seed.items():
        rr = [from_leaderboard_dict(r) for r in recs]
        ds.append(float(np.mean([r.score_composed for r in rr])))
        sr.append(100.0 * float(np.mean([is_success(r) for r in rr])))
        e = [r.meta.get("efficiency") for r in rr if isinstance(r.meta.get("efficiency"), (int, float))]
        eff.append(float(np.mean(e)) if e else None)
        c = [r.meta.get(f"comfort_{mode}") for r in rr if isinstance(r.meta.get(f"comfort_{mode}"), (int, float))]
        comf.append(float(np.mean(c)) if c else None)
        scored = []
        for a in ABILITIES:
            members = [r for r in rr if a in r.meta.get("abilities", ())]
            v = 100.0 * float(np.mean([ability_success(r, a) for r in members])) if members else None
            abil[a].append(v)
            if v is not None:
                scored.append(v)
        abil["mean"].append(float(np.mean(scored)) if scored else None)
    return {"seeds": sorted(map(str, by_seed)), "driving_score": stat(ds), "success_rate": stat(sr),
            "efficiency": stat(eff), "comfort": stat(comf), "abilities": {a: stat(v) for a, v in abil.items()}}


# ------------------------------------------------------------------------------------------------- experiments

TABLE_KEYS = {"table", "columns", "rows"}


def _num_or_none(v, where: str, arg: str):
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{arg}: {where} must be a number or null, got {v!r}")
    return float(v)


def validate_experiment(d: dict, where: str, arg: str) -> dict:
    """Check one experiment table against the schema of `crispdrive experiment` (docs/report.md)."""
    if not isinstance(d, dict):
        raise ValueError(f"{arg}: {where}: expected a JSON object")
    missing = [k for k in ("table", "columns", "rows") if k not in d]
    if missing:
        raise ValueError(f"{arg}: {where}: missing {missing} (schema: table, title, paper_label, columns, rows, notes, "
                         "command, scale)")
    cols = d["columns"]
    if not isinstance(cols, list) or not all(isinstance(c, str) for c in cols) or not cols:
        raise ValueError(f"{arg}: {where}: 'columns' must be a non-empty list of strings")
    if not isinstance(d["rows"], list):
        raise ValueError(f"{arg}: {where}: 'rows' must be a list")
    for i, row in enumerate(d["rows"]):
        w = f"{where}: rows[{i}]"
        if not isinstance(row, dict) or not isinstance(row.get("name"), str):
            raise ValueError(f"{arg}: {w} must be an object with a string 'name'")
        vals = row.get("values", {})
        if not isinstance(vals, dict):
            raise ValueError(f"{arg}: {w}.values must be an object {{column: {{mean, std, n}}}}")
        for col, v in vals.items():
            if col not in cols:
                raise ValueError(f"{arg}: {w}.values has column {col!r} that is not in 'columns' {cols}")
            if v is None:
                continue
            if not isinstance(v, dict):
                raise ValueError(f"{arg}: {w}.values[{col!r}] must be {{mean, std, n}} or null, got {v!r}")
            _num_or_none(v.get("mean"), f"{w}.values[{col!r}].mean", arg)
            _num_or_none(v.get("std"), f"{w}.values[{col!r}].std", arg)
            n = v.get("n")
            if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 0):
                raise ValueError(f"{arg}: {w}.values[{col!r}].n must be a non-negative integer, got {n!r}")
        paper = row.get("paper", {})
        if paper is not None and not isinstance(paper, dict):
            raise ValueError(f"{arg}: {w}.paper must be an object {{column: number or null}}")
        for col, v in (paper or {}).items():
            if col not in cols:
                raise ValueError(f"{arg}: {w}.paper has column {col!r} that is not in 'columns' {cols}")
            if isinstance(v, dict):
                _num_or_none(v.get("mean"), f"{w}.paper[{col!r}].mean", arg)
            else:
                _num_or_none(v, f"{w}.paper[{col!r}]", arg)
    return d


def load_experiments(path: str | Path) -> list[tuple[Path, dict]]:
    p = Path(path)
    arg = f"--experiments {p}"
    if not p.is_dir():
        raise FileNotFoundError(f"{arg}: no such directory (crispdrive experiment writes <table>.json files there)")
    out = []
    for f in sorted(p.glob("*.json")):
        d = _read_json(f, arg)
        if not (isinstance(d, dict) and TABLE_KEYS & set(d)):
            continue  # some other JSON (a manifest, a progress file): not a table
        out.append((f, validate_experiment(d, f.name, arg)))
    if not out:
        raise ValueError(f"{arg}: no experiment tables (<table>.json with table, columns, rows) in it")
    return out


# ------------------------------------------------------------------------------------------------- datasets


def check_dataset(path: str | Path):
    from ..data.format import scan_episodes

    p = Path(path)
    if not p.is_dir():
        raise FileNotFoundError(f"--data {p}: no such dataset directory")
    recs = scan_episodes(p)
    if not recs:
        raise ValueError(f"--data {p}: no episodes (ep-*.zip) in it; make a dataset with crispdrive collect")
    return recs
