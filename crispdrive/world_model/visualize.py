"""Pictures of what the world model learned: reconstructions and open-loop imagined rollouts (the first frames
observed, then the logged actions with the prior only), decoded to pixels by the frozen camera VAE."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..data.format import read_static, scan_episodes
from ..data.timescale import model_grid, read_model_steps
from ..sim.render_bev import tile_images
from .latent_cache import decode_latents
from .model import WorldModel


@torch.no_grad()
def rollout_strip(model: WorldModel, vae, latent_dir: str | Path, data_dir: str | Path, out_png: str | Path,
                  context: int = 5, horizon: int = 30, cameras: tuple[int, ...] = (0, 3), every: int = 3) -> Path:
    """PNG: for each chosen camera, three rows over time — real frames, posterior reconstructions (context) then
    imagined frames (prior only, logged actions) — every `every` model steps (`context`, `horizon` in model steps;
    the episodes read at the world model's rate, crispdrive.data.timescale)."""
    recs = scan_episodes(latent_dir)
    if not recs:
        raise ValueError(f"{latent_dir}: no cached episodes to draw")
    rec = max(recs, key=lambda r: r.length)
    from .checkpoint import frame_stride

    stride = frame_stride(model)
    n_model = len(model_grid(rec.length, stride))
    context = max(1, min(context, n_model - 1))  # a short episode: fewer observed steps, still a rollout
    length = min(n_model, context + horizon)
    horizon = length - context
    if horizon < 1:
        raise ValueError(f"episode {rec.path.name} is too short for {context} context steps")
    keys = ["lat_mean", "prev_action", "is_first"] + (["speed", "command", "target_point"]
                                                      if model.cfg.use_measurements else [])
    w = read_model_steps(rec.path, rec.length, keys, stride, 0, 0, length)
    ext = torch.as_tensor(read_static(rec.path, ["extrinsics"])["extrinsics"]).float()[None]
    prev = torch.as_tensor(w["prev_action"]).float()[None]
    model.eval()
    ctx = {k: torch.as_tensor(np.asarray(v))[None, :context] for k, v in w.items()}
    traj = model.observe_batch({**ctx, "extrinsics": ext})
    e_ext = model.encoder.ext(ext[0])
    recon = model.decoder(model.decision_features(traj).flatten(0, 1), e_ext)  # (context, N, C, h, w)
    actions = prev[0, context:context + horizon].unsqueeze(1)  # action leading into step context + k
    imag = model.imagine(traj, context - 1, horizon, actions=actions)
    pred = model.decoder(imag.features.flatten(0, 1), e_ext)  # (horizon, N, C, h, w)
    model.train()
    lat_all = torch.cat([recon, pred]).numpy()
    pix = decode_latents(vae, lat_all)  # (length, N, H, W, 3)
    real = read_model_steps(Path(data_dir) / rec.path.name, rec.length, ["images"], stride, 0, 0, length)["images"]
    if real.shape[2:4] != pix.shape[2:4]:  # frames recorded larger than the VAE's size: drawn at the VAE's size
        from .vae import prepare_images, tensor_to_images

        n_t, n_c = real.shape[:2]
        x = prepare_images(np.asarray(real).reshape(n_t * n_c, *real.shape[2:]), pix.shape[2], name="images")
        real = tensor_to_images(x).reshape(n_t, n_c, *pix.shape[2:])
    steps = list(range(0, length, every))
    rows = []
    for cam in cameras:
        rows.append(tile_images(real[steps, cam], cols=len(steps), pad=1))
        rows.append(tile_images(pix[steps, cam], cols=len(steps), pad=1))
    sep = [np.full((3, rows[0].shape[1], 3), 255, np.uint8)]
    img = np.concatenate([x for r in rows for x in (r, sep[0])][:-1])
    # Mark where imagination starts: a red bar above the first imagined column.
    col_w = pix.shape[3] + 1
    k0 = next((i for i, s in enumerate(steps) if s >= context), len(steps))
    img[:2, k0 * col_w:] = (255, 0, 0)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    import imageio.v3 as iio

    iio.imwrite(out_png, img)
    return out_png
