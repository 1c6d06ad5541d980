"""The image VAE's checkpoint files: the weights (safetensors, self-describing), the sidecar, the training state.

Checkpoints of ``vae_train.pretrain_vae(out_path="run/vae.safetensors")``::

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
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import torch
from torch import Tensor

from ..utils.atomic import atomic_write_bytes as _atomic_write
from ..utils.checkpoint import CorruptCheckpointError, state_digest
from .vae import ImageVAE, VAEConfig

__all__ = [
    "VAE_FORMAT",
    "VAE_FORMAT_VERSION",
    "VAECheckpointError",
    "VAECorruptError",
    "VAECheckpointInfo",
    "CheckpointPaths",
    "checkpoint_paths",
    "vae_digest",
    "read_vae_info",
    "load_vae",
    "check_train_state",
]

VAE_FORMAT = "crispdrive-image-vae"
VAE_FORMAT_VERSION = 1


class _Settings(Protocol):
    seed: int

    def to_json(self) -> dict[str, Any]: ...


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


def _utcnow() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _save_checkpoint(paths: CheckpointPaths, model: ImageVAE, opt: torch.optim.Optimizer, step: int,
                     settings: _Settings, skipped: int, sidecar_extra: dict[str, Any]) -> str:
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
