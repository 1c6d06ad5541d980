"""A small convolutional image VAE shared by all cameras (paper Sec. III-A, encoder E_img / decoder D_img).

The CPU lever of the project: this VAE is pretrained once on single camera frames (``pretrain_vae``), the dataset is
encoded once into cached latents (``crispdrive.world_model.latent_cache``), and the dynamics model trains on those
latents; pixels are decoded only for inspection.

Model. ``encode(x)`` maps images ``x`` (B, in_ch, S, S) float in [0, 1] to a diagonal Gaussian over a feature map
(B, latent_ch, S/2^n_down, S/2^n_down) (``Gaussian`` of ``state.py``; std = softplus(raw) + 1e-4). ``decode(z)`` maps
a latent map back to images **in [0, 1]** (a sigmoid is applied; there are no logits to post-process). Layers:
a 3x3 stem, then per level GroupNorm + SiLU + a 4x4 stride-2 conv followed by a pre-activation residual block
(GroupNorm, SiLU, 3x3 conv, skip); the decoder mirrors it with 4x4 stride-2 transposed convs. The channel width of
level i is ``base_ch * ch_mult[i]``; the default ``ch_mult`` (1, 1, 2, 4, 4, ...) keeps the full- and half-resolution
levels narrow, which is where a CPU spends its time. GroupNorm has no batch statistics, so encoding a frame gives the
same latent whatever batch it is in, and train/eval modes are identical.

Loss (``vae_loss``). ``recon_mse``: mean squared error per pixel element on the [0, 1] scale; ``kl``:
KL(q(z|x) || N(0, I)) in nats per latent element; ``total = recon_mse + beta * kl`` (each averaged over the batch).
With these per-element means, ``beta`` equals ``2 sigma^2 * L / D`` of a Gaussian-likelihood ELBO with pixel noise
sigma, L latent and D pixel elements per image (L / D = 1/24 for the default 3-channel, n_down=3, latent_ch=8 VAE,
so the default beta=1e-4 is the ELBO with sigma ~ 0.035). On simulator frames beta=1e-3 (sigma ~ 0.11) left 7 of
the 8 latent channels nearly unused after 400 steps (KL < 0.04 nats each) and blurred lane dashes and vehicles away;
beta=1e-4 used all 8 and reached a lower reconstruction error at the same step.

Salient-pixel term (``salient_weight > 0``; NOT in the paper, docs/design.md "VAE salient-pixel term"). Road users,
cones, signs and lane markings cover about 2 % of a 64x64 frame; with a uniform pixel MSE the 600-step demo VAE
reconstructs sky and grass and drops them (a parked car 30 m ahead is gone from the decoding, so nothing downstream
can brake for it). ``salient_mask`` marks the pixels whose colour differs from their image row's median colour by
more than ``SALIENT_THRESHOLD`` (mean absolute difference over the channels, [0, 1] scale): on a level camera a row is
mostly one surface (sky, ground, road), so what stands out of its row is an object or a marking. The term is the MSE
over those pixels, ``total = recon_mse + salient_weight * salient_mse + beta * kl``. No labels: it works on any
camera frames (CARLA's too), and the row statistic needs only a roughly level horizon.

Checkpoints of ``pretrain_vae(out_path="run/vae.safetensors")``::

    run/vae.safetensors   weights (safetensors); its metadata holds the config, step and digest (self-describing:
                          ``load_vae`` needs only this file)
    run/vae.json          sidecar for people and tools: config, training settings, step, digest, RNG scheme, metrics
    run/vae.train.pt      training state (torch.save): step, weights, Adam state, skip counter; ``resume`` reads it
    run/vae.recon.png     originals (top) vs posterior-mean reconstructions (bottom), written at the end

Each file is written atomically (temporary file, fsync, rename) in the order train.pt, safetensors, json. Resume uses
only ``.train.pt``, which is self-consistent by construction, so a kill at any point resumes exactly.

Integrity. ``load_vae`` / ``read_vae_info`` recompute ``vae_digest`` (config + weights) and compare it with the one in
the file's metadata; ``.train.pt`` records ``state_digest`` of its whole contents (weights, Adam state, step, ...),
checked on resume with the weights' ``digest`` (states written before ``state_digest`` existed: the weights only). A
damaged file is refused with ``VAECorruptError`` (a ``crispdrive.utils.checkpoint.CorruptCheckpointError``) naming
it; there is no older VAE checkpoint to fall back to (docs/reliability.md).

Randomness. Every training step ``k`` draws its frames and its reparameterisation noise from generators derived from
``SeedSequence([seed, k])``; the model is initialised from ``seed``. The training state is therefore (weights, Adam
state, step): a resumed run computes exactly the same next-step loss as an uninterrupted one, and no global RNG state
needs saving or is touched.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import io
import json
import math
import os
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..data.dataset import DEFAULT_CACHE_BYTES, WindowDataset
from ..utils.atomic import atomic_write_bytes as _atomic_write
from ..utils.checkpoint import CorruptCheckpointError, state_digest
from .config import SALIENT_THRESHOLD
from .state import Gaussian

__all__ = [
    "VAE_FORMAT",
    "VAE_FORMAT_VERSION",
    "STD_MIN",
    "VAEConfig",
    "VAEOutput",
    "VAELoss",
    "ImageVAE",
    "VAECheckpointError",
    "VAECorruptError",
    "VAECheckpointInfo",
    "CheckpointPaths",
    "FrameSampler",
    "images_to_tensor",
    "tensor_to_images",
    "prepare_images",
    "elbo_terms",
    "vae_loss",
    "vae_digest",
    "checkpoint_paths",
    "read_vae_info",
    "load_vae",
    "pretrain_vae",
    "recon_strip",
]

VAE_FORMAT = "crispdrive-image-vae"
VAE_FORMAT_VERSION = 1
STD_MIN = 1e-4  # std = softplus(raw) + STD_MIN


# ------------------------------------------------------------------------------------------------- image tensors
def images_to_tensor(images: np.ndarray | Tensor, *, name: str = "images",
                     device: torch.device | str | None = None) -> Tensor:
    """uint8 images (..., H, W, 3) (numpy or torch) -> float32 tensor (..., 3, H, W) in [0, 1].

    Raises ValueError naming ``name`` for a wrong type, dtype or shape.
    """
    if isinstance(images, np.ndarray):
        if images.dtype != np.uint8:
            raise ValueError(f"{name} must be uint8 of shape (..., H, W, 3), got dtype {images.dtype}")
        images = np.ascontiguousarray(images)
        t = torch.from_numpy(images if images.flags.writeable else images.copy())  # torch wants writable arrays
    elif isinstance(images, Tensor):
        if images.dtype != torch.uint8:
            raise ValueError(f"{name} must be uint8 of shape (..., H, W, 3), got dtype {images.dtype}")
        t = images
    else:
        raise ValueError(f"{name} must be a numpy array or torch tensor of uint8, got {type(images).__name__}")
    if t.ndim < 3 or t.shape[-1] != 3 or t.shape[-2] < 1 or t.shape[-3] < 1:
        raise ValueError(f"{name} must have shape (..., H, W, 3), got {tuple(t.shape)}")
    if device is not None:
        t = t.to(device)
    return t.movedim(-1, -3).to(torch.float32, memory_format=torch.contiguous_format).div_(255.0)


def tensor_to_images(x: Tensor, *, name: str = "x") -> np.ndarray:
    """float tensor (..., 3, H, W) in [0, 1] -> uint8 numpy array (..., H, W, 3) (clamped, rounded).

    The inverse of ``images_to_tensor``: ``tensor_to_images(images_to_tensor(a))`` equals ``a`` exactly. Raises
    ValueError naming ``name`` for a wrong type, dtype, shape or non-finite values.
    """
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a float tensor of shape (..., 3, H, W), got dtype {x.dtype}")
    if x.ndim < 3 or x.shape[-3] != 3:
        raise ValueError(f"{name} must have shape (..., 3, H, W), got {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or Inf")
    u8 = (x.detach().float().clamp(0.0, 1.0) * 255.0).round_().to(torch.uint8)
    return u8.movedim(-3, -1).cpu().numpy()


def prepare_images(images: np.ndarray | Tensor, image_size: int, *, name: str = "images",
                   device: torch.device | str | None = None) -> Tensor:
    """uint8 frames (B, H, W, 3) -> float (B, 3, S, S) in [0, 1] at the VAE's ``image_size`` S.

    Frames larger than S by an integer factor are area-downsampled (mean over factor x factor blocks); other sizes
    raise ValueError. ``pretrain_vae`` and the latent cache both go through this function, so they agree.
    """
    x = images_to_tensor(images, name=name, device=device)
    if x.ndim != 4:
        raise ValueError(f"{name} must have shape (B, H, W, 3), got {tuple(images.shape)}")
    H, W = int(x.shape[-2]), int(x.shape[-1])
    if H == W == image_size:
        return x
    if H != W or H % image_size != 0:
        raise ValueError(f"{name} are {H}x{W}; the VAE needs {image_size}x{image_size} (or square frames an integer "
                         f"multiple of it, which are area-downsampled)")
    return F.avg_pool2d(x, H // image_size)


# ---------------------------------------------------------------------------------------------------------- model
def _default_ch_mult(n_down: int) -> tuple[int, ...]:
    return tuple(min(2 ** max(i - 1, 0), 4) for i in range(n_down + 1))


@dataclass(frozen=True)
class VAEConfig:
    """Architecture of an ``ImageVAE`` (everything needed to rebuild it)."""

    image_size: int = 64
    in_ch: int = 3
    base_ch: int = 32
    latent_ch: int = 8
    n_down: int = 3
    ch_mult: tuple[int, ...] = ()  # () = _default_ch_mult(n_down)

    def __post_init__(self) -> None:
        if not self.ch_mult:
            object.__setattr__(self, "ch_mult", _default_ch_mult(self.n_down))
        object.__setattr__(self, "ch_mult", tuple(int(m) for m in self.ch_mult))
        for f in ("image_size", "in_ch", "base_ch", "latent_ch", "n_down"):
            if int(getattr(self, f)) < (0 if f == "n_down" else 1):
                raise ValueError(f"VAEConfig.{f}={getattr(self, f)} is out of range")
        if len(self.ch_mult) != self.n_down + 1 or min(self.ch_mult) < 1:
            raise ValueError(f"VAEConfig.ch_mult={self.ch_mult} must have n_down + 1 = {self.n_down + 1} "
                             f"positive entries")
        if self.image_size % (2 ** self.n_down) != 0:
            raise ValueError(f"VAEConfig.image_size={self.image_size} must be divisible by 2**n_down="
                             f"{2 ** self.n_down}")

    @property
    def latent_size(self) -> int:
        return self.image_size // 2 ** self.n_down

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        return (self.latent_ch, self.latent_size, self.latent_size)

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["ch_mult"] = list(self.ch_mult)
        return d

    @staticmethod
    def from_json(d: dict[str, Any]) -> "VAEConfig":
        names = {f.name for f in dataclasses.fields(VAEConfig)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown VAEConfig field(s) {sorted(unknown)}")
        kw = dict(d)
        if "ch_mult" in kw:
            kw["ch_mult"] = tuple(kw["ch_mult"])
        return VAEConfig(**kw)


def _norm(ch: int) -> nn.GroupNorm:
    groups = next(g for g in (8, 4, 2, 1) if ch % g == 0)
    return nn.GroupNorm(groups, ch)


class _ResBlock(nn.Module):
    """x + Conv3x3(SiLU(GroupNorm(x)))."""

    def __init__(self, ch: int):
        super().__init__()
        self.norm = _norm(ch)
        self.conv = nn.Conv2d(ch, ch, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv(F.silu(self.norm(x)))


def _pre(ch: int) -> list[nn.Module]:
    return [_norm(ch), nn.SiLU()]


@dataclass
class VAEOutput:
    """What ``ImageVAE.forward`` returns. ``recon`` is in [0, 1]; the ELBO terms are per sample, shape (B,)."""

    recon: Tensor  # (B, in_ch, S, S), decode(z)
    posterior: Gaussian  # over (B, latent_ch, s, s)
    z: Tensor  # the sample that was decoded (the posterior mean when sample=False)
    recon_mse: Tensor  # (B,) mean squared error per pixel element
    kl: Tensor  # (B,) KL(q || N(0, I)) in nats per latent element


@dataclass
class VAELoss:
    """Batch-mean loss terms (0-d tensors): ``total = recon_mse + salient_weight * salient_mse + beta * kl``."""

    total: Tensor
    recon_mse: Tensor
    kl: Tensor
    beta: float
    salient_mse: Tensor | None = None  # MSE over the salient pixels (None when salient_weight = 0)
    agent_mse: Tensor | None = None  # MSE over the road users' pixels (None when agent_weight = 0)

    def floats(self) -> dict[str, float]:
        out = {"loss": float(self.total.detach()), "recon_mse": float(self.recon_mse.detach()),
               "kl": float(self.kl.detach())}
        if self.salient_mse is not None:
            out["salient_mse"] = float(self.salient_mse.detach())
        if self.agent_mse is not None:
            out["agent_mse"] = float(self.agent_mse.detach())
        return out




def salient_mask(x: Tensor, threshold: float = SALIENT_THRESHOLD) -> Tensor:
    """(B, S, S) float {0, 1}: the pixels of images ``x`` (B, C, S, S) in [0, 1] whose colour differs from their
    row's median colour (per channel, over the width) by more than ``threshold`` on average over the channels."""
    if x.dim() != 4:
        raise ValueError(f"salient_mask: x must be (B, C, H, W), got shape {tuple(x.shape)}")
    med = x.median(dim=3, keepdim=True).values
    return ((x - med).abs().mean(1) > float(threshold)).to(x.dtype)


def salient_mse(x: Tensor, recon: Tensor, threshold: float = SALIENT_THRESHOLD) -> Tensor:
    """0-d: the squared error per pixel element over the salient pixels of each image (``salient_mask`` of the
    target), averaged over the batch; an image without salient pixels contributes 0."""
    return masked_pixel_mse(x, recon, salient_mask(x, threshold))


def masked_pixel_mse(x: Tensor, recon: Tensor, mask: Tensor) -> Tensor:
    """0-d: the squared error per pixel element over the pixels `mask` (B, H, W) marks in each image, averaged over
    the batch; an image with no marked pixel contributes 0."""
    m = mask.to(x.dtype).flatten(1)
    e = (recon - x).pow(2).mean(1).flatten(1)
    return ((m * e).sum(1) / m.sum(1).clamp(min=1.0)).mean()


def road_user_pixels(semantic: np.ndarray | Tensor, image_size: int, device: torch.device | str = "cpu") -> Tensor:
    """(B, S, S) float {0, 1}: the road users' pixels (``agent_map``'s classes) of semantic masks (B, H, W) uint8 at
    the VAE's size S (a pixel of a downsampled frame is a road user's when any pixel it covers is)."""
    from .agent_map import road_user_lut

    sem = torch.as_tensor(np.asarray(semantic)).to(device)
    if sem.dtype != torch.uint8 or sem.dim() != 3:
        raise ValueError(f"semantic masks must be uint8 (B, H, W), got {sem.dtype} {tuple(sem.shape)}")
    hit = road_user_lut(sem.device)[sem.long()].float()[:, None]
    h, w = hit.shape[-2:]
    if (h, w) != (image_size, image_size):
        if h % image_size or w % image_size:
            raise ValueError(f"semantic masks of {h}x{w} do not downsample to the VAE's {image_size}x{image_size}")
        hit = F.max_pool2d(hit, (h // image_size, w // image_size))
    return hit[:, 0]


def elbo_terms(x: Tensor, recon: Tensor, posterior: Gaussian) -> tuple[Tensor, Tensor]:
    """Per-sample (recon_mse, kl): MSE per pixel element, and KL(q || N(0, I)) per latent element (nats)."""
    recon_mse = (recon - x).pow(2).flatten(1).mean(1)
    m, s = posterior.mean, posterior.std
    kl = 0.5 * (s.pow(2) + m.pow(2) - 1.0 - 2.0 * torch.log(s))
    return recon_mse, kl.flatten(1).mean(1)


def vae_loss(x: Tensor, out: VAEOutput, beta: float, salient_weight: float = 0.0,
             salient_threshold: float = SALIENT_THRESHOLD, agent_weight: float = 0.0,
             agent_mask: Tensor | None = None) -> VAELoss:
    """The pretraining loss as a pure function of the images and the forward outputs (``recon_mse`` and ``kl`` in
    ``out`` were computed against ``x``; the salient term reads ``x`` itself; the road-user term the frames' road-user
    pixels ``agent_mask`` (B, S, S), ``road_user_pixels``)."""
    if salient_weight < 0 or agent_weight < 0:
        raise ValueError(f"salient_weight={salient_weight} and agent_weight={agent_weight} must be >= 0")
    if agent_weight > 0 and agent_mask is None:
        raise ValueError("agent_weight > 0 needs the frames' road-user pixels (agent_mask)")
    recon_mse = out.recon_mse.mean()
    kl = out.kl.mean()
    total = recon_mse + float(beta) * kl
    sal = None
    if salient_weight > 0:
        sal = salient_mse(x, out.recon, salient_threshold)
        total = total + float(salient_weight) * sal
    agent = None
    if agent_weight > 0:
        agent = masked_pixel_mse(x, out.recon, agent_mask)
        total = total + float(agent_weight) * agent
    return VAELoss(total=total, recon_mse=recon_mse, kl=kl, beta=float(beta), salient_mse=sal, agent_mse=agent)


class ImageVAE(nn.Module):
    """Convolutional VAE over single camera frames; one instance is shared by all cameras (see module docstring)."""

    def __init__(self, image_size: int = 64, in_ch: int = 3, base_ch: int = 32, latent_ch: int = 8, n_down: int = 3,
                 ch_mult: Sequence[int] | None = None):
        super().__init__()
        self.config = VAEConfig(image_size=image_size, in_ch=in_ch, base_ch=base_ch, latent_ch=latent_ch,
                                n_down=n_down, ch_mult=tuple(ch_mult or ()))
        cfg = self.config
        ch = [cfg.base_ch * m for m in cfg.ch_mult]
        n = cfg.n_down
        enc: list[nn.Module] = [nn.Conv2d(cfg.in_ch, ch[0], 3, padding=1)]
        for i in range(n):
            enc += [*_pre(ch[i]), nn.Conv2d(ch[i], ch[i + 1], 4, stride=2, padding=1), _ResBlock(ch[i + 1])]
        enc += [*_pre(ch[n]), nn.Conv2d(ch[n], 2 * cfg.latent_ch, 1)]
        self.encoder = nn.Sequential(*enc)
        dec: list[nn.Module] = [nn.Conv2d(cfg.latent_ch, ch[n], 3, padding=1), _ResBlock(ch[n])]
        for i in reversed(range(n)):
            dec += [*_pre(ch[i + 1]), nn.ConvTranspose2d(ch[i + 1], ch[i], 4, stride=2, padding=1)]
            if i > 0:  # no residual block at full resolution: it would cost as much as the rest of the decoder
                dec.append(_ResBlock(ch[i]))
        dec += [*_pre(ch[0]), nn.Conv2d(ch[0], cfg.in_ch, 3, padding=1)]
        self.decoder = nn.Sequential(*dec)

    @classmethod
    def from_config(cls, cfg: VAEConfig) -> "ImageVAE":
        return cls(cfg.image_size, cfg.in_ch, cfg.base_ch, cfg.latent_ch, cfg.n_down, cfg.ch_mult)

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        """(latent_ch, s, s) of one frame's latent map."""
        return self.config.latent_shape

    def _check_x(self, x: Any, name: str) -> None:
        cfg = self.config
        if not isinstance(x, Tensor):
            raise ValueError(f"{name} must be a torch tensor, got {type(x).__name__}")
        if not x.is_floating_point():
            raise ValueError(f"{name} must be float in [0, 1] (convert uint8 with images_to_tensor), got {x.dtype}")
        want = (cfg.in_ch, cfg.image_size, cfg.image_size)
        if x.ndim != 4 or tuple(x.shape[1:]) != want:
            raise ValueError(f"{name} must have shape (B, {', '.join(map(str, want))}), got {tuple(x.shape)}")
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{name} contains NaN or Inf")

    def encode(self, x: Tensor) -> Gaussian:
        """Images (B, in_ch, S, S) in [0, 1] -> posterior over the latent map (B, latent_ch, s, s)."""
        self._check_x(x, "x")
        mean, raw = self.encoder(x).chunk(2, dim=1)
        return Gaussian(mean, F.softplus(raw) + STD_MIN)

    def decode(self, z: Tensor) -> Tensor:
        """Latent map (B, latent_ch, s, s) -> images (B, in_ch, S, S) in [0, 1] (sigmoid output)."""
        if not isinstance(z, Tensor) or z.ndim != 4 or tuple(z.shape[1:]) != self.latent_shape:
            raise ValueError(f"z must have shape (B, {', '.join(map(str, self.latent_shape))}), got "
                             f"{tuple(z.shape) if isinstance(z, Tensor) else type(z).__name__}")
        return torch.sigmoid(self.decoder(z))

    def forward(self, x: Tensor, *, sample: bool = True, generator: torch.Generator | None = None) -> VAEOutput:
        """Encode, sample z (reparameterised; the mean when ``sample=False``), decode, and the per-sample ELBO terms.

        ``generator`` makes the noise reproducible (``pretrain_vae`` passes one derived from (seed, step)).
        """
        post = self.encode(x)
        if sample:
            eps = torch.randn(post.mean.shape, generator=generator, device=post.mean.device, dtype=post.mean.dtype)
            z = post.mean + post.std * eps
        else:
            z = post.mean
        recon = self.decode(z)
        recon_mse, kl = elbo_terms(x, recon, post)
        return VAEOutput(recon=recon, posterior=post, z=z, recon_mse=recon_mse, kl=kl)

    def loss(self, x: Tensor, beta: float = 1e-4, *, generator: torch.Generator | None = None,
             salient_weight: float = 0.0) -> VAELoss:
        return vae_loss(x, self(x, generator=generator), beta, salient_weight)


# ----------------------------------------------------------------------------------------------- checkpoint files
class VAECheckpointError(ValueError):
    """A VAE checkpoint is missing, unreadable, inconsistent, or incompatible with the requested run."""


class VAECorruptError(VAECheckpointError, CorruptCheckpointError):
    """A VAE file is unreadable, truncated or does not match its recorded digest (a corrupted file)."""


@dataclass(frozen=True)
class CheckpointPaths:
    weights: Path  # <stem>.safetensors
    sidecar: Path  # <stem>.json
    train_state: Path  # <stem>.train.pt
    strip: Path  # <stem>.recon.png


def checkpoint_paths(out_path: os.PathLike | str) -> CheckpointPaths:
    p = Path(out_path)
    if p.suffix != ".safetensors":
        raise ValueError(f"VAE checkpoint path {p} must end with .safetensors")
    stem = p.with_suffix("")
    return CheckpointPaths(weights=p, sidecar=Path(f"{stem}.json"), train_state=Path(f"{stem}.train.pt"),
                           strip=Path(f"{stem}.recon.png"))


def _tensors_cpu(state: dict[str, Tensor]) -> dict[str, Tensor]:
    return {k: v.detach().to("cpu").contiguous() for k, v in state.items()}


def vae_digest(state: ImageVAE | dict[str, Tensor], config: VAEConfig | None = None) -> str:
    """sha256 (hex) of the architecture config and every weight (name, dtype, shape, bytes), in name order.

    Identifies what a VAE computes: a latent cache records it, and ``check_cache`` compares it.
    """
    if isinstance(state, ImageVAE):
        config = state.config
        state = state.state_dict()
    if config is None:
        raise ValueError("vae_digest needs the VAEConfig when given a state dict")
    h = hashlib.sha256()
    h.update(json.dumps(config.to_json(), sort_keys=True).encode())
    for name in sorted(state):
        t = state[name].detach().to("cpu").contiguous()
        h.update(f"\0{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.view(torch.int16).numpy().tobytes())
    return h.hexdigest()


def _weights_bytes(model: ImageVAE, step: int, digest: str) -> bytes:
    from safetensors.torch import save

    meta = {"format": VAE_FORMAT, "format_version": str(VAE_FORMAT_VERSION),
            "config": json.dumps(model.config.to_json(), sort_keys=True), "step": str(int(step)), "digest": digest}
    return save(_tensors_cpu(model.state_dict()), metadata=meta)


@dataclass(frozen=True)
class VAECheckpointInfo:
    path: Path
    config: VAEConfig
    step: int
    digest: str  # recomputed from the stored weights (and checked against the stored one)


def _read_weights(path: os.PathLike | str) -> tuple[dict[str, Tensor], VAECheckpointInfo]:
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        hint = " (that is a directory: pass its weights file, e.g. RUN/world_model/vae/vae.safetensors)" \
            if path.is_dir() else ""
        raise FileNotFoundError(f"VAE weights {path} do not exist{hint}")
    try:
        with safe_open(os.fspath(path), framework="pt", device="cpu") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:  # safetensors raises its own error types
        raise VAECorruptError(f"VAE weights {path} are unreadable ({type(e).__name__}: {e})") from e
    if meta.get("format") != VAE_FORMAT:
        raise VAECheckpointError(f"{path} is not a crispdrive image-VAE checkpoint (metadata format="
                                 f"{meta.get('format')!r})")
    if meta.get("format_version") != str(VAE_FORMAT_VERSION):
        raise VAECheckpointError(f"{path} has VAE format_version {meta.get('format_version')}; this crispdrive "
                                 f"reads {VAE_FORMAT_VERSION}")
    try:
        config = VAEConfig.from_json(json.loads(meta["config"]))
        step = int(meta["step"])
    except (KeyError, ValueError, TypeError) as e:
        raise VAECorruptError(f"{path} has malformed metadata ({type(e).__name__}: {e})") from e
    digest = vae_digest(tensors, config)
    if meta.get("digest") != digest:
        raise VAECorruptError(f"VAE weights {path} do not match their recorded digest (corrupt file?)")
    return tensors, VAECheckpointInfo(path=path, config=config, step=step, digest=digest)


def read_vae_info(path: os.PathLike | str) -> VAECheckpointInfo:
    """Config, step and weight digest of a VAE checkpoint (``.safetensors``) without building the model."""
    return _read_weights(path)[1]


def load_vae(path: os.PathLike | str, device: torch.device | str = "cpu") -> ImageVAE:
    """The ``ImageVAE`` stored at ``path`` (a ``.safetensors`` written by ``pretrain_vae``), in eval mode."""
    tensors, info = _read_weights(path)
    model = ImageVAE.from_config(info.config)
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as e:
        raise VAECheckpointError(f"VAE weights {path} do not fit the architecture in their metadata: {e}") from e
    return model.to(device).eval()


# --------------------------------------------------------------------------------------------------- frame sampler
class FrameSampler:
    """Random single-camera frames from a dataset directory, with bounded memory.

    Reads through a ``WindowDataset(seq_len=1, keys=("images",), stride=1)``: one index entry per step, the
    decompressed chunks in its LRU cache of ``cache_bytes``. ``sample(rng, n, cameras_per_step)`` draws
    ceil(n / k) steps uniformly (with replacement) and k = min(cameras_per_step, N_cam) distinct random cameras of
    each, with the numpy Generator ``rng``, and returns the first n frames, (n, H, W, 3) uint8 — a pure function of
    ``rng``'s state. Taking several cameras of a step divides the chunk reads by k: once a dataset outgrows the
    cache, each read is a chunk decompression (~5 ms for 32 steps of 6x64x64, about half the cost of a training
    step's compute if every one of 96 frames needs its own).
    """

    def __init__(self, dataset_dir: os.PathLike | str, cache_bytes: int = DEFAULT_CACHE_BYTES, *,
                 semantic: bool = False):
        keys = ("images", "semantic") if semantic else ("images",)
        self.semantic = semantic
        try:
            self.dataset = WindowDataset(dataset_dir, seq_len=1, keys=keys, stride=1, cache_bytes=cache_bytes)
        except ValueError as e:
            if not semantic:
                raise
            raise ValueError(f"{dataset_dir}: the VAE's road-user term reads the frames' semantic masks, which its "
                             f"episodes lack ({e}); collect with crispdrive collect --semantic, or set "
                             "vae_agent_weight=0") from None
        spec = self.dataset.specs["images"]
        if spec.dtype != np.uint8 or len(spec.shape) != 4 or spec.shape[-1] != 3:
            raise ValueError(f"images of {dataset_dir} must be uint8 (N_cam, H, W, 3), got {spec.dtype} "
                             f"{spec.shape}")
        self.n_cam, self.height, self.width = (int(s) for s in spec.shape[:3])

    def __len__(self) -> int:
        return len(self.dataset)

    def fingerprint(self) -> str:
        """Identifies the indexed episodes (names and lengths); a resumed run on another dataset samples others."""
        h = hashlib.sha256()
        for e in range(self.dataset.num_episodes):
            h.update(f"{self.dataset.episode_path(e).name}:{int(self.dataset._lengths[e])};".encode())
        return h.hexdigest()[:16]

    def sample(self, rng: np.random.Generator, n: int, cameras_per_step: int = 1, *,
               return_index: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(n, H, W, 3) uint8 frames; with ``return_index`` also each frame's dataset step index and camera."""
        out, masks, idx, cams = self._draw(rng, n, cameras_per_step, False)
        return (out, idx, cams) if return_index else out

    def sample_with_masks(self, rng: np.random.Generator, n: int, cameras_per_step: int = 1
                          ) -> tuple[np.ndarray, np.ndarray]:
        """(frames (n, H, W, 3) uint8, their semantic masks (n, H, W) uint8): the frames ``sample`` draws from the
        same ``rng`` state (needs ``semantic=True``)."""
        if not self.semantic:
            raise ValueError("FrameSampler(semantic=False) holds no semantic masks")
        out, masks, _, _ = self._draw(rng, n, cameras_per_step, True)
        return out, masks

    def _draw(self, rng, n, cameras_per_step, with_masks):
        if n < 1 or cameras_per_step < 1:
            raise ValueError(f"n={n} and cameras_per_step={cameras_per_step} must be >= 1")
        k = min(int(cameras_per_step), self.n_cam)
        idx = rng.integers(0, len(self.dataset), size=-(-n // k))
        out = np.empty((len(idx) * k, self.height, self.width, 3), np.uint8)
        masks = np.empty((len(idx) * k, self.height, self.width), np.uint8) if with_masks else None
        cams = np.empty((len(idx), k), np.int64)
        for j, i in enumerate(idx.tolist()):
            cams[j] = rng.choice(self.n_cam, size=k, replace=False)
            item = self.dataset[i]
            out[j * k:(j + 1) * k] = item["images"][0].numpy()[cams[j]]
            if with_masks:
                masks[j * k:(j + 1) * k] = item["semantic"][0].numpy()[cams[j]]
        return out[:n], (None if masks is None else masks[:n]), np.repeat(idx, k)[:n], cams.reshape(-1)[:n]

    def close(self) -> None:
        self.dataset.close()


def _step_rngs(seed: int, step: int) -> tuple[np.random.Generator, int]:
    """(frame rng, noise seed) of training step ``step``."""
    data_ss, noise_ss = np.random.SeedSequence([int(seed), int(step)]).spawn(2)
    return np.random.default_rng(data_ss), int(noise_ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


def _eval_frames(sampler: FrameSampler, seed: int, n: int) -> np.ndarray:
    return sampler.sample(np.random.default_rng(np.random.SeedSequence([int(seed), 2**31 - 1, 7])), n, 1)


def recon_strip(model: ImageVAE, frames_uint8: np.ndarray, *, min_height: int = 96,
                device: torch.device | str = "cpu") -> tuple[np.ndarray, float]:
    """(2*S*k, n*S*k, 3) uint8 picture: originals (top row) over posterior-mean reconstructions (bottom row),
    nearest-upscaled by k so a row is at least ``min_height`` pixels; and the reconstruction MSE of those frames."""
    S = model.config.image_size
    x = prepare_images(frames_uint8, S, name="frames", device=device)
    was_training = model.training
    model.eval()
    with torch.inference_mode():
        out = model(x, sample=False)
    model.train(was_training)
    top, bottom = tensor_to_images(x, name="frames"), tensor_to_images(out.recon, name="recon")
    k = max(1, -(-min_height // S))
    strip = np.concatenate([np.concatenate(list(top), axis=1), np.concatenate(list(bottom), axis=1)], axis=0)
    strip = strip.repeat(k, axis=0).repeat(k, axis=1)
    return strip, float(out.recon_mse.mean())


# ------------------------------------------------------------------------------------------------------- training
@dataclass(frozen=True)
class _TrainSettings:
    """Everything besides the architecture that determines the sequence of updates (checked on resume)."""

    batch_size: int
    cameras_per_step: int
    lr: float
    beta: float
    seed: int
    grad_clip: float | None
    adam_betas: tuple[float, float] = (0.9, 0.999)
    adam_eps: float = 1e-8
    # absent from the settings of VAEs trained before the salient term existed (= weight 0)
    salient_weight: float = 0.0
    salient_threshold: float = SALIENT_THRESHOLD
    # absent from the settings of VAEs trained before the road-user term existed (= weight 0)
    agent_weight: float = 0.0

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["adam_betas"] = list(self.adam_betas)
        return d


def _utcnow() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _make_model(cfg: VAEConfig, seed: int, device: torch.device | str) -> ImageVAE:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        model = ImageVAE.from_config(cfg)
    return model.to(device)


def _save_checkpoint(paths: CheckpointPaths, model: ImageVAE, opt: torch.optim.Optimizer, step: int,
                     settings: _TrainSettings, skipped: int, sidecar_extra: dict[str, Any]) -> str:
    digest = vae_digest(model)
    state = {"format": VAE_FORMAT, "format_version": VAE_FORMAT_VERSION, "step": int(step),
             "config": model.config.to_json(), "train": settings.to_json(), "skipped_steps": int(skipped),
             "digest": digest, "model": _tensors_cpu(model.state_dict()), "optimizer": opt.state_dict()}
    state["state_digest"] = state_digest(state)  # of everything above; checked on resume (_load_train_state)
    buf = io.BytesIO()
    torch.save(state, buf)
    _atomic_write(paths.train_state, buf.getvalue())
    _atomic_write(paths.weights, _weights_bytes(model, step, digest))
    side = {"format": VAE_FORMAT, "format_version": VAE_FORMAT_VERSION, "written": _utcnow(), "step": int(step),
            "digest": digest, "config": model.config.to_json(), "train": settings.to_json(),
            "weights_file": paths.weights.name, "train_state_file": paths.train_state.name,
            "rng": {"scheme": "step k draws frames and noise from numpy SeedSequence([seed, k]).spawn(2); "
                              "model init from torch.manual_seed(seed)", "seed": settings.seed,
                    "next_step": int(step)},
            "skipped_steps": int(skipped), **sidecar_extra}
    _atomic_write(paths.sidecar, (json.dumps(side, indent=2, sort_keys=False) + "\n").encode())
    return digest


def _load_train_state(paths: CheckpointPaths, device: torch.device | str) -> dict[str, Any]:
    try:
        state = torch.load(paths.train_state, map_location=device, weights_only=True)
    except Exception as e:
        raise VAECorruptError(f"training state {paths.train_state} is unreadable ({type(e).__name__}: {e}); "
                              f"pass resume=False to start over") from e
    if not isinstance(state, dict) or state.get("format") != VAE_FORMAT:
        raise VAECheckpointError(f"{paths.train_state} is not a crispdrive VAE training state")
    check_train_state(state, paths.train_state)
    return state


def check_train_state(state: dict[str, Any], path: Path) -> None:
    """Refuse a training state whose contents do not match the digests written with them: `state_digest` (of the
    whole state; absent in states written before it existed) and the weights' `digest`."""
    recorded = state.get("state_digest")
    if recorded is not None and recorded != state_digest({k: v for k, v in state.items() if k != "state_digest"}):
        raise VAECorruptError(f"training state {path} does not match its recorded digest (corrupted); pass "
                              "resume=False to start over")
    try:
        weights_ok = state.get("digest") is None or \
            state["digest"] == vae_digest(state["model"], VAEConfig.from_json(state["config"]))
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise VAECorruptError(f"training state {path} is incomplete or garbled ({type(e).__name__}: {e})") from e
    if not weights_ok:
        raise VAECorruptError(f"training state {path}: its weights do not match their recorded digest (corrupted); "
                              "pass resume=False to start over")


def pretrain_vae(dataset_dir: os.PathLike | str, out_path: os.PathLike | str, steps: int, batch_size: int = 96,
                 lr: float = 1e-3, image_size: int = 64, seed: int = 0, device: torch.device | str = "cpu",
                 progress: bool = True, resume: bool = True, *, base_ch: int = 32, latent_ch: int = 8,
                 n_down: int = 3, ch_mult: Sequence[int] | None = None, beta: float = 1e-4,
                 cameras_per_step: int = 6, salient_weight: float = 0.0,
                 salient_threshold: float = SALIENT_THRESHOLD, agent_weight: float = 0.0,
                 grad_clip: float | None = 1.0, checkpoint_every: int = 250, cache_bytes: int = DEFAULT_CACHE_BYTES,
                 max_consecutive_skips: int = 20, strip_frames: int = 8) -> dict[str, Any]:
    """Pretrain the shared camera VAE on random single-camera frames of ``dataset_dir``; returns metrics.

    ``steps`` is the total number of optimizer steps (counting those of earlier runs when resuming); each step uses
    ``batch_size`` frames: ``cameras_per_step`` distinct random cameras of each of ceil(batch_size /
    cameras_per_step) random dataset steps (``FrameSampler``). Adam at constant ``lr``; the gradient norm is clipped to
    ``grad_clip`` (None: no clipping). A checkpoint is written every ``checkpoint_every`` steps and at the end (see
    the module docstring for the files). With ``resume=True`` and a training state at ``out_path``, training
    continues from it — the settings must match (else VAECheckpointError), and the result is identical to an
    uninterrupted run. A step whose loss or gradient norm is NaN/Inf is skipped (no update; it still consumes its
    step index) and counted; more than ``max_consecutive_skips`` in a row raise RuntimeError.

    Returned metrics: ``step`` (steps done in total), ``start_step``, ``steps_run``, ``losses`` (total loss of each
    step run in this call, NaN where skipped), ``loss`` / ``recon_mse`` / ``kl`` (means over the last up to 50
    finite steps of this call), ``skipped_steps`` (total), ``skipped_this_run``, ``images_per_s``, ``eval_mse``
    (posterior-mean reconstruction MSE of the strip frames), ``digest``, and the written ``paths``.
    """
    if steps < 0:
        raise ValueError(f"steps={steps} must be >= 0")
    if batch_size < 1:
        raise ValueError(f"batch_size={batch_size} must be >= 1")
    if checkpoint_every < 1:
        raise ValueError(f"checkpoint_every={checkpoint_every} must be >= 1")
    if not (lr > 0 and math.isfinite(lr)):
        raise ValueError(f"lr={lr} must be a positive finite number")
    paths = checkpoint_paths(out_path)
    device = torch.device(device)
    cfg = VAEConfig(image_size=image_size, in_ch=3, base_ch=base_ch, latent_ch=latent_ch, n_down=n_down,
                    ch_mult=tuple(ch_mult or ()))
    if cameras_per_step < 1:
        raise ValueError(f"cameras_per_step={cameras_per_step} must be >= 1")
    if not (salient_weight >= 0 and math.isfinite(salient_weight)):
        raise ValueError(f"salient_weight={salient_weight} must be a finite number >= 0")
    if not (agent_weight >= 0 and math.isfinite(agent_weight)):
        raise ValueError(f"agent_weight={agent_weight} must be a finite number >= 0")
    if not 0 < salient_threshold < 1:
        raise ValueError(f"salient_threshold={salient_threshold} must be in (0, 1) (a colour difference)")
    settings = _TrainSettings(batch_size=int(batch_size), cameras_per_step=int(cameras_per_step), lr=float(lr),
                              beta=float(beta), seed=int(seed),
                              grad_clip=None if grad_clip is None else float(grad_clip),
                              salient_weight=float(salient_weight), salient_threshold=float(salient_threshold),
                              agent_weight=float(agent_weight))
    sampler = FrameSampler(dataset_dir, cache_bytes=cache_bytes, semantic=agent_weight > 0)
    try:
        return _pretrain(sampler, paths, cfg, settings, steps, image_size, seed, device, progress, resume,
                         checkpoint_every, max_consecutive_skips, strip_frames, dataset_dir)
    finally:
        sampler.close()


def _pretrain(sampler: FrameSampler, paths: CheckpointPaths, cfg: VAEConfig, settings: _TrainSettings, steps: int,
              image_size: int, seed: int, device: torch.device, progress: bool, resume: bool, checkpoint_every: int,
              max_consecutive_skips: int, strip_frames: int, dataset_dir: os.PathLike | str) -> dict[str, Any]:
    fingerprint = sampler.fingerprint()
    model = _make_model(cfg, seed, device)
    opt = torch.optim.Adam(model.parameters(), lr=settings.lr, betas=settings.adam_betas, eps=settings.adam_eps)

    start, skipped = 0, 0
    if resume and paths.train_state.exists():
        state = _load_train_state(paths, device)
        diffs = []
        if state.get("config") != cfg.to_json():
            diffs.append(f"architecture {state.get('config')} != {cfg.to_json()}")
        # a VAE from before the salient term has neither key (its weight was 0)
        saved = {"salient_weight": 0.0, "salient_threshold": SALIENT_THRESHOLD, "agent_weight": 0.0,
                 **(state.get("train") or {})}
        if saved != settings.to_json():
            diffs.append(f"training settings {state.get('train')} != {settings.to_json()}")
        if diffs:
            raise VAECheckpointError(f"cannot resume {paths.train_state}: " + "; ".join(diffs) +
                                     " (pass resume=False to start over, or use another out_path)")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        start, skipped = int(state["step"]), int(state.get("skipped_steps", 0))
        old_fp = None
        if paths.sidecar.exists():
            try:
                old_fp = json.loads(paths.sidecar.read_text()).get("dataset", {}).get("fingerprint")
            except (OSError, json.JSONDecodeError):
                pass
        if old_fp is not None and old_fp != fingerprint:
            warnings.warn(f"resuming {paths.weights} on a dataset whose episodes changed since step {start}: "
                          f"frames drawn from now on differ from those of an uninterrupted run", stacklevel=2)
    elif resume and paths.weights.exists():
        raise VAECheckpointError(f"{paths.weights} exists but its training state {paths.train_state} does not, so it "
                                 f"cannot be resumed; pass resume=False to overwrite it")
    elif not resume and paths.train_state.exists():
        paths.train_state.unlink()  # starting over: a kill before the first checkpoint must not resume the old run

    sidecar_extra: dict[str, Any] = {
        "dataset": {"path": os.fspath(Path(dataset_dir).resolve()), "fingerprint": fingerprint,
                    "steps_indexed": len(sampler), "n_cam": sampler.n_cam,
                    "frame_hw": [sampler.height, sampler.width]},
        "target_steps": int(steps),
    }
    params = [p for p in model.parameters()]
    losses: list[float] = []
    finite_terms: list[tuple[float, float, float]] = []
    skipped_run = consecutive = 0
    model.train()
    t0 = time.perf_counter()
    digest = None
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, initial=min(start, steps), desc="vae", unit="step", dynamic_ncols=True)
    try:
        for step in range(start, steps):
            rng, noise_seed = _step_rngs(seed, step)
            agent_mask = None
            if settings.agent_weight > 0:
                frames, masks = sampler.sample_with_masks(rng, settings.batch_size, settings.cameras_per_step)
                agent_mask = road_user_pixels(masks, image_size, device)
            else:
                frames = sampler.sample(rng, settings.batch_size, settings.cameras_per_step)
            x = prepare_images(frames, image_size, name="frames", device=device)
            gen = torch.Generator(device=device)
            gen.manual_seed(noise_seed)
            out = model(x, generator=gen)
            loss = vae_loss(x, out, settings.beta, settings.salient_weight, settings.salient_threshold,
                            settings.agent_weight, agent_mask)
            ok = bool(torch.isfinite(loss.total))
            if ok:
                opt.zero_grad(set_to_none=True)
                loss.total.backward()
                gnorm = torch.nn.utils.clip_grad_norm_(params, settings.grad_clip if settings.grad_clip else
                                                       float("inf"))
                ok = bool(torch.isfinite(gnorm))
            if ok:
                opt.step()
                consecutive = 0
                vals = loss.floats()
                losses.append(vals["loss"])
                finite_terms.append((vals["loss"], vals["recon_mse"], vals["kl"]))
            else:
                opt.zero_grad(set_to_none=True)
                skipped += 1
                skipped_run += 1
                consecutive += 1
                losses.append(float("nan"))
                warnings.warn(f"VAE step {step}: non-finite loss or gradient; step skipped", RuntimeWarning,
                              stacklevel=2)
                if consecutive > max_consecutive_skips:
                    raise RuntimeError(f"VAE pretraining diverged: {consecutive} consecutive non-finite steps up to "
                                       f"step {step} (lr={settings.lr}); the last checkpoint is intact")
            done = step + 1
            if done % checkpoint_every == 0 or done == steps:
                digest = _save_checkpoint(paths, model, opt, done, settings, skipped, sidecar_extra)
            if bar is not None:
                bar.update(1)
                if finite_terms and (done % 10 == 0 or done == steps):
                    bar.set_postfix(loss=f"{finite_terms[-1][0]:.4f}", mse=f"{finite_terms[-1][1]:.4f}",
                                    skipped=skipped)
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - t0
    steps_run = max(0, steps - start)
    if digest is None:  # no step run: steps=0 on a fresh run (write the initial model), or already done
        digest = (vae_digest(model) if paths.train_state.exists() and resume else
                  _save_checkpoint(paths, model, opt, start, settings, skipped, sidecar_extra))

    eval_mse = float("nan")
    if strip_frames > 0:
        strip, eval_mse = recon_strip(model, _eval_frames(sampler, seed, strip_frames), device=device)
        import imageio.v3 as iio

        _atomic_write(paths.strip, iio.imwrite("<bytes>", strip, extension=".png"))

    tail = finite_terms[-50:]
    mean = (lambda j: float(np.mean([t[j] for t in tail])) if tail else float("nan"))
    return {
        "step": max(start, steps), "start_step": start, "steps_run": steps_run,
        "losses": losses, "loss": mean(0), "recon_mse": mean(1), "kl": mean(2), "skipped_steps": skipped,
        "skipped_this_run": skipped_run,
        "images_per_s": (steps_run * settings.batch_size / elapsed) if steps_run and elapsed > 0 else float("nan"),
        "seconds": elapsed, "eval_mse": eval_mse, "digest": digest,
        "paths": {k: os.fspath(v) for k, v in dataclasses.asdict(paths).items()},
    }
