"""Stage 1 training: pretrain the camera VAE, cache the dataset's latents once, train the dynamics on latents.

That is the latent path (`recon_target="latent"`, every CPU preset). The pixel path (`recon_target="pixels"`, the
`paper` preset; `crispdrive.world_model.pixels`) pretrains the VAE the same way but builds no latent cache: the
dynamics train on raw image windows read from the dataset, through the VAE, which is fine-tuned jointly and saved
with every checkpoint (`step-XXXXXXX.vae.safetensors`).

Run directory layout (RUN is shared with the later stages):

    RUN/world_model/config.json            resolved WorldModelConfig
    RUN/world_model/vae/vae.safetensors    image VAE (+ its sidecars), RUN/world_model/latents/ the latent cache
    RUN/world_model/ckpt/step-XXXXXXX.*    checkpoints (safetensors weights, optimiser state, JSON metadata; on the
                                           pixel path also the fine-tuned VAE, step-XXXXXXX.vae.safetensors)
    RUN/world_model/ckpt/latest.json       pointer to the newest complete checkpoint (written last, atomically)
                                           (the step JSON records every file's sha256, checked on each load:
                                           crispdrive.utils.checkpoint, docs/reliability.md)
    RUN/world_model/tb/                    TensorBoard scalars
    RUN/world_model/metrics.json           final metrics;  RUN/world_model/images/*.png  pictures

`cfg.architecture` picks the world model: "two_branch" (`model.WorldModel`, loss `world_model_loss`) or
"single_branch" (the Base WM baseline, `baselines.SingleBranchWorldModel`, loss `single_branch_loss`); both paths,
checkpoints, resume, TensorBoard and metrics.json are the same for both. A checkpoint records its architecture in its
config (checkpoints written before the field existed are two-branch); resuming with the other one is refused.

The checkpoint files, and loading a trained RUN/world_model for the later stages: `checkpoint.py`.

Exact resume: the batch of step k and every random draw of step k are functions of (seed, k) only, so a run killed
after checkpoint k and resumed computes the same step k+1 as an uninterrupted run.
"""

from __future__ import annotations

import json
import logging
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from ..data.dataset import WindowDataset
from ..data.format import scan_episodes
from ..data.timescale import DEFAULT_CONTROL_HZ, episode_control_hz, model_stride
from ..core.style import StyleSpace, check_style_space
from ..core.reward import RAW_NAMES
from ..utils.device import autocast, to_device
from ..utils.distributed import Dist, batch_shard, current
from ..utils.checkpoint import resolve_checkpoint
from .agent_map import SEMANTIC_KEY
from .baselines import single_branch_loss
from .checkpoint import (AnyWorldModel, _read, _restore, load_world_model, load_world_model_vae, make_world_model,
                         record_run_rig, save_checkpoint)
from .config import WorldModelConfig
from .losses import world_model_loss
from .masked import step_mask
from .measurements import MEAS_KEYS
from .road_users import ROAD_KEYS

_log = logging.getLogger(__name__)

STEP_KEYS = ["lat_mean", "prev_action", "is_first", "is_terminal", "rel_grid_dist", "rel_grid_ttc"] + \
    [f"rt_{k}" for k in RAW_NAMES]


def step_keys(cfg: WorldModelConfig) -> list[str]:
    """Step keys a training window needs: the latent path reads `lat_mean` from the latent cache, the pixel path
    reads raw `images` from the dataset."""
    keys = STEP_KEYS if cfg.recon_target == "latent" else ["images"] + STEP_KEYS[1:]
    return keys + (list(MEAS_KEYS) if cfg.use_measurements else []) + (list(ROAD_KEYS) if cfg.alpha_lead > 0 else []) \
        + ([SEMANTIC_KEY] if cfg.uses_agent_map else [])


def data_stride(data_dir: str | Path, cfg: WorldModelConfig) -> tuple[int, float]:
    """(control steps per model step, control rate) of the episodes of `data_dir` read at cfg.model_hz; the
    episodes must share one control rate."""
    rates = {episode_control_hz(r.meta) for r in scan_episodes(data_dir)}
    if len(rates) > 1:
        raise ValueError(f"{data_dir}: episodes recorded at different control rates {sorted(rates)} Hz; the world "
                         "model reads one")
    hz = rates.pop() if rates else DEFAULT_CONTROL_HZ
    try:
        return model_stride(hz, cfg.model_hz), hz
    except ValueError as exc:
        raise ValueError(f"model_hz={cfg.model_hz:g} for {data_dir} (recorded at {hz:g} Hz): {exc}") from None


def _loss_fn(cfg: WorldModelConfig):
    """The loss of `cfg.architecture` (looked up at call time, so tests can patch the module's names)."""
    return single_branch_loss if cfg.architecture == "single_branch" else world_model_loss


def _batch(ds: WindowDataset, idx: np.ndarray, device: torch.device) -> dict:
    items = [ds[int(i)] for i in idx]
    return to_device({k: torch.stack([it[k] for it in items]) for k in items[0]}, device)


class _Objective(torch.nn.Module):
    """L_w of one batch as a module, so DistributedDataParallel (which hooks a module's forward) can wrap the world
    model and, on the pixel path, the jointly trained VAE. Returns (the loss to back-propagate, the named terms
    (detached, stacked), this rank's weight).

    Under torchrun the loss is this rank's masked mean over its rows; with padded windows (`_valid`) the ranks'
    rows hold different numbers of real steps, and DDP's plain average of the gradients would weigh them equally.
    Each rank's loss is therefore scaled by world_size * (its real steps / all ranks' real steps): the averaged
    gradient is then exactly the gradient of the global batch's masked mean (one process's loss)."""

    def __init__(self, model: AnyWorldModel, vae, recon, style: StyleSpace, dist: Dist):
        super().__init__()
        self.model, self.vae, self.recon, self.style, self.dist = model, vae, recon, style, dist

    def forward(self, batch: dict, gen: torch.Generator):
        out = _loss_fn(self.model.cfg)(self.model, batch, self.style, gen, recon=self.recon)
        weight = torch.ones((), device=out.total.device)
        mask = step_mask(batch)
        if self.dist.enabled and mask is not None:
            real = mask.sum().reshape(1).float()
            weight = self.dist.world_size * real[0] / self.dist.all_reduce_sum(real.clone())[0].clamp(min=1.0)
        names = list(out.values)
        return out.total * weight, torch.stack([out.values[k].float() for k in names]), names, weight


def _adam(params, lr: float) -> torch.optim.Adam:
    """Adam with the fused kernel, whose `found_inf` skips a non-finite step on the device (no host sync)."""
    return torch.optim.Adam(params, lr=lr, fused=True)


def _fused(opt: torch.optim.Optimizer) -> None:
    """Keep the fused kernel after loading an optimiser state saved without it (checkpoints before it)."""
    for group in opt.param_groups:
        group["fused"], group["foreach"] = True, None


def _seeded(seed: int, step: int) -> tuple[np.random.Generator, torch.Generator]:
    torch.manual_seed(seed * 1_000_003 + step)
    return np.random.default_rng([seed, step]), torch.Generator().manual_seed(seed * 7_919 + step)


def sample_windows(rng: np.random.Generator, n_windows: int, batch_size: int, terminal: np.ndarray,
                   fraction: float) -> np.ndarray:
    """Window indices of one batch: round(fraction * batch_size) of them drawn from `terminal` (the windows holding an
    episode's terminal step — a collision or a reached destination — `WindowDataset.terminal_windows`), the rest uniform over all `n_windows`. fraction 0 (or no terminal
    window) is the plain uniform draw, the same numbers as before the switch existed."""
    n_term = int(round(fraction * batch_size)) if len(terminal) else 0
    if n_term == 0:
        return rng.integers(0, n_windows, batch_size)
    return np.concatenate([rng.integers(0, n_windows, batch_size - n_term),
                           terminal[rng.integers(0, len(terminal), n_term)]])


def _pixel_setup(data_dir: Path, ds: WindowDataset, cfg: WorldModelConfig, vae_path: str | Path | None,
                 device: torch.device):
    """The pixel path's VAE (initialised from `vae_path`) after checking it against the dataset and the config."""
    from .vae_checkpoint import load_vae

    if vae_path is None:
        raise ValueError("recon_target='pixels' trains through the image VAE: pass vae_path= (the pretrained VAE)")
    vae = load_vae(vae_path, device).train()
    n_cam, h, w = (int(x) for x in ds.specs["images"].shape[:3])
    s = vae.config.image_size
    if n_cam != cfg.num_cameras:
        raise ValueError(f"dataset {data_dir} has {n_cam} cameras; the config expects {cfg.num_cameras}")
    if vae.config.latent_ch != cfg.vae_latent_ch:
        raise ValueError(f"VAE {vae_path} has {vae.config.latent_ch} latent channels; the config expects "
                         f"{cfg.vae_latent_ch}")
    if h != w or h % s:
        raise ValueError(f"dataset {data_dir} has {h}x{w} images; the VAE {vae_path} reads {s}x{s} (or square "
                         f"frames an integer multiple of it)")
    return vae


def train_dynamics(latent_dir: str | Path, out_dir: str | Path, cfg: WorldModelConfig, device: torch.device,
                   resume: bool = True, progress: bool = True, checkpoint_every: int = 100,
                   stop_after: int | None = None, vae_path: str | Path | None = None, log_every: int = 10) -> dict:
    """Train the world model. `stop_after` ends the call after that many steps (tests of resume); the loss terms
    reach TensorBoard, the progress bar and the host every `log_every` steps (one transfer, no sync per step).

    Under torchrun (crispdrive.utils.distributed, the process group joined by the caller) every rank runs this with
    the same arguments: the global batch `cfg.batch_size` is split across the ranks, each reads only its rows, DDP
    averages the gradients, and rank 0 alone writes config.json, checkpoints, TensorBoard and metrics.json.

    Latent path (`cfg.recon_target == "latent"`): `latent_dir` is a latent cache. Pixel path ("pixels"): `latent_dir`
    is the raw dataset directory and `vae_path` the pretrained VAE, which initialises the jointly trained VAE (a
    resumed run takes the VAE from its checkpoint instead)."""
    from .losses import LatentRecon

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stride, control_hz = data_stride(latent_dir, cfg)
    # every phase of every episode at the model rate; episodes shorter than a window are padded, not dropped (the
    # ones that end early in a collision)
    ds = WindowDataset(latent_dir, seq_len=cfg.seq_len, keys=step_keys(cfg), static_keys=["extrinsics"],
                       frame_stride=stride, pad_short=True)
    if len(ds) == 0:
        raise ValueError(f"{latent_dir}: no window of {cfg.seq_len} steps (episodes too short or no episodes)")
    terminal = ds.terminal_windows() if cfg.terminal_fraction > 0 else np.zeros(0, np.int64)
    if cfg.terminal_fraction > 0:
        _log.info("terminal_fraction %.2f: %d of %d windows hold a terminal step", cfg.terminal_fraction, len(terminal),
                 len(ds))
        if not len(terminal):
            warnings.warn(f"terminal_fraction={cfg.terminal_fraction}: no episode in {latent_dir} ends in a terminal state; "
                          "windows are drawn uniformly", stacklevel=2)
    vae = None
    if cfg.recon_target == "pixels":
        vae = _pixel_setup(Path(latent_dir), ds, cfg, vae_path, device)
        from .pixels import PixelRecon

        recon, latent_hw = PixelRecon(vae), vae.config.latent_size
    else:
        probe = ds[0]
        lat_shape = tuple(probe["lat_mean"].shape[1:])
        if lat_shape[0] != cfg.num_cameras or lat_shape[1] != cfg.vae_latent_ch:
            raise ValueError(f"latent cache {latent_dir} holds {lat_shape[0]} cameras x {lat_shape[1]} latent "
                             f"channels; the config expects {cfg.num_cameras} x {cfg.vae_latent_ch}")
        recon, latent_hw = LatentRecon(), lat_shape[-1]
    dist = current()
    rows = dist.shard(cfg.batch_size)  # this rank's rows of every global batch (all of it in one process)
    torch.manual_seed(cfg.seed)
    model = make_world_model(cfg, latent_hw=latent_hw, control_hz=control_hz).to(device)
    params = list(model.parameters()) + (list(vae.parameters()) if vae is not None else [])
    opt = _adam(params, cfg.lr)
    ckpt_dir = out_dir / "ckpt"
    start = 0
    if resume:  # a corrupt newest checkpoint is skipped for the newest intact older one (resolve_checkpoint)
        # every rank loads the same checkpoint (read only; rank 0 alone writes)
        found = resolve_checkpoint(ckpt_dir, lambda s: _read(s, cfg, opt=True, vae=vae is not None), fallback=True)
        if found is not None:  # resuming on other reward weights would mix two targets
            check_style_space(found[1].meta.get("style_space"), f"the world-model checkpoint in {out_dir}")
            start = _restore(found[1], model, opt, vae)
            _fused(opt)
    # Written once the checkpoint (if any) is known to match, so a refused resume leaves the run's config as it was.
    if dist.is_main:
        (out_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=1))
    style = StyleSpace()
    # what the reward head learns (the policy stages check it), and the data's control rate (the agent's stride)
    meta_extra = {"style_space": style.record(), "control_hz": control_hz}
    if vae is not None:
        from .vae_checkpoint import read_vae_info

        meta_extra["vae_init"] = {"path": str(Path(vae_path).resolve()), "digest": read_vae_info(vae_path).digest}
        meta_extra["data_dir"] = str(Path(latent_dir).resolve())  # the policy stages encode it (policy_latents)
    objective = _Objective(model, vae, recon, style, dist)
    net = objective
    if dist.enabled:  # parts a config switches off (prior / posterior heads, relevance, readouts) get no gradient
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(objective, device_ids=[device.index] if device.type == "cuda" else None,
                                      find_unused_parameters=True)
    log = _DeferredLog(out_dir / "tb", dist, cfg.steps, start, progress)
    step = start
    t0 = time.time()
    try:
        while step < cfg.steps:
            rng, gen = _seeded(cfg.seed, step)
            batch = _batch(ds, sample_windows(rng, len(ds), cfg.batch_size, terminal, cfg.terminal_fraction)[rows],
                           device)
            with batch_shard(cfg.batch_size, rows), autocast(device, cfg.amp):
                loss, values, names, weight = net(batch, gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            # NaN/Inf guard on the device: a step whose loss or (all-reduced) gradient is not finite is skipped by
            # the fused Adam kernel and counted, never applied; every rank sees the same gradient norm
            bad = ~(torch.isfinite(loss.detach()) & torch.isfinite(grad_norm))
            if dist.enabled:
                bad = dist.all_reduce_sum(bad.float()) > 0
            opt.found_inf = bad.float()
            opt.step()
            step += 1
            log.add(step, values * weight.detach(), names, bad)
            if step % log_every == 0 or step == cfg.steps:
                log.flush()
            if (step % checkpoint_every == 0 or step == cfg.steps) and dist.is_main:
                save_checkpoint(ckpt_dir, model, opt, step, {"config": cfg.to_dict(), "skipped": log.skipped_total(),
                                                             **meta_extra}, vae=vae)
            if stop_after is not None and step - start >= stop_after:
                break
        log.flush()
    finally:
        opt.found_inf = None
        log.close()
    dist.barrier()  # the final checkpoint is on disk before any rank returns
    elapsed = time.time() - t0
    n = log.applied
    metrics = {"steps": step, "new_steps": n, "skipped_steps": log.skipped, "seconds": elapsed,
               "world_size": dist.world_size,
               "sequence_steps_per_s": n * cfg.batch_size * cfg.seq_len / elapsed if elapsed > 0 and n else None,
               "first": log.first, "last": log.last}
    if dist.is_main:
        (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return metrics


class _DeferredLog:
    """The dynamics' per-step terms kept on the device and read back to the host only at logging steps (one
    transfer — and under torchrun one all-reduce — per `log_every` steps instead of a host sync per term per step);
    rank 0 writes TensorBoard and the progress bar. `values` are a rank's terms times its weight (_Objective), so
    their sum over the ranks / world_size is the global batch's terms."""

    def __init__(self, tb_dir: Path, dist: Dist, total: int, start: int, progress: bool):
        self.dist, self.pending, self.names = dist, [], None
        self.first, self.last, self.applied, self.skipped, self._skipped_before = None, None, 0, 0, 0
        self.tb = self.bar = None
        if dist.is_main:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(tb_dir))
            if progress:
                from tqdm import tqdm

                self.bar = tqdm(total=total, initial=start, desc="world model", unit="step")

    def add(self, step: int, values: torch.Tensor, names: list[str], bad: torch.Tensor) -> None:
        self.names = names
        self.pending.append((step, torch.cat([values.detach().float(), bad.float().reshape(1)])))
        if self.bar is not None:
            self.bar.update(1)

    def skipped_total(self) -> int:
        """Skipped steps so far (reads the pending flags: called at checkpoints only)."""
        if not self.pending:
            return self.skipped
        flags = torch.stack([v[-1] for _, v in self.pending]).cpu()
        return self.skipped + int((flags > 0).sum())

    def flush(self) -> None:
        if not self.pending:
            return
        steps = [s for s, _ in self.pending]
        m = torch.stack([v for _, v in self.pending])
        self.pending = []
        if self.dist.enabled:
            m[:, :-1] = self.dist.all_reduce_sum(m[:, :-1].contiguous()) / self.dist.world_size
        rows = m.cpu().tolist()
        for step, row in zip(steps, rows):
            if row[-1] > 0:  # skipped (the flag is the same on every rank)
                self.skipped += 1
                if self.tb is not None:
                    self.tb.add_scalar("train/skipped_steps", self.skipped, step)
                continue
            terms = dict(zip(self.names, row[:-1]))
            self.applied += 1
            self.first = self.first or terms
            self.last = terms
            if self.tb is not None:
                for k, v in terms.items():
                    self.tb.add_scalar(f"train/{k}", v, step)
        if self.bar is not None and self.last is not None:
            self.bar.set_postfix(loss=f"{self.last['total']:.3f}", recon=f"{self.last.get('post/recon', 0):.3f}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        if self.tb is not None:
            self.tb.close()


# The config fields a resumed world-model run may change: how far it trains (more dynamics steps continue it).
RESUMABLE_FIELDS = frozenset({"steps"})
SETTINGS_FILE = "settings.json"


def run_settings(data_dir: str | Path, cfg: WorldModelConfig) -> dict:
    """What defines a world-model run's content: the dataset's episodes (their count and a digest of their
    identities — not the path, so a moved dataset still resumes) and the config."""
    import hashlib

    from ..data.format import episode_identity

    ids = sorted(repr(episode_identity(r.meta) or r.path.name) for r in scan_episodes(data_dir))
    digest = hashlib.sha256("\n".join(ids).encode()).hexdigest()[:16]
    return {"data": {"episodes": len(ids), "episodes_digest": digest}, "config": cfg.to_dict()}


def check_run_settings(wm: Path, data_dir: str | Path, cfg: WorldModelConfig, resume: bool) -> None:
    """Refuse, before any work, a resumed run whose dataset or config differs from the one recorded in
    WM/settings.json (the dynamics steps may grow); then record the current settings. A run made before the record
    (no settings.json) is recorded as it is resumed; resume=False starts over and records anew."""
    from ..utils.atomic import atomic_write_text
    from ..utils.settings import check_same_settings

    now = run_settings(data_dir, cfg)
    path = wm / SETTINGS_FILE
    if resume and path.exists():
        try:
            recorded = json.loads(path.read_text())
        except ValueError as e:
            raise ValueError(f"{path} is not valid JSON ({e}); delete it to record the current settings") from e
        check_same_settings(recorded, now, f"the world model in {wm}",
                            flags={"data.episodes": "--data", "data.episodes_digest": "--data"},
                            hint="rerun with the recorded data and settings to resume it, --no-resume to train it "
                                 "over, or choose another --run",
                            ignore=frozenset(f"config.{k}" for k in RESUMABLE_FIELDS))
    if current().is_main:
        atomic_write_text(path, json.dumps(now, indent=1))


def train_world_model(data_dir: str | Path, run_dir: str | Path, cfg: WorldModelConfig, device: torch.device,
                      resume: bool = True, progress: bool = True) -> dict:
    """The whole stage: VAE pretraining -> latent cache -> dynamics (latent path), or VAE pretraining -> dynamics on
    raw images through the jointly fine-tuned VAE (pixel path). Each part resumes where it stopped; a resume on other
    data or another config is refused before any work (`check_run_settings`)."""
    from .latent_cache import build_latent_cache, check_cache
    from .vae_train import pretrain_vae_for

    wm = Path(run_dir) / "world_model"
    check_run_settings(wm, data_dir, cfg, resume)  # first: a bad --data or a refused resume writes nothing
    wm.mkdir(parents=True, exist_ok=True)
    vae_path = wm / "vae" / "vae.safetensors"
    vae_path.parent.mkdir(parents=True, exist_ok=True)
    dist = current()
    if dist.is_main:
        record_run_rig(wm, data_dir)  # the cameras the closed-loop stages render for this model (checkpoint.run_rig)
    vae_summary = None
    # Under torchrun rank 0 pretrains the VAE and builds the latent cache while the others wait; the dynamics then
    # train on every rank (train_dynamics). Only rank 0 draws the pictures and writes metrics.json.
    if dist.is_main:
        vae_metrics = pretrain_vae_for(cfg, data_dir, vae_path, device=device, progress=progress, resume=resume)
        vae_summary = {k: v for k, v in vae_metrics.items() if isinstance(v, (int, float, str, type(None)))}
    latents = wm / "latents"
    if cfg.recon_target == "latent" and dist.is_main:
        build_latent_cache(data_dir, vae_path, latents, device=device, progress=progress)
        check_cache(latents, vae_path)
    dist.barrier()
    if cfg.recon_target == "pixels":
        from .pixels import pixel_rollout_strip

        metrics = train_dynamics(data_dir, wm, cfg, device, resume=resume, progress=progress, vae_path=vae_path)
        metrics["vae"] = vae_summary
        if dist.is_main:
            model, vae = load_world_model(wm, device="cpu"), load_world_model_vae(wm, device="cpu")
            metrics["images"] = [str(pixel_rollout_strip(model, vae, data_dir, wm / "images" / "rollout.png"))]
            (wm / "metrics.json").write_text(json.dumps(metrics, indent=1))
        return metrics
    metrics = train_dynamics(latents, wm, cfg, device, resume=resume, progress=progress)
    metrics["vae"] = vae_summary
    if dist.is_main:
        from .vae_checkpoint import load_vae
        from .visualize import rollout_strip

        model = load_world_model(wm, device="cpu")
        vae = load_vae(vae_path)
        metrics["images"] = [str(rollout_strip(model, vae, latents, data_dir, wm / "images" / "rollout.png"))]
        (wm / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return metrics

