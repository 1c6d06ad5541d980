"""One agent interface for the expert, the baselines and learned policies.

A camera-only `Agent` receives a `CameraObservation` — exactly what it may see: the camera images, the rig's
extrinsics and intrinsics, the ego speed, the route command and the next target point. A `PrivilegedAgent` (the
expert, and nothing else) additionally receives the simulator's ground-truth `World`; the runner only ever hands the
world to agents that declare `privileged = True`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class CameraObservation:
    images: np.ndarray  # (N_cam, H, W, 3) uint8
    extrinsics: np.ndarray  # (N_cam, 3, 4) camera-to-ego
    intrinsics: np.ndarray  # (N_cam, 3, 3)
    speed: float  # m/s
    command: int  # Bench2Drive road option minus 1 (0..5)
    target_point: np.ndarray  # (2,) metres in the ego frame (x forward, y right)
    timestamp: float  # seconds since the route started


class Agent(ABC):
    """Camera-only agent. `act` returns (steer, throttle_brake) in [-1, 1]."""

    name = "agent"
    privileged = False
    needs_images = True
    identity: dict | None = None  # a learned agent's checkpoint (stage, step, ckpt_id); None for fixed agents

    def setup(self, style: float | None = None) -> None:
        self.style = style

    def reset(self, route_id: str, seed: int) -> None:  # called before every route
        pass

    @abstractmethod
    def act(self, obs: CameraObservation) -> np.ndarray: ...

    def close(self) -> None:
        pass


class PrivilegedAgent(Agent):
    """An agent that drives from ground truth. Only the expert is one."""

    privileged = True

    def act(self, obs: CameraObservation) -> np.ndarray:  # pragma: no cover - guarded by the runner
        raise RuntimeError(f"{self.name} is privileged: the runner calls act_privileged(obs, world)")

    @abstractmethod
    def act_privileged(self, obs: CameraObservation, world) -> np.ndarray: ...


class ExpertAgent(PrivilegedAgent):
    """The privileged expert; `--style s` makes it drive in that style (`crispdrive.sim.expert.driving_style`)."""

    name = "expert"
    needs_images = False

    def __init__(self):
        from ..sim.expert import Expert

        self.expert = Expert()
        self._world = None
        self._seed = 0

    def setup(self, style: float | None = None) -> None:
        from ..sim.expert import Expert, ExpertConfig

        super().setup(style)
        self.expert = Expert(ExpertConfig(style=style))

    def reset(self, route_id: str, seed: int) -> None:
        self._world = None
        self._seed = seed

    def act_privileged(self, obs: CameraObservation, world) -> np.ndarray:
        if world is not self._world:
            self.expert.reset(world, self._seed)
            self._world = world
        return self.expert.act(world)


class RandomAgent(Agent):
    name = "random"
    needs_images = False

    def reset(self, route_id: str, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, obs: CameraObservation) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, 2).astype(np.float32)


class ConstantAgent(Agent):
    """Straight ahead at a constant throttle."""

    name = "constant"
    needs_images = False

    def __init__(self, throttle: float = 0.3):
        self.throttle = throttle

    def act(self, obs: CameraObservation) -> np.ndarray:
        return np.array([0.0, self.throttle], np.float32)


class LaneKeepAgent(Agent):
    """Follows the route's target point (pure pursuit) at 8 m/s; blind to other road users."""

    name = "lane-keep"
    needs_images = False

    def __init__(self, speed: float = 8.0, max_steer: float = 0.5, wheelbase_half: float = 2.3):
        self.v_ref, self.max_steer, self.l2 = speed, max_steer, wheelbase_half

    def act(self, obs: CameraObservation) -> np.ndarray:
        x, y = float(obs.target_point[0]), float(obs.target_point[1])
        d2 = max(x * x + y * y, 1e-3)
        beta = np.arcsin(np.clip(2.0 * y / d2 * self.l2, -1, 1))
        steer = np.arctan(2 * np.tan(beta)) / self.max_steer
        accel = 0.5 * (self.v_ref - obs.speed)
        tb = accel / 4.0 if accel >= 0 else accel / 8.0
        return np.clip(np.array([steer, tb]), -1, 1).astype(np.float32)


BUILTIN_AGENTS = {"expert": ExpertAgent, "random": RandomAgent, "constant": ConstantAgent, "lane-keep": LaneKeepAgent}


def make_agent(spec: str) -> Agent:
    """`expert`, `random`, `constant`, `lane-keep`, a run directory with a policy checkpoint (its newest policy:
    GRPO when fine-tuned, else PPO; `RUN#ppo` / `RUN#grpo` picks one stage), or `sb3:PATH` — the model-free PPO
    baseline (crispdrive.baselines.model_free) of a train-model-free run directory or one of its .zip files, or
    `onnx:FILE` — an agent exported by `crispdrive export` run on onnxruntime (crispdrive.deploy.runtime)."""
    if spec in BUILTIN_AGENTS:
        return BUILTIN_AGENTS[spec]()
    if spec.startswith("sb3:"):
        path = spec[len("sb3:"):]
        if not path:
            raise ValueError(f"agent {spec!r}: give a path after 'sb3:' (a train-model-free run directory or a .zip)")
        from ..baselines import require_sb3

        require_sb3()
        from ..baselines.model_free import SB3Agent

        return SB3Agent(path)
    if spec.startswith("onnx:"):
        path = spec[len("onnx:"):]
        if not path:
            raise ValueError(f"agent {spec!r}: give a path after 'onnx:' (a file written by crispdrive export)")
        from ..deploy.runtime import OnnxAgent

        return OnnxAgent(path)
    path, _, stage = spec.partition("#")
    if not Path(path).exists():
        raise ValueError(f"unknown agent {spec!r}: use one of {', '.join(BUILTIN_AGENTS)}, a path to a run "
                         "directory holding a policy checkpoint, sb3:PATH (a model-free baseline run) or onnx:FILE "
                         "(an exported agent)")
    if stage not in ("", "ppo", "grpo"):
        raise ValueError(f"agent {spec!r}: the stage after '#' must be ppo or grpo")
    from ..policy.agent import PolicyAgent

    return PolicyAgent(path, stage or "newest")
