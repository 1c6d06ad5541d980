"""Policy-stage throughput on this machine:

- imagined steps/s of PPO (rollout + update) at batch >= 1024 on the demo world model's shapes (random weights);
- policy latency per control step on one CPU core: 6 camera images at 64x64 -> VAE encoder -> posterior update ->
  e~ -> action (the camera-only PolicyAgent, demo shapes);
- closed-loop GRPO rollouts/s with 1 and 2 workers (needs a trained run: --run RUN, e.g. demo_out/run).

    python benchmarks/bench_policy.py [--run demo_out/run] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from crispdrive.policy.config import get_preset as policy_preset
from crispdrive.policy.imagination import StartStates, imagine_batch
from crispdrive.policy.ppo import build_actor_critic, ppo_update
from crispdrive.core.style import StyleSpace
from crispdrive.world_model.config import get_preset as wm_preset
from crispdrive.world_model.measurements import D_MEAS
from crispdrive.world_model.model import ObservedStates, WorldModel
from crispdrive.world_model.vae import ImageVAE


def demo_parts():
    cfg = wm_preset("demo")
    vae = ImageVAE(cfg.image_size, base_ch=cfg.vae_base_ch, latent_ch=cfg.vae_latent_ch).eval()
    torch.manual_seed(0)
    model = WorldModel(cfg, vae.latent_shape[-1]).eval()
    return model, vae


def synthetic_starts(model: WorldModel, n: int = 4096, context: int = 8) -> StartStates:
    c = model.cfg
    g = torch.Generator().manual_seed(0)

    def r(d):
        return torch.randn(n, d, generator=g)

    return StartStates(ObservedStates(r(c.d_h_ego), r(c.d_h_env), r(c.d_ego), r(c.d_env), r(c.d_ego), r(c.d_env)),
                       torch.arange(context - 1, n), context, meas=r(D_MEAS))


def bench_imagination(batch: int, updates: int = 3) -> dict:
    model, _ = demo_parts()
    for p in model.parameters():
        p.requires_grad_(False)
    cfg = policy_preset("demo").override(batch=batch)
    ac = build_actor_critic(model, cfg)
    opt = torch.optim.Adam(ac.parameters(), lr=cfg.lr)
    starts = synthetic_starts(model, context=cfg.context)
    t_roll, t_upd = [], []
    for k in range(updates + 1):
        gen = torch.Generator().manual_seed(k)
        t0 = time.perf_counter()
        ro = imagine_batch(model, ac, starts, StyleSpace(), batch, cfg.horizon, cfg.policy_input, gen,
                           cfg.obs_measurements)
        t1 = time.perf_counter()
        ppo_update(ac, opt, ro, cfg, gen)
        t2 = time.perf_counter()
        if k:  # the first is warm-up
            t_roll.append(t1 - t0), t_upd.append(t2 - t1)
    roll, upd = float(np.median(t_roll)), float(np.median(t_upd))
    steps = batch * cfg.horizon
    return {"batch": batch, "horizon": cfg.horizon, "rollout_s": roll, "update_s": upd,
            "imagined_steps_per_s_rollout": steps / roll, "imagined_steps_per_s_total": steps / (roll + upd)}


def bench_latency(reps: int = 200) -> dict:
    from crispdrive.eval.agents import CameraObservation
    from crispdrive.policy.agent import PolicyAgent
    from crispdrive.sim.cameras import CameraRig

    torch.set_num_threads(1)
    model, vae = demo_parts()
    cfg = policy_preset("demo")
    ac = build_actor_critic(model, cfg).eval()
    agent = PolicyAgent("bench", ac=ac, cfg=cfg, parts=(model, vae), stage="bench")
    agent.setup(0.5)
    rig = CameraRig.bench2drive(64, 64)
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 255, (6, 64, 64, 3), dtype=np.uint8)
    obs = CameraObservation(imgs, rig.extrinsics(), rig.intrinsics(), 8.0, 3, np.array([15.0, 1.0]), 0.0)
    for _ in range(10):
        agent.act(obs)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        agent.act(obs)
        times.append(time.perf_counter() - t0)
    ms = 1000 * np.asarray(times)
    return {"threads": 1, "median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)),
            "context": cfg.context}


def bench_grpo(run: Path, workers: int, groups: int = 2) -> dict:
    from crispdrive.policy.grpo import finetune

    import shutil
    import tempfile

    tmp = Path(tempfile.mkdtemp())
    try:
        shutil.copytree(run / "world_model" / "ckpt", tmp / "world_model" / "ckpt")
        shutil.copytree(run / "world_model" / "vae", tmp / "world_model" / "vae")
        shutil.copy(run / "world_model" / "config.json", tmp / "world_model" / "config.json")
        shutil.copytree(run / "policy", tmp / "policy")
        cfg = policy_preset("demo").override(grpo_updates=1, groups_per_update=groups, group_size=4,
                                             grpo_max_steps=200, workers=workers)
        t0 = time.time()
        m = finetune(tmp, cfg, progress=False)
        dt = time.time() - t0
        steps = m["last"]["steps"]
        return {"workers": workers, "rollouts": m["last"]["rollouts"], "control_steps": steps, "seconds": dt,
                "rollouts_per_s": m["last"]["rollouts"] / dt, "control_steps_per_s": steps / dt}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", default=None, help="trained run for the GRPO rollout benchmark")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    out = {"machine": platform.machine(), "torch": torch.__version__, "date": time.strftime("%Y-%m-%d")}
    out["imagination"] = [bench_imagination(b) for b in (1024, 4096)]
    out["latency"] = bench_latency()
    if args.run:
        out["grpo"] = [bench_grpo(Path(args.run), w) for w in (1, 2)]
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
