"""Does the length of e~'s causal prefix matter? Training computes e~ over the prefix inside a window (up to seq_len
model steps); the driving agent and imagination over its last `context` posterior states (+ tau imagined ones).

    python benchmarks/prefix_length.py --wm RUN/world_model [--context 8] [--max-steps 20000]

For every model step t >= context of every (episode, phase) sequence of the world model's latent cache (the training
filter over the whole sequence), the decision representation e~_t and the head features are computed twice: over the
whole causal prefix 0..t (capped at seq_len, as a training window sees at most) and over the last `context` steps
t-context+1..t (as the agent does). Printed: the relative difference |a - b| / |a| of e~ and of the features, and the
difference of the reward head's prediction (moderate style) and of the continuation probability.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from crispdrive.data.format import read_static  # noqa: E402
from crispdrive.policy.actor_critic import style_tensor  # noqa: E402
from crispdrive.policy.imagination import model_rate_sequences  # noqa: E402
from crispdrive.core.style import StyleSpace  # noqa: E402
from crispdrive.world_model.checkpoint import frame_stride, load_world_model  # noqa: E402


def windows(x: torch.Tensor, starts: range, length: int) -> torch.Tensor:
    """(T, ...) -> (length, len(starts), ...): the `length` steps ending at each t in `starts`."""
    return torch.stack([x[t - length + 1:t + 1] for t in starts], 1)


def compare(model, latent_dir: Path, context: int, max_steps: int) -> dict:
    cfg = model.cfg
    keys = ["lat_mean", "prev_action", "is_first", "speed", "command", "target_point"]
    _, alpha_norm = style_tensor(StyleSpace(), 0.5)
    c = model.style_embedding(alpha_norm[None])
    rel_e, rel_f, d_r, d_c, n = [], [], [], [], 0
    for rec, _phase, w in model_rate_sequences(latent_dir, frame_stride(model), context + 1, keys):
        if n >= max_steps:
            break
        batch = {k: torch.as_tensor(np.asarray(v))[None] for k, v in w.items()}
        batch["extrinsics"] = torch.as_tensor(read_static(rec.path, ["extrinsics"])["extrinsics"]).float()[None]
        if not cfg.use_measurements:
            batch = {k: v for k, v in batch.items() if k not in ("speed", "command", "target_point")}
        with torch.no_grad():
            traj = model.observe_batch(batch)
            z_ego, z_env, h_ego, h_env = (x[:, 0] for x in (traj.z_ego, traj.z_env, traj.h_ego, traj.h_env))
            T = z_ego.shape[0]
            ts = range(context, T)
            # training: the prefix inside a window of seq_len steps ending at t
            full = []
            for t in ts:
                lo = max(0, t - cfg.seq_len + 1)
                full.append(model.decide(*(x[lo:t + 1, None] for x in (z_ego, z_env, h_ego, h_env))))
            e_full = torch.cat([d.e_tilde[-1] for d in full])
            f_full = torch.cat([d.features[-1] for d in full])
            short = model.decide(*(windows(x, ts, context) for x in (z_ego, z_env, h_ego, h_env)))
            e_short, f_short = short.e_tilde[-1], short.features[-1]
            rel_e.append(((e_full - e_short).norm(dim=-1) / e_full.norm(dim=-1).clamp(min=1e-8)).numpy())
            rel_f.append(((f_full - f_short).norm(dim=-1) / f_full.norm(dim=-1).clamp(min=1e-8)).numpy())
            cc = c.expand(len(ts), -1)
            d_r.append((model.reward(f_full, cc) - model.reward(f_short, cc)).abs().numpy())
            d_c.append((torch.sigmoid(model.cont(f_full)) - torch.sigmoid(model.cont(f_short))).abs().numpy())
        n += len(ts)
    cat = np.concatenate
    r_e, r_f, r, cdiff = cat(rel_e), cat(rel_f), cat(d_r).ravel(), cat(d_c).ravel()
    return {"steps": int(len(r_e)), "context": context, "seq_len": cfg.seq_len,
            "e_tilde_rel_diff": {"median": float(np.median(r_e)), "p95": float(np.percentile(r_e, 95))},
            "features_rel_diff": {"median": float(np.median(r_f)), "p95": float(np.percentile(r_f, 95))},
            "reward_abs_diff": {"median": float(np.median(r)), "p95": float(np.percentile(r, 95))},
            "continuation_abs_diff": {"median": float(np.median(cdiff)), "p95": float(np.percentile(cdiff, 95))}}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--wm", required=True, type=Path, help="world-model directory (RUN/world_model, with latents/)")
    ap.add_argument("--context", type=int, default=8, help="the agent's prefix in model steps (policy context)")
    ap.add_argument("--max-steps", type=int, default=20_000, help="stop after this many compared steps")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args(argv)
    if args.context < 1:
        ap.error(f"--context {args.context} must be >= 1")
    if not (args.wm / "latents").is_dir():
        ap.error(f"--wm {args.wm}: no latents/ (a latent-path world-model directory written by train-world-model)")
    torch.manual_seed(0)
    model = load_world_model(args.wm).eval()
    out = compare(model, args.wm / "latents", args.context, args.max_steps)
    print(f"{out['steps']} steps: e~ over the last {out['context']} steps vs over the window's prefix "
          f"(up to {out['seq_len']})")
    for k in ("e_tilde_rel_diff", "features_rel_diff", "reward_abs_diff", "continuation_abs_diff"):
        print(f"  {k:24s} median {out[k]['median']:.4f}   p95 {out[k]['p95']:.4f}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
