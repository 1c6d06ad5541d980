"""Evaluation speed: crisp-bench routes per minute for the expert with 1 and 2 worker processes.

    python benchmarks/bench_eval.py [--seeds 1000000]     (every scenario type x each seed)
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

from crispdrive.eval.bench import get_bench, parse_seeds
from crispdrive.eval.runner import evaluate


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seeds", default="1000000")
    p.add_argument("--agent", default="expert")
    args = p.parse_args()
    bench = get_bench("crisp-bench").with_seeds(parse_seeds(args.seeds))
    res = {}
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            s = evaluate(args.agent, bench, d, workers=workers, progress=False)
            dt = time.perf_counter() - t0
        res[workers] = {"routes": len(bench.routes), "seconds": dt, "routes_per_minute": 60 * len(bench.routes) / dt,
                        "driving_score": s["driving_score"]}
        print(f"{args.agent} workers={workers}: {len(bench.routes)} routes in {dt:.1f} s = "
              f"{res[workers]['routes_per_minute']:.1f} routes/min (DS {s['driving_score']:.1f})")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
