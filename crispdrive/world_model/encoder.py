"""Multi-camera encoder (paper, Encoder): a shared image feature extractor per camera, global average pooling,
an extrinsics MLP, the per-camera projection W_f and the fused observation feature v_t = W_v[f^(1); ...; f^(N)].

    g^(n) = GAP(E_img(I^(n)))      e_ext^(n) = E_ext(vec(T_n))      f^(n) = W_f [g^(n); e_ext^(n)]

On the CPU path E_img reads the cached latent map of the pretrained image VAE (its encoder already applied) through
a small trainable conv head; on the pixel path the VAE encoder runs first (see `crispdrive.world_model.vae`).
Cameras are always in the rig's fixed order.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .config import WorldModelConfig
from .measurements import D_MEAS, MeasurementEncoder


def check_shape(name: str, t: Tensor, shape: tuple) -> None:
    """Raise ValueError naming `name` unless `t` matches `shape` (None = any size)."""
    if t.dim() != len(shape) or any(s is not None and d != s for d, s in zip(t.shape, shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} has shape {tuple(t.shape)}, expected {want}")
    if t.is_floating_point() and not torch.isfinite(t).all():
        raise ValueError(f"{name} contains NaN or infinity")


class ExtrinsicsEncoder(nn.Module):
    """E_ext: MLP over the flattened camera-to-ego transform [R|t] (12 numbers)."""

    def __init__(self, d_ext: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(12, 64), nn.SiLU(), nn.Linear(64, d_ext))

    def forward(self, extrinsics: Tensor) -> Tensor:
        return self.net(extrinsics.flatten(-2))


def pool(e: Tensor, kind: str) -> Tensor:
    """(B, C, h, w) feature maps -> (B, d_g) per `kind` (config.ENCODER_POOLS)."""
    if kind == "flatten":
        return e.flatten(1)
    # Over the cells of a (B, h * w, C) view — for the channels-last maps the encoder makes, a plain view — so that
    # the backward pass writes channels-last gradients: amax over (h, w) cost a mask, a count and a division there,
    # and a layout copy before the convolution's backward; a sum scaled on the pooled (B, C) instead of a mean
    # leaves the backward's (B, h * w, C) gradient an expanded view. The same values (issue 25).
    cells = e.permute(0, 2, 3, 1).flatten(1, 2)
    avg = cells.sum(1) * (1.0 / cells.shape[1])
    if kind == "gap_max":
        return torch.cat([avg, cells.max(1).values], -1)
    return avg


class MultiCameraEncoder(nn.Module):
    def __init__(self, cfg: WorldModelConfig, latent_hw: int):
        super().__init__()
        self.cfg = cfg
        self.latent_hw = latent_hw
        c = cfg.vae_latent_ch
        # Two coordinate channels (CoordConv) let E_img's features say *where* something is in the view, which
        # global average pooling would otherwise erase: a translation-equivariant conv followed by GAP cannot
        # tell a car on the left from one on the right (docs/design.md).
        yy, xx = torch.meshgrid(torch.linspace(-1, 1, latent_hw), torch.linspace(-1, 1, latent_hw), indexing="ij")
        self.register_buffer("coords", torch.stack([yy, xx])[None], persistent=False)
        self.feature = nn.Sequential(
            nn.Conv2d(c + 2, cfg.feat_ch, 3, padding=1), nn.GroupNorm(8 if cfg.feat_ch % 8 == 0 else 1, cfg.feat_ch),
            nn.SiLU(), nn.Conv2d(cfg.feat_ch, cfg.feat_ch, 3, padding=1), nn.SiLU(),
        )
        self.ext = ExtrinsicsEncoder(cfg.d_ext)
        # "gap": g = GAP(E_img(I)) (feat_ch numbers); "flatten": every cell's features (feat_ch * h * w numbers);
        # "gap_max": [GAP; global max pool] (2 * feat_ch): a feature one or two cells light up survives the max where
        # the average dilutes it by the map's 64 cells (docs/design.md "encoder_pool")
        d_g = cfg.feat_ch * {"gap": 1, "flatten": latent_hw * latent_hw, "gap_max": 2}[cfg.encoder_pool]
        self.w_f = nn.Linear(d_g + cfg.d_ext, cfg.d_f)
        self.meas = MeasurementEncoder(cfg.d_meas) if cfg.use_measurements else None
        self.w_v = nn.Linear(cfg.num_cameras * cfg.d_f + (cfg.d_meas if cfg.use_measurements else 0), cfg.d_v)

    def forward(self, latents: Tensor, extrinsics: Tensor, meas: Tensor | None = None) -> Tensor:
        """latents (B, N, C, h, w) VAE latent maps; extrinsics (B, N, 3, 4) or (N, 3, 4); meas (B, 9) the ego
        measurements (`measurement_vector`; required when cfg.use_measurements) -> v (B, d_v)."""
        cfg = self.cfg
        check_shape("latents", latents, (None, cfg.num_cameras, cfg.vae_latent_ch, self.latent_hw, self.latent_hw))
        b, n = latents.shape[:2]
        if extrinsics.dim() == 3:
            extrinsics = extrinsics.unsqueeze(0).expand(b, -1, -1, -1)
        check_shape("extrinsics", extrinsics, (b, cfg.num_cameras, 3, 4))
        x = latents.flatten(0, 1)
        x = torch.cat([x, self.coords.expand(x.shape[0], -1, -1, -1)], 1)
        e = self.feature(x.contiguous(memory_format=torch.channels_last))  # oneDNN's faster layout on a CPU
        g = pool(e, cfg.encoder_pool).view(b, n, -1)  # g^(n)
        f = self.w_f(torch.cat([g, self.ext(extrinsics)], -1)).flatten(1)
        if self.meas is not None:
            if meas is None:
                raise ValueError("use_measurements=True but no ego measurements were given (speed, command, "
                                 "target_point)")
            check_shape("measurements", meas, (b, D_MEAS))
            f = torch.cat([f, self.meas(meas)], -1)
        return self.w_v(f)

    def encode_window(self, latents: Tensor, extrinsics: Tensor, prev_action: Tensor, is_first: Tensor,
                      meas: Tensor | None = None) -> Tensor:
        """Windows (B, T, ...) -> v (B, T, d_v), with the shape checks every world model's `observe` needs.
        latents (B, T, N, C, h, w), extrinsics (B, N, 3, 4) or (N, 3, 4), prev_action (B, T, 2), is_first (B, T),
        meas (B, T, 9) or None."""
        cfg, hw = self.cfg, self.latent_hw
        check_shape("latents", latents, (None, None, cfg.num_cameras, cfg.vae_latent_ch, hw, hw))
        b, t = latents.shape[:2]
        check_shape("prev_action", prev_action, (b, t, cfg.d_action))
        check_shape("is_first", is_first.float(), (b, t))
        ext = extrinsics if extrinsics.dim() == 4 else extrinsics.unsqueeze(0).expand(b, -1, -1, -1)
        if meas is not None:
            check_shape("measurements", meas, (b, t, D_MEAS))
            meas = meas.flatten(0, 1)
        return self(latents.flatten(0, 1), ext.repeat_interleave(t, 0), meas).view(b, t, -1)
