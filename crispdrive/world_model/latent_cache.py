"""Encode a dataset once with the pretrained camera VAE; the dynamics model then trains on the cached latents.

``build_latent_cache(dataset_dir, vae_path, out_dir)`` writes, for every episode of ``dataset_dir``, an episode of the
same name into ``out_dir`` — a regular dataset directory of the ``crispdrive.data.format`` format, so
``WindowDataset(out_dir, ...)`` reads it — in which the raw ``images`` are replaced by

    lat_mean  (T, N_cam, latent_ch, h, w) float16   posterior mean of every camera frame
    lat_std   (T, N_cam, latent_ch, h, w) float16   posterior std (>= 1e-4, exactly representable in float16)

and every other step key, every static key (extrinsics, intrinsics, ...) and the meta are copied unchanged. The meta
gains ``meta["latent_cache"]`` (VAE digest, step and config, source episode), and the directory's ``dataset.json``
records the same under ``info["latent_cache"]``.

The format requires an ``images`` key in validated episodes (``REQUIRED_KEYS``). A cached episode is validated
against all other rules by ``Episode.validate`` with a zero-stride stand-in for ``images`` (no memory, never
written), and then written with ``write_episode(..., validate=False)``, the format's escape hatch.

Staleness: the VAE is identified by ``vae_digest`` (architecture config + every weight). ``check_cache(out_dir,
vae_path)`` raises ``StaleCacheError`` when the VAE at ``vae_path`` is not the one the cache was built with, and
``build_latent_cache`` refuses to add to a cache built with another VAE. Resumable: episodes already in ``out_dir``
(same file name, same VAE) are skipped; an interrupted run leaves only complete episode files (atomic writes).
Memory: one episode at a time, its images read one format chunk (32 steps) at a time.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..data.format import (
    DATASET_MARKER,
    Episode,
    EpisodeReader,
    EpisodeRecord,
    cleanup_partial,
    open_dataset,
    scan_episodes,
    write_episode,
)
from .vae import ImageVAE, prepare_images, tensor_to_images
from .vae_checkpoint import VAECheckpointInfo, load_vae, read_vae_info

__all__ = [
    "CACHE_META_KEY",
    "LATENT_KEYS",
    "StaleCacheError",
    "build_latent_cache",
    "check_cache",
    "cache_info",
    "encode_frames",
    "decode_latents",
]

CACHE_META_KEY = "latent_cache"
LATENT_KEYS = ("lat_mean", "lat_std")
CACHE_VERSION = 1
_F16_MAX = float(np.finfo(np.float16).max)


class StaleCacheError(ValueError):
    """A latent cache was built with another VAE than the one given (or is incomplete / not a latent cache)."""


def _vae_record(vae_path: Path, info: VAECheckpointInfo, dropped: Sequence[str]) -> dict[str, Any]:
    return {"version": CACHE_VERSION, "vae_digest": info.digest, "vae_step": int(info.step),
            "vae_path": os.fspath(vae_path.resolve()), "vae_config": info.config.to_json(),
            "latent_keys": list(LATENT_KEYS), "dtype": "float16", "dropped_keys": list(dropped)}


@torch.inference_mode()
def encode_frames(vae: ImageVAE, frames: np.ndarray, batch_size: int = 256,
                  device: torch.device | str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """uint8 frames (..., H, W, 3) -> posterior (mean, std), each float32 (..., latent_ch, h, w).

    Encodes ``batch_size`` frames at a time; the result does not depend on the batching (GroupNorm, eval mode).
    """
    lead = frames.shape[:-3]
    flat = frames.reshape(-1, *frames.shape[-3:])
    n = flat.shape[0]
    mean = np.empty((n, *vae.latent_shape), np.float32)
    std = np.empty_like(mean)
    for i in range(0, n, batch_size):
        x = prepare_images(flat[i:i + batch_size], vae.config.image_size, name="images", device=device)
        post = vae.encode(x)
        mean[i:i + batch_size] = post.mean.float().cpu().numpy()
        std[i:i + batch_size] = post.std.float().cpu().numpy()
    return mean.reshape(*lead, *vae.latent_shape), std.reshape(*lead, *vae.latent_shape)


@torch.inference_mode()
def decode_latents(vae: ImageVAE, lat: np.ndarray | torch.Tensor, batch_size: int = 256,
                   device: torch.device | str = "cpu") -> np.ndarray:
    """Latent maps (..., latent_ch, h, w) (e.g. a cached ``lat_mean``, any float dtype) -> uint8 (..., H, W, 3)."""
    z = torch.as_tensor(lat)
    if z.ndim < 3 or tuple(z.shape[-3:]) != vae.latent_shape:
        raise ValueError(f"lat must have shape (..., {', '.join(map(str, vae.latent_shape))}), got {tuple(z.shape)}")
    lead = tuple(z.shape[:-3])
    flat = z.reshape(-1, *vae.latent_shape)
    out = []
    for i in range(0, flat.shape[0], batch_size):
        out.append(tensor_to_images(vae.decode(flat[i:i + batch_size].to(device=device, dtype=torch.float32)),
                                    name="recon"))
    S = vae.config.image_size
    return np.concatenate(out, 0).reshape(*lead, S, S, vae.config.in_ch)


def _encode_episode(reader: EpisodeReader, vae: ImageVAE, batch_size: int,
                    device: torch.device | str) -> tuple[np.ndarray, np.ndarray]:
    h = reader.header
    spec = h.steps["images"]
    if spec.dtype != np.uint8 or len(spec.shape) != 4 or spec.shape[-1] != 3:
        raise ValueError(f"{reader.path}: images must be uint8 (T, N_cam, H, W, 3), got {spec.dtype} "
                         f"(T, {', '.join(map(str, spec.shape))})")
    T, n_cam = h.length, spec.shape[0]
    lat_mean = np.empty((T, n_cam, *vae.latent_shape), np.float16)
    lat_std = np.empty_like(lat_mean)
    for c in range(spec.n_chunks):  # one stored chunk at a time: each is decompressed exactly once
        imgs = reader.read_chunk("images", c)
        m, s = encode_frames(vae, imgs, batch_size=batch_size, device=device)
        t0 = c * spec.chunk_len
        if not (np.all(np.isfinite(m)) and np.all(np.isfinite(s))):
            raise ValueError(f"{reader.path}: the VAE produced non-finite latents for steps [{t0}, {t0 + len(imgs)})")
        if np.abs(m).max(initial=0.0) > _F16_MAX or s.max(initial=0.0) > _F16_MAX:
            raise ValueError(f"{reader.path}: latents exceed the float16 range for steps [{t0}, {t0 + len(imgs)})")
        lat_mean[t0:t0 + len(imgs)] = m
        lat_std[t0:t0 + len(imgs)] = s
    return lat_mean, lat_std


def _check_marker(out_dir: Path, digest: str, vae_path: Path) -> None:
    info = open_dataset(out_dir).info
    rec = info.get(CACHE_META_KEY)
    if not isinstance(rec, dict):
        raise StaleCacheError(f"{out_dir} is a dataset but not a latent cache (its {DATASET_MARKER} has no "
                              f"info[{CACHE_META_KEY!r}])")
    if rec.get("vae_digest") != digest:
        raise StaleCacheError(
            f"latent cache {out_dir} was built with another VAE (digest {str(rec.get('vae_digest'))[:12]}..., step "
            f"{rec.get('vae_step')}, from {rec.get('vae_path')}) than {vae_path} (digest {digest[:12]}...); delete "
            f"the cache or build into a new directory")


def build_latent_cache(dataset_dir: os.PathLike | str, vae_path: os.PathLike | str, out_dir: os.PathLike | str,
                       device: torch.device | str = "cpu", batch_size: int = 256, progress: bool = True, *,
                       drop_keys: Sequence[str] = ("images",)) -> Path:
    """Encode every episode of ``dataset_dir`` with the VAE at ``vae_path`` into the latent cache ``out_dir``.

    ``batch_size`` frames are encoded at a time. ``drop_keys`` are the step keys not copied (``images`` is always
    dropped; add e.g. ``semantic`` to drop it too). Episodes already cached are skipped. Returns ``out_dir``.
    """
    dataset_dir, out_dir, vae_path = Path(dataset_dir), Path(out_dir), Path(vae_path)
    if batch_size < 1:
        raise ValueError(f"batch_size={batch_size} must be >= 1")
    if out_dir.resolve() == dataset_dir.resolve():
        raise ValueError(f"out_dir {out_dir} must differ from dataset_dir")
    drop = tuple(dict.fromkeys(["images", *drop_keys]))
    clash = set(drop) & set(LATENT_KEYS)
    if clash:
        raise ValueError(f"drop_keys {sorted(clash)} name the cache's own keys")
    vae = load_vae(vae_path, device)
    info = read_vae_info(vae_path)
    digest = info.digest
    records = scan_episodes(dataset_dir)

    if (out_dir / DATASET_MARKER).exists():
        _check_marker(out_dir, digest, vae_path)
    elif out_dir.exists() and any(out_dir.iterdir()):
        raise ValueError(f"{out_dir} exists, is not empty and is not a dataset; refusing to write a cache into it")
    else:
        rec = _vae_record(vae_path, info, drop)
        rec["source"] = os.fspath(dataset_dir.resolve())
        open_dataset(out_dir, create=True, info={"kind": "latent-cache", CACHE_META_KEY: rec})
    cleanup_partial(out_dir, older_than_s=3600.0)  # temp files of a crashed run (an hour old: not a live writer)
    done = {r.name: r for r in scan_episodes(out_dir)}

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(records), desc="latent cache", unit="ep", dynamic_ncols=True)
    try:
        for src in records:
            have = done.get(src.name)
            if have is not None:
                _check_episode(have, digest, src)
                if bar is not None:
                    bar.update(1)
                continue
            if "images" not in src.steps:
                raise ValueError(f"episode {src.path} has no 'images' to encode")
            with EpisodeReader(src.path) as r:
                lat_mean, lat_std = _encode_episode(r, vae, batch_size, device)
                keep = [k for k in r.header.steps if k not in drop]
                steps = r.window(0, r.header.length, keep) if keep else {}
                static = {k: r.read_static(k) for k in r.header.static}
                meta = dict(r.header.meta)
                created = r.header.created
            steps["lat_mean"] = lat_mean
            steps["lat_std"] = lat_std
            ep_rec = _vae_record(vae_path, info, drop)
            ep_rec.update({"source_episode": src.name, "source_bytes": int(src.n_bytes), "source_created": created})
            meta[CACHE_META_KEY] = ep_rec
            ep = Episode(steps=steps, static=static, meta=meta)
            # validate everything but the dropped images against the format's rules, with a zero-memory stand-in
            stand_in = dict(steps)
            stand_in["images"] = np.broadcast_to(np.zeros((), np.uint8), (src.length, *src.steps["images"].shape))
            Episode(steps=stand_in, static=static, meta=meta).validate()
            try:
                write_episode(out_dir, ep, name=src.name, validate=False)
            except FileExistsError:  # a concurrent builder finished it first
                pass
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return out_dir


def _check_episode(rec: EpisodeRecord, digest: str, src: EpisodeRecord | None = None) -> None:
    lc = rec.meta.get(CACHE_META_KEY)
    if not isinstance(lc, dict) or any(k not in rec.steps for k in LATENT_KEYS):
        raise StaleCacheError(f"{rec.path} is not a latent-cache episode (no meta[{CACHE_META_KEY!r}] or latents)")
    if lc.get("vae_digest") != digest:
        raise StaleCacheError(f"cached episode {rec.path} was encoded with another VAE (digest "
                              f"{str(lc.get('vae_digest'))[:12]}..., expected {digest[:12]}...)")
    if src is not None and rec.length != src.length:
        raise StaleCacheError(f"cached episode {rec.path} has {rec.length} steps but its source {src.path} has "
                              f"{src.length}")


def cache_info(out_dir: os.PathLike | str) -> dict[str, Any]:
    """The ``info["latent_cache"]`` record of a cache directory (VAE digest/step/config/path, source, keys)."""
    info = open_dataset(out_dir).info
    rec = info.get(CACHE_META_KEY)
    if not isinstance(rec, dict):
        raise StaleCacheError(f"{out_dir} is not a latent cache")
    return dict(rec)


def check_cache(out_dir: os.PathLike | str, vae_path: os.PathLike | str,
                dataset_dir: os.PathLike | str | None = None) -> dict[str, Any]:
    """Check that the cache ``out_dir`` was built with the VAE at ``vae_path`` (every episode and the marker).

    With ``dataset_dir``, also check that every episode of it is cached (same name and length). Raises
    StaleCacheError naming what differs; returns ``{"episodes", "steps", "vae_digest", "vae_step", "latent_shape"}``.
    """
    out_dir, vae_path = Path(out_dir), Path(vae_path)
    vinfo = read_vae_info(vae_path)
    _check_marker(out_dir, vinfo.digest, vae_path)
    cached = scan_episodes(out_dir)
    for r in cached:
        _check_episode(r, vinfo.digest)
        shape = tuple(r.steps["lat_mean"].shape[1:])
        if shape != vinfo.config.latent_shape:
            raise StaleCacheError(f"{r.path}: latents of shape {shape}, the VAE makes {vinfo.config.latent_shape}")
    if dataset_dir is not None:
        by_name = {r.name: r for r in cached}
        missing = []
        for src in scan_episodes(dataset_dir):
            have = by_name.get(src.name)
            if have is None:
                missing.append(src.name)
            else:
                _check_episode(have, vinfo.digest, src)
        if missing:
            raise StaleCacheError(f"latent cache {out_dir} lacks {len(missing)} episode(s) of {dataset_dir} (e.g. "
                                  f"{missing[0]}); rerun build_latent_cache to add them")
    return {"episodes": len(cached), "steps": int(sum(r.length for r in cached)), "vae_digest": vinfo.digest,
            "vae_step": vinfo.step, "latent_shape": vinfo.config.latent_shape}
