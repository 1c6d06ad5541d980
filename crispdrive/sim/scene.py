"""What the renderers draw: a static scene (road surface, markings) and dynamic boxes (actors).

Coordinates are the simulator's world frame, which is highway-env's and CARLA's: x forward, y to the right,
z up (a left-handed frame), headings in radians measured from +x towards +y. Renderers convert to OpenGL's
right-handed frame internally; nothing outside the renderer needs to know.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class Semantic(IntEnum):
    """Semantic classes rendered into the cameras' masks (uint8 values)."""

    BACKGROUND = 0
    ROAD = 1
    LANE_MARKING = 2
    VEHICLE = 3
    PEDESTRIAN = 4
    TRAFFIC_LIGHT = 5
    OBSTACLE = 6
    TRAFFIC_SIGN = 7


SEMANTIC_NAMES = tuple(s.name.lower() for s in Semantic)
# The other road users among the classes: the open-loop metrics' "agent" class (NTA-IoU, crispdrive.eval.segmentation)
# and the world model's road-user map (crispdrive.world_model.agent_map).
ROAD_USER_CLASSES = (Semantic.VEHICLE, Semantic.PEDESTRIAN)

# Palette used to colour semantic masks for people (index = class id).
SEMANTIC_PALETTE = np.array(
    [
        [20, 20, 20],
        [90, 90, 90],
        [240, 240, 240],
        [30, 120, 255],
        [255, 60, 60],
        [255, 210, 0],
        [255, 140, 0],
        [200, 0, 200],
    ],
    dtype=np.uint8,
)


@dataclass(frozen=True)
class StaticScene:
    """Flat geometry that never moves during an episode: road surface, lane markings, stop lines, crosswalks.

    triangles: (M, 3, 3) float32 world xyz of each triangle's vertices.
    colors:    (M, 3) float32 RGB in [0, 1].
    semantic:  (M,) uint8 `Semantic` class of each triangle.
    """

    triangles: np.ndarray
    colors: np.ndarray
    semantic: np.ndarray

    def __post_init__(self) -> None:
        m = self.triangles.shape[0]
        if self.triangles.shape != (m, 3, 3):
            raise ValueError(f"triangles must have shape (M, 3, 3), got {self.triangles.shape}")
        if self.colors.shape != (m, 3):
            raise ValueError(f"colors must have shape ({m}, 3), got {self.colors.shape}")
        if self.semantic.shape != (m,):
            raise ValueError(f"semantic must have shape ({m},), got {self.semantic.shape}")

    @staticmethod
    def empty() -> "StaticScene":
        return StaticScene(
            np.zeros((0, 3, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros((0,), np.uint8)
        )

    @staticmethod
    def concat(parts: list["StaticScene"]) -> "StaticScene":
        parts = [p for p in parts if p.triangles.shape[0]]
        if not parts:
            return StaticScene.empty()
        return StaticScene(
            np.concatenate([p.triangles for p in parts]).astype(np.float32),
            np.concatenate([p.colors for p in parts]).astype(np.float32),
            np.concatenate([p.semantic for p in parts]).astype(np.uint8),
        )


@dataclass(frozen=True)
class Boxes:
    """Oriented 3-D boxes standing on the ground (vehicles, pedestrians, obstacles, light heads, signs).

    centers: (K, 3) float32 world xyz of the box centre (z = height of the centre above ground).
    sizes:   (K, 3) float32 length (along heading), width, height in metres.
    yaws:    (K,) float32 heading in radians (world frame).
    colors:  (K, 3) float32 RGB in [0, 1].
    semantic:(K,) uint8 `Semantic` class.
    """

    centers: np.ndarray
    sizes: np.ndarray
    yaws: np.ndarray
    colors: np.ndarray
    semantic: np.ndarray

    def __post_init__(self) -> None:
        k = self.centers.shape[0]
        for name, arr, shape in (
            ("centers", self.centers, (k, 3)),
            ("sizes", self.sizes, (k, 3)),
            ("yaws", self.yaws, (k,)),
            ("colors", self.colors, (k, 3)),
            ("semantic", self.semantic, (k,)),
        ):
            if arr.shape != shape:
                raise ValueError(f"Boxes.{name} must have shape {shape}, got {arr.shape}")

    def __len__(self) -> int:
        return int(self.centers.shape[0])

    @staticmethod
    def empty() -> "Boxes":
        z3 = np.zeros((0, 3), np.float32)
        return Boxes(z3, z3.copy(), np.zeros((0,), np.float32), z3.copy(), np.zeros((0,), np.uint8))


@dataclass(frozen=True)
class EgoPose:
    """Pose of the ego vehicle in the world frame (the rig is mounted relative to it)."""

    x: float
    y: float
    yaw: float
