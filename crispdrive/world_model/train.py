"""Stage 1 training: pretrain the camera VAE, cache the dataset's latents once, train the dynamics on latents.

Run directory layout (RUN is shared with the later stages):

    RUN/world_model/config.json            resolved WorldModelConfig
    RUN/world_model/vae/vae.safetensors    image VAE (+ its sidecars), RUN/world_model/latents/ the latent cache
    RUN/world_model/ckpt/step-XXXXXXX.*    checkpoints (safetensors weights, optimiser state, JSON metadata)
    RUN/world_model/ckpt/latest.json       pointer to the newest complete checkpoint (written last, atomically)
    RUN/world_model/tb/                    TensorBoard scalars
    RUN/world_model/metrics.json           final metrics;  RUN/world_model/images/*.png  pictures

Exact resume: the batch of step k and every random draw of step k are functions of (seed, k) only, so a run killed
after checkpoint k and resumed computes the same step k+1 as an uninterrupted run.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from ..data.dataset import WindowDataset
from ..policy.style import StyleSpace
from ..sim.reward import RAW_NAMES
from ..utils.atomic import atomic_write_bytes as _atomic_bytes
from .config import WorldModelConfig
from .losses import world_model_loss
from .measurements import MEAS_KEYS
from .model import WorldModel

CODE_VERSION = "crispdrive-wm-2"
STEP_KEYS = ["lat_mean", "prev_action", "is_first", "is_terminal", "rel_grid_dist", "rel_grid_ttc"] + \
    [f"rt_{k}" for k in RAW_NAMES]


def step_keys(cfg: WorldModelConfig) -> list[str]:
    return STEP_KEYS + (list(MEAS_KEYS) if cfg.use_measurements else [])


def resolve_device(spec: str) -> torch.device:
    if spec == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if spec not in ("cpu", "cuda") and not spec.startswith("cuda:"):
        raise ValueError(f"--device {spec!r}; use auto, cpu, cuda or cuda:N")
    if spec.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {spec!r} but no CUDA GPU is available; use --device cpu or auto")
    return torch.device(spec)


def save_checkpoint(ckpt_dir: Path, model: WorldModel, opt: torch.optim.Optimizer, step: int, meta: dict) -> Path:
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    stem = ckpt_dir / f"step-{step:07d}"
    tmp = stem.with_name(f".{stem.name}.{os.getpid()}.safetensors")
    save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}, str(tmp),
              metadata={"step": str(step), "code_version": CODE_VERSION})
    os.replace(tmp, stem.with_suffix(".safetensors"))
    import io

    buf = io.BytesIO()
    torch.save(opt.state_dict(), buf)
    _atomic_bytes(stem.with_suffix(".opt.pt"), buf.getvalue())
    _atomic_bytes(stem.with_suffix(".json"), json.dumps({**meta, "step": step, "code_version": CODE_VERSION},
                                                        indent=1).encode())
    _atomic_bytes(ckpt_dir / "latest.json", json.dumps({"step": step, "stem": stem.name}).encode())
    return stem


def load_checkpoint(ckpt_dir: Path, model: WorldModel, opt: torch.optim.Optimizer | None = None) -> int:
    """Load the newest complete checkpoint; returns its step (0 when there is none)."""
    latest = ckpt_dir / "latest.json"
    if not latest.exists():
        return 0
    info = json.loads(latest.read_text())
    stem = ckpt_dir / info["stem"]
    meta = json.loads(stem.with_suffix(".json").read_text())
    if meta.get("code_version") != CODE_VERSION:
        raise ValueError(f"checkpoint {stem} is from model version {meta.get('code_version')!r}; this code reads "
                         f"{CODE_VERSION!r} (start a new run directory)")
    model.load_state_dict(load_file(str(stem.with_suffix(".safetensors"))))
    if opt is not None:
        opt.load_state_dict(torch.load(stem.with_suffix(".opt.pt"), weights_only=False))
    return int(info["step"])


def _batch(ds: WindowDataset, idx: np.ndarray, device: torch.device) -> dict:
    items = [ds[int(i)] for i in idx]
    return {k: torch.stack([it[k] for it in items]).to(device) for k in items[0]}


def _seeded(seed: int, step: int) -> tuple[np.random.Generator, torch.Generator]:
    torch.manual_seed(seed * 1_000_003 + step)
    return np.random.default_rng([seed, step]), torch.Generator().manual_seed(seed * 7_919 + step)


def train_dynamics(latent_dir: str | Path, out_dir: str | Path, cfg: WorldModelConfig, device: torch.device,
                   resume: bool = True, progress: bool = True, checkpoint_every: int = 100,
                   stop_after: int | None = None) -> dict:
    """Train the world model on a latent cache. `stop_after` ends the call after that many steps (tests of resume)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=1))
    ds = WindowDataset(latent_dir, seq_len=cfg.seq_len, keys=step_keys(cfg), static_keys=["extrinsics"])
    if len(ds) == 0:
        raise ValueError(f"{latent_dir}: no window of {cfg.seq_len} steps (episodes too short or no episodes)")
    probe = ds[0]
    lat_shape = tuple(probe["lat_mean"].shape[1:])
    if lat_shape[0] != cfg.num_cameras or lat_shape[1] != cfg.vae_latent_ch:
        raise ValueError(f"latent cache {latent_dir} holds {lat_shape[0]} cameras x {lat_shape[1]} latent channels; "
                         f"the config expects {cfg.num_cameras} x {cfg.vae_latent_ch}")
    torch.manual_seed(cfg.seed)
    model = WorldModel(cfg, latent_hw=lat_shape[-1]).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    ckpt_dir = out_dir / "ckpt"
    start = load_checkpoint(ckpt_dir, model, opt) if resume else 0
    style = StyleSpace()
    from torch.utils.tensorboard import SummaryWriter

    tb = SummaryWriter(str(out_dir / "tb"))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=start, desc="world model", unit="step")
    skipped, history, t0 = 0, [], time.time()
    step = start
    try:
        while step < cfg.steps:
            rng, gen = _seeded(cfg.seed, step)
            batch = _batch(ds, rng.integers(0, len(ds), cfg.batch_size), device)
            out = world_model_loss(model, batch, style, gen)
            if not torch.isfinite(out.total):
                skipped += 1  # NaN/Inf guard: skip and report, never apply
                tb.add_scalar("train/skipped_steps", skipped, step)
                step += 1
                continue
            opt.zero_grad(set_to_none=True)
            out.total.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            step += 1
            history.append(out.terms)
            for k, v in out.terms.items():
                tb.add_scalar(f"train/{k}", v, step)
            if bar:
                bar.update(1)
                bar.set_postfix(loss=f"{out.terms['total']:.3f}", recon=f"{out.terms.get('post/recon', 0):.3f}")
            if step % checkpoint_every == 0 or step == cfg.steps:
                save_checkpoint(ckpt_dir, model, opt, step, {"config": cfg.to_dict(), "skipped": skipped})
            if stop_after is not None and step - start >= stop_after:
                break
    finally:
        if bar:
            bar.close()
        tb.close()
    elapsed = time.time() - t0
    n = len(history)
    metrics = {"steps": step, "new_steps": n, "skipped_steps": skipped, "seconds": elapsed,
               "sequence_steps_per_s": n * cfg.batch_size * cfg.seq_len / elapsed if elapsed > 0 and n else None,
               "first": history[0] if history else None, "last": history[-1] if history else None}
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return metrics


def train_world_model(data_dir: str | Path, run_dir: str | Path, cfg: WorldModelConfig, device: torch.device,
                      resume: bool = True, progress: bool = True) -> dict:
    """The whole stage: VAE pretraining -> latent cache -> dynamics. Each part resumes where it stopped."""
    from .latent_cache import build_latent_cache, check_cache
    from .vae import pretrain_vae

    wm = Path(run_dir) / "world_model"
    wm.mkdir(parents=True, exist_ok=True)
    vae_path = wm / "vae" / "vae.safetensors"
    vae_path.parent.mkdir(parents=True, exist_ok=True)
    vae_metrics = pretrain_vae(data_dir, vae_path, steps=cfg.vae_steps, batch_size=cfg.vae_batch,
                               image_size=cfg.image_size, seed=cfg.seed, device=device, progress=progress,
                               resume=resume, base_ch=cfg.vae_base_ch, latent_ch=cfg.vae_latent_ch)
    latents = wm / "latents"
    build_latent_cache(data_dir, vae_path, latents, device=device, progress=progress)
    check_cache(latents, vae_path)
    metrics = train_dynamics(latents, wm, cfg, device, resume=resume, progress=progress)
    metrics["vae"] = {k: v for k, v in vae_metrics.items() if isinstance(v, (int, float, str, type(None)))}
    from .vae import load_vae
    from .visualize import rollout_strip

    model = load_world_model(wm, device="cpu")
    vae = load_vae(vae_path)
    metrics["images"] = [str(rollout_strip(model, vae, latents, data_dir, wm / "images" / "rollout.png"))]
    (wm / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return metrics


def load_world_model(wm_dir: str | Path, device: str | torch.device = "cpu") -> WorldModel:
    """The newest checkpoint of RUN/world_model as a WorldModel (config read from the checkpoint)."""
    wm_dir = Path(wm_dir)
    latest = wm_dir / "ckpt" / "latest.json"
    if not latest.exists():
        raise ValueError(f"{wm_dir}: no world-model checkpoint (run crispdrive train-world-model first)")
    stem = wm_dir / "ckpt" / json.loads(latest.read_text())["stem"]
    meta = json.loads(stem.with_suffix(".json").read_text())
    cfg = WorldModelConfig(**meta["config"])
    weights = load_file(str(stem.with_suffix(".safetensors")))
    model = WorldModel(cfg, latent_hw=_latent_hw(weights, cfg))
    load_checkpoint(wm_dir / "ckpt", model)
    return model.to(device)


def _latent_hw(weights: dict, cfg: WorldModelConfig) -> int:
    # The decoder's first layer maps to dec_ch * (hw/2)^2 features.
    n = weights["decoder.w_d.weight"].shape[0] // cfg.dec_ch
    return int(round(n ** 0.5)) * 2
