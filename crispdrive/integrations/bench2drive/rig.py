"""The sensor suite the leaderboard mounts for the agent, its validation, and the check that it is the camera geometry
the trained model saw.

Sensors. Bench2Drive's six cameras (`CameraRig.bench2drive`: the poses and fields of view of its dataset) plus IMU,
GNSS and speedometer, as leaderboard sensor dicts (`type, id, x, y, z, roll, pitch, yaw`, cameras also `width,
height, fov`). `check_sensor_configuration` is our own reading of the leaderboard's documented rules (track SENSORS):
unique ids, allowed types at most so many times each, no OpenDRIVE map, every mount within 3 m of the vehicle origin
(`sqrt(x² + y² + z²)`, as the leaderboard measures; 100 m when SAVE_PATH is set, Bench2Drive's visualisation mode).

Geometry. The world model reads each camera's camera-to-ego extrinsics, and its VAE saw images of one projection.
`TrainedGeometry` is what the run's training episodes recorded (static `extrinsics`, `intrinsics`, meta
`camera_names`); `check_geometry` compares it with the geometry the sensors give after the agent's preprocessing
(a resize of each W x H frame to the model's S x S, which keeps the intrinsics normalised by the image size:
fx/W, fy/H, cx/W, cy/H). A model trained on the simulator's square 70° cameras therefore needs square frames of
the same horizontal fields of view (`sensor_suite(width=w, height=w)`); one trained on imported Bench2Drive
clips (1600 x 900, resized to S x S by `crispdrive import-bench2drive`) needs Bench2Drive's 1600 x 900.
`camera_size` picks the size from the trained aspect. Any other difference (camera names or order, a pose, a field
of view) is refused with an error naming the camera and the quantity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...sim.cameras import CameraRig, CameraSpec

IMU_GNSS_MOUNT = (-1.4, 0.0, 0.0)  # Bench2Drive's IMU / GNSS mount (x, y, z), metres
SENSOR_LIMITS = {"sensor.camera.rgb": 8, "sensor.lidar.ray_cast": 2, "sensor.other.radar": 4, "sensor.other.gnss": 1,
                 "sensor.other.imu": 1, "sensor.opendrive_map": 1, "sensor.speedometer": 1}
MAX_MOUNT_RADIUS_M = 3.0
MAX_MOUNT_RADIUS_SAVE_PATH_M = 100.0  # Bench2Drive allows this when SAVE_PATH is set (its visualisation cameras)
B2D_WIDTH, B2D_HEIGHT = 1600, 900
GEOMETRY_ATOL_M = 1e-3  # extrinsics: metres (translation) and unitless (rotation entries)
INTRINSICS_RTOL = 2e-3  # normalised intrinsics (fx/W ...): relative


class SensorConfigurationError(ValueError):
    """A sensor list the leaderboard would refuse; the message names the sensor and the rule."""


def _b2d_rig() -> CameraRig:
    return CameraRig.bench2drive(B2D_WIDTH, B2D_HEIGHT)


def sensor_suite(width: int = B2D_WIDTH, height: int = B2D_HEIGHT) -> list[dict]:
    """Bench2Drive's six cameras at `width` x `height`, then IMU, GNSS and speedometer (leaderboard sensor dicts)."""
    for name, v in (("width", width), ("height", height)):
        if not isinstance(v, int) or isinstance(v, bool) or v < 2 or v % 2:
            raise ValueError(f"camera {name}={v!r} must be an even integer >= 2 (pixels)")
    out = []
    for c in _b2d_rig().cameras:
        out.append({"type": "sensor.camera.rgb", "id": c.name, "x": c.x, "y": c.y, "z": c.z, "roll": 0.0,
                    "pitch": c.pitch_deg, "yaw": c.yaw_deg, "width": width, "height": height, "fov": c.fov_deg})
    x, y, z = IMU_GNSS_MOUNT
    out.append({"type": "sensor.other.imu", "id": "IMU", "x": x, "y": y, "z": z, "roll": 0.0, "pitch": 0.0,
                "yaw": 0.0, "sensor_tick": 0.05})
    out.append({"type": "sensor.other.gnss", "id": "GPS", "x": x, "y": y, "z": z, "roll": 0.0, "pitch": 0.0,
                "yaw": 0.0, "sensor_tick": 0.01})
    out.append({"type": "sensor.speedometer", "id": "SPEED", "reading_frequency": 20})
    return out


def check_sensor_configuration(sensors: list[dict], save_path_set: bool = False) -> None:
    """Our check of the leaderboard's rules for track SENSORS; SensorConfigurationError naming the sensor."""
    if not isinstance(sensors, (list, tuple)) or not sensors:
        raise SensorConfigurationError(f"sensors must be a non-empty list of dicts, got {sensors!r}")
    seen: set[str] = set()
    counts: dict[str, int] = {}
    limit_r = MAX_MOUNT_RADIUS_SAVE_PATH_M if save_path_set else MAX_MOUNT_RADIUS_M
    for i, s in enumerate(sensors):
        if not isinstance(s, dict) or "type" not in s or "id" not in s:
            raise SensorConfigurationError(f"sensors[{i}] must be a dict with 'type' and 'id', got {s!r}")
        sid, typ = s["id"], s["type"]
        if sid in seen:
            raise SensorConfigurationError(f"sensor id {sid!r} is used twice (ids must be unique)")
        seen.add(sid)
        if typ.startswith("sensor.opendrive_map"):
            raise SensorConfigurationError(f"sensor {sid!r}: 'sensor.opendrive_map' is not allowed on track SENSORS")
        if typ not in SENSOR_LIMITS:
            raise SensorConfigurationError(f"sensor {sid!r} has type {typ!r}; allowed: {', '.join(SENSOR_LIMITS)}")
        if all(k in s for k in ("x", "y", "z")):
            r = math.sqrt(float(s["x"]) ** 2 + float(s["y"]) ** 2 + float(s["z"]) ** 2)
            if not r <= limit_r:
                raise SensorConfigurationError(f"sensor {sid!r} is mounted {r:.2f} m from the vehicle origin; at "
                                               f"most {limit_r:g} m is allowed (sqrt(x^2 + y^2 + z^2))")
        if typ == "sensor.camera.rgb":
            for k in ("width", "height", "fov"):
                v = s.get(k)
                if not isinstance(v, (int, float)) or isinstance(v, bool) or not v > 0:
                    raise SensorConfigurationError(f"camera {sid!r}: {k}={v!r} must be a positive number")
        counts[typ] = counts.get(typ, 0) + 1
        if counts[typ] > SENSOR_LIMITS[typ]:
            raise SensorConfigurationError(f"too many {typ}: at most {SENSOR_LIMITS[typ]} are allowed "
                                           f"(sensor {sid!r} is number {counts[typ]})")


# ------------------------------------------------------------------------------------------------------ geometry
@dataclass(frozen=True)
class TrainedGeometry:
    """The camera geometry a run's world model was trained on (from its training episodes)."""

    names: tuple[str, ...]
    extrinsics: np.ndarray  # (N, 3, 4) camera-to-ego, OpenCV camera axes (crispdrive.sim.cameras)
    intrinsics: np.ndarray  # (N, 3, 3) at the recorded image size
    image_hw: tuple[int, int]  # the recorded (H, W)
    source: str  # the episode file it was read from
    target_point_distance: float = 15.0  # metres along the route to the target point the model was given

    @property
    def normalised_intrinsics(self) -> np.ndarray:
        h, w = self.image_hw
        return np.asarray(self.intrinsics, np.float64) / np.array([[w], [h], [1.0]])


def trained_geometry(run_dir: str | Path) -> TrainedGeometry:
    """The geometry recorded by the first training episode of RUN's world model (the latent cache of the latent
    path, the dataset the checkpoint names on the pixel path)."""
    from ...data.format import scan_episodes
    from ...world_model.checkpoint import _newest_checkpoint

    wm = Path(run_dir) / "world_model"
    candidates = [wm / "latents"]
    try:
        data = _newest_checkpoint(wm)[1].get("data_dir")
        if data:
            candidates.append(Path(data))
    except (ValueError, FileNotFoundError):
        pass
    for d in candidates:
        recs = scan_episodes(d) if d.is_dir() else []
        if recs:
            return geometry_of_episode(recs[0].path)
    raise ValueError(f"run {run_dir}: no training episodes found in {', '.join(map(str, candidates))} to read the "
                     "camera geometry the world model was trained on (train it with crispdrive train-world-model)")


def geometry_of_episode(path: str | Path) -> TrainedGeometry:
    from ...data.format import read_header, read_static

    header = read_header(path)
    static = read_static(path, ["extrinsics", "intrinsics"])
    ext, k = np.asarray(static["extrinsics"], np.float64), np.asarray(static["intrinsics"], np.float64)
    names = tuple(header.meta.get("camera_names") or ())
    if len(names) != ext.shape[0]:
        raise ValueError(f"{path}: camera_names {list(names)} do not match its {ext.shape[0]} extrinsics")
    w, h = (int(round(2 * float(k[0, 0, 2]))), int(round(2 * float(k[0, 1, 2]))))  # principal point at the centre
    sim = header.meta.get("sim_config") or {}
    return TrainedGeometry(names, ext, k, (h, w), str(path), float(sim.get("target_point_distance", 15.0)))


def sensor_geometry(sensors: list[dict]) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """(names, extrinsics (N, 3, 4), normalised intrinsics (N, 3, 3)) of the cameras of a sensor list, in order."""
    names, ext, kn = [], [], []
    for s in sensors:
        if s.get("type") != "sensor.camera.rgb":
            continue
        if abs(float(s.get("roll", 0.0))) > 1e-9:
            raise ValueError(f"camera {s['id']!r}: roll={s['roll']} is not supported (the rig model has none)")
        spec = CameraSpec(s["id"], float(s["x"]), float(s["y"]), float(s["z"]), float(s["yaw"]), float(s["fov"]),
                          int(s["width"]), int(s["height"]), float(s.get("pitch", 0.0)))
        names.append(spec.name)
        ext.append(spec.extrinsic())
        kn.append(spec.intrinsic() / np.array([[spec.width], [spec.height], [1.0]]))
    return tuple(names), np.stack(ext), np.stack(kn)


def check_geometry(trained: TrainedGeometry, sensors: list[dict]) -> None:
    """Refuse sensors whose cameras (after the resize to the model's S x S) differ from the trained geometry."""
    names, ext, kn = sensor_geometry(sensors)
    where = f"the world model was trained on the cameras of {trained.source}"
    if names != trained.names:
        raise ValueError(f"camera rig mismatch: the sensors give cameras {list(names)} but {where}: "
                         f"{list(trained.names)} (same names in the same order are required)")
    tk = trained.normalised_intrinsics
    labels = ("fx/W", "fy/H", "cx/W", "cy/H")
    for i, name in enumerate(names):
        d = np.abs(ext[i] - trained.extrinsics[i])
        if d.max() > GEOMETRY_ATOL_M:
            r, c = np.unravel_index(int(d.argmax()), d.shape)
            part = "translation" if c == 3 else "rotation"
            raise ValueError(f"camera rig mismatch: camera {name!r} extrinsic {part} entry [{r}, {c}] is "
                             f"{ext[i][r, c]:.4f} from the sensors but {trained.extrinsics[i][r, c]:.4f} in {where} "
                             f"(sensor pose x, y, z, yaw, pitch must match the training rig)")
        got = np.array([kn[i][0, 0], kn[i][1, 1], kn[i][0, 2], kn[i][1, 2]])
        want = np.array([tk[i][0, 0], tk[i][1, 1], tk[i][0, 2], tk[i][1, 2]])
        bad = np.abs(got - want) > INTRINSICS_RTOL * np.abs(want)
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            raise ValueError(f"camera rig mismatch: camera {name!r} normalised intrinsic {labels[j]} is {got[j]:.4f} "
                             f"from the sensors but {want[j]:.4f} in {where} (a different field of view or aspect "
                             f"ratio; camera_size() gives the frame size that matches)")


def camera_size(trained: TrainedGeometry, width: int = B2D_WIDTH) -> tuple[int, int]:
    """(width, height) of the camera frames whose resize to S x S reproduces the trained projection: `width` wide
    and as tall as the trained aspect ratio W/H = (fy/H) / (fx/W) asks (Bench2Drive-trained: 1600 x 900; trained
    on the simulator's square cameras: 1600 x 1600)."""
    k = trained.normalised_intrinsics[0]
    aspect = float(k[1, 1] / k[0, 0])
    height = int(round(width / aspect / 2.0)) * 2
    return int(width), max(height, 2)
