"""Pretraining of the shared camera VAE on random single-camera frames (``pretrain_vae``), and its frame sampler.

Randomness. Every training step ``k`` draws its frames and its reparameterisation noise from generators derived from
``SeedSequence([seed, k])``; the model is initialised from ``seed``. The training state is therefore (weights, Adam
state, step): a resumed run computes exactly the same next-step loss as an uninterrupted one, and no global RNG state
needs saving or is touched.
"""

from __future__ import annotations

import dataclasses
import hashlib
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

from ..data.dataset import DEFAULT_CACHE_BYTES, WindowDataset
from ..utils.atomic import atomic_write_bytes as _atomic_write
from ..utils.errors import StageFailed
from .config import SALIENT_THRESHOLD, WorldModelConfig
from .vae import ImageVAE, VAEConfig, prepare_images, road_user_pixels, tensor_to_images, vae_loss
from .vae_checkpoint import (CheckpointPaths, VAECheckpointError, _load_train_state, _save_checkpoint,
                             checkpoint_paths, vae_digest)

__all__ = ["FrameSampler", "pretrain_vae", "pretrain_vae_for", "recon_strip"]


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


def _make_model(cfg: VAEConfig, seed: int, device: torch.device | str) -> ImageVAE:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        model = ImageVAE.from_config(cfg)
    return model.to(device)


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
                    raise StageFailed(f"VAE pretraining diverged: {consecutive} consecutive non-finite steps up to "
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


def pretrain_vae_for(cfg: WorldModelConfig, dataset_dir: os.PathLike | str, out_path: os.PathLike | str, *,
                     seed: int | None = None, device: torch.device | str = "cpu", progress: bool = True,
                     resume: bool = True) -> dict[str, Any]:
    """`pretrain_vae` with the VAE settings of a world-model config (its `vae` section and image_size; the seed
    `cfg.seed` unless given): the one place that maps the config onto the pretraining."""
    v = cfg.vae
    return pretrain_vae(dataset_dir, out_path, steps=v.steps, batch_size=v.batch, lr=v.lr,
                        image_size=cfg.image_size, seed=cfg.seed if seed is None else seed, device=device,
                        progress=progress, resume=resume, base_ch=v.base_ch, latent_ch=v.latent_ch,
                        n_down=v.n_down, beta=v.beta, salient_weight=v.salient_weight,
                        salient_threshold=v.salient_threshold, agent_weight=v.agent_weight)
