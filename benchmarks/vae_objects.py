"""How well image VAEs reconstruct what driving needs: the reconstruction error per semantic class.

    python benchmarks/vae_objects.py --data D --vae A.safetensors [B.safetensors ...] [--frames 400] [--json F]

D must hold semantic masks (`crispdrive collect --semantic ...`; held-out episodes, i.e. other seeds than the VAEs'
training data). For each VAE, `--frames` random camera frames of D (the same frames for every VAE) are encoded and
decoded through the posterior mean; per class of the simulator's masks (`crispdrive.sim.scene.Semantic`) the table
gives the mean absolute error per pixel ([0, 1] scale, mean over the channels) and in parentheses the share of the
class's pixels reconstructed within `--kept` (default 0.05) — "kept". Road users, cones, signs and markings cover ~2 %
of a frame, so the all-pixel error says little about them; the road's asphalt differs from the grass beside it by
only ~0.05 (mean over the channels), so a road error near 0.05 means the decoding has lost where the road is.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from crispdrive.data.dataset import WindowDataset  # noqa: E402
from crispdrive.sim.scene import Semantic  # noqa: E402
from crispdrive.world_model.vae import load_vae, prepare_images  # noqa: E402

CLASSES = {
    "vehicle": (Semantic.VEHICLE,), "pedestrian": (Semantic.PEDESTRIAN,), "obstacle": (Semantic.OBSTACLE,),
    "light / sign": (Semantic.TRAFFIC_LIGHT, Semantic.TRAFFIC_SIGN), "marking": (Semantic.LANE_MARKING,),
    "road": (Semantic.ROAD,), "background": (Semantic.BACKGROUND,),
}


def frames(data: Path, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(n, H, W, 3) uint8 frames and their (n, H, W) semantic masks, all cameras of n // N_cam random steps."""
    ds = WindowDataset(data, seq_len=1, keys=("images", "semantic"), stride=1)
    try:
        if "semantic" not in ds.specs:
            raise SystemExit(f"{data} has no semantic masks: collect it with `crispdrive collect --semantic`")
        n_cam = int(ds.specs["images"].shape[0])
        idx = np.random.default_rng(seed).choice(len(ds), size=min(max(1, n // n_cam), len(ds)), replace=False)
        ims, sems = [], []
        for i in idx.tolist():
            item = ds[int(i)]
            ims.append(item["images"][0].numpy())
            sems.append(item["semantic"][0].numpy())
    finally:
        ds.close()
    return np.concatenate(ims), np.concatenate(sems)


@torch.no_grad()
def class_errors(vae_path: Path, ims: np.ndarray, sems: np.ndarray, kept: float, batch: int = 96) -> dict:
    vae = load_vae(vae_path).eval()
    errs = []
    for j in range(0, len(ims), batch):
        x = prepare_images(ims[j:j + batch], vae.config.image_size, name="frames")
        errs.append((vae.decode(vae.encode(x).mean) - x).abs().mean(1).numpy())
    err = np.concatenate(errs)
    if err.shape[1:] != sems.shape[1:]:
        raise SystemExit(f"{vae_path} decodes {err.shape[1:]} frames; the masks are {sems.shape[1:]}")
    out = {"all": {"pixels": int(err.size), "mae": float(err.mean()), "kept": float((err < kept).mean())}}
    for name, ids in CLASSES.items():
        e = err[np.isin(sems, ids)]
        out[name] = {"pixels": int(e.size), "mae": float(e.mean()) if e.size else None,
                     "kept": float((e < kept).mean()) if e.size else None}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="episodes with semantic masks (collect --semantic)")
    ap.add_argument("--vae", type=Path, nargs="+", required=True, help="VAE weights (.safetensors)")
    ap.add_argument("--frames", type=int, default=400, help="camera frames scored (default 400)")
    ap.add_argument("--kept", type=float, default=0.05, help="error under which a pixel counts as kept (0.05)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args(argv)
    if args.frames < 1:
        ap.error(f"--frames {args.frames} must be >= 1")
    if not 0 < args.kept < 1:
        ap.error(f"--kept {args.kept} must be in (0, 1)")
    for p in args.vae:
        if not p.is_file():
            ap.error(f"--vae {p} is not a file")
    torch.set_num_threads(max(1, torch.get_num_threads()))
    ims, sems = frames(args.data, args.frames)
    results = {str(p): class_errors(p, ims, sems, args.kept) for p in args.vae}
    names = ["all", *CLASSES]
    print(f"{len(ims)} frames of {args.data}; mean absolute error per pixel (kept within {args.kept})")
    print("| VAE | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for p, r in results.items():
        cells = ["—" if r[k]["mae"] is None else f"{r[k]['mae']:.3f} ({100 * r[k]['kept']:.0f} %)" for k in names]
        print(f"| {p} | " + " | ".join(cells) + " |")
    print("pixels per class: " + ", ".join(f"{k} {next(iter(results.values()))[k]['pixels']}" for k in names))
    if args.json:
        args.json.write_text(json.dumps({"data": str(args.data), "frames": len(ims), "kept": args.kept,
                                          "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
