"""World-model checkpoints: which model class a config builds, writing and reading its checkpoints, and loading
RUN/world_model for the later stages (the policy, evaluation, export, the report).

Files (written by `save_checkpoint` through crispdrive.utils.checkpoint.write_checkpoint, in the training loop of
`train.py`):

    RUN/world_model/ckpt/step-XXXXXXX.safetensors      weights (safetensors)
    RUN/world_model/ckpt/step-XXXXXXX.opt.pt           optimiser state
    RUN/world_model/ckpt/step-XXXXXXX.vae.safetensors  the fine-tuned VAE (pixel path only)
    RUN/world_model/ckpt/step-XXXXXXX.json             metadata: config, step, style space, control rate, every
                                                       file's sha256 (checked on each load; docs/reliability.md)
    RUN/world_model/ckpt/latest.json                   pointer to the newest complete checkpoint (written last)

`CODE_VERSION` names the layout of the weights; a checkpoint of another one is refused by name.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from ..core.style import check_style_space
from ..data.timescale import DEFAULT_CONTROL_HZ, model_stride
from ..utils.checkpoint import (FILES_KEY, CorruptCheckpointError, check_bytes, check_code_version, read_latest,
                                read_meta, read_torch, read_weights, resolve_checkpoint, torch_bytes, weights_bytes,
                                write_checkpoint)
from .baselines import SingleBranchWorldModel
from .config import LEGACY_MODEL_HZ, WorldModelConfig, config_from_record
from .model import WorldModel

AnyWorldModel = WorldModel | SingleBranchWorldModel

CODE_VERSION = "crispdrive-wm-2"
VAE_SUFFIX = ".vae.safetensors"  # the fine-tuned VAE of a pixel-path checkpoint, beside step-XXXXXXX.safetensors


def make_world_model(cfg: WorldModelConfig, latent_hw: int, control_hz: float = DEFAULT_CONTROL_HZ) -> AnyWorldModel:
    """The world model class `cfg.architecture` names, for data recorded at `control_hz`."""
    model = SingleBranchWorldModel(cfg, latent_hw) if cfg.architecture == "single_branch" else WorldModel(cfg, latent_hw)
    model.control_hz = float(control_hz)
    return model


def frame_stride(model: AnyWorldModel) -> int:
    """Control steps per world-model step of `model` (its data's control rate over cfg.model_hz)."""
    return model_stride(getattr(model, "control_hz", DEFAULT_CONTROL_HZ), model.cfg.model_hz)


def save_checkpoint(ckpt_dir: Path, model: AnyWorldModel, opt: torch.optim.Optimizer, step: int, meta: dict,
                    vae=None) -> Path:
    """Write checkpoint `step` (crispdrive.utils.checkpoint.write_checkpoint: atomic files, their sha256 in the
    step JSON, latest.json last); `vae` (pixel path) is saved beside it as a VAE file `load_vae` reads."""
    files = {".safetensors": weights_bytes(model, {"step": str(step), "code_version": CODE_VERSION})}
    if vae is not None:
        from .vae_checkpoint import _weights_bytes, vae_digest

        files[VAE_SUFFIX] = _weights_bytes(vae, step, vae_digest(vae))
        meta = {**meta, "vae_file": f"step-{step:07d}{VAE_SUFFIX}"}
    files[".opt.pt"] = torch_bytes(opt.state_dict())
    # the step JSON's ckpt_id: the policy stages record it (crispdrive.utils.checkpoint.checkpoint_identity)
    return write_checkpoint(ckpt_dir, step, files, meta, CODE_VERSION)


@dataclass(frozen=True)
class _Read:
    """A world-model checkpoint read and verified: metadata, weights, optimiser state and VAE (when asked for)."""

    meta: dict
    weights: dict
    opt: dict | None = None
    vae: dict | None = None


def _read(stem: Path, cfg: WorldModelConfig | None, opt: bool = False, vae: bool = False) -> _Read:
    """Read checkpoint `stem` (every file's digest checked; CorruptCheckpointError naming a damaged one) and refuse
    another code version, or (with `cfg`, the run's config) another architecture or recon_target."""
    meta = read_meta(stem)
    check_code_version(stem, meta, CODE_VERSION, "start a new run directory")
    if cfg is not None:
        for name, default in (("architecture", "two_branch"), ("recon_target", "latent"),
                              ("model_hz", LEGACY_MODEL_HZ)):
            saved = meta.get("config", {}).get(name, default)
            if saved != getattr(cfg, name):
                raise ValueError(f"checkpoint {stem} was trained with {name}={saved!r}, this run has "
                                 f"{name}={getattr(cfg, name)!r} (start a new run directory)")
    weights = read_weights(stem, meta)
    return _Read(meta, weights, read_torch(stem, meta) if opt else None,
                 _read_checkpoint_vae(stem, meta)[0] if vae else None)


def load_checkpoint(ckpt_dir: Path, model: AnyWorldModel, opt: torch.optim.Optimizer | None = None,
                    vae=None, resume: bool | None = None) -> int:
    """Load the checkpoint `resolve_checkpoint` picks (crispdrive.utils.checkpoint: when resuming — `resume`,
    by default whether `opt` is given — a corrupt newest checkpoint is skipped for the newest intact older one; for
    use it is refused by name); returns its step (0 when there is none). With `vae` (pixel path), also load the
    checkpoint's fine-tuned VAE into it."""
    resume = opt is not None if resume is None else resume
    found = resolve_checkpoint(ckpt_dir, lambda s: _read(s, model.cfg, opt is not None, vae is not None), resume)
    if found is None:
        return 0
    return _restore(found[1], model, opt, vae)


def _restore(ck: _Read, model: AnyWorldModel, opt: torch.optim.Optimizer | None, vae) -> int:
    try:
        model.load_state_dict(ck.weights)
    except RuntimeError as e:  # another network width / a head more or less: name the settings that differ
        try:  # both as flat records (a stored config may be nested or flat)
            saved = config_from_record(ck.meta.get("config", {})).flat()
        except (TypeError, ValueError):
            saved = {}
        now = model.cfg.flat()
        diff = [f"{k}={saved[k]!r} there, {now[k]!r} now" for k in now if k in saved and saved[k] != now[k]]
        raise ValueError(f"the world-model checkpoint (step {ck.meta.get('step')}) holds a network that does not fit "
                         f"this config ({'; '.join(diff) or str(e).splitlines()[0]}); resume with the checkpoint's "
                         "settings or start a new run directory") from None
    if vae is not None:
        vae.load_state_dict(ck.vae)
    if opt is not None:
        opt.load_state_dict(ck.opt)
    return int(ck.meta["step"])


def _read_checkpoint_vae(stem: Path, meta: dict) -> tuple[dict, object]:
    """The fine-tuned VAE of a pixel-path checkpoint: its file's sha256 checked against the step JSON, then read by
    `vae_checkpoint._read_weights` (which checks the VAE's own config+weights digest)."""
    from .vae_checkpoint import _read_weights

    name = meta.get("vae_file")
    if not name:
        raise ValueError(f"checkpoint {stem} holds no VAE (not a recon_target='pixels' checkpoint)")
    path = stem.parent / name
    if path.is_file():
        check_bytes(path, path.read_bytes(), meta.get(FILES_KEY, {}).get(name))
    elif not path.exists():
        raise CorruptCheckpointError(f"checkpoint file {path} is missing (incomplete checkpoint)")
    return _read_weights(path)


def _newest_checkpoint(wm_dir: Path) -> tuple[Path, dict]:
    """(stem, metadata) of the newest checkpoint of RUN/world_model (its weights are not read)."""
    latest = read_latest(wm_dir / "ckpt")
    if latest is None:
        raise ValueError(f"{wm_dir}: no world-model checkpoint (run crispdrive train-world-model first)")
    stem = wm_dir / "ckpt" / latest["stem"]
    return stem, read_meta(stem)


def check_world_model_styles(wm_dir: str | Path) -> None:
    """Refuse RUN/world_model when its reward head learned another style space than this code's (policy stages)."""
    check_style_space(_newest_checkpoint(Path(wm_dir))[1].get("style_space"), f"the world model in {wm_dir}")


def load_world_model_config(wm_dir: str | Path) -> WorldModelConfig:
    """The config of the newest checkpoint of RUN/world_model (without loading the weights)."""
    return config_from_record(_newest_checkpoint(Path(wm_dir))[1]["config"])


def load_world_model(wm_dir: str | Path, device: str | torch.device = "cpu") -> AnyWorldModel:
    """The newest checkpoint of RUN/world_model as the model class its config's `architecture` names: a WorldModel
    (two_branch) or a SingleBranchWorldModel (single_branch). A corrupt newest checkpoint is refused by name (the
    message names an older intact step, if any), never replaced by an older one (resolve_checkpoint)."""
    wm_dir = Path(wm_dir)
    found = resolve_checkpoint(wm_dir / "ckpt", lambda s: _read(s, None), fallback=False)
    if found is None:
        raise ValueError(f"{wm_dir}: no world-model checkpoint (run crispdrive train-world-model first)")
    ck = found[1]
    cfg = config_from_record(ck.meta["config"])
    model = make_world_model(cfg, latent_hw=_latent_hw(ck.weights, cfg),
                             control_hz=float(ck.meta.get("control_hz", DEFAULT_CONTROL_HZ)))
    _restore(ck, model, None, None)
    return model.to(device)


def load_world_model_vae(wm_dir: str | Path, device: str | torch.device = "cpu"):
    """The image VAE whose encoder makes the latents the newest checkpoint's model observes (eval mode): the VAE
    fine-tuned with the model (saved in the checkpoint) on the pixel path, the pretrained RUN/world_model/vae on the
    latent path."""
    from .vae import ImageVAE
    from .vae_checkpoint import load_vae

    wm_dir = Path(wm_dir)
    stem, meta = _newest_checkpoint(wm_dir)
    if meta.get("config", {}).get("recon_target", "latent") != "pixels":
        return load_vae(wm_dir / "vae" / "vae.safetensors", device)
    # the newest checkpoint's VAE, refused by name when damaged (resolve_checkpoint, as load_world_model)
    tensors, info = resolve_checkpoint(wm_dir / "ckpt", lambda s: _read_checkpoint_vae(s, read_meta(s)), False)[1]
    vae = ImageVAE.from_config(info.config)
    vae.load_state_dict(tensors)
    return vae.to(device).eval()


def run_image_size(run_dir: str | Path) -> int | None:
    """The camera resolution (square, pixels) the world model of RUN reads — its config's `image_size` — or None
    where RUN holds no world-model config. The closed-loop stages render the simulator's cameras at it."""
    import json

    path = Path(run_dir) / "world_model" / "config.json"
    if not path.is_file():
        return None
    return int(json.loads(path.read_text()).get("image_size", 64))


RIG_FILE = "rig.json"  # RUN/world_model/rig.json: the camera rig of the episodes the world model was trained on


def record_run_rig(wm_dir: str | Path, data_dir: str | Path) -> dict | None:
    """Write WM/rig.json, the camera rig (`CameraRig.to_dict()` form) every episode of `data_dir` recorded, so that
    the closed-loop stages render the cameras the model was trained on without being told again. Episodes without a
    recorded rig (imported clips) or of several rigs write nothing (and remove a stale record); returns the rig."""
    import json

    from ..data.format import scan_episodes
    from ..utils.atomic import atomic_write_text

    rigs = {json.dumps(r.meta.get("rig"), sort_keys=True) for r in scan_episodes(data_dir)}
    path = Path(wm_dir) / RIG_FILE
    if len(rigs) != 1 or rigs == {"null"}:
        path.unlink(missing_ok=True)
        return None
    rig = json.loads(rigs.pop())
    atomic_write_text(path, json.dumps(rig, indent=1))
    return rig


def run_rig(run_dir: str | Path) -> dict | None:
    """The camera rig RUN's world model was trained on (`record_run_rig`), or None where none is recorded (runs made
    before the record, imported data): the closed-loop stages then render the simulator's default rig at
    `run_image_size`."""
    import json

    path = Path(run_dir) / "world_model" / RIG_FILE
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except ValueError as e:
        raise ValueError(f"{path} is not valid JSON ({e}); delete it, or rerun train-world-model to record it") from e


def run_sim_config(run_dir: str | Path):
    """`SimConfig` whose cameras are those RUN's world model reads: its recorded rig, else the default rig at its
    image size, else the simulator's defaults."""
    from ..sim.config import SimConfig

    rig = run_rig(run_dir)
    if rig is not None:
        return SimConfig(rig=rig)
    image = run_image_size(run_dir)
    return SimConfig() if image is None else SimConfig(image_width=image, image_height=image)


def world_model_vae_file(wm_dir: str | Path) -> Path:
    """The VAE file whose encoder makes the latents the newest checkpoint observes: RUN/world_model/vae/vae.safetensors
    on the latent path, the checkpoint's jointly fine-tuned VAE on the pixel path."""
    wm_dir = Path(wm_dir)
    stem, meta = _newest_checkpoint(wm_dir)
    if meta.get("config", {}).get("recon_target", "latent") != "pixels":
        return wm_dir / "vae" / "vae.safetensors"
    return stem.parent / meta.get("vae_file", stem.name + VAE_SUFFIX)


def encode_extra_episodes(wm_dir: str | Path, data_dir: str | Path, out_dir: str | Path,
                          device: str | torch.device = "cpu", progress: bool = False) -> Path:
    """Episodes the world model did not train on (`data_dir`: e.g. `crispdrive collect --agent`'s, a camera-only
    agent driving, the expert labelling) encoded with the VAE it observes through into the latent cache `out_dir`, so
    the policy stages can filter them with the frozen world model (`PolicyConfig.extra_data`). Resumable; a cache
    built with another VAE (the world model was retrained on a new one) is rebuilt. Refused by name: a directory that
    is no dataset, one without episodes, and episodes whose camera count differs from the world model's."""
    from ..data.format import scan_episodes
    from .latent_cache import StaleCacheError, build_latent_cache, check_cache

    data_dir, out_dir = Path(data_dir), Path(out_dir)
    if not data_dir.is_dir():
        raise ValueError(f"extra data {data_dir}: no such directory (a dataset written by crispdrive collect)")
    try:
        recs = scan_episodes(data_dir)
    except (FileNotFoundError, ValueError) as e:
        raise ValueError(f"extra data {data_dir}: not a crispdrive dataset ({e})") from None
    if not recs:
        raise ValueError(f"extra data {data_dir}: the dataset holds no complete episode")
    cams = load_world_model_config(wm_dir).num_cameras
    for r in recs:
        spec = r.steps.get("images")
        if spec is None or len(spec.shape) != 4 or spec.shape[0] != cams:  # per step: (N_cam, H, W, 3)
            got = "no images" if spec is None else f"images of (N_cam, H, W, 3) = {tuple(spec.shape)} per step"
            raise ValueError(f"extra data {r.path}: {got}; the world model in {wm_dir} reads {cams} cameras; "
                             "collect it with the world model's rig")
    vae = world_model_vae_file(wm_dir)
    try:
        build_latent_cache(data_dir, vae, out_dir, device=device, progress=progress)
    except StaleCacheError:  # our own derived cache, built with an older VAE: encode again
        import shutil

        shutil.rmtree(out_dir)
        build_latent_cache(data_dir, vae, out_dir, device=device, progress=progress)
    check_cache(out_dir, vae, data_dir)
    return out_dir


def policy_latents(wm_dir: str | Path, device: str | torch.device = "cpu", progress: bool = False) -> Path:
    """The latent cache the policy stages read start states from: RUN/world_model/latents on the latent path; on
    the pixel path (the `paper` preset) the training dataset encoded once with the newest checkpoint's jointly
    fine-tuned VAE, into RUN/world_model/latents-step-XXXXXXX (built on first use, resumable, refused when stale)."""
    from .latent_cache import build_latent_cache, check_cache

    wm_dir = Path(wm_dir)
    stem, meta = _newest_checkpoint(wm_dir)
    if meta.get("config", {}).get("recon_target", "latent") != "pixels":
        latents = wm_dir / "latents"
        if not latents.is_dir():
            raise ValueError(f"{latents}: no latent cache (run crispdrive train-world-model)")
        return latents
    data = meta.get("data_dir")
    if not data or not Path(data).is_dir():
        raise ValueError(f"the pixel-path world model {stem} records no readable training dataset "
                         f"(data_dir={data!r}); PPO's start states are encoded from it")
    vae_file = world_model_vae_file(wm_dir)
    out = wm_dir / f"latents-{stem.name}"
    build_latent_cache(data, vae_file, out, device=device, progress=progress)
    check_cache(out, vae_file, data)
    return out


def _latent_hw(weights: dict, cfg: WorldModelConfig) -> int:
    # The decoder's first layer maps to dec_ch * (hw/2)^2 features.
    n = weights["decoder.w_d.weight"].shape[0] // cfg.dec_ch
    return int(round(n ** 0.5)) * 2
