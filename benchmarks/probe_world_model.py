"""What does the world model's state know about the other road users? Linear and small-MLP probes on held-out data.

The policy drives on the world model's head features (`policy_input="features"`, posterior means filtered as the
driving agent filters them). It can only avoid a car the features encode. This script fits probes from

  * the observed ego measurements alone (speed, command, target point: what is known without the cameras),
  * the world model's features (the policy input),
  * the encoder's output v_t at that step (cameras, extrinsics and measurements fused, before the RSSM),
  * the VAE latents of the six cameras at that step (what the images hand to the world model),

to two ground-truth quantities of each step, read from the episodes' privileged `ego` and `agents` records:

  * lead distance: the nearest road user ahead in the ego's corridor (0 < x < 40 m, |y| < 2.5 m), 40 m when none;
  * nearest distance: the nearest road user's centre distance, clipped at 30 m,

trained on the world model's own training episodes (its latent cache) and scored (R²) on held-out episodes, encoded
with the same VAE. When both sets hold semantic masks (`crispdrive collect --semantic`), also where each road user is
in each view: ridge probes from the same inputs to the road-user cells of the six cameras (the road-user map's target,
`crispdrive.world_model.agent_map`), scored by the IoU of the cells predicted > 0.5, and the world model's own map head
when it was trained with one (`alpha_agent_map > 0`). The ridge probe's λ is chosen on the held-out set (slightly optimistic, the same for every input).

Usage:  .venv/bin/python benchmarks/probe_world_model.py --wm RUN/world_model --heldout DATASET [--json OUT]
                                                         [--mlp-steps 3000]
        (DATASET: `crispdrive collect --seed-start 5000 ...`, seeds the world model never saw)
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from crispdrive.data.format import read_static  # noqa: E402
from crispdrive.eval.probes import lead_and_nearest, mlp_probe, ridge_cells_iou, ridge_probe  # noqa: E402
from crispdrive.policy.imagination import StartStates, model_rate_sequences  # noqa: E402
from crispdrive.world_model.agent_map import SEMANTIC_KEY, agent_cells  # noqa: E402
from crispdrive.world_model.latent_cache import build_latent_cache  # noqa: E402
from crispdrive.world_model.losses import batch_measurements  # noqa: E402
from crispdrive.world_model.measurements import MEAS_KEYS  # noqa: E402
from crispdrive.world_model.checkpoint import frame_stride, load_world_model  # noqa: E402

CONTEXT = 8


def probe_inputs(model, latent_dir: Path) -> dict[str, torch.Tensor]:
    """Per valid step (episodes of at least CONTEXT steps, from their CONTEXT-th step on): probe inputs and targets."""
    st = StartStates.build(model, latent_dir, CONTEXT, recurrence="means")
    idx = st.valid
    with torch.no_grad():
        feats = torch.cat([st.decision_features(model, idx[i:i + 1024], "features") for i in range(0, len(idx), 1024)])
    ys, lats, vs, cells = [], [], [], []
    keys = ["lat_mean", "ego", "agents", "agents_mask", *MEAS_KEYS]
    # every phase of every episode at the model rate, in StartStates.build's order
    for rec, _phase, w in model_rate_sequences(latent_dir, frame_stride(model), CONTEXT, keys, extra=(SEMANTIC_KEY,)):
        n = len(w["lat_mean"])
        ys.append(lead_and_nearest(np.asarray(w["ego"]), np.asarray(w["agents"]), np.asarray(w["agents_mask"])))
        if SEMANTIC_KEY in w:  # the road-user cells of each camera (the road-user map's target)
            cells.append(agent_cells(torch.as_tensor(np.asarray(w[SEMANTIC_KEY])), model.latent_hw).reshape(n, -1))
        lat = torch.as_tensor(np.asarray(w["lat_mean"], np.float32))
        lats.append(lat.reshape(n, -1))
        ext = torch.as_tensor(read_static(rec.path, ["extrinsics"])["extrinsics"]).float()
        meas = batch_measurements({k: torch.as_tensor(np.asarray(w[k]))[None] for k in MEAS_KEYS})[0] \
            if model.cfg.use_measurements else None
        with torch.no_grad():
            vs.append(model.encoder(lat, ext.expand(n, *ext.shape), meas))
    cat = lambda xs: torch.cat(xs)[idx]  # noqa: E731
    out = {"measurements": st.meas[idx], "world-model features": feats, "encoder output v": cat(vs),
           "VAE latents": cat(lats), "y": torch.tensor(np.concatenate(ys)).float()[idx]}
    if len(cells) == len(ys):  # every episode holds semantic masks
        out["cells"] = cat(cells)
        if model.decoder.map_ch:  # the world model's own road-user map, decoded from its features
            e_ext = model.encoder.ext(torch.as_tensor(read_static(rec.path, ["extrinsics"])["extrinsics"]).float())
            with torch.no_grad():
                out["map logits"] = torch.cat([model.decoder.decode(feats[i:i + 1024], e_ext)[1].flatten(1)
                                               for i in range(0, len(feats), 1024)])
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--wm", required=True, help="world-model directory (RUN/world_model, with vae/ and latents/)")
    ap.add_argument("--heldout", required=True, help="a dataset of episodes the world model was not trained on")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", help="also write the figures to this JSON file")
    ap.add_argument("--mlp-steps", type=int, default=3000, help="Adam updates of each MLP probe (3000)")
    args = ap.parse_args(argv)
    if args.mlp_steps < 1 or args.threads < 1:
        ap.error(f"--mlp-steps ({args.mlp_steps}) and --threads ({args.threads}) must be >= 1")
    torch.set_num_threads(args.threads)
    wm = Path(args.wm)
    for need in (wm / "vae" / "vae.safetensors", wm / "latents"):
        if not need.exists():
            ap.error(f"--wm {wm}: {need} does not exist (a world-model directory written by train-world-model)")
    if not (Path(args.heldout) / "dataset.json").is_file():
        ap.error(f"--heldout {args.heldout}: not a dataset directory written by crispdrive collect")
    t0 = time.time()
    model = load_world_model(wm).eval()
    train = probe_inputs(model, wm / "latents")
    with tempfile.TemporaryDirectory() as tmp:
        cache = build_latent_cache(args.heldout, wm / "vae" / "vae.safetensors", Path(tmp) / "latents",
                                   progress=False)
        test = probe_inputs(model, cache)
    out = {"wm": str(wm), "heldout": str(args.heldout), "train_steps": len(train["y"]), "test_steps": len(test["y"]),
           "lead_present_frac": float((test["y"][:, 0] < 1).float().mean()), "probes": {}}
    print(f"train {out['train_steps']} steps, held-out {out['test_steps']} (a road user ahead within 40 m on "
          f"{100 * out['lead_present_frac']:.0f} % of them)")
    print(f"{'input':22s} {'dims':>5s} | ridge R²: lead  nearest | MLP R²: lead  nearest")
    for name in ("measurements", "world-model features", "encoder output v", "VAE latents"):
        (rl, rn), lam = ridge_probe(train[name], train["y"], test[name], test["y"])
        ml, mn = mlp_probe(train[name], train["y"], test[name], test["y"], steps=args.mlp_steps)
        out["probes"][name] = {"dims": train[name].shape[1], "ridge_lead": rl, "ridge_nearest": rn, "ridge_lambda": lam,
                               "mlp_lead": ml, "mlp_nearest": mn}
        print(f"{name:22s} {train[name].shape[1]:5d} |        {rl:5.3f}  {rn:5.3f}   |      {ml:5.3f}  {mn:5.3f}")
    if "cells" in train and "cells" in test:  # both sets hold semantic masks: where the road users are lost
        out["cells"] = {"positive_frac": float(test["cells"].mean()), "ridge_iou": {}}
        print(f"road-user cells ({100 * out['cells']['positive_frac']:.1f} % of the held-out cells): ridge IoU")
        for name in ("measurements", "world-model features", "encoder output v", "VAE latents"):
            iou, lam = ridge_cells_iou(train[name], train["cells"], test[name], test["cells"])
            out["cells"]["ridge_iou"][name] = {"iou": iou, "lambda": lam}
            print(f"  {name:22s} {iou:5.3f}")
        if "map logits" in test:
            hit, truth = test["map logits"] > 0, test["cells"] > 0.5
            out["cells"]["map_head_iou"] = float((hit & truth).sum()) / max(float((hit | truth).sum()), 1.0)
            print(f"  {'the map head itself':22s} {out['cells']['map_head_iou']:5.3f}")
    out["seconds"] = time.time() - t0
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
