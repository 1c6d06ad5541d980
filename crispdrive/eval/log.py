"""What the evaluation records about one driven route: everything Bench2Drive's criteria and aggregate tools need.

A `RouteLog` is built by the runner from the environment's per-step `info` (events, ego kinematics, flags, route
progress, background vehicle speeds) and scored by `crispdrive.eval.criteria` / `crispdrive.eval.metrics`.
Per-step arrays have one entry per control step (10 Hz), index t = after the t-th action.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class RouteLog:
    route_id: str  # e.g. "crisp-bench-v1/HardBrake/1000000"
    scenario: str
    seed: int
    abilities: tuple[str, ...]
    route_length: float  # metres
    control_dt: float  # seconds per step (0.1)
    completion: np.ndarray  # (T,) route completion in % after each step (Bench2Drive's RC rule, already applied)
    distance: np.ndarray  # (T,) route distance reached, metres (monotone)
    speed: np.ndarray  # (T,) ego speed, m/s
    acceleration: np.ndarray  # (T, 3) world-frame acceleration, m/s^2
    angular_velocity: np.ndarray  # (T, 3) rad/s (z = yaw rate)
    forward: np.ndarray  # (T, 3) unit forward vector
    right: np.ndarray  # (T, 3) unit right vector
    outside_lane: np.ndarray  # (T,) bool: the ego is outside the route's lanes (or off road) in this step
    step_length: np.ndarray  # (T,) metres driven in this step
    background_speed: np.ndarray  # (T,) mean speed of background vehicles within 50 m (NaN when none)
    events: list[dict] = field(default_factory=list)  # each: {"step": t, "type": ..., + event fields}
    end_reason: str = "route_completed"  # route_completed | collision | route_deviation | agent_blocked |
    #                                      route_timeout | tick_cap | max_steps
    junction_completion: float | None = None  # route completion (%) at which the first junction is left
    meta: dict = field(default_factory=dict)

    @property
    def length(self) -> int:
        return int(len(self.speed))
