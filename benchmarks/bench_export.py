"""Latency per control step of the exported agent on onnxruntime against the PyTorch agent, in the same run, on one
CPU core (torch.set_num_threads(1); onnxruntime intra_op_num_threads=1): six camera frames -> VAE encoder ->
posterior update -> e~ -> action, each through its agent's `act` (the onnxruntime one with its thin Python driver).

Without --run it builds an untrained agent at the demo presets' model size (world model, VAE and policy: the shapes
that set the cost; the weights do not). The two agents are timed in alternating rounds on the same observations, so
a neighbour's load on a shared machine falls on both; the medians and 90th percentiles are over all rounds. The
largest action difference over the timed steps is reported too.

    python benchmarks/bench_export.py [--run demo_out/run] [--reps 100] [--rounds 5] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from crispdrive.deploy.export import export_onnx, synthetic_observations, untrained_agent
from crispdrive.deploy.runtime import OnnxAgent


def timed(agent, observations, reps: int, style: float) -> tuple[list[tuple[float, float]], np.ndarray]:
    """(wall, CPU time of this thread) per control step, and the actions."""
    agent.setup(style)
    agent.reset("bench", 0)
    times, acts = [], []
    for k in range(reps):
        obs = observations[k % len(observations)]
        t0, c0 = time.perf_counter(), time.thread_time()
        a = agent.act(obs)
        times.append((time.perf_counter() - t0, time.thread_time() - c0))
        acts.append(a)
    return times, np.stack(acts)


def stats(times: list[tuple[float, float]]) -> dict:
    """Wall-clock and thread-CPU milliseconds per step. With one thread (onnxruntime's single intra-op thread is the
    caller's) the CPU time is the compute a step costs; on a shared machine the wall time adds the waits for a core."""
    wall, cpu = (1000 * np.asarray([t[i] for t in times]) for i in (0, 1))
    return {"median_ms": float(np.median(wall)), "p90_ms": float(np.percentile(wall, 90)),
            "cpu_median_ms": float(np.median(cpu)), "cpu_p90_ms": float(np.percentile(cpu, 90)), "steps": len(wall)}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", default=None, help="a trained run (default: an untrained agent of --preset's size)")
    ap.add_argument("--stage", default="newest", help="newest | ppo | grpo (with --run)")
    ap.add_argument("--preset", default="demo", help="world-model and policy preset of the untrained agent")
    ap.add_argument("--reps", type=int, default=100, help="control steps per agent per round")
    ap.add_argument("--rounds", type=int, default=5, help="alternating timing rounds")
    ap.add_argument("--warmup", type=int, default=10, help="untimed steps per agent first")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    for flag in ("reps", "rounds"):
        if getattr(args, flag) < 1:
            raise SystemExit(f"--{flag} {getattr(args, flag)}: must be at least 1")
    torch.set_num_threads(1)
    if args.run:
        from crispdrive.policy.agent import PolicyAgent

        torch_agent, what = PolicyAgent(args.run, args.stage), f"run {args.run}"
    else:
        torch_agent, what = untrained_agent(args.preset, args.preset), f"untrained {args.preset}-size agent"
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "agent.onnx"
        meta = export_onnx(torch_agent, path)
        size_mb = path.stat().st_size / 2**20
        onnx_agent = OnnxAgent(path, threads=1)
        obs = synthetic_observations(20, meta["num_cameras"], meta["camera_size"])
        for ag in (torch_agent, onnx_agent):
            timed(ag, obs, args.warmup, 0.5)
        t_torch, t_onnx, diff = [], [], 0.0
        for _ in range(args.rounds):
            tt, a_t = timed(torch_agent, obs, args.reps, 0.5)
            to, a_o = timed(onnx_agent, obs, args.reps, 0.5)
            t_torch += tt
            t_onnx += to
            diff = max(diff, float(np.abs(a_t - a_o).max()))
    out = {"agent": what, "machine": platform.machine(), "torch": torch.__version__, "date": time.strftime("%Y-%m-%d"),
           "threads": 1, "num_cameras": meta["num_cameras"], "camera_size": meta["camera_size"],
           "context": meta["context"], "state_dim": meta["state_dim"], "onnx_mb": size_mb,
           "pytorch": stats(t_torch), "onnxruntime": stats(t_onnx), "max_abs_action_diff": diff}
    out["speedup_median"] = out["pytorch"]["median_ms"] / out["onnxruntime"]["median_ms"]
    out["speedup_cpu_median"] = out["pytorch"]["cpu_median_ms"] / out["onnxruntime"]["cpu_median_ms"]
    out["load_average"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    out["cpus"] = os.cpu_count()
    import onnxruntime

    out["onnxruntime_version"] = onnxruntime.__version__
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
