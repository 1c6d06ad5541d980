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

The checkpoint files are ``vae_checkpoint.py``'s, the pretraining loop and its frame sampler ``vae_train.py``'s.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import SALIENT_THRESHOLD
from .state import Gaussian

__all__ = [
    "STD_MIN",
    "VAEConfig",
    "VAEOutput",
    "VAELoss",
    "ImageVAE",
    "images_to_tensor",
    "tensor_to_images",
    "prepare_images",
    "salient_mask",
    "salient_mse",
    "masked_pixel_mse",
    "road_user_pixels",
    "elbo_terms",
    "vae_loss",
]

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
