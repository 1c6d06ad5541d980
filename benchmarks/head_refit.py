"""Can a collision be read from the world model's features at all? Fresh heads refitted on the frozen features.

    python benchmarks/head_refit.py --wm RUN/world_model [--others 120] [--iters 400] [--weights 1,20] [--json F]

`terminal_heads.py` shows that the trained reward and continuation heads say ~0 and ~1 at the collision steps of the
model's own training episodes. This script asks whether that is the heads or the features: the windows of RUN's
latent cache that hold a collision (episodes whose end_reason is "collision", `WindowDataset.terminal_windows`) and
`--others` random windows are filtered once by the frozen world model (posterior path, and the refined-prior path
imagination runs on); copies of the reward and continuation heads are then refitted on those cached features for
`--iters` full-batch Adam steps, collision steps weighted by each of `--weights`. Every 4th collision episode is held
out of the fit. Reported per path and weight: the refitted heads at the collision steps of the fitted and of the
held-out episodes, against the target (the reward rescored under the style drawn for that window); the share of
ordinary steps the refitted continuation calls terminal (< 0.5).

A refit that reaches the target on fitted episodes but not on held-out ones memorises; one that reaches neither says
the features do not hold what a collision is.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from crispdrive.data.dataset import WindowDataset  # noqa: E402
from crispdrive.data.format import scan_episodes  # noqa: E402
from crispdrive.core.style import StyleSpace  # noqa: E402
from crispdrive.world_model.losses import batch_measurements, reward_targets  # noqa: E402
from crispdrive.world_model.masked import step_mask  # noqa: E402
from crispdrive.world_model.checkpoint import frame_stride, load_world_model  # noqa: E402
from crispdrive.world_model.train import _batch, step_keys  # noqa: E402


def _features(model, ds, idx: np.ndarray, chunk: int = 16):
    """Features of both paths (T, N, d_e), style embeddings, reward / continuation targets, masks, window episodes."""
    style = StyleSpace()
    feats = {"post": [], "prior": []}
    r_all, c_all, m_all, a_all, eps = [], [], [], [], []
    with torch.no_grad():
        for k in range(0, len(idx), chunk):
            sel = idx[k:k + chunk]
            b = _batch(ds, sel, torch.device("cpu"))
            lat, ext = b["lat_mean"].float(), b["extrinsics"].float()
            meas = batch_measurements(b) if model.cfg.use_measurements else None
            traj = model.observe(lat, ext, b["prev_action"].float(), b["is_first"].bool(), meas)
            alpha_norm, r, c = reward_targets(b, style, len(sel), lat.device, torch.Generator().manual_seed(k))
            m = step_mask(b)
            for path in feats:
                z_ego, z_env = (traj.z_ego, traj.z_env) if path == "post" else (traj.zr_ego, traj.zr_env)
                feats[path].append(model.decide(z_ego, z_env, traj.h_ego, traj.h_env).features)
            r_all.append(r)
            c_all.append(c)
            m_all.append(torch.ones_like(r) if m is None else m.float())
            a_all.append(model.style_embedding(alpha_norm)[None].expand(r.shape[0], -1, -1))
            eps += [ds.window_index(int(i))[0] for i in sel]
    cat = lambda xs: torch.cat(xs, 1)  # noqa: E731
    return ({p: cat(v) for p, v in feats.items()}, cat(a_all), cat(r_all), cat(c_all), cat(m_all), np.array(eps))


def _refit(model, feats, c_alpha, r, c, weight, iters: int, lr: float) -> tuple:
    reward, cont = copy.deepcopy(model.reward), copy.deepcopy(model.cont)
    opt = torch.optim.Adam(list(reward.parameters()) + list(cont.parameters()), lr=lr)
    total = weight.sum().clamp(min=1e-8)
    for _ in range(iters):
        loss = (((reward(feats, c_alpha) - r) ** 2 * weight).sum()
                + (torch.nn.functional.binary_cross_entropy_with_logits(cont(feats), c, reduction="none")
                   * weight).sum()) / total
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        return reward(feats, c_alpha), torch.sigmoid(cont(feats))


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--wm", required=True, type=Path, help="world-model directory (RUN/world_model, with latents/)")
    ap.add_argument("--others", type=int, default=120, help="random windows beside the collision windows (120)")
    ap.add_argument("--iters", type=int, default=400, help="full-batch Adam steps per refit (400)")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--weights", default="1,20", help="comma-separated weights of the collision steps (1,20)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args(argv)
    if args.others < 0:
        ap.error(f"--others {args.others} must be >= 0")
    if args.iters < 1:
        ap.error(f"--iters {args.iters} must be >= 1")
    try:
        weights = [float(w) for w in args.weights.split(",")]
    except ValueError:
        ap.error(f"--weights {args.weights!r}: comma-separated numbers, e.g. 1,20")
    if not weights or any(not np.isfinite(w) or w <= 0 for w in weights):
        ap.error(f"--weights {args.weights!r}: every weight must be finite and > 0")
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    model = load_world_model(args.wm).eval()
    ds = WindowDataset(args.wm / "latents", seq_len=model.cfg.seq_len, keys=step_keys(model.cfg),
                       static_keys=["extrinsics"], frame_stride=frame_stride(model), pad_short=True)
    try:
        reason = {str(r.path): r.meta.get("end_reason") for r in scan_episodes(args.wm / "latents")}
        is_col = lambda e: reason.get(str(ds.episode_path(e))) == "collision"  # noqa: E731
        col = np.array([i for i in ds.terminal_windows() if is_col(ds.window_index(int(i))[0])], np.int64)
        if not len(col):
            raise SystemExit(f"{args.wm}/latents: no episode ends in a collision; nothing to refit on")
        col_eps = sorted({ds.window_index(int(i))[0] for i in col})
        held = set(col_eps[::4]) if len(col_eps) > 1 else set()
        rng = np.random.default_rng(args.seed)
        others = rng.choice(len(ds), min(args.others, len(ds)), replace=False)
        feats, c_alpha, r, c, m, eps = _features(model, ds, np.concatenate([col, others]))
    finally:
        ds.close()
    col_step = (c == 0) & torch.as_tensor([is_col(int(e)) for e in eps])[None]
    test = torch.as_tensor([int(e) in held for e in eps])[None].expand_as(c)
    normal = (c == 1) & (m > 0)
    fit = (m > 0) & ~test
    mean = lambda x, sel: float(x[sel].mean()) if bool(sel.any()) else None  # noqa: E731
    out = {"wm": str(args.wm), "collision_windows": int(len(col)), "collision_episodes": len(col_eps),
           "held_out_episodes": len(held), "iters": args.iters, "target_reward_at_collision": mean(r, col_step)}
    for path, f in feats.items():
        with torch.no_grad():
            r0, c0 = model.reward(f, c_alpha), torch.sigmoid(model.cont(f))
        res = {"trained_heads": {"reward_at_collision": mean(r0, col_step), "cont_at_collision": mean(c0, col_step)}}
        for w in weights:
            pr, pc = _refit(model, f, c_alpha, r, c, torch.where(col_step, w, 1.0) * fit, args.iters, args.lr)
            res[f"refit_w{w:g}"] = {
                "fitted_reward_at_collision": mean(pr, col_step & ~test),
                "fitted_cont_at_collision": mean(pc, col_step & ~test),
                "held_out_reward_at_collision": mean(pr, col_step & test),
                "held_out_cont_at_collision": mean(pc, col_step & test),
                "ordinary_steps_called_terminal": mean((pc < 0.5).float(), normal),
            }
        out[path] = res
    print(json.dumps(out, indent=1))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
