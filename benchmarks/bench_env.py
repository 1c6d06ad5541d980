"""Environment speed: env steps/s with 6 cameras at 64x64 and about 15 background vehicles, single process and with
2 worker processes; the share of step time spent rendering vs simulating; bytes on disk per recorded step.

    python benchmarks/bench_env.py [--steps 600] [--scenario HardBrake] [--vector-workers 1,2] [--disk-episodes 4]
                                   [--disk-max-steps N] [--json F]

Only `env.step` is timed for steps/s (the expert's own cost is reported separately). Results go to stdout as a
table and as JSON (--json PATH) for BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing


def _bench_single(scenario: str, steps: int, seed: int, size: int, extra_vehicles: int) -> dict:
    from crispdrive.sim import make_env
    from crispdrive.sim.expert import Expert
    from crispdrive.sim.scenarios.base import spawn_flow

    env = make_env(scenario, image_width=size, image_height=size)
    obs, info = env.reset(seed=seed)
    world = env.unwrapped.world
    if extra_vehicles:
        rng = np.random.default_rng(seed)
        lane = world.ego.lane_index
        side = world.road.network.side_lanes(lane)
        target = side[0] if side else lane
        before = len(world.road.vehicles)
        spawn_flow(world, target, 0.0, 400.0, 9.0, rng, gap=(14.0, 20.0))
        world.road.vehicles = world.road.vehicles[:before + extra_vehicles]
    expert = Expert()
    expert.reset(world, seed)
    env_t = render_t = expert_t = 0.0
    n = 0
    counts = []
    orig_render = env.unwrapped._render_cameras

    def timed_render():
        nonlocal render_t
        t0 = time.perf_counter()
        out = orig_render()
        render_t += time.perf_counter() - t0
        return out

    env.unwrapped._render_cameras = timed_render
    while n < steps:
        t0 = time.perf_counter()
        a = expert.act(world)
        t1 = time.perf_counter()
        obs, r, term, trunc, info = env.step(a)
        t2 = time.perf_counter()
        expert_t += t1 - t0
        env_t += t2 - t1
        counts.append(len(world.road.vehicles) - 1)
        n += 1
        if term or trunc:
            obs, info = env.reset(seed=seed)
            expert.reset(world := env.unwrapped.world, seed)
    env.close()
    return {"scenario": scenario, "steps": n, "image_size": size, "env_steps_per_s": n / env_t,
            "render_share": render_t / env_t, "sim_share": 1 - render_t / env_t,
            "render_ms_per_step": 1000 * render_t / n, "sim_ms_per_step": 1000 * (env_t - render_t) / n,
            "expert_ms_per_step": 1000 * expert_t / n, "mean_background_vehicles": float(np.mean(counts))}


def _bench_vector(scenario: str, steps: int, workers: int, size: int) -> dict:
    import gymnasium as gym

    from crispdrive.sim import make_env

    def make(k):
        return lambda: make_env(scenario, image_width=size, image_height=size)

    envs = gym.vector.AsyncVectorEnv([make(k) for k in range(workers)], context="spawn")
    envs.reset(seed=list(range(workers)))
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(steps):
        a = np.stack([np.array([rng.uniform(-0.05, 0.05), 0.2], np.float32) for _ in range(workers)])
        envs.step(a)
    dt = time.perf_counter() - t0
    envs.close()
    return {"workers": workers, "total_steps_per_s": steps * workers / dt, "per_worker_steps_per_s": steps / dt}


def _bytes_per_step(size: int, episodes: int = 4, max_steps: int | None = None) -> dict:
    from crispdrive.data.collect import CollectConfig, collect
    from crispdrive.data.format import scan_episodes
    from crispdrive.sim.config import SimConfig

    with tempfile.TemporaryDirectory() as d:
        cfg = CollectConfig(episodes=episodes, scenarios=("SignalizedJunction", "HighwayMerge", "PedestrianCrossing",
                                                          "ConstructionZoneTwoWays"),
                            max_steps=max_steps, sim=SimConfig(image_width=size, image_height=size))
        collect(d, cfg, progress=False)
        recs = scan_episodes(d)
        steps = sum(r.length for r in recs)
        return {"episodes": len(recs), "steps": steps, "bytes_per_step": sum(r.n_bytes for r in recs) / steps}


def main(argv: list[str] | None = None) -> dict:
    from crispdrive.sim.scenarios import SCENARIO_NAMES

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--scenario", default="HardBrake")
    p.add_argument("--extra-vehicles", type=int, default=14, help="vehicles added next to the ego's lane")
    p.add_argument("--vector-workers", default="1,2",
                   help="worker processes of the vector-env runs, comma-separated (empty: none)")
    p.add_argument("--disk-episodes", type=int, default=4, help="episodes collected for bytes/step (0: skip)")
    p.add_argument("--disk-max-steps", type=int, default=None, help="cut those episodes after this many steps")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if args.steps < 2:
        p.error(f"--steps {args.steps} must be >= 2")
    if args.scenario not in SCENARIO_NAMES:
        p.error(f"--scenario {args.scenario!r} unknown; known: {', '.join(SCENARIO_NAMES)}")
    if args.extra_vehicles < 0 or args.disk_episodes < 0:
        p.error("--extra-vehicles and --disk-episodes must be >= 0")
    if args.disk_max_steps is not None and args.disk_max_steps < 1:
        p.error(f"--disk-max-steps {args.disk_max_steps} must be >= 1")
    try:
        vector_workers = [int(w) for w in args.vector_workers.split(",") if w]
    except ValueError:
        vector_workers = [0]
    if any(w < 1 for w in vector_workers):
        p.error(f"--vector-workers {args.vector_workers!r} must be comma-separated counts >= 1")
    res = {"machine": f"{platform.machine()} {platform.processor() or ''} cores={__import__('os').cpu_count()}",
           "date": time.strftime("%Y-%m-%d")}
    res["single_64"] = _bench_single(args.scenario, args.steps, 0, 64, args.extra_vehicles)
    res["single_64_junction"] = _bench_single("SignalizedJunction", args.steps, 0, 64, 0)
    res["single_128"] = _bench_single(args.scenario, args.steps // 2, 0, 128, args.extra_vehicles)
    for w in vector_workers:
        res[f"vector_{w}"] = _bench_vector(args.scenario, args.steps // 2, w, 64)
    if args.disk_episodes:
        res["disk"] = _bytes_per_step(64, args.disk_episodes, args.disk_max_steps)
    for k, v in res.items():
        print(f"{k:20s} {v}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return res


if __name__ == "__main__":
    main()
