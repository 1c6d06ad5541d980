"""The `paper` preset on a GPU: world-model updates/s, imagined steps/s and peak GPU memory.

- updates/s: the training step of `crispdrive train-world-model` (crispdrive.world_model.train) on one synthetic
  batch of the preset's shapes — on the paper preset the pixel path: uint8 camera windows through the jointly
  trained VAE, L_w, backward, gradient clipping, fused Adam — under the preset's (or `--amp`'s) autocast;
- imagined steps/s: PPO's imagination (crispdrive.policy.imagination.imagine_batch: prior rollout with the policy in
  the loop) at `--imagine-batch` x the policy preset's horizon, from synthetic start states, in fp32 (`amp` is the
  dynamics' training switch: the Beta policy's sampler has no bf16 kernel);
- peak GPU memory (torch.cuda.max_memory_allocated) of each, on CUDA.

On a CUDA device it runs the paper preset; without one (or with --device cpu) it runs the `debug` preset on the
pixel path at a tiny size, so the same code is exercised on a CPU (tests/world_model/test_bench_gpu.py). Prints one
line per measurement and a JSON document.

    python benchmarks/bench_gpu.py [--device auto] [--preset paper] [--amp bf16] [--steps 10] [--warmup 3]
                                   [--imagine-batch 1024] [--set KEY=VALUE] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import torch

from crispdrive.utils.overrides import parse_overrides
from crispdrive.policy.config import get_preset as policy_preset
from crispdrive.policy.imagination import StartStates, imagine_batch
from crispdrive.policy.inputs import D_MEAS
from crispdrive.policy.ppo import build_actor_critic
from crispdrive.core.style import StyleSpace
from crispdrive.core.reward import RAW_NAMES
from crispdrive.utils.device import autocast, resolve_device, to_device
from crispdrive.world_model.config import WorldModelConfig, get_preset
from crispdrive.world_model.model import ObservedStates
from crispdrive.world_model.checkpoint import make_world_model
from crispdrive.world_model.train import _adam, _loss_fn


def synthetic_batch(cfg: WorldModelConfig, latent_hw: int) -> dict:
    """One window batch (B, T, ...) with every key the loss reads: raw uint8 images on the pixel path, VAE latents
    on the latent path."""
    b, t, n = cfg.batch_size, cfg.seq_len, cfg.num_cameras
    g = torch.Generator().manual_seed(0)
    batch = {"extrinsics": torch.randn(b, n, 3, 4, generator=g),
             "prev_action": torch.rand(b, t, 2, generator=g) * 2 - 1,
             "is_first": torch.zeros(b, t, dtype=torch.bool), "is_terminal": torch.zeros(b, t, dtype=torch.bool),
             "rel_grid_dist": (torch.rand(b, t, 8, 8, generator=g) < 0.2).to(torch.uint8),
             "rel_grid_ttc": (torch.rand(b, t, 8, 8, generator=g) < 0.1).to(torch.uint8),
             "speed": torch.rand(b, t, generator=g) * 12, "command": torch.randint(0, 6, (b, t), generator=g),
             "target_point": torch.randn(b, t, 2, generator=g) * 10}
    if cfg.recon_target == "pixels":
        s = cfg.image_size
        batch["images"] = torch.randint(0, 256, (b, t, n, s, s, 3), dtype=torch.uint8, generator=g)
    else:
        batch["lat_mean"] = torch.randn(b, t, n, cfg.vae_latent_ch, latent_hw, latent_hw, generator=g)
    batch["is_first"][:, 0] = True
    for k in RAW_NAMES:
        batch[f"rt_{k}"] = torch.rand(b, t, generator=g)
    if cfg.alpha_lead > 0:
        batch["ego"] = torch.randn(b, t, 3, generator=g)
        batch["agents"] = torch.randn(b, t, 3, 10, generator=g) * 20
        batch["agents_mask"] = torch.ones(b, t, 3, dtype=torch.bool)
    return batch


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_reset(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def _peak_gib(device: torch.device) -> float | None:
    return torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None


def bench_updates(cfg: WorldModelConfig, device: torch.device, steps: int, warmup: int) -> tuple[dict, object]:
    """Median seconds of one world-model training step (batch moved to the device each step, as in training)."""
    from crispdrive.world_model.losses import LatentRecon

    vae = None
    if cfg.recon_target == "pixels":
        from crispdrive.world_model.pixels import PixelRecon
        from crispdrive.world_model.vae import ImageVAE

        vae = ImageVAE(cfg.image_size, base_ch=cfg.vae_base_ch, latent_ch=cfg.vae_latent_ch).to(device).train()
        recon, latent_hw = PixelRecon(vae), vae.latent_shape[-1]
    else:
        recon, latent_hw = LatentRecon(), cfg.image_size // 8
    torch.manual_seed(cfg.seed)
    model = make_world_model(cfg, latent_hw).to(device)
    params = list(model.parameters()) + (list(vae.parameters()) if vae is not None else [])
    opt = _adam(params, cfg.lr)
    host = synthetic_batch(cfg, latent_hw)
    style = StyleSpace()
    _peak_reset(device)
    times = []
    for k in range(warmup + steps):
        _sync(device)
        t0 = time.perf_counter()
        batch = to_device(host, device)
        with autocast(device, cfg.amp):
            out = _loss_fn(cfg)(model, batch, style, torch.Generator().manual_seed(k), recon=recon)
        opt.zero_grad(set_to_none=True)
        out.total.backward()
        gn = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.found_inf = (~(torch.isfinite(out.total.detach()) & torch.isfinite(gn))).float()
        opt.step()
        _sync(device)
        if k >= warmup:
            times.append(time.perf_counter() - t0)
    sec = statistics.median(times)
    return {"updates_per_s": 1.0 / sec, "seconds_per_update": sec, "batch": cfg.batch_size, "seq_len": cfg.seq_len,
            "sequence_steps_per_s": cfg.batch_size * cfg.seq_len / sec, "peak_gib": _peak_gib(device),
            "loss": float(out.total.detach())}, model


def synthetic_starts(model, n: int, context: int, device: torch.device) -> StartStates:
    c = model.cfg
    g = torch.Generator().manual_seed(0)

    def r(d):
        return torch.randn(n, d, generator=g)

    states = ObservedStates(r(c.d_h_ego), r(c.d_h_env), r(c.d_ego), r(c.d_env), r(c.d_ego), r(c.d_env))
    return StartStates(states, torch.arange(context - 1, n), context, meas=r(D_MEAS)).to(device)


@torch.no_grad()
def bench_imagination(model, policy: str, batch: int, device: torch.device, reps: int) -> dict:
    """In fp32, as PPO runs it: the Beta policy's sampler has no bf16 kernel (amp is the dynamics' training)."""
    cfg = policy_preset(policy).override(batch=batch)
    model = model.eval()
    ac = build_actor_critic(model, cfg).to(device)
    starts = synthetic_starts(model, max(4 * batch, 64), cfg.context, device)
    space = StyleSpace()
    _peak_reset(device)
    times = []
    for k in range(reps + 1):
        _sync(device)
        t0 = time.perf_counter()
        imagine_batch(model, ac, starts, space, batch, cfg.horizon, cfg.policy_input,
                      torch.Generator().manual_seed(k), cfg.obs_measurements)
        _sync(device)
        if k:  # the first is warm-up
            times.append(time.perf_counter() - t0)
    sec = statistics.median(times)
    return {"imagined_steps_per_s": batch * cfg.horizon / sec, "batch": batch, "horizon": cfg.horizon,
            "seconds_per_rollout": sec, "peak_gib": _peak_gib(device)}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    p.add_argument("--preset", default=None, help="world-model preset (default: paper on CUDA, debug on the CPU)")
    p.add_argument("--policy-preset", default=None, help="policy preset (default: the world-model preset's name)")
    p.add_argument("--amp", default=None, help="off | bf16 (default: the preset's)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="world-model config override (repeatable)")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--imagine-batch", type=int, default=None, help="default: 1024 on CUDA, 64 on the CPU")
    p.add_argument("--imagine-reps", type=int, default=5)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    device = resolve_device(args.device)
    on_gpu = device.type == "cuda"
    preset = args.preset or ("paper" if on_gpu else "debug")
    parsed = parse_overrides(args.set, get_preset(preset))
    over = {"recon_target": "pixels", **parsed} if not on_gpu and args.preset is None else parsed
    if args.amp is not None:
        over["amp"] = args.amp
    cfg = get_preset(preset).override(**over)
    policy = args.policy_preset or (preset if preset in ("debug", "demo", "paper") else "demo")
    result = {"device": str(device), "device_name": torch.cuda.get_device_name(device) if on_gpu else platform.processor()
              or platform.machine(), "torch": torch.__version__, "preset": preset, "overrides": over,
              "amp": cfg.amp, "recon_target": cfg.recon_target, "cpu_threads": torch.get_num_threads()}
    upd, model = bench_updates(cfg, device, args.steps, args.warmup)
    result["world_model"] = upd
    print(f"world model ({preset}, {cfg.recon_target}, amp={cfg.amp}) on {device}: {upd['updates_per_s']:.3f} "
          f"updates/s ({upd['sequence_steps_per_s']:.1f} sequence steps/s), peak {upd['peak_gib']} GiB")
    im = bench_imagination(model, policy, args.imagine_batch or (1024 if on_gpu else 64), device, args.imagine_reps)
    result["imagination"] = im
    print(f"imagination (batch {im['batch']} x horizon {im['horizon']}): {im['imagined_steps_per_s']:.0f} "
          f"imagined steps/s, peak {im['peak_gib']} GiB")
    print(json.dumps(result, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return result


if __name__ == "__main__":
    main()
