"""Policy-stage throughput on this machine:

- imagined steps/s of PPO (rollout + update) at batch >= 1024 on the demo world model's shapes (random weights);
- policy latency per control step on one CPU core: 6 camera images at 64x64 -> VAE encoder -> posterior update ->
  e~ -> action (the camera-only PolicyAgent, demo shapes);
- closed-loop GRPO rollouts/s with 1 and 2 workers (needs a trained run: --run RUN, e.g. demo_out/run).

    python benchmarks/bench_policy.py [--run demo_out/run] [--json out.json]
                                      [--preset demo] [--batches 1024,4096] [--updates 3] [--latency-reps 200]
                                      [--grpo-workers 1,2] [--grpo-groups 2] [--grpo-group-size 4]
                                      [--grpo-max-steps 200]

--preset names the world-model and policy presets whose shapes are measured (debug: a smoke test) and the policy
preset of the GRPO run (RUN's policy must have been trained with it).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from crispdrive.policy.config import PRESETS as POLICY_PRESETS  # noqa: E402
from crispdrive.policy.config import get_preset as policy_preset  # noqa: E402
from crispdrive.policy.imagination import StartStates, imagine_batch  # noqa: E402
from crispdrive.policy.ppo import build_actor_critic, ppo_update  # noqa: E402
from crispdrive.core.style import StyleSpace  # noqa: E402
from crispdrive.world_model.config import PRESETS as WM_PRESETS  # noqa: E402
from crispdrive.world_model.config import get_preset as wm_preset  # noqa: E402
from crispdrive.world_model.measurements import D_MEAS  # noqa: E402
from crispdrive.world_model.model import ObservedStates, WorldModel  # noqa: E402
from crispdrive.world_model.vae import ImageVAE  # noqa: E402


def demo_parts(preset: str = "demo"):
    cfg = wm_preset(preset)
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


def bench_imagination(batch: int, updates: int = 3, preset: str = "demo") -> dict:
    model, _ = demo_parts(preset)
    for p in model.parameters():
        p.requires_grad_(False)
    cfg = policy_preset(preset).override(batch=batch)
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
    return {"preset": preset, "batch": batch, "horizon": cfg.horizon, "rollout_s": roll, "update_s": upd,
            "imagined_steps_per_s_rollout": steps / roll, "imagined_steps_per_s_total": steps / (roll + upd)}


def bench_latency(reps: int = 200, preset: str = "demo") -> dict:
    from crispdrive.eval.agents import CameraObservation
    from crispdrive.policy.agent import PolicyAgent
    from crispdrive.sim.cameras import CameraRig

    torch.set_num_threads(1)  # left at 1: the GRPO runs after it were measured so (BENCHMARKS.md)
    model, vae = demo_parts(preset)
    cfg = policy_preset(preset)
    ac = build_actor_critic(model, cfg).eval()
    agent = PolicyAgent("bench", ac=ac, cfg=cfg, parts=(model, vae), stage="bench")
    agent.setup(0.5)
    size = model.cfg.image_size  # 64 on demo
    rig = CameraRig.bench2drive(size, size)
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 255, (6, size, size, 3), dtype=np.uint8)
    obs = CameraObservation(imgs, rig.extrinsics(), rig.intrinsics(), 8.0, 3, np.array([15.0, 1.0]), 0.0)
    for _ in range(10):
        agent.act(obs)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        agent.act(obs)
        times.append(time.perf_counter() - t0)
    ms = 1000 * np.asarray(times)
    return {"preset": preset, "threads": 1, "median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)),
            "context": cfg.context}


def bench_grpo(run: Path, workers: int, groups: int = 2, preset: str = "demo", max_steps: int = 200,
               group_size: int = 4) -> dict:
    from crispdrive.policy.grpo import finetune

    import shutil
    import tempfile

    tmp = Path(tempfile.mkdtemp())
    try:
        shutil.copytree(run / "world_model" / "ckpt", tmp / "world_model" / "ckpt")
        shutil.copytree(run / "world_model" / "vae", tmp / "world_model" / "vae")
        shutil.copy(run / "world_model" / "config.json", tmp / "world_model" / "config.json")
        shutil.copytree(run / "policy", tmp / "policy")
        cfg = policy_preset(preset).override(grpo_updates=1, groups_per_update=groups, group_size=group_size,
                                             grpo_max_steps=max_steps, workers=workers)
        t0 = time.time()
        m = finetune(tmp, cfg, progress=False)
        dt = time.time() - t0
        steps = m["last"]["steps"]
        return {"workers": workers, "rollouts": m["last"]["rollouts"], "control_steps": steps, "seconds": dt,
                "rollouts_per_s": m["last"]["rollouts"] / dt, "control_steps_per_s": steps / dt}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _counts(ap: argparse.ArgumentParser, flag: str, spec: str) -> list[int]:
    try:
        out = [int(x) for x in spec.split(",") if x]
    except ValueError:
        out = []
    if not out or any(x < 1 for x in out):
        ap.error(f"{flag} {spec!r} must be comma-separated counts >= 1")
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", default=None, help="trained run for the GRPO rollout benchmark")
    ap.add_argument("--json", default=None)
    ap.add_argument("--preset", default="demo", help="world-model and policy preset of the shapes (debug | demo | paper)")
    ap.add_argument("--batches", default="1024,4096", help="imagination batch sizes, comma-separated")
    ap.add_argument("--updates", type=int, default=3, help="timed PPO updates per batch size (after one warm-up)")
    ap.add_argument("--latency-reps", type=int, default=200, help="timed control steps of the latency benchmark")
    ap.add_argument("--grpo-workers", default="1,2", help="GRPO worker counts to time with --run, comma-separated")
    ap.add_argument("--grpo-max-steps", type=int, default=200, help="control steps per GRPO rollout")
    ap.add_argument("--grpo-groups", type=int, default=2, help="GRPO groups of the one timed update")
    ap.add_argument("--grpo-group-size", type=int, default=4, help="closed-loop rollouts per GRPO group (K)")
    args = ap.parse_args(argv)
    if args.preset not in WM_PRESETS or args.preset not in POLICY_PRESETS:
        ap.error(f"--preset {args.preset!r}; allowed: {', '.join(p for p in WM_PRESETS if p in POLICY_PRESETS)}")
    batches = _counts(ap, "--batches", args.batches)
    grpo_workers = _counts(ap, "--grpo-workers", args.grpo_workers)
    for flag, v in (("--updates", args.updates), ("--latency-reps", args.latency_reps),
                    ("--grpo-max-steps", args.grpo_max_steps), ("--grpo-groups", args.grpo_groups)):
        if v < 1:
            ap.error(f"{flag} {v} must be >= 1")
    if args.grpo_group_size < 2:
        ap.error(f"--grpo-group-size {args.grpo_group_size} must be >= 2 (a group's returns are normalised)")
    if args.run and not (Path(args.run) / "policy").is_dir():
        ap.error(f"--run {args.run}: no policy/ (train one with crispdrive train-policy --run {args.run} first)")
    out = {"machine": platform.machine(), "torch": torch.__version__, "date": time.strftime("%Y-%m-%d"),
           "preset": args.preset}
    out["imagination"] = [bench_imagination(b, args.updates, args.preset) for b in batches]
    out["latency"] = bench_latency(args.latency_reps, args.preset)
    if args.run:
        out["grpo"] = [bench_grpo(Path(args.run), w, args.grpo_groups, args.preset, args.grpo_max_steps,
                                  args.grpo_group_size)
                       for w in grpo_workers]
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
