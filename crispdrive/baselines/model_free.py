"""Model-free PPO from the surround cameras, with stable-baselines3 (issue 6, the first baseline; docs/baselines.md).

The same simulator, scenario types, camera rig, observation and reward as Crisp-Drive, without a world model:

- `ModelFreeDrivingEnv` wraps `CrispDriveEnv`. Every episode draws a scenario type and a *training* route seed
  (crispdrive.sim.seeds; evaluation seeds are refused). Observation, a Dict SB3's `MultiInputPolicy` reads:
  `cameras` uint8 (3 * N_cam, S, S), the N_cam RGB images channels-first and stacked in rig order (channel
  3k + c is colour c of camera k), area-resized from the render size to S = `image_size`; `measurements` float32 (9,)
  = [speed / 10, clip(target_point / 20, -3, 3), one_hot(command, 6)], the world model's own measurement vector
  (crispdrive.world_model.measurements). Only what a camera-only agent may see, never `info`.
- Reward: the style reward R_t = r_wpt + r_dest + r_time + r_smooth + r_col + r_dev for one fixed style (moderate by
  default), recomputed from the env's logged raw quantities with `StyleSpace().weights(s)` and `total_reward`, as
  the policy stage's GRPO rollouts do.
- Network: `CameraExtractor`, a NatureCNN (conv 8/4, 4/2, 3/1, 32-64-64 channels) over the stacked cameras to
  `features_dim`, beside a 64-unit MLP of the measurements; SB3's actor and critic MLPs on top (diagonal Gaussian,
  actions clipped to [-1, 1]).
- Training: SB3 PPO with SB3's defaults except the rollout/batch sizes of the preset, n_envs SubprocVecEnv workers
  (DummyVecEnv for one), deterministic seeds, TensorBoard under RUN/tb, SB3 .zip checkpoints written atomically
  under RUN/ckpt and resumable, the resolved config in RUN/config.json, RUN/metrics.json at the end.
- `SB3Agent`: the trained policy behind the evaluation `Agent` interface (camera-only, deterministic).

Why one module of this length: it is the whole baseline — config, environment wrapper, network, checkpoints,
training loop and agent — read as one unit beside docs/baselines.md; the rest of crispdrive uses only its config,
`train_model_free` and `SB3Agent`.
"""

from __future__ import annotations

import functools
import json
import math
import pickle
import re
import signal
import threading
import time
import warnings
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor, VecNormalize
from torch import nn

from ..core.agent import Agent, CameraObservation
from ..core.style import StyleSpace
from ..core.reward import RewardWeights
from ..sim.config import SimConfig
from ..core.reward import RAW_NAMES, total_reward
from ..sim.scenarios import SCENARIO_NAMES, parse_scenarios
from ..sim.seeds import TRAIN_SEEDS, check_train_seed
from ..utils.atomic import atomic_write, atomic_write_text
from ..utils.overrides import parse_overrides as _parse_overrides
from ..world_model.measurements import D_MEAS, NUM_COMMANDS, measurement_vector

CKPT_DIR = "ckpt"
CKPT_RE = re.compile(r"^ppo_(\d{12})\.zip$")
FINAL_MODEL = "model.zip"
MIN_NATURE_SIZE = 36  # NatureCNN's 8/4, 4/2, 3/1 convolutions need at least 36 x 36 pixels


# ------------------------------------------------------------------------------------------------------- style
def resolve_style(spec: str | float) -> float:
    """'conservative' | 'moderate' | 'aggressive' | a number in [0, 1] -> s (the evaluation runner's parser)."""
    from ..eval.runner import parse_style

    return float(parse_style(str(spec))[1])


def style_weights(style: str | float) -> RewardWeights:
    """The reward weights of a style: g_style(s) with the shared v_tgt / alpha_smooth / alpha_time."""
    return StyleSpace().weights(resolve_style(style))


def style_reward(reward_terms: dict, weights: RewardWeights) -> float:
    """R_t from one step's logged raw quantities (info["reward_terms"]) under `weights`, as GRPO rescores rollouts."""
    return float(total_reward({k: reward_terms[k] for k in RAW_NAMES}, weights))


# ------------------------------------------------------------------------------------------------------ config
@dataclass(frozen=True)
class ModelFreeConfig:
    """Everything a model-free run depends on; RUN/config.json holds the resolved values."""

    total_timesteps: int = 5_000_000  # environment steps (10 Hz control steps) over all envs
    n_envs: int = 8  # parallel environments (SubprocVecEnv when > 1)
    # PPO (SB3's defaults but the rollout and minibatch sizes)
    n_steps: int = 512  # steps per env per rollout
    batch_size: int = 256
    n_epochs: int = 10
    learning_rate: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    log_std_init: float = 0.0
    # reward scaling: SB3's VecNormalize divides rewards by a running std of the discounted return (observations are
    # not normalised); the style reward's scale (r_dev up to -15 per step off the road) otherwise swamps the critic
    normalize_reward: bool = True
    # network
    image_size: int = 64  # S: cameras are area-resized from the render size to S x S (>= 36 for the NatureCNN)
    features_dim: int = 256  # NatureCNN output
    hidden: int = 256  # width of the actor and critic MLPs
    layers: int = 2  # depth of the actor and critic MLPs
    # episodes
    scenarios: str = "all"  # comma-separated scenario types trained on, or "all"
    max_episode_steps: int = 1000  # cut (truncate, bootstrapped) training episodes after this many steps; 0 = none
    style: str = "moderate"  # conservative | moderate | aggressive | a number in [0, 1]
    # simulator (the bench renders 6 cameras at 64 x 64; train at what you evaluate at)
    num_cameras: int = 6
    sim_image_size: int = 64
    # bookkeeping
    seed: int = 0
    checkpoint_every: int = 100_000  # environment steps between checkpoints (taken between rollouts)
    keep_checkpoints: int = 3  # newest checkpoints kept in RUN/ckpt
    torch_threads: int = 1  # torch threads of the learner (each env worker uses one)

    def __post_init__(self) -> None:
        for name in ("total_timesteps", "n_envs", "n_steps", "batch_size", "n_epochs", "image_size", "features_dim",
                     "hidden", "layers", "num_cameras", "sim_image_size", "checkpoint_every", "keep_checkpoints",
                     "torch_threads"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"ModelFreeConfig.{name}={v!r} must be an integer >= 1")
        if not isinstance(self.max_episode_steps, int) or self.max_episode_steps < 0:
            raise ValueError(f"ModelFreeConfig.max_episode_steps={self.max_episode_steps!r} must be an integer >= 0 "
                             "(0 = only the simulator's own episode ends)")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"ModelFreeConfig.seed={self.seed!r} must be an integer >= 0")
        for name in ("learning_rate", "clip_range"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"ModelFreeConfig.{name}={v!r} must be a finite number > 0")
        for name in ("gamma", "gae_lambda"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"ModelFreeConfig.{name}={getattr(self, name)!r} must be in [0, 1]")
        for name in ("ent_coef", "vf_coef", "max_grad_norm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"ModelFreeConfig.{name}={v!r} must be a finite number >= 0")
        if not math.isfinite(self.log_std_init):
            raise ValueError(f"ModelFreeConfig.log_std_init={self.log_std_init!r} must be finite")
        if self.image_size < MIN_NATURE_SIZE:
            raise ValueError(f"ModelFreeConfig.image_size={self.image_size}: the NatureCNN needs at least "
                             f"{MIN_NATURE_SIZE} x {MIN_NATURE_SIZE} pixels")
        if self.image_size <= 3 * self.num_cameras:  # SB3 takes the smallest axis of an image space for channels
            raise ValueError(f"ModelFreeConfig.image_size={self.image_size} must exceed the {3 * self.num_cameras} "
                             "stacked channels (stable-baselines3 detects channels-first images by the smallest axis)")
        if self.sim_image_size % 2:
            raise ValueError(f"ModelFreeConfig.sim_image_size={self.sim_image_size} must be even")
        if self.batch_size > self.n_steps * self.n_envs:
            raise ValueError(f"ModelFreeConfig.batch_size={self.batch_size} exceeds a rollout of n_steps * n_envs = "
                             f"{self.n_steps * self.n_envs} steps")
        self.scenario_list  # validates the names
        resolve_style(self.style)

    @property
    def scenario_list(self) -> list[str]:
        spec = None if str(self.scenarios).strip().lower() in ("", "all") else self.scenarios
        try:
            return parse_scenarios(spec)
        except ValueError as e:
            raise ValueError(f"ModelFreeConfig.scenarios={self.scenarios!r}: {e}") from None

    @property
    def sim(self) -> SimConfig:
        return SimConfig(num_cameras=self.num_cameras, image_width=self.sim_image_size,
                         image_height=self.sim_image_size)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def override(self, **kw: Any) -> "ModelFreeConfig":
        known = {f.name for f in fields(self)}
        bad = sorted(set(kw) - known)
        if bad:
            raise ValueError(f"unknown model-free options {bad}; known: {sorted(known)}")
        return replace(self, **kw)


PRESETS: dict[str, ModelFreeConfig] = {
    # a smoke test: a few hundred steps in seconds
    "debug": ModelFreeConfig(total_timesteps=256, n_envs=1, n_steps=32, batch_size=32, n_epochs=2, features_dim=64,
                             hidden=64, max_episode_steps=50, checkpoint_every=64),
    # what trains in about 10 minutes on 2 CPU cores with --envs 2 (docs/baselines.md: measured)
    "demo": ModelFreeConfig(total_timesteps=40_960, n_envs=2, n_steps=512, batch_size=256, n_epochs=4,
                            max_episode_steps=600, checkpoint_every=10_240),
    # a GPU budget: 5M steps from 16 environment workers
    "paper": ModelFreeConfig(total_timesteps=5_000_000, n_envs=16, n_steps=512, batch_size=1024, n_epochs=10,
                             max_episode_steps=1000, checkpoint_every=250_000),
}


def get_preset(name: str) -> ModelFreeConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"--preset {name!r}: unknown preset; known presets: {', '.join(PRESETS)}") from None


def parse_overrides(items: list[str] | None) -> dict[str, Any]:
    """`--set KEY=VALUE` pairs, each cast to the type of the config field it names (crispdrive.utils.overrides)."""
    return _parse_overrides(items, ModelFreeConfig)


# ------------------------------------------------------------------------------------------------ observation
def observation_space(num_cameras: int, image_size: int) -> spaces.Dict:
    lo = np.array([0.0, -3.0, -3.0] + [0.0] * NUM_COMMANDS, np.float32)
    hi = np.array([10.0, 3.0, 3.0] + [1.0] * NUM_COMMANDS, np.float32)
    return spaces.Dict({
        "cameras": spaces.Box(0, 255, (3 * num_cameras, image_size, image_size), np.uint8),
        "measurements": spaces.Box(lo, hi, (D_MEAS,), np.float32),
    })


@functools.lru_cache(maxsize=16)
def _area_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) weights of area (box) resampling: output pixel i averages input span [i, i+1) * n_in / n_out."""
    m = np.zeros((n_out, n_in), np.float32)
    scale = n_in / n_out
    for i in range(n_out):
        a, b = i * scale, (i + 1) * scale
        for j in range(int(math.floor(a)), min(int(math.ceil(b)), n_in)):
            m[i, j] = (min(b, j + 1) - max(a, j)) / scale
    return m


def camera_stack(images: np.ndarray, image_size: int) -> np.ndarray:
    """(N, H, W, 3) uint8 camera images -> (3N, S, S) uint8, channels-first, area-resized to S = image_size."""
    x = np.asarray(images)
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"camera images have shape {x.shape}; expected (N_cam, H, W, 3)")
    n, h, w, _ = x.shape
    if (h, w) != (image_size, image_size):
        x = np.matmul(_area_matrix(h, image_size), x.astype(np.float32).reshape(n, h, w * 3))  # rows
        x = np.matmul(_area_matrix(w, image_size), x.reshape(n, image_size, w, 3))  # columns, per row
        x = np.clip(np.rint(x), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2).reshape(3 * n, image_size, image_size), dtype=np.uint8)


def measurements(speed: float, command: int, target_point: np.ndarray) -> np.ndarray:
    """The 9 ego measurements, exactly the world model's vector (crispdrive.world_model.measurements)."""
    m = measurement_vector(torch.tensor([float(speed)]), torch.tensor([int(command)]),
                           torch.as_tensor(np.asarray(target_point, np.float32).reshape(1, 2)))
    m[:, 0] = m[:, 0].clamp(0.0, 10.0)
    return m[0].numpy().astype(np.float32)


def build_observation(images: np.ndarray, speed: float, command: int, target_point: np.ndarray,
                      image_size: int) -> dict[str, np.ndarray]:
    """What the policy sees, from what a camera-only agent gets; training and evaluation both call this."""
    return {"cameras": camera_stack(images, image_size), "measurements": measurements(speed, command, target_point)}


# ------------------------------------------------------------------------------------------------ environment
class ModelFreeDrivingEnv(gym.Env):
    """The crisp simulator for SB3: random (scenario type, training seed) per episode, Dict observation of cameras
    and measurements, the fixed-style reward. `reset(options={"scenario": ..., "route_seed": ...})` pins a route
    (a training seed only). `info` keeps only what logging needs (scenario, seed, reward terms, completion, events)."""

    metadata = {"render_modes": []}

    def __init__(self, cfg: ModelFreeConfig, rank: int = 0, offset: int = 0):
        super().__init__()
        self.cfg = cfg
        self.rank, self.offset = int(rank), int(offset)
        self.style_value = resolve_style(cfg.style)
        self.weights = StyleSpace().weights(self.style_value)
        self.scenarios = cfg.scenario_list
        self.sim = cfg.sim
        self.observation_space = observation_space(cfg.num_cameras, cfg.image_size)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._rng = np.random.default_rng([cfg.seed, self.rank, self.offset])
        self._env = None
        self._scenario: str | None = None
        self._t = 0
        self._return = 0.0

    def _draw(self) -> tuple[str, int]:
        scenario = self.scenarios[int(self._rng.integers(len(self.scenarios)))]
        return scenario, check_train_seed(int(self._rng.integers(TRAIN_SEEDS.start, TRAIN_SEEDS.stop)))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._rng = np.random.default_rng([int(seed), self.offset])
        scenario, route_seed = self._draw()
        options = options or {}
        if "scenario" in options:
            scenario = str(options["scenario"])
            if scenario not in SCENARIO_NAMES:
                raise ValueError(f"options['scenario']={scenario!r}; known scenarios: {', '.join(SCENARIO_NAMES)}")
        if "route_seed" in options:
            route_seed = check_train_seed(options["route_seed"])
        if scenario != self._scenario or self._env is None:
            from ..sim import make_env

            if self._env is not None:
                self._env.close()
            self._env = make_env(scenario, config=self.sim, render_cameras=True, render_semantic=False)
            self._scenario = scenario
        obs, info = self._env.reset(seed=route_seed)
        self._t, self._return = 0, 0.0
        return self._observe(obs), {"scenario": scenario, "route_seed": route_seed}

    def step(self, action):
        if self._env is None:
            raise RuntimeError("call reset() before step()")
        a = np.clip(np.nan_to_num(np.asarray(action, np.float64).reshape(-1), nan=0.0), -1.0, 1.0)
        obs, _, terminated, truncated, info = self._env.step(a)
        reward = style_reward(info["reward_terms"], self.weights)
        self._t += 1
        self._return += reward
        if self.cfg.max_episode_steps and self._t >= self.cfg.max_episode_steps and not terminated:
            truncated = True
        out = {"scenario": self._scenario, "route_seed": self._env.route_seed,
               "reward_terms": {k: float(v) for k, v in info["reward_terms"].items()},
               "completion": float(info["route"]["completion"]),
               "events": [ev["type"] for ev in info["events"]]}
        if terminated or truncated:
            out["crisp_episode"] = {"return": self._return, "steps": self._t, "completion": out["completion"],
                                    "collided": "collision" in out["events"],
                                    "completed": "route_completed" in out["events"]}
        return self._observe(obs), reward, bool(terminated), bool(truncated), out

    def _observe(self, obs: dict) -> dict[str, np.ndarray]:
        return build_observation(obs["images"], float(obs["speed"][0]), int(obs["command"]), obs["target_point"],
                                 self.cfg.image_size)

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None
            self._scenario = None


def _make_env(cfg: ModelFreeConfig, rank: int, offset: int) -> ModelFreeDrivingEnv:
    torch.set_num_threads(1)
    return ModelFreeDrivingEnv(cfg, rank, offset)


def make_vec_env(cfg: ModelFreeConfig, offset: int = 0):
    """n_envs workers (SubprocVecEnv, forkserver) or one in-process DummyVecEnv, with episode statistics."""
    fns = [functools.partial(_make_env, cfg, k, offset) for k in range(cfg.n_envs)]
    venv = SubprocVecEnv(fns) if cfg.n_envs > 1 else DummyVecEnv(fns)
    return VecMonitor(venv)


# ---------------------------------------------------------------------------------------------------- network
class CameraExtractor(BaseFeaturesExtractor):
    """NatureCNN over the stacked cameras (to `features_dim`) beside a small MLP of the measurements."""

    def __init__(self, observation_space: spaces.Dict, features_dim: int = 256, meas_dim: int = 64):
        super().__init__(observation_space, features_dim + meas_dim)
        c, h, w = observation_space["cameras"].shape
        if min(h, w) < MIN_NATURE_SIZE:
            raise ValueError(f"camera images of {h} x {w}: the NatureCNN needs at least {MIN_NATURE_SIZE} pixels")
        self.cnn = nn.Sequential(
            nn.Conv2d(c, 32, 8, 4), nn.ReLU(),
            nn.Conv2d(32, 64, 4, 2), nn.ReLU(),
            nn.Conv2d(64, 64, 3, 1), nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            n_flat = self.cnn(torch.zeros(1, c, h, w)).shape[1]
        self.cam_fc = nn.Sequential(nn.Linear(n_flat, features_dim), nn.ReLU())
        self.meas = nn.Sequential(nn.Linear(observation_space["measurements"].shape[0], meas_dim), nn.ReLU())

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        # SB3 has already scaled the uint8 cameras to [0, 1] (normalize_images)
        return torch.cat([self.cam_fc(self.cnn(obs["cameras"])), self.meas(obs["measurements"])], dim=1)


def policy_kwargs(cfg: ModelFreeConfig) -> dict:
    arch = [cfg.hidden] * cfg.layers
    return {"features_extractor_class": CameraExtractor,
            "features_extractor_kwargs": {"features_dim": cfg.features_dim},
            "net_arch": {"pi": arch, "vf": arch}, "log_std_init": cfg.log_std_init, "normalize_images": True}


# ------------------------------------------------------------------------------------------------ checkpoints
def list_checkpoints(run_dir: str | Path) -> list[tuple[int, Path]]:
    """(timesteps, path) of RUN/ckpt/ppo_<timesteps>.zip, oldest first."""
    d = Path(run_dir) / CKPT_DIR
    if not d.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in d.iterdir() if (m := CKPT_RE.match(p.name))]
    return sorted(found)


def save_model(model: PPO, path: Path) -> Path:
    """model.save to a temporary file beside `path`, fsync, rename: never a torn .zip."""
    return atomic_write(Path(path), lambda f: model.save(f))


def vecnormalize_path(ckpt: Path) -> Path:
    """The reward-normalisation statistics saved beside a checkpoint (ppo_<steps>.vecnormalize.pkl)."""
    return Path(ckpt).with_suffix(".vecnormalize.pkl")


def save_checkpoint(model: PPO, run_dir: Path, keep: int) -> Path:
    """RUN/ckpt/ppo_<steps>.zip (and its VecNormalize statistics first, so a .zip never lacks them), atomically;
    only the newest `keep` are kept."""
    path = Path(run_dir) / CKPT_DIR / f"ppo_{int(model.num_timesteps):012d}.zip"
    vn = model.get_vec_normalize_env()
    if vn is not None:
        atomic_write(vecnormalize_path(path), lambda f: pickle.dump(vn, f))
    save_model(model, path)
    for _, old in list_checkpoints(run_dir)[:-keep]:
        old.unlink(missing_ok=True)
        vecnormalize_path(old).unlink(missing_ok=True)
    return path


class TrainingCallback(BaseCallback):
    """Checkpoints between rollouts (and at the end) and crisp episode statistics for TensorBoard and metrics.json."""

    def __init__(self, run_dir: Path, cfg: ModelFreeConfig):
        super().__init__()
        self.run_dir, self.cfg = Path(run_dir), cfg
        self.last_saved = 0
        self.episodes: list[dict] = []

    def _on_training_start(self) -> None:
        self.last_saved = self.num_timesteps

    def _on_rollout_start(self) -> None:  # parameters only change in train(), which ran just before this
        if self.num_timesteps - self.last_saved >= self.cfg.checkpoint_every:
            save_checkpoint(self.model, self.run_dir, self.cfg.keep_checkpoints)
            self.last_saved = self.num_timesteps

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", []):
            ep = info.get("crisp_episode")
            if ep is not None:
                self.episodes.append({**ep, "scenario": info.get("scenario")})
        return True

    def _on_rollout_end(self) -> None:
        recent = self.episodes[-100:]
        if recent:
            self.logger.record("crisp/route_completion", float(np.mean([e["completion"] for e in recent])))
            self.logger.record("crisp/collision_rate", float(np.mean([e["collided"] for e in recent])))
            self.logger.record("crisp/success_rate", float(np.mean([e["completed"] for e in recent])))
            self.logger.record("crisp/style_return", float(np.mean([e["return"] for e in recent])))

    def _on_training_end(self) -> None:
        save_checkpoint(self.model, self.run_dir, self.cfg.keep_checkpoints)
        self.last_saved = self.num_timesteps


# ---------------------------------------------------------------------------------------------------- training
# Config fields a resumed run may change; every other field must match the run's config.json.
RESUMABLE_CHANGES = ("total_timesteps", "n_envs", "checkpoint_every", "keep_checkpoints", "torch_threads")


def check_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"--device {device!r}: use auto, cpu, cuda or cuda:N") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {device!r}: CUDA is not available here; use --device cpu or auto")
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"--device {device!r}: use auto, cpu, cuda or cuda:N")
    return str(dev)


def _check_resume(run_dir: Path, cfg: ModelFreeConfig) -> None:
    path = run_dir / "config.json"
    if not path.exists():
        return
    try:
        prev = json.loads(path.read_text())["config"]
    except (json.JSONDecodeError, KeyError, TypeError):
        raise ValueError(f"--out {run_dir}: config.json is not a model-free run config; choose another --out") \
            from None
    now = cfg.to_dict()
    diff = sorted(k for k in now if k not in RESUMABLE_CHANGES and prev.get(k) != now[k])
    if diff:
        detail = ", ".join(f"{k}: {prev.get(k)!r} -> {now[k]!r}" for k in diff)
        raise ValueError(f"--resume: the settings differ from the run in {run_dir} ({detail}); only "
                         f"{', '.join(RESUMABLE_CHANGES)} may change on resume; use the run's settings or another "
                         "--out")


def train_model_free(run_dir: str | Path, cfg: ModelFreeConfig, device: str = "auto", resume: bool = False,
                     progress: bool = True, verbose: int = 0) -> dict:
    """Train (or, with resume, continue) a model-free PPO run in RUN; returns the metrics written to metrics.json."""
    run_dir = Path(run_dir)
    device = check_device(device)
    if run_dir.exists() and not run_dir.is_dir():
        raise ValueError(f"--out {run_dir} is a file; give a run directory")
    ckpts = list_checkpoints(run_dir)
    if ckpts and not resume:
        raise ValueError(f"--out {run_dir} already holds checkpoints (newest at {ckpts[-1][0]} steps); pass --resume "
                         "to continue it or choose another --out")
    if resume and ckpts:
        _check_resume(run_dir, cfg)
    start = ckpts[-1][0] if ckpts else 0
    run_dir.mkdir(parents=True, exist_ok=True)
    style = resolve_style(cfg.style)
    header = {"format": "crispdrive-model-free-run", "version": 1, "config": cfg.to_dict(), "style_value": style,
              "reward_weights": asdict(StyleSpace().weights(style)), "sim": cfg.sim.to_dict(), "device": device,
              "observation": {"cameras": [3 * cfg.num_cameras, cfg.image_size, cfg.image_size],
                              "measurements": D_MEAS},
              "versions": _versions()}
    atomic_write_text(run_dir / "config.json", json.dumps(header, indent=2))
    if start >= cfg.total_timesteps:
        metrics = _read_metrics(run_dir)
        metrics.update({"num_timesteps": start, "steps_this_session": 0, "note": "already trained to total_timesteps"})
        return metrics

    torch.set_num_threads(cfg.torch_threads)
    venv = make_vec_env(cfg, offset=start)
    t0 = time.time()
    try:
        if cfg.normalize_reward:
            if ckpts:
                stats = vecnormalize_path(ckpts[-1][1])
                if not stats.is_file():
                    raise ValueError(f"--resume: {stats} is missing (the reward-normalisation statistics of "
                                     f"{ckpts[-1][1].name}); choose another --out")
                venv = VecNormalize.load(str(stats), venv)
                venv.training = True
            else:
                venv = VecNormalize(venv, norm_obs=False, norm_reward=True, gamma=cfg.gamma)
        if ckpts:
            model = PPO.load(ckpts[-1][1], env=venv, device=device, tensorboard_log=str(run_dir / "tb"))
            model.set_random_seed(cfg.seed + start)
        else:
            model = PPO("MultiInputPolicy", venv, n_steps=cfg.n_steps, batch_size=cfg.batch_size,
                        n_epochs=cfg.n_epochs, learning_rate=cfg.learning_rate, gamma=cfg.gamma,
                        gae_lambda=cfg.gae_lambda, clip_range=cfg.clip_range, ent_coef=cfg.ent_coef,
                        vf_coef=cfg.vf_coef, max_grad_norm=cfg.max_grad_norm, policy_kwargs=policy_kwargs(cfg),
                        tensorboard_log=str(run_dir / "tb"), seed=cfg.seed, device=device, verbose=verbose)
        cb = TrainingCallback(run_dir, cfg)
        old_term = None
        if threading.current_thread() is threading.main_thread():  # `kill PID` saves a checkpoint like Ctrl-C
            old_term = signal.signal(signal.SIGTERM, _raise_interrupt)
        try:
            model.learn(total_timesteps=cfg.total_timesteps - model.num_timesteps, callback=cb, tb_log_name="ppo",
                        reset_num_timesteps=False, progress_bar=progress)
        except KeyboardInterrupt:
            save_checkpoint(model, run_dir, cfg.keep_checkpoints)  # parameters are consistent between updates
            raise
        finally:
            if old_term is not None:
                signal.signal(signal.SIGTERM, old_term)
        save_model(model, run_dir / FINAL_MODEL)
    finally:
        venv.close()
    elapsed = time.time() - t0
    steps = int(model.num_timesteps) - start
    eps = cb.episodes
    metrics = {"num_timesteps": int(model.num_timesteps), "start_timesteps": start, "steps_this_session": steps,
               "elapsed_s": elapsed, "steps_per_s": steps / elapsed if elapsed > 0 else None,
               "episodes_this_session": len(eps), "n_envs": cfg.n_envs, "device": device,
               "last_100_episodes": _episode_summary(eps[-100:]),
               "checkpoint": str(list_checkpoints(run_dir)[-1][1]), "model": str(run_dir / FINAL_MODEL)}
    atomic_write_text(run_dir / "metrics.json", json.dumps(metrics, indent=2))
    return metrics


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def _episode_summary(eps: list[dict]) -> dict:
    if not eps:
        return {"episodes": 0}
    return {"episodes": len(eps), "style_return": float(np.mean([e["return"] for e in eps])),
            "steps": float(np.mean([e["steps"] for e in eps])),
            "route_completion": float(np.mean([e["completion"] for e in eps])),
            "collision_rate": float(np.mean([e["collided"] for e in eps])),
            "success_rate": float(np.mean([e["completed"] for e in eps]))}


def _read_metrics(run_dir: Path) -> dict:
    try:
        return json.loads((run_dir / "metrics.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def _versions() -> dict:
    import stable_baselines3

    return {"stable_baselines3": stable_baselines3.__version__, "torch": torch.__version__,
            "gymnasium": gym.__version__, "numpy": np.__version__}


# ------------------------------------------------------------------------------------------------------ agent
def resolve_model_path(path: str | Path) -> Path:
    """A .zip as given, or a run directory's newest checkpoint (its final model.zip when it has no ckpt/)."""
    p = Path(path)
    if p.is_file():
        if p.suffix != ".zip":
            raise ValueError(f"sb3:{path}: not a stable-baselines3 .zip (give a run directory of crispdrive "
                             "train-model-free or one of its .zip checkpoints)")
        return p
    if p.is_dir():
        ckpts = list_checkpoints(p)
        if ckpts:
            return ckpts[-1][1]
        if (p / FINAL_MODEL).is_file():
            return p / FINAL_MODEL
        raise ValueError(f"sb3:{path}: no model in this directory (expected {CKPT_DIR}/ppo_*.zip or {FINAL_MODEL}, "
                         "written by crispdrive train-model-free)")
    raise ValueError(f"sb3:{path}: no such file or directory (give a run directory of crispdrive train-model-free "
                     "or a .zip checkpoint)")


class SB3Agent(Agent):
    """A model-free PPO policy as a camera-only agent: builds the training observation from a CameraObservation and
    acts deterministically (the Gaussian's mean, clipped to [-1, 1]). Trained for one style: `setup(style)` records
    the style asked for but cannot change how it drives."""

    needs_images = True

    def __init__(self, path: str | Path, device: str = "cpu"):
        zpath = resolve_model_path(path)
        device = check_device(device)
        try:
            self.model = PPO.load(zpath, device=device)
        except Exception as e:  # a bad zip, a foreign pickle, another algorithm's parameters
            raise ValueError(f"sb3:{path}: could not load a stable-baselines3 PPO model from {zpath} "
                             f"({type(e).__name__}: {e})") from None
        space = self.model.observation_space
        if not isinstance(space, spaces.Dict) or set(space.spaces) != {"cameras", "measurements"}:
            raise ValueError(f"sb3:{path}: {zpath} is not a crispdrive model-free policy (observation space {space})")
        c, h, w = space["cameras"].shape
        self.num_cameras, self.image_size = c // 3, h
        run_dir = zpath.parent.parent if zpath.parent.name == CKPT_DIR else zpath.parent
        self.trained_style = None
        try:
            self.trained_style = json.loads((run_dir / "config.json").read_text()).get("style_value")
        except (FileNotFoundError, json.JSONDecodeError, AttributeError):
            pass
        self.path = zpath
        self.name = f"sb3:{run_dir.name}"
        self.setup(None)

    def setup(self, style: float | None = None) -> None:
        self.style = style
        if style is not None and self.trained_style is not None and abs(float(style) - self.trained_style) > 1e-9:
            warnings.warn(f"{self.name} was trained for style s={self.trained_style:g}; it drives that style whatever "
                          f"style s={float(style):g} is asked for", stacklevel=2)

    def act(self, obs: CameraObservation) -> np.ndarray:
        imgs = np.asarray(obs.images)
        if imgs.ndim != 4 or imgs.shape[0] != self.num_cameras:
            raise ValueError(f"observation images have shape {imgs.shape}; this policy was trained on "
                             f"{self.num_cameras} cameras ({self.num_cameras}, H, W, 3)")
        o = build_observation(imgs, obs.speed, obs.command, obs.target_point, self.image_size)
        a, _ = self.model.predict(o, deterministic=True)
        return np.clip(np.asarray(a, np.float32).reshape(-1), -1.0, 1.0)
