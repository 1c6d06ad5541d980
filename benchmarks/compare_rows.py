"""Two recipes ("rows") against each other over training seeds: each seed's driving score, success rate and collided
routes, and the paired verdict of `crispdrive.eval.seeds.claim_verdict` (A − B per route and seed; docs/experiments.md
"A claim's verdict").

    python benchmarks/compare_rows.py --a A0 A1 A2 --b B0 B1 B2 [--style moderate] [--names A B] [--json out.json]

A*, B*: `crispdrive evaluate --out` directories, or the `routes.csv` they write (the committed form of an
evaluation in docs/results/), one per training seed, in the same seed order for both rows. With several styles in
one evaluation, `--style` picks the one compared.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from crispdrive.eval.seeds import load_records, paired_claim  # noqa: E402

COLLIDED_ENDS = ("collision",)


def load_routes(path: str | Path) -> list[dict]:
    """Route records — route id, style, driving score and whether the route ended in a collision — from an evaluation
    directory (its results.json) or a routes.csv."""
    p = Path(path)
    if p.is_dir():
        recs = load_records(p)
        return [{"route_id": r["route_id"], "scores": {"score_composed": float(r["scores"]["score_composed"])},
                 "meta": {"style": r.get("meta", {}).get("style")}, "status": r.get("status"),
                 "collided": any(r["infractions"].get(k) for k in r["infractions"] if k.startswith("collisions"))}
                for r in recs]
    if p.suffix != ".csv" or not p.is_file():
        raise SystemExit(f"{path}: neither a `crispdrive evaluate --out` directory nor a routes.csv")
    with open(p, newline="") as f:
        rows = list(csv.DictReader(f))
    missing = {"route_id", "style", "score_composed", "status"} - set(rows[0] if rows else {})
    if missing:
        raise SystemExit(f"{path}: not a routes.csv of `crispdrive evaluate` (no column {', '.join(sorted(missing))})")
    return [{"route_id": r["route_id"], "scores": {"score_composed": float(r["score_composed"])},
             "meta": {"style": r["style"] or None}, "status": r["status"],
             "collided": r.get("end_reason", "") in COLLIDED_ENDS} for r in rows]


def _seed_row(recs: list[dict], style) -> dict:
    sel = [r for r in recs if style is None or r["meta"]["style"] in (style, None)]
    ds = [r["scores"]["score_composed"] for r in sel]
    ok = [r["status"] == "Perfect" for r in sel]  # Bench2Drive's success: the route completed without infraction
    return {"routes": len(sel), "driving_score": float(np.mean(ds)), "success_rate": 100.0 * float(np.mean(ok)),
            "collided_routes": int(sum(r["collided"] for r in sel))}


def compare(a: list[str], b: list[str], style: str | None = None) -> dict:
    if len(a) != len(b) or not a:
        raise SystemExit(f"--a and --b need the same number (>= 1) of seed evaluations; got {len(a)} and {len(b)}")
    ra, rb = [load_routes(x) for x in a], [load_routes(x) for x in b]
    styles = {r["meta"]["style"] for recs in ra + rb for r in recs}
    if style is None and len(styles - {None}) > 1:
        raise SystemExit(f"the evaluations hold the styles {sorted(s for s in styles if s)}: pick one with --style")
    sa = [[r for r in recs if style is None or r["meta"]["style"] in (style, None)] for recs in ra]
    sb = [[r for r in recs if style is None or r["meta"]["style"] in (style, None)] for recs in rb]
    return {"a": [_seed_row(r, style) for r in ra], "b": [_seed_row(r, style) for r in rb],
            "verdict": paired_claim(sa, sb)}


def markdown(res: dict, names: tuple[str, str]) -> str:
    lines = [f"| seed | {names[0]}: DS / SR % / collided routes | {names[1]}: DS / SR % / collided routes | "
             f"{names[0]} − {names[1]} DS |", "|---|---|---|---|"]
    v = res["verdict"]
    for i, (x, y) in enumerate(zip(res["a"], res["b"])):
        lines.append(f"| {i} | {x['driving_score']:.1f} / {x['success_rate']:.1f} / {x['collided_routes']} | "
                     f"{y['driving_score']:.1f} / {y['success_rate']:.1f} / {y['collided_routes']} | "
                     f"{v['per_seed'][i]:+.1f} |")
    se = "" if v["se"] != v["se"] else f" ± {v['se']:.1f}"
    unit_p = "–" if v["unit_p"] is None else f"{v['unit_p']:.3f}"
    lines += ["", f"{names[0]} − {names[1]}: {v['mean']:+.1f}{se} DS (SE over {v['seeds']} seeds, {v['routes']} "
              f"routes paired); sign-flip p over routes {unit_p}, over seeds {v['seed_p']:.3f}; verdict: "
              f"**{v['verdict']}** ({v['rule']})"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--a", nargs="+", required=True, help="row A's evaluations, one per training seed")
    ap.add_argument("--b", nargs="+", required=True, help="row B's evaluations, the same seeds in the same order")
    ap.add_argument("--style", default=None, help="the style compared when an evaluation holds several")
    ap.add_argument("--names", nargs=2, default=("A", "B"), help="the rows' names in the printed table")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    res = compare(args.a, args.b, args.style)
    print(markdown(res, tuple(args.names)))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
