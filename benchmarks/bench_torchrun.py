"""World-model training throughput under torchrun: N CPU processes (gloo) against 1, same data, same global batch.

Writes a synthetic latent cache of the given preset's shapes, then runs `train_dynamics` under
`torchrun --standalone --nproc_per_node=K` for each K in --procs (one thread per process), alternating the runs
--repeats times so each sees the same load, and prints sequence steps/s (global batch x seq_len / wall second of the
training loop, metrics.json) and the ratio to 1 process.

    python benchmarks/bench_torchrun.py [--procs 1,2] [--preset debug] [--batch 8] [--steps 30] [--repeats 2]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def worker(cache: str, out: str, preset: str, batch: int, steps: int) -> None:
    import torch

    from crispdrive.utils.distributed import setup, shutdown
    from crispdrive.world_model.config import get_preset
    from crispdrive.world_model.train import train_dynamics

    torch.set_num_threads(1)
    _, device = setup("cpu")
    cfg = get_preset(preset).override(vae_latent_ch=4, batch_size=batch, steps=steps, seq_len=8)
    try:
        train_dynamics(cache, out, cfg, device, progress=False, checkpoint_every=10**9, resume=False)
    finally:
        shutdown()


def main(argv: list[str] | None = None) -> dict | None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--procs", default="1,2")
    p.add_argument("--preset", default="debug")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--episodes", type=int, default=8, help="synthetic episodes in the latent cache (8)")
    p.add_argument("--length", type=int, default=200, help="steps per synthetic episode (200)")
    p.add_argument("--worker", nargs=2, metavar=("CACHE", "OUT"), help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    try:
        procs = [int(x) for x in a.procs.split(",")]
    except ValueError:
        p.error(f"--procs {a.procs!r}: comma-separated process counts, e.g. 1,2")
    for name in ("batch", "steps", "repeats", "episodes", "length"):
        if getattr(a, name) < 1:
            p.error(f"--{name} {getattr(a, name)} must be >= 1")
    if not a.worker and (not procs or min(procs) < 1 or any(a.batch % k for k in procs)):
        p.error(f"--procs {a.procs!r}: counts >= 1 that divide --batch {a.batch}")
    if a.worker:
        return worker(a.worker[0], a.worker[1], a.preset, a.batch, a.steps)
    sys.path.insert(0, str(ROOT))
    from tests.world_model.test_train import make_cache

    tmp = Path(tempfile.mkdtemp(prefix="bench_torchrun_"))
    cache = make_cache(tmp / "lat", episodes=a.episodes, T=a.length)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    rates: dict[int, list[float]] = {}
    for r in range(a.repeats):
        for k in procs:
            out = tmp / f"run-{k}-{r}"
            cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={k}", __file__,
                   "--preset", a.preset, "--batch", str(a.batch), "--steps", str(a.steps), "--worker", str(cache),
                   str(out)]
            subprocess.run(cmd, check=True, env=env, capture_output=True)
            m = json.loads((out / "metrics.json").read_text())
            rates.setdefault(k, []).append(m["sequence_steps_per_s"])
            print(f"{k} process(es), repeat {r}: {m['sequence_steps_per_s']:.1f} sequence steps/s "
                  f"({m['steps']} steps of global batch {a.batch}, {m['seconds']:.1f} s)", flush=True)
    base = statistics.median(rates[min(rates)])
    out = {"rates": {str(k): v for k, v in sorted(rates.items())}, "ratio": {}}
    for k, v in sorted(rates.items()):
        out["ratio"][str(k)] = statistics.median(v) / base
        print(f"procs={k}: median {statistics.median(v):.1f} sequence steps/s, ratio to {min(rates)} process: "
              f"{statistics.median(v) / base:.2f}")
    shutil.rmtree(tmp, ignore_errors=True)
    return out


if __name__ == "__main__":
    main()
