"""Policy results over training seeds, from `crispdrive evaluate` output directories: the per-seed table and the
across-seed lines of BENCHMARKS.md's policy sections (`crispdrive.eval.seeds`).

    python benchmarks/policy_seeds.py --grpo G0 G1 ... [--ppo P0 P1 ...] [--baseline LANE_KEEP] [--seeds 0 1 ...]
                                      [--json out.json]

G*: `crispdrive evaluate --agent RUN#grpo --style conservative,moderate,aggressive --out G*`, one per seed;
P*: `crispdrive evaluate --agent RUN#ppo --style moderate --out P*`, in the same seed order; LANE_KEEP:
`crispdrive evaluate --agent lane-keep --out LANE_KEEP` on the same bench.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from crispdrive.eval.seeds import CHECKS, STYLES, SeedEvals, load_records, seed_summary  # noqa: E402


def _fmt_styles(q: dict, key: str, f: str) -> str:
    return " / ".join("–" if q.get(s, {}).get(key) is None else format(q[s][key], f) for s in STYLES if s in q)


def _pm(d: dict, f: str = "+.1f") -> str:
    return f"{format(d['mean'], f)} ± {d['se']:.1f}"


def markdown(summary: dict) -> str:
    lines = ["| seed | PPO DS (vs baseline) | GRPO DS C / M / A (vs baseline) | efficiency C / M / A | "
             "jerk m/s³ C / M / A | min clearance m C / M / A | collision-free C vs A (routes, median m, sign test) | "
             "collisions GRPO C / M / A |", "|" + "---|" * 8]
    for r in summary["rows"]:
        q = r["grpo"]
        ppo = "–" if "ppo_driving_score" not in r else f"{r['ppo_driving_score']:.1f}" + (
            f" ({_pm(r['ppo_vs_baseline'])})" if "ppo_vs_baseline" in r else "")
        grpo = _fmt_styles(q, "driving_score", ".1f") + (
            f" ({_pm(r['grpo_vs_baseline'])})" if "grpo_vs_baseline" in r else "")
        p = r["clearance_pairs"]
        pair = "–" if p is None else f"{p['conservative_larger']} / {p['aggressive_larger']} of {p['routes']}, " \
                                     f"{p['median']:+.2f}, p {p['sign_p']:.2f}"
        lines.append(f"| {r['seed']} | {ppo} | {grpo} | {_fmt_styles(q, 'efficiency', '.1f')} | "
                     f"{_fmt_styles(q, 'mean_abs_jerk', '.2f')} | {_fmt_styles(q, 'min_clearance_m', '.2f')} | "
                     f"{pair} | {_fmt_styles(q, 'collisions', 'd')} |")
    lines.append("")
    if "ppo_driving_score" in summary:
        d = summary["ppo_driving_score"]
        lines.append(f"- PPO DS {d['mean']:.1f} ± {d['sd']:.1f} over {d['n']} seeds")
    for s, d in summary["grpo_driving_score"].items():
        lines.append(f"- GRPO {s} DS {d['mean']:.1f} ± {d['sd']:.1f}")
    if "grpo_minus_ppo" in summary:
        d = summary["grpo_minus_ppo"]
        lines.append(f"- GRPO − PPO per seed: {', '.join(f'{v:+.1f}' for v in d['values'])} "
                     f"({d['mean']:+.1f} ± {d['sd']:.1f})")
    if "ppo_vs_baseline_seed_averaged" in summary:
        lines.append(f"- PPO vs baseline, seed-averaged per route: {_pm(summary['ppo_vs_baseline_seed_averaged'])}")
    for s, d in summary.get("grpo_vs_baseline_seed_averaged", {}).items():
        lines.append(f"- GRPO {s} vs baseline, seed-averaged per route: {_pm(d)}")
    for k in CHECKS:
        c = summary["checks_passed"][k]
        lines.append(f"- {k}: {c['passed']} of {c['of']} seeds (sign test over seeds p = {c['sign_p']:.3f})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    """The summary of `crispdrive.eval.seeds.seed_summary`; exit status 2 (SystemExit) on unreadable input."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grpo", nargs="+", required=True, help="multi-style evaluation directories, one per seed")
    ap.add_argument("--ppo", nargs="+", help="the PPO policies' evaluation directories, same seed order")
    ap.add_argument("--baseline", help="a baseline's evaluation directory (e.g. lane-keep) on the same routes")
    ap.add_argument("--seeds", nargs="+", type=int, help="seed labels (default 0, 1, ...)")
    ap.add_argument("--json", help="also write the whole summary here")
    args = ap.parse_args(argv)
    seeds = args.seeds or list(range(len(args.grpo)))
    if len(seeds) != len(args.grpo):
        ap.error(f"--seeds names {len(seeds)} seeds for {len(args.grpo)} --grpo directories")
    if args.ppo and len(args.ppo) != len(args.grpo):
        ap.error(f"--ppo names {len(args.ppo)} directories for {len(args.grpo)} --grpo directories")
    try:
        evals = [SeedEvals(s, load_records(g), load_records(args.ppo[i]) if args.ppo else None)
                 for i, (s, g) in enumerate(zip(seeds, args.grpo))]
        base = load_records(args.baseline) if args.baseline else None
        summary = seed_summary(evals, base)
    except (FileNotFoundError, ValueError) as e:
        print(f"policy_seeds: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    print(markdown(summary))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summary, f, indent=1)
    return summary


if __name__ == "__main__":
    main()
