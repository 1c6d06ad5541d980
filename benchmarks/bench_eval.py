"""Evaluation speed: crisp-bench routes per minute for the expert with 1 and 2 worker processes.

    python benchmarks/bench_eval.py [--seeds 1000000] [--agent expert] [--workers 1,2] [--scenarios A,B]
                                    [--max-steps N] [--json F]
    (default: every scenario type x each seed, each route driven to its end)
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from crispdrive.eval.bench import Bench, get_bench, parse_seeds  # noqa: E402
from crispdrive.eval.runner import evaluate  # noqa: E402
from crispdrive.sim.scenarios import parse_scenarios  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="1000000")
    p.add_argument("--agent", default="expert")
    p.add_argument("--workers", default="1,2", help="worker counts to time, comma-separated")
    p.add_argument("--scenarios", default=None, help="comma-separated scenario types (default: all of the bench)")
    p.add_argument("--max-steps", type=int, default=None, help="cut routes after this many steps (smoke tests)")
    p.add_argument("--json", type=Path, help="also write the figures here")
    args = p.parse_args(argv)
    try:
        workers = [int(w) for w in args.workers.split(",") if w]
    except ValueError:
        workers = []
    if not workers or any(w < 1 for w in workers):
        p.error(f"--workers {args.workers!r} must be comma-separated counts >= 1")
    try:
        scenarios = parse_scenarios(args.scenarios)
        bench = get_bench("crisp-bench").with_seeds(parse_seeds(args.seeds, override_flag=None))
    except ValueError as e:
        p.error(str(e))
    bench = Bench(bench.name, bench.version, tuple(r for r in bench.routes if r.scenario in scenarios))
    res = {}
    for w in workers:
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            s = evaluate(args.agent, bench, d, workers=w, progress=False, max_steps=args.max_steps)
            dt = time.perf_counter() - t0
        res[w] = {"routes": len(bench.routes), "seconds": dt, "routes_per_minute": 60 * len(bench.routes) / dt,
                  "driving_score": s["driving_score"]}
        print(f"{args.agent} workers={w}: {len(bench.routes)} routes in {dt:.1f} s = "
              f"{res[w]['routes_per_minute']:.1f} routes/min (DS {s['driving_score']:.1f})")
    print(json.dumps(res))
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
