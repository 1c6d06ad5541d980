"""Imagination speed (issue 25, items 1, 2 and 5): PPO's imagined steps/s and the temporal module's share of an
imagined step, each as a ratio in one run against the code path before the issue (`reference_paths.py`),
with the roofline that bounds them on this machine.

    python benchmarks/bench_imagination.py [--preset demo] [--batch 1024] [--tau 6] [--reps 5] [--threads 2]
                                           [--json out.json]

Measured, on the `--preset` world-model and policy shapes with random weights (the speed does not depend on them):

- **PPO rollout** (`crispdrive.policy.imagination.imagine_batch`: the policy samples every action, the world model
  steps, then reward, continuation and critic over the rollout), imagined steps/s at `--batch`, τ = `--tau`, with the
  model's `imagine` and with the reference paths in its place, interleaved repetitions of one process.
- **An imagined step of the world model alone** (`WorldModel.imagine` with a one-op policy, context 1), ms per step at
  batch 1 and at `--batch`, for `temporal=none` and `gated_xattn`: the temporal module's share, new and reference.
- **The roofline**: FLOPs per imagined PPO step (torch.utils.flop_counter) and the machine's fp32 matmul rate
  (a (batch × 512) @ (512 × 512) product), so steps/s ≤ rate / FLOPs whatever the code does.
- **Agreement**: the largest difference between the two paths' imagined features (same weights, same noise).

The reference (`reference_paths.use_reference`): at every imagined step it recomputes ẽ and the head features over
the whole causal prefix (`WorldModel.decide`), the temporal module re-projects all m history entries
(`TemporalRefiner.forward` on raw priors), and the relevance module forms every region's projections. The model's
`imagine` computes the newest row only (`decide_last`), keeps the history encoded (each entry projected once, when
pushed) and pools the regions before projecting them.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing
sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling scripts' synthetic inputs

from crispdrive.core.style import StyleSpace  # noqa: E402
from crispdrive.policy.config import get_preset as policy_preset  # noqa: E402
from crispdrive.policy.imagination import imagine_batch  # noqa: E402
from crispdrive.policy.ppo import build_actor_critic  # noqa: E402
from crispdrive.world_model.config import PRESETS  # noqa: E402
from crispdrive.world_model.config import get_preset as wm_preset  # noqa: E402
from crispdrive.world_model.model import WorldModel  # noqa: E402
from bench_policy import synthetic_starts  # noqa: E402
from bench_world_model import synthetic_batch  # noqa: E402
from reference_paths import use_reference  # noqa: E402


def _parts(preset: str, temporal: str | None = None, batch: int | None = None):
    cfg = wm_preset(preset)
    if temporal is not None:
        cfg = cfg.override(temporal=temporal)
    torch.manual_seed(0)
    model = WorldModel(cfg, cfg.image_size // 8).eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model


def _starts(model: WorldModel, n: int, context: int):
    return synthetic_starts(model, n=n, context=context)


def _timed(fn, reps: int) -> list[float]:
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _median(xs: list[float]) -> float:
    xs = sorted(xs)
    return xs[len(xs) // 2]


@torch.inference_mode()
def ppo_rollout(preset: str, batch: int, tau: int, reps: int) -> dict:
    """imagine_batch with the model's imagine, with the reference, and with the model's imagine on temporal=none
    (the temporal module's share of PPO's imagined step), interleaved; steps/s and the paths' agreement."""
    cfg = policy_preset(preset).override(batch=batch, horizon=tau, minibatches=1)  # (no update runs here)
    paths = {}
    for name, temporal in (("new", None), ("reference", None), ("no_temporal", "none")):
        model = _parts(preset, temporal)
        torch.manual_seed(1)  # the same actor-critic weights on every path
        ac = build_actor_critic(model, cfg)
        starts = _starts(model, max(4 * batch, 64), cfg.context)
        paths[name] = (use_reference(model) if name == "reference" else model, ac, starts)

    def run(name, seed=0):
        m, ac, starts = paths[name]
        torch.manual_seed(seed)  # the prior's rsample draws from the global generator
        return imagine_batch(m, ac, starts, StyleSpace(), batch, tau, cfg.policy_input,
                             torch.Generator().manual_seed(seed), cfg.obs_measurements)

    a, b = run("new"), run("reference")
    diff = max(float((x - y).abs().max()) for x, y in ((a.inputs, b.inputs), (a.rewards, b.rewards),
                                                       (a.values, b.values), (a.continues, b.continues)))
    times = {name: [] for name in paths}
    for rep in range(reps + 1):  # interleaved, so that a change of machine load hits every path alike
        for name in paths:
            t = _timed(lambda: run(name), 1)
            if rep:
                times[name] += t
    steps = batch * tau
    rate = {name: steps / _median(t) for name, t in times.items()}
    # the share within each repetition (the two paths ran one after the other there), then the median and the
    # quartiles over repetitions: less sensitive to a change of machine speed than the ratio of the two medians
    paired = sorted(a / b - 1 for a, b in zip(times["new"], times["no_temporal"]))
    return {"batch": batch, "tau": tau, "reps": reps, "steps_per_s": rate["new"],
            "reference_steps_per_s": rate["reference"], "speedup": rate["new"] / rate["reference"],
            "no_temporal_steps_per_s": rate["no_temporal"],
            "temporal_share": rate["no_temporal"] / rate["new"] - 1,
            "temporal_share_paired": _median(paired),
            "temporal_share_paired_quartiles": [paired[len(paired) // 4], paired[(3 * len(paired)) // 4]],
            "max_abs_diff": diff}


@torch.inference_mode()
def world_model_step(preset: str, batch: int, tau: int, reps: int) -> dict:
    """ms per imagined step of WorldModel.imagine alone, temporal none / gated_xattn, new and reference paths, the
    four interleaved within every repetition (so that load changes hit all alike); medians."""
    runs = {}
    for temporal in ("none", "gated_xattn"):
        model = _parts(preset, temporal)
        traj = model.observe_batch(synthetic_batch(model.cfg, batch, 4))
        for path, m in (("new", model), ("reference", use_reference(model))):
            runs[temporal, path] = (lambda m=m, traj=traj: m.imagine(traj, 3, tau, policy=_one_op_policy))
    times = {key: [] for key in runs}
    for rep in range(reps + 2):
        for key, fn in runs.items():
            t = _timed(fn, 1)
            if rep >= 2:  # two warm-up rounds
                times[key] += t
    ms = {key: 1000 * _median(t) / tau for key, t in times.items()}
    from torch.utils.flop_counter import FlopCounterMode

    flops = {}
    for temporal in ("none", "gated_xattn"):
        with FlopCounterMode(display=False) as fc:
            runs[temporal, "new"]()
        flops[temporal] = fc.get_total_flops()
    rows = {k: {"ms_per_step": ms[k, "new"], "reference_ms_per_step": ms[k, "reference"]}
            for k in ("none", "gated_xattn")}
    return {"batch": batch, "tau": tau, "reps": reps, "variants": rows,
            "temporal_share": ms["gated_xattn", "new"] / ms["none", "new"] - 1,
            "reference_temporal_share": ms["gated_xattn", "reference"] / ms["none", "reference"] - 1,
            "temporal_flop_share": flops["gated_xattn"] / flops["none"] - 1}


def _one_op_policy(features):
    return torch.tanh(features[:, :2])


def _flops_per_step(preset: str, batch: int, tau: int, temporal: str | None = None) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    model = _parts(preset, temporal)
    cfg = policy_preset(preset).override(batch=batch, horizon=tau, minibatches=1)
    ac = build_actor_critic(model, cfg)
    starts = _starts(model, max(4 * batch, 64), cfg.context)
    with FlopCounterMode(display=False) as fc:
        imagine_batch(model, ac, starts, StyleSpace(), batch, tau, cfg.policy_input, torch.Generator().manual_seed(0),
                      cfg.obs_measurements)
    return fc.get_total_flops() / (batch * tau)


@torch.inference_mode()
def roofline(preset: str, batch: int, tau: int) -> dict:
    """FLOPs per imagined PPO step (with and without the temporal module) and the matmul rate of this machine: the
    bound on imagined steps/s, and the temporal module's share of the step's arithmetic."""
    flops_per_step = _flops_per_step(preset, batch, tau)
    no_temporal = _flops_per_step(preset, batch, tau, "none")
    x, w = torch.randn(batch, 512), torch.randn(512, 512)
    x @ w
    t = _median(_timed(lambda: [x @ w for _ in range(20)], 5)) / 20
    rate = 2 * batch * 512 * 512 / t
    return {"flops_per_step": flops_per_step, "no_temporal_flops_per_step": no_temporal,
            "temporal_flop_share": flops_per_step / no_temporal - 1, "matmul_flops_per_s": rate,
            "bound_steps_per_s": rate / flops_per_step}


def markdown(res: dict) -> str:
    w, r = res["wm_step"], res["roofline"]
    lines = []
    for p in res["ppo"]:
        lines.append(f"PPO rollout, batch {p['batch']}, τ = {p['tau']}: **{p['steps_per_s']:,.0f}** imagined steps/s "
                     f"(reference {p['reference_steps_per_s']:,.0f}; ×{p['speedup']:.2f}), largest difference "
                     f"{p['max_abs_diff']:.1e}; without the temporal module {p['no_temporal_steps_per_s']:,.0f} "
                     f"(its share of PPO's imagined step {100 * p['temporal_share']:+.1f} %; within each repetition "
                     f"median {100 * p['temporal_share_paired']:+.1f} %, quartiles "
                     f"{100 * p['temporal_share_paired_quartiles'][0]:+.1f} / "
                     f"{100 * p['temporal_share_paired_quartiles'][1]:+.1f} %)")
    lines += [f"roofline: {r['flops_per_step'] / 1e6:.2f} MFLOP per imagined step, matmul "
              f"{r['matmul_flops_per_s'] / 1e9:.1f} GFLOP/s → at most {r['bound_steps_per_s']:,.0f} steps/s; the "
              f"temporal module adds {100 * r['temporal_flop_share']:.1f} % of the step's FLOPs", "",
              "| batch | temporal | ms / imagined step of the world model | reference |", "|---|---|---|---|"]
    for row in w:
        for kind, v in row["variants"].items():
            lines.append(f"| {row['batch']} | {kind} | {v['ms_per_step']:.3f} | {v['reference_ms_per_step']:.3f} |")
    lines.append("")
    for row in w:
        lines.append(f"temporal module's share of the world model's step at batch {row['batch']}: "
                     f"{100 * row['temporal_share']:+.1f} % (reference {100 * row['reference_temporal_share']:+.1f} %;"
                     f" in FLOPs {100 * row['temporal_flop_share']:+.1f} %)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="demo", choices=sorted(PRESETS))
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--tau", type=int, default=6)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    for name in ("batch", "tau", "reps"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.threads is not None:
        if args.threads < 1:
            ap.error(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    res = {"machine": platform.node(), "threads": torch.get_num_threads(), "preset": args.preset,
           "ppo": [ppo_rollout(args.preset, b, args.tau, args.reps if b > 1 else max(args.reps, 30))
                   for b in sorted({1, args.batch})],
           "wm_step": [world_model_step(args.preset, b, args.tau, args.reps if b > 1 else max(args.reps, 100))
                       for b in sorted({1, args.batch})],
           "roofline": roofline(args.preset, args.batch, args.tau)}
    print(markdown(res))
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
