"""World-model throughput on this machine, in one run:

- training: sequence steps/s (= batch * seq_len / median seconds per update: loss, backward, Adam) of the two-branch
  world model and of the single-branch RSSM baseline of the same width (crispdrive.world_model.baselines), on a
  synthetic batch of each preset's shapes (ego measurements included); the two models' updates alternate so both see
  the same load, and process CPU seconds per update are reported beside wall seconds;
- imagination latency per step and per tau = 6 rollout (policy in the loop) at batch 1 and 1024, without and with
  the temporal module (gated cross-attention), and for the single-branch baseline.

Prints one line per measurement, then a JSON document and Markdown tables.

    python benchmarks/bench_world_model.py [--train-presets demo,paper] [--imagine-presets demo] [--steps 8]
                                           [--paper-steps 1] [--warmup 2] [--imagine-batches 1,1024]
                                           [--reps 30] [--reps-large 10] [--threads N] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from crispdrive.core.style import StyleSpace  # noqa: E402
from crispdrive.sim.env import AGENT_FEATURES  # noqa: E402
from crispdrive.core.reward import RAW_NAMES  # noqa: E402
from crispdrive.world_model.baselines import SingleBranchWorldModel, single_branch_loss  # noqa: E402
from crispdrive.world_model.config import PRESETS, WorldModelConfig, get_preset  # noqa: E402
from crispdrive.world_model.losses import world_model_loss  # noqa: E402
from crispdrive.world_model.model import WorldModel  # noqa: E402

MODELS = {"two-branch": (WorldModel, world_model_loss), "single-branch": (SingleBranchWorldModel, single_branch_loss)}


def synthetic_batch(cfg: WorldModelConfig, b: int, t: int, seed: int = 0) -> dict:
    """A batch of windows with every key the loss reads, in the shapes of `cfg` (latent maps of image_size / 8)."""
    hw = cfg.image_size // 8
    g = torch.Generator().manual_seed(seed)
    batch = {
        "lat_mean": torch.randn(b, t, cfg.num_cameras, cfg.vae_latent_ch, hw, hw, generator=g),
        "extrinsics": torch.randn(b, cfg.num_cameras, 3, 4, generator=g),
        "prev_action": torch.rand(b, t, 2, generator=g) * 2 - 1,
        "is_first": torch.zeros(b, t, dtype=torch.bool),
        "is_terminal": torch.zeros(b, t, dtype=torch.bool),
        "rel_grid_dist": (torch.rand(b, t, 8, 8, generator=g) < 0.2).to(torch.uint8),
        "rel_grid_ttc": (torch.rand(b, t, 8, 8, generator=g) < 0.1).to(torch.uint8),
        "speed": torch.rand(b, t, generator=g) * 12,
        "command": torch.randint(0, 6, (b, t), generator=g),
        "target_point": torch.randn(b, t, 2, generator=g) * 10,
        # the road-user records the lead readout reads (alpha_lead > 0, as on the debug and demo presets)
        "ego": torch.randn(b, t, 3, generator=g) * 5,
        "agents": torch.randn(b, t, 16, len(AGENT_FEATURES), generator=g) * 20,
        "agents_mask": torch.ones(b, t, 16, dtype=torch.bool),
    }
    batch["is_first"][:, 0] = True
    for k in RAW_NAMES:
        batch[f"rt_{k}"] = torch.rand(b, t, generator=g)
    return batch


def train_rates(preset: str, steps: int, warmup: int) -> list[dict]:
    """Median seconds per update of each model in MODELS on one fixed batch. The models' updates alternate, so both
    see the same load on a shared machine."""
    cfg = get_preset(preset)
    b, t = cfg.batch_size, cfg.seq_len
    batch = synthetic_batch(cfg, b, t)
    style = StyleSpace()
    runs = {}
    for kind, (cls, loss_fn) in MODELS.items():
        torch.manual_seed(0)
        model = cls(cfg, cfg.image_size // 8)
        runs[kind] = (model, loss_fn, torch.optim.Adam(model.parameters(), lr=cfg.lr), [], [])
    for k in range(warmup + steps):
        for model, loss_fn, opt, times, cpu in runs.values():
            t0, c0 = time.perf_counter(), time.process_time()
            out = loss_fn(model, batch, style, torch.Generator().manual_seed(k))
            opt.zero_grad(set_to_none=True)
            out.total.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    res = []
    for kind, (model, _, _, times, cpu) in runs.items():
        dt = float(np.median(times[warmup:]))
        res.append({"preset": preset, "model": kind, "batch": b, "seq_len": t, "updates_timed": steps,
                    "warmup": warmup, "s_per_update": dt, "sequence_steps_per_s": b * t / dt,
                    "cpu_s_per_update": float(np.median(cpu[warmup:])),
                    "params_M": sum(p.numel() for p in model.parameters()) / 1e6})
    return res


@torch.no_grad()
def imagine_latency(preset: str, kind: str, temporal: str, batch: int = 1, tau: int = 6, reps: int = 30) -> dict:
    cfg = get_preset(preset).override(temporal=temporal)
    cls, _ = MODELS[kind]
    torch.manual_seed(0)
    model = cls(cfg, cfg.image_size // 8).eval()
    traj = model.observe_batch(synthetic_batch(cfg, batch, 4))
    policy = lambda f: torch.tanh(f[:, :2])  # noqa: E731
    for _ in range(3):
        model.imagine(traj, 3, tau, policy=policy)
    t0 = time.perf_counter()
    for _ in range(reps):
        model.imagine(traj, 3, tau, policy=policy)
    per = (time.perf_counter() - t0) / reps
    return {"preset": preset, "model": kind, "temporal": temporal if kind == "two-branch" else "-", "batch": batch,
            "tau": tau, "reps": reps, "ms_per_rollout": 1000 * per, "ms_per_step": 1000 * per / tau}


def markdown(res: dict) -> str:
    lines = ["| preset | model | batch × seq | params | s / update | CPU s / update | sequence steps / s |",
             "|---|---|---|---|---|---|---|"]
    for r in res["train"]:
        lines.append(f"| {r['preset']} | {r['model']} | {r['batch']} × {r['seq_len']} | {r['params_M']:.2f} M | "
                     f"{r['s_per_update']:.3g} | {r['cpu_s_per_update']:.3g} | {r['sequence_steps_per_s']:.0f} |")
    lines += ["", "| preset | model | temporal | batch | ms / rollout (τ = 6) | ms / step |",
              "|---|---|---|---|---|---|"]
    for r in res["imagine"]:
        lines.append(f"| {r['preset']} | {r['model']} | {r['temporal']} | {r['batch']} | {r['ms_per_rollout']:.1f} | "
                     f"{r['ms_per_step']:.2f} |")
    return "\n".join(lines)


def _names(p: argparse.ArgumentParser, flag: str, spec: str) -> list[str]:
    out = [x for x in spec.split(",") if x]
    bad = [x for x in out if x not in PRESETS]
    if bad:
        p.error(f"{flag}: unknown presets {bad}; known: {', '.join(PRESETS)}")
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--train-presets", default="demo,paper")
    p.add_argument("--imagine-presets", default="demo")
    p.add_argument("--steps", type=int, default=8, help="timed updates per model (after 2 warm-up updates)")
    p.add_argument("--paper-steps", type=int, default=1,
                   help="timed updates for the paper preset (no warm-up: one update takes minutes on a CPU)")
    p.add_argument("--warmup", type=int, default=2, help="warm-up updates per model (not on the paper preset)")
    p.add_argument("--imagine-batches", default="1,1024", help="imagination batch sizes, comma-separated")
    p.add_argument("--reps", type=int, default=30, help="timed rollouts at batch 1")
    p.add_argument("--reps-large", type=int, default=10, help="timed rollouts at the larger batches")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads (default: torch's choice; 1 is robust to other jobs on a shared machine)")
    p.add_argument("--json", default=None, help="also write the JSON document here")
    args = p.parse_args(argv)
    train_presets = _names(p, "--train-presets", args.train_presets)
    imagine_presets = _names(p, "--imagine-presets", args.imagine_presets)
    try:
        batches = [int(x) for x in args.imagine_batches.split(",") if x]
    except ValueError:
        batches = [0]
    if any(b < 1 for b in batches):
        p.error(f"--imagine-batches {args.imagine_batches!r} must be comma-separated batch sizes >= 1")
    for flag, v, lo in (("--steps", args.steps, 1), ("--paper-steps", args.paper_steps, 1),
                        ("--warmup", args.warmup, 0), ("--reps", args.reps, 1), ("--reps-large", args.reps_large, 1)):
        if v < lo:
            p.error(f"{flag} {v} must be >= {lo}")
    if args.threads:
        torch.set_num_threads(args.threads)
    res = {"threads": torch.get_num_threads(), "torch": torch.__version__, "train": [], "imagine": []}
    for pr in train_presets:
        steps, warmup = (args.paper_steps, 0) if pr == "paper" else (args.steps, args.warmup)
        for r in train_rates(pr, steps, warmup):
            res["train"].append(r)
            print(r, flush=True)
    for pr in imagine_presets:
        for b in batches:
            reps = args.reps_large if b > 1 else args.reps
            for kind, tmp in (("two-branch", "none"), ("two-branch", "gated_xattn"), ("single-branch", "none")):
                res["imagine"].append(imagine_latency(pr, kind, tmp, batch=b, reps=reps))
                print(res["imagine"][-1], flush=True)
    doc = json.dumps(res)
    print(doc)
    print(markdown(res))
    if args.json:
        with open(args.json, "w") as f:
            f.write(doc)
    return res


if __name__ == "__main__":
    main()
