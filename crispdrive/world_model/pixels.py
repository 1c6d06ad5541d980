"""The pixel reconstruction path (`recon_target="pixels"`, the `paper` preset; meant for GPUs): the camera VAE becomes
a trainable part of the world model, and the reconstruction term of L_w is measured on pixels.

    x_t^(n)   = prepare_images(I_t^(n))                 frames as the VAE sees them, (3, S, S) in [0, 1]
    l_t^(n)   = VAE.encode(x_t^(n)).mean                the latent map the world model observes (E_img's backbone)
    x^_t^(n)  = VAE.decode(LatentMapDecoder(e_t, e_ext^(n)))
    recon     = alpha_o * sum over cameras and pixels (x^_t - x_t)^2, averaged over (T, B)   (losses.mse)

Training (`crispdrive.world_model.train.train_dynamics` with `vae_path=`) reads windows of raw `images` straight from
the dataset directory (no latent cache). The VAE pretrained by `pretrain_vae` initialises encoder and decoder; both
are then fine-tuned jointly with the world model (one Adam over both, one gradient clip) and saved with each
checkpoint as ``RUN/world_model/ckpt/step-XXXXXXX.vae.safetensors`` — a regular VAE file that `load_vae` reads.
`crispdrive.world_model.checkpoint.load_world_model_vae` returns the VAE a checkpoint's model observes through.

Memory: a batch is B * T * N frames (16 * 64 * 6 = 6144 at the paper's settings), each through the VAE encoder and,
per head path, the VAE decoder; keeping every full-resolution activation for the backward pass would need hundreds
of GiB. `PixelRecon` therefore runs the VAE in chunks of `chunk_frames` frames under activation checkpointing
(recomputed in the backward pass; same values, about one extra VAE forward of compute) whenever a call has more
frames than that.

The encoder's posterior *mean* is used (no sampling, no VAE KL term): the RSSM's posterior is the stochastic latent
of the world model; the VAE here is a deterministic, pretrained-initialised backbone and pixel decoder.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..data.format import read_static, scan_episodes
from ..sim.render_bev import tile_images
from .losses import batch_measurements
from .measurements import MEAS_KEYS
from .model import WorldModel
from .vae import ImageVAE, prepare_images, tensor_to_images

__all__ = ["PixelRecon", "pixel_rollout_strip"]


class PixelRecon:
    """Reconstruction path of `recon_target="pixels"` for `losses.world_model_loss`; holds the (trainable) VAE.

    `chunk_frames`: with gradients enabled, calls on more frames than this run the VAE chunk by chunk under
    activation checkpointing (None or 0: never)."""

    def __init__(self, vae: ImageVAE, chunk_frames: int | None = 512):
        self.vae = vae
        self.chunk_frames = chunk_frames

    def _run(self, fn, x: Tensor) -> Tensor:
        c = self.chunk_frames
        if not (c and torch.is_grad_enabled() and x.shape[0] > c):
            return fn(x)
        from torch.utils.checkpoint import checkpoint

        return torch.cat([checkpoint(fn, x[i:i + c], use_reentrant=False) for i in range(0, x.shape[0], c)])

    def _encode(self, x: Tensor) -> Tensor:
        return self.vae.encode(x).mean

    def frames(self, images: Tensor) -> Tensor:
        """uint8 images (B, T, N, H, W, 3) -> float frames (B, T, N, 3, S, S) in [0, 1] at the VAE's size S."""
        if images.dim() != 6:
            raise ValueError(f"images has shape {tuple(images.shape)}, expected (B, T, N, H, W, 3)")
        lead = tuple(images.shape[:3])
        s = self.vae.config.image_size
        return prepare_images(images.flatten(0, 2), s, name="images").view(*lead, 3, s, s)

    def observations(self, batch: dict) -> tuple[Tensor, Tensor]:
        """(latent maps (B, T, N, C, h, w) from the VAE encoder, differentiable; target frames (T, B, N, 3, S, S))."""
        x = self.frames(batch["images"])
        lead = tuple(x.shape[:3])
        lat = self._run(self._encode, x.flatten(0, 2))
        return lat.view(*lead, *lat.shape[1:]), x.transpose(0, 1)

    def render(self, lat_hat: Tensor) -> Tensor:
        """Decoder-head latent maps (T, B, N, C, h, w) -> frames (T, B, N, 3, S, S) through the VAE decoder."""
        lead = tuple(lat_hat.shape[:3])
        x = self._run(self.vae.decode, lat_hat.flatten(0, 2))
        return x.view(*lead, *x.shape[1:])


@torch.no_grad()
def pixel_rollout_strip(model: WorldModel, vae: ImageVAE, data_dir: str | Path, out_png: str | Path,
                        context: int = 5, horizon: int = 30, cameras: tuple[int, ...] = (0, 3),
                        every: int = 3) -> Path:
    """The rollout picture of `visualize.rollout_strip` for the pixel path, read from the raw dataset: for each chosen
    camera, real frames (at the VAE's size) above the model's frames — posterior reconstructions for the `context`
    steps, then imagined frames (prior only, logged actions) — every `every` steps; a red bar marks imagination."""
    recs = scan_episodes(data_dir)
    if not recs:
        raise ValueError(f"{data_dir}: no episodes to draw")
    rec = max(recs, key=lambda r: r.length)
    from ..data.timescale import model_grid, read_model_steps
    from .checkpoint import frame_stride

    stride = frame_stride(model)
    n_model = len(model_grid(rec.length, stride))
    context = max(1, min(context, n_model - 1))  # a short episode: fewer observed steps, still a rollout
    length = min(n_model, context + horizon)
    horizon = length - context
    if horizon < 1:
        raise ValueError(f"episode {rec.path.name} is too short for {context} context steps")
    cfg = model.cfg
    keys = ["images", "prev_action", "is_first"] + (list(MEAS_KEYS) if cfg.use_measurements else [])
    device = next(model.parameters()).device
    w = read_model_steps(rec.path, rec.length, keys, stride, 0, 0, length)
    batch = {k: torch.as_tensor(np.asarray(v))[None].to(device) for k, v in w.items()}
    ext = torch.as_tensor(read_static(rec.path, ["extrinsics"])["extrinsics"]).float()[None].to(device)
    path = PixelRecon(vae)
    was_training = model.training
    model.eval()
    try:
        lat, target = path.observations(batch)  # (1, L, N, C, h, w), (L, 1, N, 3, S, S)
        ctx = {k: v[:, :context] for k, v in batch.items()}
        meas = batch_measurements(ctx) if cfg.use_measurements else None
        traj = model.observe(lat[:, :context], ext, ctx["prev_action"].float(), ctx["is_first"].bool(), meas)
        e_ext = model.encoder.ext(ext[0])
        recon = model.decoder(model.decision_features(traj).flatten(0, 1), e_ext)  # (context, N, C, h, w)
        actions = batch["prev_action"][0, context:context + horizon].float().unsqueeze(1)
        imag = model.imagine(traj, context - 1, horizon, actions=actions)
        pred = model.decoder(imag.features.flatten(0, 1), e_ext)  # (horizon, N, C, h, w)
        pix = tensor_to_images(path.render(torch.cat([recon, pred])[:, None])[:, 0], name="recon")  # (L, N, S, S, 3)
        real = tensor_to_images(target[:, 0], name="frames")
    finally:
        model.train(was_training)
    steps = list(range(0, length, every))
    rows = []
    for cam in [c for c in cameras if c < real.shape[1]] or [0]:
        rows.append(tile_images(real[steps, cam], cols=len(steps), pad=1))
        rows.append(tile_images(pix[steps, cam], cols=len(steps), pad=1))
    sep = np.full((3, rows[0].shape[1], 3), 255, np.uint8)
    img = np.concatenate([x for r in rows for x in (r, sep)][:-1])
    col_w = real.shape[3] + 1
    k0 = next((i for i, s in enumerate(steps) if s >= context), len(steps))
    img[:2, k0 * col_w:] = (255, 0, 0)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    import imageio.v3 as iio

    iio.imwrite(out_png, img)
    return out_png
