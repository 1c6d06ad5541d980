"""Typed configuration of the simulator (one dataclass per concern), with validation at the boundary."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from ..core.reward import RewardWeights


# the largest camera side the offscreen renderer draws (its framebuffer); Bench2Drive's cameras are 1600 x 900
MAX_IMAGE_SIDE = 2048
# the cameras' square resolution unless a command or a trained run says otherwise (the debug/demo world models read it)
DEFAULT_IMAGE_SIZE = 64

@dataclass(frozen=True)
class RelevanceConfig:
    """Relevance pseudo-labels (the paper's y_{t,j}) and their BEV rasterisation."""

    distance_threshold: float = 20.0  # m, centre to centre
    ttc_threshold: float = 4.0  # s, constant-velocity time to collision
    ttc_radius: float = 2.5  # m, combined collision radius for the TTC test
    grid_size: int = 8  # N_reg = grid_size**2 regions
    grid_extent: float = 32.0  # m from the ego to the grid edge (the grid spans 2*extent on each side)
    max_agents: int = 32  # rows of the per-step `agents` array

    def __post_init__(self) -> None:
        if self.grid_size < 1:
            raise ValueError(f"RelevanceConfig.grid_size={self.grid_size} must be >= 1")
        if self.max_agents < 1:
            raise ValueError(f"RelevanceConfig.max_agents={self.max_agents} must be >= 1")
        for name in ("distance_threshold", "ttc_threshold", "ttc_radius", "grid_extent"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"RelevanceConfig.{name}={v!r} must be a finite number > 0")


@dataclass(frozen=True)
class SimConfig:
    sim_hz: float = 20.0
    control_hz: float = 10.0
    traffic_decision_hz: float = 10.0  # background vehicles re-decide (IDM/MOBIL/rules) at this rate
    num_cameras: int = 6  # 6 = Bench2Drive's rig; other counts use an evenly spaced ring
    image_width: int = DEFAULT_IMAGE_SIZE
    image_height: int = DEFAULT_IMAGE_SIZE
    rig: dict | None = None  # a custom camera rig (CameraRig.to_dict() form); overrides num_cameras / image size
    render_semantic: bool = False  # also put per-camera semantic masks in obs["semantic"]
    render_cameras: bool = True  # False: no GL at all (images are zeros); for privileged-only uses
    max_steer: float = 0.5  # rad at |steer| = 1
    max_accel: float = 4.0  # m/s² at throttle 1
    max_brake: float = 8.0  # m/s² at brake 1
    collision_ends_episode: bool = True
    max_ticks: int = 4000  # Bench2Drive's hard cap, in simulation ticks
    route_deviation_m: float = 30.0
    blocked_seconds: float = 60.0
    target_point_distance: float = 15.0
    rewards: RewardWeights = field(default_factory=RewardWeights)
    relevance: RelevanceConfig = field(default_factory=RelevanceConfig)

    def __post_init__(self) -> None:
        if not (self.sim_hz > 0 and self.control_hz > 0):
            raise ValueError(f"sim_hz={self.sim_hz} and control_hz={self.control_hz} must be > 0")
        ratio = self.sim_hz / self.control_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(f"sim_hz={self.sim_hz} must be a whole multiple of control_hz={self.control_hz}")
        dec = self.sim_hz / self.traffic_decision_hz if self.traffic_decision_hz > 0 else 0.0
        if self.traffic_decision_hz <= 0 or abs(dec - round(dec)) > 1e-9 or round(dec) < 1:
            raise ValueError(f"traffic_decision_hz={self.traffic_decision_hz} must divide sim_hz={self.sim_hz}")
        if not 1 <= self.num_cameras <= 8:
            raise ValueError(f"num_cameras={self.num_cameras}: Bench2Drive allows 1 to 8 cameras")
        for name in ("image_width", "image_height"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0 or v % 2 or v > MAX_IMAGE_SIDE:
                raise ValueError(f"{name}={v!r} must be a positive even integer <= {MAX_IMAGE_SIDE} (the offscreen "
                                 "renderer's limit; Bench2Drive's cameras are 1600 x 900)")

    @property
    def decision_every(self) -> int:
        return int(round(self.sim_hz / self.traffic_decision_hz))

    @property
    def substeps(self) -> int:
        return int(round(self.sim_hz / self.control_hz))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "SimConfig":
        d = dict(d)
        known = {f.name for f in fields(SimConfig)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown SimConfig fields {sorted(unknown)}; allowed: {sorted(known)}")
        if "rewards" in d and isinstance(d["rewards"], dict):
            d["rewards"] = RewardWeights(**d["rewards"])
        if "relevance" in d and isinstance(d["relevance"], dict):
            d["relevance"] = RelevanceConfig(**d["relevance"])
        return SimConfig(**d)

    def with_overrides(self, **kw: Any) -> "SimConfig":
        return replace(self, **kw)
