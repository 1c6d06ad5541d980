"""Evaluation on the two job backends, in one run: crisp-bench routes per minute for the same agent on the local
worker pool and on Ray actors (crispdrive.utils.backends), and a check that both wrote the same route records.

    python benchmarks/bench_backends.py [--seeds 1000000,...,1000004] [--scenarios A,B] [--workers 2]
                                        [--agent expert] [--backends local,ray] [--max-steps N] [--json OUT]

The default is the whole of crisp-bench v1 (15 scenario types x 5 evaluation seeds = 75 routes) driven by the
privileged expert (no trained model needed). Each backend's time runs from the start of `evaluate` to its end: the
workers' start (spawned processes, or Ray actors) is inside it; the start of the local Ray itself (`ray.init`, once
per process) is timed apart and printed as `ray_start_s`. Backends run one after the other, in the order given.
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
from crispdrive.sim.config import SimConfig  # noqa: E402
from crispdrive.sim.scenarios import parse_scenarios  # noqa: E402
from crispdrive.utils.backends import BACKENDS, init_ray  # noqa: E402

EVAL_SEEDS = "1000000,1000001,1000002,1000003,1000004"


def route_records(out: Path) -> list[dict]:
    """A results file's route records in route order, without the completion-order index."""
    recs = json.loads((out / "results.json").read_text())["_checkpoint"]["records"]
    return sorted(({k: v for k, v in r.items() if k != "index"} for r in recs),
                  key=lambda r: (r["route_id"], str(r["meta"].get("style"))))


def bench_of(seeds: str, scenarios: str | None) -> Bench:
    bench = get_bench("crisp-bench").with_seeds(parse_seeds(seeds, override_flag=None))
    if scenarios:
        keep = set(parse_scenarios(scenarios))
        bench = Bench(bench.name, bench.version, tuple(r for r in bench.routes if r.scenario in keep))
    return bench


def run(bench: Bench, backends: list[str], workers: int, agent: str = "expert", max_steps: int | None = None,
        sim: SimConfig | None = None) -> dict:
    """{backend: {routes, seconds, routes_per_minute, driving_score}, ray_start_s, identical}."""
    res: dict = {"agent": agent, "workers": workers, "routes": len(bench.routes), "max_steps": max_steps}
    records = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in backends:
            if name == "ray":
                t0 = time.perf_counter()
                init_ray()
                res["ray_start_s"] = time.perf_counter() - t0
            out = Path(tmp) / name
            t0 = time.perf_counter()
            s = evaluate(agent, bench, out, workers=workers, sim=sim, max_steps=max_steps, progress=False,
                         backend=name)
            dt = time.perf_counter() - t0
            res[name] = {"seconds": dt, "routes_per_minute": 60.0 * len(bench.routes) / dt,
                         "driving_score": s["driving_score"]}
            records[name] = route_records(out)
            print(f"{agent} on {name} ({workers} workers): {len(bench.routes)} routes in {dt:.1f} s = "
                  f"{res[name]['routes_per_minute']:.1f} routes/min (DS {s['driving_score']:.2f})", flush=True)
    first = records[backends[0]]
    res["identical"] = all(records[b] == first for b in backends[1:])
    return res


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", default=EVAL_SEEDS, help="evaluation seeds (default: crisp-bench v1's five)")
    p.add_argument("--scenarios", default=None, help="comma-separated scenario types (default: all 15)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--agent", default="expert")
    p.add_argument("--backends", default="local,ray", help=f"comma-separated, from {', '.join(BACKENDS)}")
    p.add_argument("--max-steps", type=int, default=None, help="cut each route (smoke tests)")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--json", default=None, help="also write the figures here")
    args = p.parse_args(argv)
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    bad = [b for b in backends if b not in BACKENDS]
    if bad or not backends:
        p.error(f"--backends {args.backends!r}: use one or more of {', '.join(BACKENDS)}")
    bench = bench_of(args.seeds, args.scenarios)
    res = run(bench, backends, args.workers, args.agent, args.max_steps,
              SimConfig(image_width=args.image_size, image_height=args.image_size))
    if "local" in res and "ray" in res:
        res["ray_over_local"] = res["ray"]["routes_per_minute"] / res["local"]["routes_per_minute"]
    print(json.dumps(res, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
