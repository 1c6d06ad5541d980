"""How well image VAEs reconstruct what driving needs: the reconstruction error per semantic class.

    python benchmarks/vae_objects.py --data D --vae A.safetensors [B.safetensors ...] [--frames 400] [--json F]
                                     [--picture PNG --scenario ParkedObstacle] [--segmenter SEG]

D must hold semantic masks (`crispdrive collect --semantic ...`; held-out episodes, i.e. other seeds than the VAEs'
training data). For each VAE, `--frames` random camera frames of D (the same frames for every VAE) are encoded and
decoded through the posterior mean; per class of the simulator's masks (`crispdrive.sim.scene.Semantic`) the table
gives the mean absolute error per pixel ([0, 1] scale, mean over the channels) and in parentheses the share of the
class's pixels reconstructed within `--kept` (default 0.05) — "kept". Road users, cones, signs and markings cover ~2 %
of a frame, so the all-pixel error says little about them; the road's asphalt differs from the grass beside it by
only ~0.05 (mean over the channels), so a road error near 0.05 means the decoding has lost where the road is.

`--segmenter SEG` (a `crispdrive train-segmenter` file) also scores the frames as `crispdrive openloop` scores its
reference rows: the segmenter's road-user (NTA) and lane-marking (NTL) IoU, pooled over the frames, on the real frames
and on each VAE's reconstructions — the ceiling a world model decoding through that VAE can reach in open loop,
measured without training one.

`--picture PNG` also draws the front camera of the first `--scenario` episode of D as the road user ahead closes in
(5 frames from where the closest one appears within 40 m to its closest approach): the frames on top, each VAE's decoding below.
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
from crispdrive.world_model.vae import prepare_images  # noqa: E402
from crispdrive.world_model.vae_checkpoint import load_vae  # noqa: E402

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
def picture(data: Path, scenario: str, vaes: list[Path], out: Path, n_frames: int = 5) -> None:
    """Front-camera frames of the first `scenario` episode as the road user it comes closest to closes in, and
    their decodings."""
    import imageio.v3 as iio

    from crispdrive.data.format import EpisodeReader, scan_episodes
    from crispdrive.world_model.road_users import LEAD_MAX, lead_and_nearest

    recs = [r for r in scan_episodes(data) if r.scenario == scenario]
    if not recs:
        raise SystemExit(f"--picture: no {scenario} episode in {data}")
    reader = EpisodeReader(recs[0].path)
    try:
        w = reader.window(0, reader.header.length, ["images", "ego", "agents", "agents_mask"])
    finally:
        reader.close()
    lead = lead_and_nearest(torch.as_tensor(w["ego"]), torch.as_tensor(w["agents"]),
                            torch.as_tensor(w["agents_mask"]))[:, 0].numpy() * LEAD_MAX
    ahead = lead < LEAD_MAX - 0.5
    if not ahead.any():
        raise SystemExit(f"--picture: nothing comes within {LEAD_MAX:g} m ahead in {recs[0].path.name}")
    closest = int(np.argmin(lead))  # the closest approach, from where that road user appeared ahead
    first = closest
    while first > 0 and ahead[first - 1]:
        first -= 1
    steps = np.linspace(first, closest, n_frames).round().astype(int).tolist()
    frames = w["images"][steps, 0]  # (k, H, W, 3), CAM_FRONT
    rows = [np.concatenate(list(frames), 1)]
    with torch.no_grad():
        for p in vaes:
            vae = load_vae(p).eval()
            x = prepare_images(frames, vae.config.image_size, name="frames")
            rec = (vae.decode(vae.encode(x).mean).clamp(0, 1).permute(0, 2, 3, 1).numpy() * 255).astype(np.uint8)
            rows.append(np.concatenate(list(rec), 1))
    img = np.concatenate(rows, 0).repeat(3, 0).repeat(3, 1)
    iio.imwrite(out, img)
    print(f"picture: {out} ({scenario} {recs[0].path.name}, steps {steps}, lead "
          f"{', '.join(f'{lead[s]:.0f}' for s in steps)} m; rows: frames, then {', '.join(str(p) for p in vaes)})")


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


@torch.no_grad()
def segmenter_ious(seg_path: Path, vae_paths: list[Path], ims: np.ndarray, sems: np.ndarray, batch: int = 96) -> dict:
    """NTA-IoU and NTL-IoU % (crispdrive.eval.openloop's definitions) of the segmenter on the real frames and on each
    VAE's posterior-mean reconstructions."""
    from crispdrive.eval.segmentation import AGENT, LANE_MARKING, group_semantic, iou_counts, load_segmenter

    seg = load_segmenter(seg_path)
    gt = group_semantic(sems)
    h, w = sems.shape[1:]
    n = seg.config.n_classes

    def score(make) -> dict:
        inter, union = np.zeros(n, np.int64), np.zeros(n, np.int64)
        for j in range(0, len(ims), batch):
            i, u = iou_counts(seg.predict(make(ims[j:j + batch]), size=(h, w)), gt[j:j + batch], n)
            inter += i
            union += u
        return {"nta_iou": float(inter[AGENT] / union[AGENT]) if union[AGENT] else None,
                "ntl_iou": 100.0 * float(inter[LANE_MARKING] / union[LANE_MARKING]) if union[LANE_MARKING] else None}

    out = {"real_frames": score(lambda f: prepare_images(f, w, name="frames"))}
    for p in vae_paths:
        vae = load_vae(p).eval()
        out[str(p)] = score(lambda f: vae.decode(vae.encode(prepare_images(f, vae.config.image_size,
                                                                            name="frames")).mean))
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="episodes with semantic masks (collect --semantic)")
    ap.add_argument("--vae", type=Path, nargs="+", required=True, help="VAE weights (.safetensors)")
    ap.add_argument("--frames", type=int, default=400, help="camera frames scored (default 400)")
    ap.add_argument("--kept", type=float, default=0.05, help="error under which a pixel counts as kept (0.05)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    ap.add_argument("--picture", type=Path, help="also draw the front camera and its decodings here (PNG)")
    ap.add_argument("--scenario", default="ParkedObstacle", help="the picture's scenario type (ParkedObstacle)")
    ap.add_argument("--segmenter", type=Path, help="also score the frames with this segmenter (NTA / NTL-IoU)")
    args = ap.parse_args(argv)
    if args.frames < 1:
        ap.error(f"--frames {args.frames} must be >= 1")
    if not 0 < args.kept < 1:
        ap.error(f"--kept {args.kept} must be in (0, 1)")
    for p in args.vae:
        if not p.is_file():
            ap.error(f"--vae {p} is not a file")
    if args.segmenter is not None and not args.segmenter.is_file():
        ap.error(f"--segmenter {args.segmenter} is not a file")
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
    out = {"data": str(args.data), "frames": len(ims), "kept": args.kept, "results": results}
    if args.segmenter is not None:
        out["segmenter"] = {"path": str(args.segmenter), **segmenter_ious(args.segmenter, args.vae, ims, sems)}
        print(f"segmenter {args.segmenter}: NTA-IoU / NTL-IoU % (pooled over the frames)")
        for k, v in out["segmenter"].items():
            if k != "path":
                print(f"| {k} | {v['nta_iou'] if v['nta_iou'] is None else round(v['nta_iou'], 3)} | "
                      f"{v['ntl_iou'] if v['ntl_iou'] is None else round(v['ntl_iou'], 1)} |")
    if args.picture:
        picture(args.data, args.scenario, args.vae, args.picture)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
