"""Heads on the decision representation (paper, Decoder):

    r^_t(alpha) = MLP_r([e_t; c_alpha])     gamma^_t = sigma(MLP_gamma(e_t))     I^_t^(n) = D_img(W_d [e_t; e_ext^(n)])

One decoder is shared by all cameras; which camera it draws is told by that camera's extrinsics embedding. It always
predicts each camera's VAE latent map. On the latent path (CPU presets) that map is the reconstruction (loss in
VAE-latent space; pixels come from the frozen VAE decoder for inspection only); on the pixel path
(`recon_target="pixels"`, `crispdrive.world_model.pixels`) the map continues through the jointly fine-tuned VAE
decoder to pixels, and the loss is on pixels.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import WorldModelConfig


class StyleEncoder(nn.Module):
    """f_psi: a two-layer SiLU MLP from the normalised style configuration (crispdrive.core.style.StyleSpace.normalise)
    to the style embedding c. The world model's reward head reads it (c_alpha); the policy has its own copy
    (crispdrive.policy.actor_critic)."""

    def __init__(self, d_out: int, d_in: int = 5, hidden: int = 64):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d_in, hidden), nn.SiLU(), nn.Linear(hidden, d_out))

    def forward(self, alpha_norm: Tensor) -> Tensor:
        return self.net(alpha_norm)


def mlp(d_in: int, hidden: int, d_out: int, layers: int = 2) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = d_in
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.LayerNorm(hidden), nn.SiLU()]
        d = hidden
    mods.append(nn.Linear(d, d_out))
    return nn.Sequential(*mods)


class RewardHead(nn.Module):
    def __init__(self, d_e: int, d_style: int, hidden: int):
        super().__init__()
        self.net = mlp(d_e + d_style, hidden, 1)

    def forward(self, e: Tensor, c_alpha: Tensor) -> Tensor:
        return self.net(torch.cat([e, c_alpha], -1)).squeeze(-1)


class ContinuationHead(nn.Module):
    """Returns logits; sigma(logit) is the continuation probability gamma^_t."""

    def __init__(self, d_e: int, hidden: int):
        super().__init__()
        self.net = mlp(d_e, hidden, 1)

    def forward(self, e: Tensor) -> Tensor:
        return self.net(e).squeeze(-1)


class MeasurementHead(nn.Module):
    """Reconstructs the ego measurement vector m_t (measurements.py) from the heads' features."""

    def __init__(self, d_e: int, hidden: int, d_out: int):
        super().__init__()
        self.net = mlp(d_e, hidden, d_out, layers=1)

    def forward(self, e: Tensor) -> Tensor:
        return self.net(e)


class LatentMapDecoder(nn.Module):
    """D_img up to the VAE latent map: (…, d_e) + camera embedding -> the camera's VAE latent map (C, h, w)."""

    def __init__(self, cfg: WorldModelConfig, d_e: int, latent_hw: int):
        super().__init__()
        self.c, self.hw, self.ch = cfg.vae_latent_ch, latent_hw, cfg.dec_ch
        # one more output channel, the road-user map's logits (agent_map.py), when its term is on
        self.map_ch = 1 if cfg.alpha_agent_map > 0 else 0
        ch = self.ch
        self.w_d = nn.Linear(d_e + cfg.d_ext, ch * (latent_hw // 2) ** 2 if latent_hw >= 2 else ch)
        self.up = nn.Sequential(
            nn.SiLU(), nn.ConvTranspose2d(ch, ch, 4, stride=2, padding=1) if latent_hw >= 2 else nn.Identity(),
            nn.SiLU(), nn.Conv2d(ch, self.c + self.map_ch, 3, padding=1),
        )

    def decode(self, e: Tensor, e_ext: Tensor) -> tuple[Tensor, Tensor | None]:
        """e (B, d_e), e_ext (N, d_ext) -> (latent maps (B, N, C, h, w), road-user map logits (B, N, h, w) or None
        without the map)."""
        b, n = e.shape[0], e_ext.shape[0]
        half = max(self.hw // 2, 1)
        # w_d([e; e_ext]) = W_e e + (W_x e_ext + bias): the state's part once per state, not once per camera
        d_e = e.shape[-1]
        y = (F.linear(e, self.w_d.weight[:, :d_e])[:, None]
             + F.linear(e_ext, self.w_d.weight[:, d_e:], self.w_d.bias)[None]).view(b * n, self.ch, half, half)
        out = self.up(y.contiguous(memory_format=torch.channels_last))  # oneDNN's faster layout on a CPU
        out = out.contiguous().view(b, n, self.c + self.map_ch, self.hw, self.hw)
        return out[:, :, :self.c], (out[:, :, self.c] if self.map_ch else None)

    def forward(self, e: Tensor, e_ext: Tensor) -> Tensor:
        """e (B, d_e), e_ext (N, d_ext) -> (B, N, C, h, w)."""
        return self.decode(e, e_ext)[0]
