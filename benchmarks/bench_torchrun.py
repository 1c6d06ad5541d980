"""Training throughput under torchrun: N CPU processes (gloo) against 1, same data, same global batch.

`--stage world_model` (default): writes a synthetic latent cache of the given preset's shapes, then runs
`train_dynamics` under `torchrun --standalone --nproc_per_node=K` for each K in --procs (one thread per process),
alternating the runs --repeats times so each sees the same load, and prints sequence steps/s (global batch x seq_len
/ wall second of the training loop, metrics.json) and the ratio to 1 process.

`--stage policy --run RUN`: PPO in imagination (`train_policy`) on RUN's trained world model, the policy preset
`--preset` with `--batch` imagined rollouts per update and `--steps` updates; prints imagined steps/s (batch x
horizon / wall second of the update loop: imagination, the rollouts' exchange and the DDP update) and the ratio.

    python benchmarks/bench_torchrun.py [--procs 1,2] [--preset debug] [--batch 8] [--steps 30] [--repeats 2]
    python benchmarks/bench_torchrun.py --stage policy --run RUN [--preset demo] [--batch 512] [--steps 5]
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


def policy_worker(run: str, preset: str, batch: int, steps: int) -> None:
    import torch

    from crispdrive.policy.config import get_preset
    from crispdrive.policy.ppo import train_policy
    from crispdrive.utils.distributed import setup, shutdown

    torch.set_num_threads(1)
    _, device = setup("cpu")
    cfg = get_preset(preset).override(batch=batch, updates=steps, checkpoint_every=10**9)
    try:
        train_policy(run, cfg, device, progress=False, resume=False)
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
    p.add_argument("--stage", choices=("world_model", "policy"), default="world_model")
    p.add_argument("--run", help="--stage policy: a run directory with a trained world model (its world_model/ is "
                                 "linked, never written)")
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
    if a.stage == "policy" and not a.worker and not (a.run and (Path(a.run) / "world_model" / "ckpt").is_dir()):
        p.error(f"--stage policy needs --run RUN with a trained world model (RUN/world_model/ckpt); got {a.run!r}")
    if a.worker:
        if a.stage == "policy":
            return policy_worker(a.worker[1], a.preset, a.batch, a.steps)
        return worker(a.worker[0], a.worker[1], a.preset, a.batch, a.steps)
    tmp = Path(tempfile.mkdtemp(prefix="bench_torchrun_"))
    if a.stage == "policy":
        cache = Path(a.run).resolve() / "world_model"
        unit, key = "imagined steps/s", "imagined_steps_per_s"
    else:
        sys.path.insert(0, str(ROOT))
        from tests.world_model.test_train import make_cache

        cache = make_cache(tmp / "lat", episodes=a.episodes, T=a.length)
        unit, key = "sequence steps/s", "sequence_steps_per_s"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    rates: dict[int, list[float]] = {}
    for r in range(a.repeats):
        for k in procs:
            out = tmp / f"run-{k}-{r}"
            if a.stage == "policy":  # the trained world model, linked; the policy is written beside it
                out.mkdir()
                (out / "world_model").symlink_to(cache, target_is_directory=True)
            cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={k}", __file__,
                   "--stage", a.stage, "--preset", a.preset, "--batch", str(a.batch), "--steps", str(a.steps),
                   "--worker", str(cache), str(out)]
            subprocess.run(cmd, check=True, env=env, capture_output=True)
            m = json.loads(((out / "policy") if a.stage == "policy" else out).joinpath("metrics.json").read_text())
            rates.setdefault(k, []).append(m[key])
            print(f"{k} process(es), repeat {r}: {m[key]:.1f} {unit} ({a.steps} steps of global batch {a.batch}, "
                  f"{m['seconds']:.1f} s)", flush=True)
    base = statistics.median(rates[min(rates)])
    out = {"stage": a.stage, "unit": unit, "rates": {str(k): v for k, v in sorted(rates.items())}, "ratio": {}}
    for k, v in sorted(rates.items()):
        out["ratio"][str(k)] = statistics.median(v) / base
        print(f"procs={k}: median {statistics.median(v):.1f} {unit}, ratio to {min(rates)} process: "
              f"{statistics.median(v) / base:.2f}")
    shutil.rmtree(tmp, ignore_errors=True)
    return out


if __name__ == "__main__":
    main()
