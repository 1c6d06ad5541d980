"""Camera rig specification: where the ego's cameras are mounted and how they project.

Frames
------
* **Ego frame** (CARLA / highway-env convention, left-handed): x forward, y to the RIGHT, z up, origin at the
  ego's reference point on the ground. Yaw is measured from +x towards +y, so a *positive* yaw turns the camera to
  the right; pitch is positive when the camera looks up.
* **Camera frame** (OpenCV convention): x to the right of the image, y down the image, z along the optical axis
  (forward, into the scene).

Matrices
--------
* ``CameraRig.extrinsics()`` returns, per camera, the 3x4 camera-to-ego transform ``[R | t]``:
  ``p_ego = R @ p_cam + t``. The columns of ``R`` are the camera's x (right), y (down) and z (forward) axes
  written in ego coordinates, and ``t`` is the mount position ``(x, y, z)``. Because the ego frame is left-handed
  and the camera frame right-handed, ``det(R) == -1``; ``R`` is still orthogonal, so the ego-to-camera transform
  is ``p_cam = R.T @ (p_ego - t)``.
* ``CameraRig.intrinsics()`` returns the pinhole matrix ``K`` with ``fx = fy = (W/2) / tan(fov/2)``,
  ``cx = W/2``, ``cy = H/2`` (``fov`` is horizontal). A camera-frame point projects to continuous pixel
  coordinates ``(u, v) = (fx*x/z + cx, fy*y/z + cy)``; pixel ``(row, col)`` covers ``[row, row+1) x [col, col+1)``,
  so the image centre ``(W/2, H/2)`` is the corner shared by the four middle pixels and row 0 is the top row.

The renderers (``render_gl``) use exactly these matrices, so a point projected with them lands on the pixel
where it is drawn.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import MISSING, asdict, dataclass, fields
from typing import Any

import numpy as np

MAX_CAMERAS = 8
MAX_MOUNT_RADIUS_M = 3.0
DEFAULT_MOUNT_HEIGHT_M = 1.60


def _is_int(v: Any) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_real(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


@dataclass(frozen=True)
class CameraSpec:
    """One camera's mount pose in the ego frame (x forward, y right, z up; yaw > 0 turns right, pitch > 0 looks up),
    horizontal field of view in degrees and image resolution in pixels."""

    name: str
    x: float
    y: float
    z: float
    yaw_deg: float
    fov_deg: float
    width: int
    height: int
    pitch_deg: float = 0.0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the camera and field if anything is out of range."""
        if not isinstance(self.name, str) or not self.name.strip():
            raise ValueError(f"camera name must be a non-empty string, got {self.name!r}")
        who = f"camera {self.name!r}"
        for f in ("x", "y", "z", "yaw_deg", "fov_deg", "pitch_deg"):
            v = getattr(self, f)
            if not _is_real(v) or not math.isfinite(float(v)):
                raise ValueError(f"{who}: {f}={v!r} must be a finite number")
        for f in ("width", "height"):
            v = getattr(self, f)
            if not _is_int(v) or v <= 0 or v % 2:
                raise ValueError(f"{who}: {f}={v!r} must be a positive even integer (e.g. 64 or 128)")
        if not 1.0 < self.fov_deg < 179.0:
            raise ValueError(
                f"{who}: fov_deg={self.fov_deg!r} must be strictly between 1 and 179 degrees (horizontal FOV)"
            )
        if not -89.0 <= self.pitch_deg <= 89.0:
            raise ValueError(f"{who}: pitch_deg={self.pitch_deg!r} must be within [-89, 89] degrees")
        r = math.hypot(self.x, self.y)
        if r > MAX_MOUNT_RADIUS_M:
            raise ValueError(
                f"{who}: mount position (x={self.x}, y={self.y}) is {r:.2f} m from the ego origin; "
                f"at most {MAX_MOUNT_RADIUS_M:g} m is allowed (sqrt(x^2 + y^2) <= {MAX_MOUNT_RADIUS_M:g})"
            )

    # -- geometry ---------------------------------------------------------------------------------------------
    def rotation(self) -> np.ndarray:
        """(3, 3) float64 camera-to-ego rotation; columns = camera right, down, forward axes in ego coordinates."""
        yaw, pitch = math.radians(self.yaw_deg), math.radians(self.pitch_deg)
        cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
        forward = (cy * cp, sy * cp, sp)
        right = (-sy, cy, 0.0)
        down = (cy * sp, sy * sp, -cp)
        return np.array([right, down, forward], dtype=np.float64).T

    def extrinsic(self) -> np.ndarray:
        """(3, 4) float64 camera-to-ego ``[R | t]``."""
        return np.concatenate([self.rotation(), np.array([[self.x], [self.y], [self.z]])], axis=1)

    def intrinsic(self) -> np.ndarray:
        """(3, 3) float64 pinhole matrix."""
        f = (self.width / 2.0) / math.tan(math.radians(self.fov_deg) / 2.0)
        return np.array([[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]])

    @property
    def vertical_fov_deg(self) -> float:
        f = (self.width / 2.0) / math.tan(math.radians(self.fov_deg) / 2.0)
        return math.degrees(2.0 * math.atan((self.height / 2.0) / f))


@dataclass(frozen=True)
class CameraRig:
    """An ordered set of 1..8 cameras sharing one resolution. Validated on construction."""

    cameras: tuple[CameraSpec, ...]

    def __post_init__(self) -> None:
        if isinstance(self.cameras, CameraSpec):
            raise ValueError("CameraRig.cameras must be a sequence of CameraSpec, got a single CameraSpec")
        try:
            cams = tuple(self.cameras)
        except TypeError:
            raise ValueError(
                f"CameraRig.cameras must be a sequence of CameraSpec, got {type(self.cameras).__name__}"
            ) from None
        object.__setattr__(self, "cameras", cams)
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` with a descriptive message if the rig is not usable."""
        n = len(self.cameras)
        if n < 1:
            raise ValueError("a camera rig needs at least 1 camera, got 0")
        if n > MAX_CAMERAS:
            raise ValueError(f"a camera rig may have at most {MAX_CAMERAS} cameras, got {n}")
        for i, cam in enumerate(self.cameras):
            if not isinstance(cam, CameraSpec):
                raise ValueError(f"CameraRig.cameras[{i}] must be a CameraSpec, got {type(cam).__name__}")
            cam.validate()
        seen: dict[str, int] = {}
        for i, cam in enumerate(self.cameras):
            if cam.name in seen:
                raise ValueError(
                    f"camera names must be unique: {cam.name!r} is used by cameras {seen[cam.name]} and {i}"
                )
            seen[cam.name] = i
        first = self.cameras[0]
        for cam in self.cameras[1:]:
            if (cam.width, cam.height) != (first.width, first.height):
                raise ValueError(
                    f"all cameras must share one resolution: camera {cam.name!r} is {cam.width}x{cam.height} "
                    f"but camera {first.name!r} is {first.width}x{first.height}"
                )

    # -- constructors ------------------------------------------------------------------------------------------
    @staticmethod
    def bench2drive(width: int = 64, height: int = 64) -> "CameraRig":
        """Bench2Drive's 6-camera rig (nuScenes-like layout), in its fixed order."""
        z = DEFAULT_MOUNT_HEIGHT_M
        layout = (
            ("CAM_FRONT", 0.80, 0.00, 0.0, 70.0),
            ("CAM_FRONT_LEFT", 0.27, -0.55, -55.0, 70.0),
            ("CAM_FRONT_RIGHT", 0.27, 0.55, 55.0, 70.0),
            ("CAM_BACK", -2.00, 0.00, 180.0, 110.0),
            ("CAM_BACK_LEFT", -0.32, -0.55, -110.0, 70.0),
            ("CAM_BACK_RIGHT", -0.32, 0.55, 110.0, 70.0),
        )
        return CameraRig(
            tuple(CameraSpec(nm, x, y, z, yaw, fov, width, height) for nm, x, y, yaw, fov in layout)
        )

    @staticmethod
    def from_count(n: int, width: int = 64, height: int = 64, radius_m: float = 1.0) -> "CameraRig":
        """``n`` cameras evenly spaced in yaw on a circle of ``radius_m`` around the roof centre, the first looking
        straight ahead, then going clockwise seen from above (to the right). The horizontal FOV is
        ``clip(360/n + 10, 60, 120)`` degrees: for n >= 4 neighbouring views overlap by 10 degrees, n = 3 gives
        exactly 360-degree coverage (120 is the cap), and n = 1, 2 use 120 degrees."""
        if not _is_int(n) or not 1 <= n <= MAX_CAMERAS:
            raise ValueError(f"from_count: n={n!r} must be an integer between 1 and {MAX_CAMERAS}")
        fov = float(np.clip(360.0 / n + 10.0, 60.0, 120.0))
        cams = []
        for i in range(n):
            yaw = 360.0 * i / n
            if yaw > 180.0:
                yaw -= 360.0
            if i == 0:
                name = "CAM_FRONT"
            elif abs(yaw) == 180.0:
                name = "CAM_BACK"
            elif yaw > 0:
                name = f"CAM_RIGHT_{round(yaw):03d}"
            else:
                name = f"CAM_LEFT_{round(-yaw):03d}"
            rad = math.radians(yaw)
            cams.append(
                CameraSpec(
                    name,
                    round(radius_m * math.cos(rad), 6),
                    round(radius_m * math.sin(rad), 6),
                    DEFAULT_MOUNT_HEIGHT_M,
                    yaw,
                    fov,
                    width,
                    height,
                )
            )
        return CameraRig(tuple(cams))

    # -- properties --------------------------------------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    @property
    def num_cameras(self) -> int:
        return len(self.cameras)

    @property
    def resolution(self) -> tuple[int, int]:
        """(height, width) in pixels, shared by all cameras (the order of image array axes)."""
        return (self.cameras[0].height, self.cameras[0].width)

    @property
    def width(self) -> int:
        return self.cameras[0].width

    @property
    def height(self) -> int:
        return self.cameras[0].height

    def __len__(self) -> int:
        return len(self.cameras)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no camera named {name!r}; the rig has {list(self.names)}") from None

    # -- matrices ----------------------------------------------------------------------------------------------
    def extrinsics(self) -> np.ndarray:
        """(N, 3, 4) float32 camera-to-ego ``[R | t]`` (see the module docstring)."""
        return np.stack([c.extrinsic() for c in self.cameras]).astype(np.float32)

    def intrinsics(self) -> np.ndarray:
        """(N, 3, 3) float32 pinhole matrices."""
        return np.stack([c.intrinsic() for c in self.cameras]).astype(np.float32)

    def project(self, points_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project ego-frame points into every camera.

        points_ego: (P, 3). Returns ``uv`` (N, P, 2) continuous pixel coordinates (column, row) and ``depth``
        (N, P) camera-frame z in metres; points with ``depth <= 0`` are behind the camera and their ``uv`` is
        meaningless (NaN/inf are avoided by clamping the divisor).
        """
        p = np.asarray(points_ego, dtype=np.float64).reshape(-1, 3)
        uv = np.empty((self.num_cameras, p.shape[0], 2))
        depth = np.empty((self.num_cameras, p.shape[0]))
        for i, cam in enumerate(self.cameras):
            r, t = cam.rotation(), np.array([cam.x, cam.y, cam.z])
            pc = (p - t) @ r  # == (R.T @ (p - t).T).T
            k = cam.intrinsic()
            z = pc[:, 2]
            zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
            uv[i, :, 0] = k[0, 0] * pc[:, 0] / zs + k[0, 2]
            uv[i, :, 1] = k[1, 1] * pc[:, 1] / zs + k[1, 2]
            depth[i] = z
        return uv, depth

    # -- serialisation -----------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-able description (plain str/float/int), e.g. for dataset metadata."""
        cams = []
        for c in self.cameras:
            d = asdict(c)
            for f in ("x", "y", "z", "yaw_deg", "fov_deg", "pitch_deg"):
                d[f] = float(d[f])
            d["width"], d["height"] = int(d["width"]), int(d["height"])
            cams.append(d)
        return {"version": 1, "cameras": cams}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "CameraRig":
        if not isinstance(d, dict) or "cameras" not in d:
            raise ValueError("CameraRig.from_dict expects a dict with a 'cameras' list (as written by to_dict)")
        known = {f.name for f in fields(CameraSpec)}
        required = [f.name for f in fields(CameraSpec) if f.default is MISSING]
        if not isinstance(d["cameras"], (list, tuple)):
            raise ValueError(f"CameraRig.from_dict: 'cameras' must be a list of cameras, got {type(d['cameras']).__name__}")
        cams = []
        for i, c in enumerate(d["cameras"]):
            if not isinstance(c, dict):
                raise ValueError(f"CameraRig.from_dict: camera {i} must be an object with the fields {required}")
            extra = set(c) - known
            if extra:
                raise ValueError(f"CameraRig.from_dict: camera {i} has unknown fields {sorted(extra)}")
            missing = [k for k in required if k not in c]
            if missing:
                raise ValueError(f"CameraRig.from_dict: camera {i} ({c.get('name', 'unnamed')!r}) lacks the fields "
                                 f"{missing}; each camera needs {required} (pitch_deg optional)")
            cams.append(CameraSpec(**c))
        return CameraRig(tuple(cams))
