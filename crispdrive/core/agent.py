"""The agent interface every driver implements: the expert, the fixed agents, the learned policy, the model-free
baseline and the exported ONNX agent.

A camera-only `Agent` receives a `CameraObservation` — exactly what it may see: the camera images, the rig's
extrinsics and intrinsics, the ego speed, the route command and the next target point. A `PrivilegedAgent` (the
expert, and nothing else) additionally receives the simulator's ground-truth `World`; the evaluation runner only
ever hands the world to agents that declare `privileged = True`. Agents are made from a spec string by
`crispdrive.eval.agents.make_agent`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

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


__all__ = ["CameraObservation", "Agent", "PrivilegedAgent"]
