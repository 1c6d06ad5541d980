"""Style-space calibration on a collected dataset: per style s, how much more a step of the expert's driving earns
than standing still (`crispdrive.core.style.driving_margin`), and the mean of each reward term over the moving steps,
for this code's anchors and for the anchors before the calibration (`LEGACY_ANCHORS`).

A negative margin means that style's reward is maximised by not driving: PPO and GRPO then learn to stop.

    python benchmarks/style_calibration.py DATA_DIR [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from crispdrive.data.format import read_window, scan_episodes  # noqa: E402
from crispdrive.core.style import StyleSpace, driving_margin  # noqa: E402
from crispdrive.core.reward import RAW_NAMES, TERM_NAMES, reward_terms  # noqa: E402

STYLES = np.linspace(0.0, 1.0, 5)


def load_raw(data_dir: Path) -> tuple[dict, np.ndarray]:
    """The logged raw reward quantities and speed of every step of every episode in `data_dir`."""
    recs = list(scan_episodes(data_dir))
    if not recs:
        raise SystemExit(f"{data_dir}: no episode (crispdrive collect --out DIR writes them)")
    raw: dict[str, list] = {k: [] for k in RAW_NAMES}
    speed = []
    for rec in recs:
        w = read_window(rec.path, 0, rec.length, [f"rt_{k}" for k in RAW_NAMES] + ["speed"])
        for k in RAW_NAMES:
            raw[k].append(np.asarray(w[f"rt_{k}"], float).reshape(-1))
        speed.append(np.asarray(w["speed"], float).reshape(-1))
    return {k: np.concatenate(v) for k, v in raw.items()}, np.concatenate(speed)


def table(raw: dict, speed: np.ndarray, space: StyleSpace, min_speed: float = 3.0) -> list[dict]:
    moving = speed >= min_speed
    margins = driving_margin(raw, speed, STYLES, space, min_speed)
    rows = []
    for s, m in zip(STYLES, margins):
        terms = reward_terms({k: v[moving] for k, v in raw.items()}, space.weights(float(s)))
        rows.append({"s": float(s), "margin": float(m), **{k: float(np.mean(terms[k])) for k in TERM_NAMES}})
    return rows


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if not args.data.is_dir():
        ap.error(f"data {args.data}: not a directory (a dataset written by crispdrive collect)")
    raw, speed = load_raw(args.data)
    moving = speed >= 3.0
    d = np.abs(raw["d_perp"][moving])
    print(f"{len(speed)} steps, {moving.sum()} at >= 3 m/s; |d_perp| median {np.median(d):.2f} m, P90 "
          f"{np.percentile(d, 90):.2f} m, {100 * (d > 0.5).mean():.0f} % > 0.5 m")
    out = {"steps": int(len(speed)), "moving": int(moving.sum())}
    for name, space in (("current", StyleSpace()), ("legacy", StyleSpace.legacy())):
        rows = table(raw, speed, space)
        out[name] = {"conservative": list(space.conservative), "aggressive": list(space.aggressive), "rows": rows}
        print(f"\n{name} anchors: conservative {space.conservative}, aggressive {space.aggressive}")
        print("    s  margin " + " ".join(f"{k:>8s}" for k in TERM_NAMES))
        for r in rows:
            print(f" {r['s']:4.2f} {r['margin']:+7.3f} " + " ".join(f"{r[k]:+8.3f}" for k in TERM_NAMES))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
