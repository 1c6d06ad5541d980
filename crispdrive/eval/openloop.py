"""Open-loop rollout metrics of a trained world model (the open-loop part of the paper's Table 7): FID, FVD,
NTA-IoU and NTL-IoU of imagined camera frames at horizons of 1, 3, 5 and 10 s, plus pixel MSE. docs/openloop.md
has the definitions and the caveats; in short:

Rollouts. For each held-out episode (recorded with ``crispdrive collect --semantic``) and each of
``windows_per_episode`` seeded window starts s, the model observes ``context`` steps (s .. s+context-1; posterior),
then imagines with the logged actions (prior only) up to the longest horizon H_max = round(max(horizons_s) * model_hz)
model steps (the world model's rate, ``WorldModelConfig.model_hz``: 2 Hz -> 20 steps at 10 s). Steps are model steps
read from the control-rate episodes every ``stride`` = control_hz / model_hz control steps (crispdrive.data.timescale:
the logged actions averaged over each interval); s is a control step, model step i of the window is control step
s + i * stride, and imagined step k (1-based) is compared with the real frame of model step context - 1 + k. Every camera's imagined latent map goes through the world model's VAE decoder
(``load_world_model_vae``: the pretrained VAE on the latent path, the jointly fine-tuned one on the pixel path);
real frames are taken at the same VAE size S (area-downsampled). Episodes too short for context + H_max steps, or
without semantic masks, are skipped and counted.

Per horizon h (H = round(h * model_hz) model steps), every number is computed on the band of the L = min(clip_len, H) imagined
steps ending at H (steps H-L+1 .. H), all cameras, all windows:
- FID: Fréchet distance of frame features, real vs imagined band frames (N = windows * cameras * L frames a side).
- FVD: Fréchet distance of clip embeddings, one clip per (window, camera): the band as an L-frame clip.
  Clip embedding (offline default): [mean_t f_t ; mean_t (f_{t+1} - f_t) ; mean_t |f_{t+1} - f_t|] of the frame
  features f_1..f_L (3 D numbers): appearance, drift and motion magnitude. With an I3D module, its clip features.
- NTA-IoU / NTL-IoU: the segmenter's masks of the imagined frames (logits resized to the dataset's mask size)
  against the ground-truth masks of the same steps; IoU of the agent class / the lane-marking class, pooled over
  all band frames (sum of intersections over sum of unions). NTA-IoU as a fraction, NTL-IoU in percent (the
  paper's units).
- MSE: mean squared error of imagined vs real band frames in [0, 1] pixel units.
- agent_map (world models trained with the road-user map, ``alpha_agent_map > 0``): IoU of the map the decoder draws
  from the imagined states (cells with logit > 0) against the cells the masks show a road user in
  (``crispdrive.world_model.agent_map``), pooled over the band; with ``posterior_recon`` also from the posterior states.
- reference (per horizon, same frames): ``real_frames`` — the segmenter's IoUs on the real frames (at the VAE size),
  the ceiling this segmenter allows; ``vae_recon`` — FID, IoUs and MSE of the VAE's own reconstructions of the real
  frames, the floor the decoder sets without any dynamics error; with ``posterior_recon=True`` also
  ``posterior_recon`` — IoUs and MSE of the world model's decoding of its *posterior* state at the band steps, having
  observed every frame of the window (are the road users drawn when the state has seen them? the gap to
  ``vae_recon`` is lost between the state and the decoded frame, the gap from it to the imagined frames by the
  dynamics; a probe of the state, ``benchmarks/probe_world_model.py``, tells which of state and decoder).

Feature extractors. Default: the pooled encoder features of the project's segmenter (``crispdrive.eval.
segmentation``; labelled "crispdrive-seg (project-trained, not Inception)" wherever a number is shown). With
``inception=PATH``: a TorchScript module (``torch.jit.load``, nothing is downloaded) taking float frames
(B, 3, S_in, S_in) in [0, 1], S_in = its ``input_size`` attribute if it has one, else 299, and returning features
(B, D) (trailing singleton dims are flattened). With ``i3d=PATH``: a TorchScript module taking clips
(B, 3, L, S_in, S_in) in [0, 1], S_in = its ``input_size`` attribute or 224, returning (B, D). Modules that want
other normalisation ([-1, 1], ImageNet mean/std) must do it inside (wrap and re-script them).

Why one module of this length: one pass over the held-out windows accumulates every metric at once (FID, FVD, the
IoUs, MSE and the references), so each frame is decoded and segmented once; the definitions are in docs/openloop.md.
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..data.timescale import episode_control_hz, interval_starts, model_stride, to_model_steps
from .frechet import frechet_features
from .segmentation import AGENT, EXTRACTOR_LABEL, LANE_MARKING, SegNet, group_semantic, iou_counts, load_segmenter

__all__ = ["OPENLOOP_VERSION", "TorchScriptFeatures", "clip_embedding", "openloop_metrics", "format_table"]

OPENLOOP_VERSION = 1
DEFAULT_HZ = 10.0


# ------------------------------------------------------------------------------------------------ extractors
class TorchScriptFeatures:
    """A TorchScript feature extractor loaded from a local file (never downloaded).

    kind="frames": (B, 3, S, S) in [0, 1] -> (B, D), default input size 299 (Inception-style);
    kind="clips": (B, 3, L, S, S) in [0, 1] -> (B, D), default input size 224 (I3D-style).
    A module attribute ``input_size`` (int) overrides the default. ``arg`` names the argument in errors."""

    def __init__(self, path: os.PathLike | str, kind: str, arg: str, device: torch.device | str = "cpu"):
        if kind not in ("frames", "clips"):
            raise ValueError(f"kind={kind!r}; use 'frames' or 'clips'")
        p = Path(path)
        if not p.is_file():
            raise ValueError(f"{arg}={os.fspath(path)!r}: no such file (a local TorchScript module; nothing is "
                             "downloaded)")
        try:
            with warnings.catch_warnings():  # torch 2.13 marks torch.jit as deprecated; TorchScript files still load
                warnings.simplefilter("ignore", DeprecationWarning)
                self.module = torch.jit.load(os.fspath(p), map_location=device).eval()
        except Exception as e:  # torch raises RuntimeError / ValueError / pickle errors
            raise ValueError(f"{arg}={os.fspath(p)!r} is not a loadable TorchScript module ({type(e).__name__}: "
                             f"{str(e).splitlines()[0] if str(e) else ''})") from e
        size = getattr(self.module, "input_size", None)
        default = 299 if kind == "frames" else 224
        try:
            self.input_size = int(size) if size is not None else default
        except (TypeError, ValueError):
            raise ValueError(f"{arg}={os.fspath(p)!r}: its input_size attribute {size!r} is not an integer") from None
        self.kind, self.arg, self.path, self.device = kind, arg, p, torch.device(device)
        self.label = f"{'inception' if kind == 'frames' else 'i3d'}: {os.fspath(p)}"

    def _resize(self, x: Tensor) -> Tensor:
        s = self.input_size
        if tuple(x.shape[-2:]) == (s, s):
            return x
        return F.interpolate(x, size=(s, s), mode="bilinear", align_corners=False, antialias=bool(x.shape[-1] > s))

    @torch.no_grad()
    def __call__(self, x: Tensor) -> Tensor:
        if self.kind == "frames":
            inp = self._resize(x.float())
        else:  # (B, 3, L, S, S): resize every frame
            b, c, t = x.shape[:3]
            inp = self._resize(x.float().transpose(1, 2).flatten(0, 1)).view(b, t, c, self.input_size,
                                                                             self.input_size).transpose(1, 2)
        try:
            out = self.module(inp.to(self.device))
        except Exception as e:
            want = "(B, 3, S, S)" if self.kind == "frames" else "(B, 3, L, S, S)"
            raise ValueError(f"{self.arg}={os.fspath(self.path)!r} failed on input {tuple(inp.shape)} "
                             f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); it must take "
                             f"{want} floats in [0, 1]") from e
        if isinstance(out, (tuple, list)):
            out = out[0]
        if not isinstance(out, Tensor) or out.ndim < 2 or out.shape[0] != inp.shape[0] or \
                any(d != 1 for d in out.shape[2:]):
            got = tuple(out.shape) if isinstance(out, Tensor) else type(out).__name__
            raise ValueError(f"{self.arg}={os.fspath(self.path)!r} returned {got} for a batch of {inp.shape[0]}; "
                             "expected features (B, D)")
        out = out.flatten(1).float()
        if not bool(torch.isfinite(out).all()):
            raise ValueError(f"{self.arg}={os.fspath(self.path)!r} returned NaN or Inf features")
        return out.cpu()


class _SegFeatures:
    def __init__(self, net: SegNet):
        self.net = net
        self.label = EXTRACTOR_LABEL

    @torch.no_grad()
    def __call__(self, x: Tensor) -> Tensor:
        return self.net.features(x).float().cpu()


def clip_embedding(feats: Tensor | np.ndarray) -> np.ndarray:
    """Per-frame features (B, L, D) of B clips of L >= 2 frames -> clip embeddings (B, 3 D):
    [mean_t f_t ; mean_t (f_{t+1} - f_t) ; mean_t |f_{t+1} - f_t|]."""
    f = torch.as_tensor(feats, dtype=torch.float64)
    if f.ndim != 3 or f.shape[1] < 2:
        raise ValueError(f"clip_embedding needs features (B, L >= 2, D), got {tuple(f.shape)}")
    d = f[:, 1:] - f[:, :-1]
    return torch.cat([f.mean(1), d.mean(1), d.abs().mean(1)], -1).numpy()


def _batched(fn, x: Tensor, batch: int) -> Tensor:
    return torch.cat([fn(x[i:i + batch]) for i in range(0, x.shape[0], batch)]) if x.shape[0] else fn(x)


# ---------------------------------------------------------------------------------------------------- inputs
def _resolve_wm_dir(wm_dir: os.PathLike | str) -> Path:
    p = Path(wm_dir)
    if not p.is_dir():
        raise ValueError(f"wm_dir={os.fspath(wm_dir)!r}: no such directory (RUN/world_model of a trained run)")
    for cand in (p, p / "world_model"):
        if (cand / "ckpt" / "latest.json").is_file():
            return cand
    raise ValueError(f"wm_dir={os.fspath(wm_dir)!r}: no world-model checkpoint there (expected "
                     "RUN/world_model/ckpt/latest.json; run crispdrive train-world-model first)")


def _check_horizons(horizons_s) -> list[float]:
    if isinstance(horizons_s, (int, float)):
        horizons_s = (horizons_s,)
    try:
        hs = [float(h) for h in horizons_s]
    except (TypeError, ValueError):
        raise ValueError(f"horizons_s={horizons_s!r} must be a sequence of seconds, e.g. (1, 3, 5, 10)") from None
    if not hs or any(not (math.isfinite(h) and h > 0) for h in hs):
        raise ValueError(f"horizons_s={horizons_s!r} must be a non-empty sequence of positive seconds")
    return sorted(set(hs))


def _episode_hz(rec) -> float:
    return episode_control_hz(rec.meta)


def _interleave(recs: list) -> list:
    """Episodes round-robin over scenarios (each scenario's episodes in name order): a prefix is balanced."""
    by: dict[Any, list] = {}
    for r in recs:
        by.setdefault(r.scenario, []).append(r)
    groups = [by[k] for k in sorted(by, key=lambda s: str(s))]
    out = []
    for i in range(max((len(g) for g in groups), default=0)):
        out.extend(g[i] for g in groups if i < len(g))
    return out


def _device(spec: torch.device | str) -> torch.device:
    if isinstance(spec, str):
        from ..utils.device import resolve_device

        return resolve_device(spec)  # auto | cpu | cuda | cuda:N, ValueError otherwise
    return torch.device(spec)


def _check_int(name: str, v, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"{name}={v!r} must be an integer >= {lo}")
    return int(v)


# ---------------------------------------------------------------------------------------------------- metric
def openloop_metrics(wm_dir: os.PathLike | str, data_dir: os.PathLike | str, extractor: SegNet | os.PathLike | str,
                     horizons_s: Sequence[float] = (1, 3, 5, 10), context: int = 5, episodes: int | None = None,
                     seed: int = 0, inception: os.PathLike | str | None = None, i3d: os.PathLike | str | None = None,
                     *, clip_len: int = 8, windows_per_episode: int = 1, device: torch.device | str = "cpu",
                     batch_frames: int = 256, progress: bool = True, posterior_recon: bool = False) -> dict[str, Any]:
    """Open-loop rollout metrics of the world model in ``wm_dir`` (RUN/world_model, or RUN) on the held-out
    episodes of ``data_dir``; see the module docstring for the definitions. ``extractor``: the segmenter (a
    ``SegNet`` or the path of one written by ``train_segmenter``) — its masks give NTA/NTL-IoU and its pooled
    features FID/FVD unless ``inception`` / ``i3d`` (local TorchScript files) are given. ``episodes``: use at most
    this many eligible episodes (round-robin over scenarios, name order). Every random draw (window starts, the
    prior samples) is a function of ``seed``. Returns a JSON-able dict (``format_table`` prints it)."""
    from ..data.format import read_static, read_window, scan_episodes
    from ..world_model.agent_map import agent_cells
    from ..world_model.losses import batch_measurements
    from ..world_model.measurements import MEAS_KEYS
    from ..world_model.checkpoint import load_world_model, load_world_model_config, load_world_model_vae
    from ..world_model.vae import prepare_images

    t_start = time.time()
    wm = _resolve_wm_dir(wm_dir)
    hs = _check_horizons(horizons_s)
    context = _check_int("context", context, 1)
    clip_len = _check_int("clip_len", clip_len, 2)
    windows_per_episode = _check_int("windows_per_episode", windows_per_episode, 1)
    batch_frames = _check_int("batch_frames", batch_frames, 1)
    seed = _check_int("seed", seed, 0)
    if episodes is not None:
        episodes = _check_int("episodes", episodes, 1)
    device = _device(device)
    data = Path(data_dir)
    if not data.is_dir():
        raise ValueError(f"data_dir={os.fspath(data_dir)!r}: no such dataset directory (collect held-out episodes "
                         "with crispdrive collect --semantic)")

    # --- extractors (cheap checks first: bad paths fail before the model loads)
    if isinstance(extractor, SegNet):
        seg, seg_src = extractor.to(device).eval(), "<in memory>"
    elif isinstance(extractor, (str, os.PathLike)):
        seg, seg_src = load_segmenter(extractor, device), os.fspath(extractor)
    else:
        raise ValueError(f"extractor must be a SegNet or the path of a segmenter file, got {type(extractor).__name__}")
    frame_fx = TorchScriptFeatures(inception, "frames", "inception", device) if inception else _SegFeatures(seg)
    clip_fx = TorchScriptFeatures(i3d, "clips", "i3d", device) if i3d else None

    # --- episodes
    recs = scan_episodes(data)
    if not recs:
        raise ValueError(f"data_dir={os.fspath(data)!r}: the dataset holds no episodes")
    hz_all = {_episode_hz(r) for r in recs}
    if len(hz_all) != 1:
        raise ValueError(f"data_dir={os.fspath(data)!r}: episodes have different control rates {sorted(hz_all)} Hz")
    hz = hz_all.pop()
    model_hz = float(load_world_model_config(wm).model_hz)
    stride = model_stride(hz, model_hz)
    steps_h = [int(round(h * model_hz)) for h in hs]
    for h, k in zip(hs, steps_h):
        if k < 2:
            raise ValueError(f"horizons_s: {h:g} s is {k} step(s) at the world model's {model_hz:g} Hz; each horizon "
                             "needs >= 2 steps")
    h_max = max(steps_h)
    need_model = context + h_max  # model steps of a window
    need = (need_model - 1) * stride + 1  # control steps they span
    with_sem = [r for r in recs if "semantic" in r.steps]
    if not with_sem:
        raise ValueError(f"data_dir={os.fspath(data)!r}: none of its {len(recs)} episodes holds semantic masks, which "
                         "NTA/NTL-IoU compare against; collect held-out data with crispdrive collect --semantic")
    long_enough = [r for r in with_sem if r.length >= need]
    if not long_enough:
        raise ValueError(f"horizons_s: the longest horizon {max(hs):g} s is {h_max} steps at {model_hz:g} Hz; with "
                         f"context={context} the episodes need >= {need} control steps, but the longest episode with "
                         f"semantic masks in {os.fspath(data)} has {max(r.length for r in with_sem)} (shorten "
                         "horizons_s or context, or collect longer episodes)")
    chosen = _interleave(long_enough)
    if episodes is not None:
        chosen = chosen[:episodes]

    # --- model and VAE
    model = load_world_model(wm, device=device).eval()
    vae = load_world_model_vae(wm, device=device).eval()
    cfg = model.cfg
    S = vae.config.image_size
    shapes = {tuple(r.steps["images"].shape) for r in chosen}
    if len(shapes) != 1:
        raise ValueError(f"data_dir={os.fspath(data)!r}: episodes have different camera image shapes {sorted(shapes)}")
    n_cam, H, W, _ = shapes.pop()
    if n_cam != cfg.num_cameras:
        raise ValueError(f"data_dir={os.fspath(data)!r} has {n_cam} cameras; the world model in {wm} expects "
                         f"{cfg.num_cameras}")
    if H != W or H % S:
        raise ValueError(f"data_dir={os.fspath(data)!r} has {H}x{W} frames; the world model's VAE reads {S}x{S} "
                         "(or square frames an integer multiple of it)")
    keys = ["images", "semantic", "prev_action", "is_first"] + (list(MEAS_KEYS) if cfg.use_measurements else [])
    for r in chosen:
        missing = [k for k in keys if k not in r.steps]
        if missing:
            raise ValueError(f"episode {r.path}: missing step key(s) {missing} the world model needs")
        if "extrinsics" not in r.static:
            raise ValueError(f"episode {r.path}: no static 'extrinsics' (camera-to-ego transforms)")
    train_names = None
    if (wm / "latents").is_dir():
        train_names = {p.name for p in (wm / "latents").glob("ep-*.zip")}
    overlap = sorted(r.name for r in chosen if train_names is not None and r.name in train_names)
    if overlap:
        warnings.warn(f"{len(overlap)} evaluation episode(s) (e.g. {overlap[0]}) are in the world model's training "
                      "latent cache; open-loop metrics should use held-out episodes", RuntimeWarning, stacklevel=2)

    # --- accumulators per horizon
    acc = [{"real_f": [], "fake_f": [], "real_c": [], "fake_c": [], "sq": 0.0, "n_px": 0,
            "inter": np.zeros(seg.config.n_classes, np.int64), "union": np.zeros(seg.config.n_classes, np.int64),
            "inter_real": np.zeros(seg.config.n_classes, np.int64),
            "union_real": np.zeros(seg.config.n_classes, np.int64),
            "inter_rec": np.zeros(seg.config.n_classes, np.int64),
            "union_rec": np.zeros(seg.config.n_classes, np.int64), "rec_f": [], "sq_rec": 0.0,
            "map_i": 0, "map_u": 0, "map_i_post": 0, "map_u_post": 0, "map_pos": 0,
            "inter_post": np.zeros(seg.config.n_classes, np.int64),
            "union_post": np.zeros(seg.config.n_classes, np.int64), "sq_post": 0.0,
            "gt_agent_px": 0, "gt_lane_px": 0}
           for _ in hs]
    bands = [(k - min(clip_len, k), k) for k in steps_h]  # imagined indices [lo, hi) <-> steps lo+1 .. hi
    band_idx = sorted({k for lo, hi in bands for k in range(lo, hi)})
    pos = {k: i for i, k in enumerate(band_idx)}

    rng = np.random.default_rng(seed)
    windows: list[tuple[Any, int]] = []
    for r in chosen:
        n_start = r.length - need + 1
        starts = np.sort(rng.choice(n_start, size=min(windows_per_episode, n_start), replace=False))
        windows.extend((r, int(s)) for s in starts)

    if len(windows) * n_cam < 2:
        raise ValueError(f"{len(windows)} window(s) x {n_cam} camera(s) give fewer than 2 clips per horizon; a Frechet "
                         "distance needs at least 2 (use more episodes or windows_per_episode)")
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(windows), desc="open-loop", unit="window", dynamic_ncols=True)
    fork_devices = [device.index if device.index is not None else torch.cuda.current_device()] \
        if device.type == "cuda" else []
    try:
        with torch.random.fork_rng(devices=fork_devices), torch.inference_mode():
            torch.manual_seed(seed)
            for r, s0 in windows:
                grid = s0 + stride * np.arange(need_model, dtype=np.int64)
                starts = interval_starts(grid)  # (g_{i-1}, g_i]; the first interval is the stride before s0
                starts[0] = max(0, s0 - stride + 1)
                lo = int(starts[0])
                w = to_model_steps(read_window(r.path, lo, int(grid[-1]) - lo + 1, keys), lo, grid, starts, stride)
                ext = torch.as_tensor(read_static(r.path, ["extrinsics"])["extrinsics"]).float()[None].to(device)
                # the frames that are observed (context) or compared (bands) go through the VAE; with
                # posterior_recon every step (the posterior filters the whole window)
                enc_steps = list(range(context)) + [context + k for k in band_idx]
                if posterior_recon:
                    enc_steps = list(range(need_model))
                x = prepare_images(w["images"][enc_steps].reshape(-1, H, W, 3), S, name="images", device=device)
                lat = _batched(lambda b: vae.encode(b).mean, x, batch_frames)
                if cfg.recon_target == "latent":
                    lat = lat.half().float()  # what the latent cache stores (float16)
                lat = lat.view(len(enc_steps), n_cam, *lat.shape[1:])
                batch = {k: torch.as_tensor(np.asarray(w[k]))[None, :context].to(device) for k in keys
                         if k not in ("images", "semantic")}
                meas = batch_measurements(batch) if cfg.use_measurements else None
                traj = model.observe(lat[None, :context], ext, batch["prev_action"].float(),
                                     batch["is_first"].bool(), meas)
                actions = torch.as_tensor(w["prev_action"][context:context + h_max]).float().to(device)[:, None]
                imag = model.imagine(traj, context - 1, h_max, actions=actions, context=context)
                e_ext = model.encoder.ext(ext[0])
                pred_lat, pred_map = model.decoder.decode(imag.features[band_idx].flatten(0, 1), e_ext)  # (nb, N, ...)
                pred = _batched(vae.decode, pred_lat.flatten(0, 1), batch_frames).view(len(band_idx), n_cam, 3, S, S)
                if not bool(torch.isfinite(pred).all()):
                    raise ValueError(f"episode {r.path.name} (start {s0}): the world model imagined non-finite frames")
                real = x.view(len(enc_steps), n_cam, 3, S, S)[context:]
                lat_b = lat[context:]
                sem = w["semantic"][enc_steps[context:]]  # (nb, N, H, W) Semantic ids
                post = None
                if posterior_recon:  # the posterior's own decoding of the band steps, having seen every frame
                    full = {k: torch.as_tensor(np.asarray(w[k]))[None].to(device) for k in keys
                            if k not in ("images", "semantic")}
                    meas_f = batch_measurements(full) if cfg.use_measurements else None
                    with torch.random.fork_rng(devices=fork_devices):  # the imagined samples stay those without it
                        traj_f = model.observe(lat[None], ext, full["prev_action"].float(), full["is_first"].bool(),
                                               meas_f)
                    feats_f = model.decision_features(traj_f)[[context + k for k in band_idx], 0]
                    post_lat, post_map = model.decoder.decode(feats_f, e_ext)
                    post = _batched(vae.decode, post_lat.flatten(0, 1), batch_frames)
                    post = post.view(len(band_idx), n_cam, 3, S, S)
                    # every step was encoded: keep the band steps, aligned with pred
                    real, lat_b, sem = real[band_idx], lat_b[band_idx], sem[band_idx]
                cells = None
                if pred_map is not None:  # the road-user map the decoder draws, against the masks' cells
                    cells = agent_cells(torch.as_tensor(np.ascontiguousarray(sem)), model.latent_hw).bool()
                for a, (lo, hi) in zip(acc, bands):
                    L = hi - lo
                    b0 = pos[lo]
                    b1 = b0 + L  # bands are contiguous runs of band_idx
                    rf, ff = real[b0:b1].flatten(0, 1), pred[b0:b1].flatten(0, 1)  # (L*N, 3, S, S), time-major
                    a["sq"] += float((ff - rf).double().pow(2).sum())
                    a["n_px"] += ff.numel()
                    fr = _batched(frame_fx, rf, batch_frames)
                    fk = _batched(frame_fx, ff, batch_frames)
                    a["real_f"].append(fr.numpy())
                    a["fake_f"].append(fk.numpy())
                    if clip_fx is None:
                        a["real_c"].append(clip_embedding(fr.view(L, n_cam, -1).transpose(0, 1)))
                        a["fake_c"].append(clip_embedding(fk.view(L, n_cam, -1).transpose(0, 1)))
                    else:  # clips (N, 3, L, S, S)
                        a["real_c"].append(clip_fx(real[b0:b1].permute(1, 2, 0, 3, 4)).numpy())
                        a["fake_c"].append(clip_fx(pred[b0:b1].permute(1, 2, 0, 3, 4)).numpy())
                    # reference: the VAE's reconstructions of the real band frames (no dynamics error)
                    rec = _batched(vae.decode, lat_b[b0:b1].flatten(0, 1), batch_frames)
                    a["sq_rec"] += float((rec - rf).double().pow(2).sum())
                    a["rec_f"].append(_batched(frame_fx, rec, batch_frames).numpy())
                    gt = group_semantic(sem[b0:b1].reshape(-1, H, W))
                    a["gt_agent_px"] += int((gt == AGENT).sum())
                    a["gt_lane_px"] += int((gt == LANE_MARKING).sum())
                    if cells is not None:
                        y = cells[b0:b1]
                        a["map_pos"] += int(y.sum())
                        maps = [(pred_map[b0:b1], "")] + ([] if post is None else [(post_map[b0:b1], "_post")])
                        for logits, tag in maps:
                            hit = logits.cpu() > 0
                            a["map_i" + tag] += int((hit & y).sum())
                            a["map_u" + tag] += int((hit | y).sum())
                    sets = [(ff, ""), (rf, "_real"), (rec, "_rec")]
                    if post is not None:
                        pf = post[b0:b1].flatten(0, 1)
                        a["sq_post"] += float((pf - rf).double().pow(2).sum())
                        sets.append((pf, "_post"))
                    for frames, tag in sets:
                        pm = _batched(lambda b: seg.predict(b, size=(H, W)), frames, batch_frames)
                        i, u = iou_counts(pm, gt, seg.config.n_classes)
                        a["inter" + tag] += i
                        a["union" + tag] += u
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()

    def iou(inter, union, c, scale):
        return None if union[c] == 0 else float(inter[c] / union[c]) * scale

    fvd_label = clip_fx.label if clip_fx is not None else \
        f"clip stats [mean f, mean df, mean |df|] of {frame_fx.label} frame features"
    out_h: dict[str, Any] = {}
    for h, k, (lo, hi), a in zip(hs, steps_h, bands, acc):
        fid = frechet_features(np.concatenate(a["real_f"]), np.concatenate(a["fake_f"]))
        fvd = frechet_features(np.concatenate(a["real_c"]), np.concatenate(a["fake_c"]))
        out_h[f"{h:g}s"] = {
            "seconds": h, "steps": k, "band_steps": [lo + 1, hi], "clip_len": hi - lo,
            "fid": {**fid, "extractor": frame_fx.label},
            "fvd": {**fvd, "extractor": fvd_label},
            "nta_iou": iou(a["inter"], a["union"], AGENT, 1.0),
            "ntl_iou": iou(a["inter"], a["union"], LANE_MARKING, 100.0),
            "iou_frames": int(sum(len(f) for f in a["fake_f"])),
            "gt_agent_pixels": a["gt_agent_px"], "gt_lane_pixels": a["gt_lane_px"],
            "mse": a["sq"] / max(a["n_px"], 1),
            **({"agent_map": {"iou": a["map_i"] / max(a["map_u"], 1), "positive_cells": a["map_pos"],
                              **({"posterior_iou": a["map_i_post"] / max(a["map_u_post"], 1)}
                                 if posterior_recon else {})}} if model.decoder.map_ch else {}),
            "reference": {
                "real_frames": {"nta_iou": iou(a["inter_real"], a["union_real"], AGENT, 1.0),
                                "ntl_iou": iou(a["inter_real"], a["union_real"], LANE_MARKING, 100.0)},
                "vae_recon": {"fid": {**frechet_features(np.concatenate(a["real_f"]), np.concatenate(a["rec_f"])),
                                      "extractor": frame_fx.label},
                              "nta_iou": iou(a["inter_rec"], a["union_rec"], AGENT, 1.0),
                              "ntl_iou": iou(a["inter_rec"], a["union_rec"], LANE_MARKING, 100.0),
                              "mse": a["sq_rec"] / max(a["n_px"], 1)},
                **({"posterior_recon": {"nta_iou": iou(a["inter_post"], a["union_post"], AGENT, 1.0),
                                        "ntl_iou": iou(a["inter_post"], a["union_post"], LANE_MARKING, 100.0),
                                        "mse": a["sq_post"] / max(a["n_px"], 1)}} if posterior_recon else {}),
            },
        }
    ckpt = json.loads((wm / "ckpt" / "latest.json").read_text())
    return {
        "version": OPENLOOP_VERSION,
        "world_model": os.fspath(wm), "checkpoint_step": int(ckpt.get("step", -1)), "recon_target": cfg.recon_target,
        "data": os.fspath(data), "hz": hz, "model_hz": model_hz, "stride": stride, "context": context,
        "clip_len": clip_len,
        "windows_per_episode": windows_per_episode, "seed": seed, "vae_image_size": S, "mask_size": [H, W],
        "extractor": frame_fx.label, "fvd_extractor": fvd_label, "segmenter": f"{EXTRACTOR_LABEL}: {seg_src}",
        "episodes": {"found": len(recs), "without_semantic": len(recs) - len(with_sem),
                     "too_short": len(with_sem) - len(long_enough), "eligible": len(long_enough),
                     "used": len(chosen), "windows": len(windows), "min_length": need,
                     "in_training_cache": None if train_names is None else len(overlap),
                     "names": [r.name for r in chosen]},
        "horizons": out_h,
        "seconds": time.time() - t_start,
        "notes": [
            "FID/FVD here are Frechet distances of the features named in 'extractor' / 'fvd_extractor'; with the "
            "default crispdrive-seg features they are NOT comparable to Inception/I3D numbers such as the paper's.",
            "Frechet distances from few samples are biased upwards (about O(dim / n)); compare only at equal n_real / "
            "n_fake, and distrust rank_deficient ones.",
            "NTA-IoU (fraction) and NTL-IoU (percent) come from a segmenter trained on simulator masks; "
            "reference.real_frames is its IoU on the real frames of the same steps (at the VAE size), "
            "reference.vae_recon the numbers of the VAE's reconstructions of those real frames (the floor the "
            "decoder sets, without any dynamics error).",
        ],
    }


def format_table(res: dict[str, Any]) -> str:
    """A small text table of ``openloop_metrics``' result (sample counts in brackets)."""
    lines = [f"open-loop rollouts: {res['episodes']['used']} episodes, {res['episodes']['windows']} windows, "
             f"context {res['context']} model steps at {res.get('model_hz', res['hz']):g} Hz (episodes at "
             f"{res['hz']:g} Hz) ({res['recon_target']} world model, step "
             f"{res['checkpoint_step']})",
             f"FID features: {res['extractor']}",
             f"FVD features: {res['fvd_extractor']}",
             f"{'horizon':>8} {'FID':>9} {'[n]':>6} {'FVD':>9} {'[n]':>5} {'NTA-IoU':>8} {'NTL-IoU%':>9} {'MSE':>8}"
             f"  | reference: {'FID-rec':>8} {'NTA-rec':>8} {'NTL%-rec':>8} {'NTA-real':>8} {'NTL%-real':>9}"]

    def f(v, fmt):
        return "-" if v is None else format(v, fmt)

    posts = [h["reference"].get("posterior_recon") for h in res["horizons"].values()]
    if any(p is not None for p in posts):
        lines[-1] += f" {'NTA-post':>8} {'NTL%-post':>9}"
    for (name, h), post in zip(res["horizons"].items(), posts):
        rec, real = h["reference"]["vae_recon"], h["reference"]["real_frames"]
        lines.append(f"{name:>8} {h['fid']['value']:9.3f} {h['fid']['n_fake']:6d} {h['fvd']['value']:9.3f} "
                     f"{h['fvd']['n_fake']:5d} {f(h['nta_iou'], '.3f'):>8} {f(h['ntl_iou'], '.2f'):>9} "
                     f"{h['mse']:8.4f}  |            {rec['fid']['value']:8.3f} {f(rec['nta_iou'], '.3f'):>8} "
                     f"{f(rec['ntl_iou'], '.2f'):>8} {f(real['nta_iou'], '.3f'):>8} {f(real['ntl_iou'], '.2f'):>9}"
                     + ("" if post is None else f" {f(post['nta_iou'], '.3f'):>8} {f(post['ntl_iou'], '.2f'):>9}"))
    for name, h in res["horizons"].items():
        m = h.get("agent_map")
        if m is not None:
            post = m.get("posterior_iou")
            lines.append(f"{name:>8} road-user map IoU: imagined {m['iou']:.3f}"
                         + ("" if post is None else f", posterior {post:.3f}") + f" [{m['positive_cells']} cells]")
    sk = res["episodes"]
    lines.append(f"skipped episodes: {sk['without_semantic']} without semantic masks, {sk['too_short']} shorter than "
                 f"{sk['min_length']} steps; FID/FVD from few samples are biased (n beside each; see docs/openloop.md)")
    return "\n".join(lines)
