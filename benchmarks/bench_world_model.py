"""World-model throughput on this machine: training sequence steps/s per preset (on a synthetic latent cache of the
preset's shapes) and imagination latency (per step and for a tau = 6 rollout) with and without the temporal module.

    python benchmarks/bench_world_model.py [--presets debug,demo] [--steps 10]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from world_model.test_train import make_cache  # noqa: E402  (a synthetic cache of the right keys)

from crispdrive.policy.style import StyleSpace  # noqa: E402
from crispdrive.world_model.config import get_preset  # noqa: E402
from crispdrive.world_model.losses import world_model_loss  # noqa: E402
from crispdrive.world_model.model import WorldModel  # noqa: E402


def train_rate(preset: str, steps: int) -> dict:
    cfg = get_preset(preset)
    hw = cfg.image_size // 8
    b, t = cfg.batch_size, cfg.seq_len
    g = torch.Generator().manual_seed(0)
    batch = {
        "lat_mean": torch.randn(b, t, cfg.num_cameras, cfg.vae_latent_ch, hw, hw, generator=g),
        "extrinsics": torch.randn(b, cfg.num_cameras, 3, 4, generator=g),
        "prev_action": torch.rand(b, t, 2, generator=g), "is_first": torch.zeros(b, t, dtype=torch.bool),
        "is_terminal": torch.zeros(b, t, dtype=torch.bool),
        "rel_grid_dist": (torch.rand(b, t, 8, 8, generator=g) < 0.2).to(torch.uint8),
        "rel_grid_ttc": (torch.rand(b, t, 8, 8, generator=g) < 0.1).to(torch.uint8),
    }
    for k in ("n_pass", "dest_reached", "v_parallel", "v_perp", "d_perp", "collision", "collision_speed"):
        batch[f"rt_{k}"] = torch.rand(b, t, generator=g)
    model = WorldModel(cfg, hw)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    style = StyleSpace()
    times = []
    for k in range(steps + 2):
        t0 = time.perf_counter()
        out = world_model_loss(model, batch, style, torch.Generator().manual_seed(k))
        opt.zero_grad()
        out.total.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    dt = float(np.median(times[2:]))
    return {"preset": preset, "batch": b, "seq_len": t, "s_per_update": dt, "sequence_steps_per_s": b * t / dt,
            "params_M": sum(p.numel() for p in model.parameters()) / 1e6}


@torch.no_grad()
def imagine_latency(preset: str, temporal: str, batch: int = 1, tau: int = 6, reps: int = 30) -> dict:
    cfg = get_preset(preset).override(temporal=temporal)
    hw = cfg.image_size // 8
    model = WorldModel(cfg, hw).eval()
    lat = torch.randn(batch, 4, cfg.num_cameras, cfg.vae_latent_ch, hw, hw)
    traj = model.observe(lat, torch.randn(batch, cfg.num_cameras, 3, 4), torch.zeros(batch, 4, 2),
                         torch.zeros(batch, 4, dtype=torch.bool))
    policy = lambda f: torch.tanh(f[:, :2])  # noqa: E731
    for _ in range(3):
        model.imagine(traj, 3, tau, policy=policy)
    t0 = time.perf_counter()
    for _ in range(reps):
        model.imagine(traj, 3, tau, policy=policy)
    per = (time.perf_counter() - t0) / reps
    return {"preset": preset, "temporal": temporal, "batch": batch, "tau": tau, "ms_per_rollout": 1000 * per,
            "ms_per_step": 1000 * per / tau}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--presets", default="debug,demo")
    p.add_argument("--steps", type=int, default=8)
    args = p.parse_args()
    torch.manual_seed(0)
    res = {"threads": torch.get_num_threads(), "train": [], "imagine": []}
    for pr in args.presets.split(","):
        res["train"].append(train_rate(pr, args.steps))
        print(res["train"][-1], flush=True)
        for tmp in ("none", "gated_xattn"):
            for b in (1, 1024):
                res["imagine"].append(imagine_latency(pr, tmp, batch=b, reps=10 if b > 1 else 30))
                print(res["imagine"][-1], flush=True)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
