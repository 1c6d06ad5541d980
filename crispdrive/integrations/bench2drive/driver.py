"""The Bench2Drive leaderboard agent's logic, as a plain class that runs without CARLA's server or the leaderboard.

`Bench2DriveDriver` wraps crispdrive's camera-only `PolicyAgent` (crispdrive.policy.agent; loaded from a run
directory as `crispdrive evaluate --agent RUN` loads it) and speaks the leaderboard's interface:

- `sensors()`: Bench2Drive's six cameras (rig.sensor_suite) at the size whose resize reproduces the projection the
  world model was trained on (rig.camera_size), IMU, GNSS and speedometer. Construction refuses a run whose
  trained camera geometry differs from these sensors (rig.check_geometry).
- `set_global_plan(gps_route, world_route)`: the route; the geo-reference is fitted from the two (geo.py).
- `run_step(input_data, timestamp)`: `input_data` is the leaderboard's `{id: (frame, data)}`: cameras uint8
  (H, W, 4) BGRA, GPS float64 [lat, lon, alt], IMU [acc x, y, z, gyro x, y, z, compass], SPEED {'speed': v}.
  Cameras: BGRA -> RGB (optionally a JPEG round trip at `jpeg_quality`, as Bench2Drive's data was stored), resized
  to the model's S x S by area averaging — the importer's resize (crispdrive.data.bench2drive.resize_rgb;
  `bgra_resized_to_rgb` gives the same pixels without copying the full frame). Ego pose:
  GNSS -> world metres; heading = compass - 90° (CARLA's compass is 0 at north, clockwise; yaw 0 is +x). A NaN
  compass (CARLA emits them) is replaced by the last finite one, or before any by the route's first direction.
  Target point and command: geo.RoutePlanner, in the ego frame (x forward, y right) as crispdrive's agents get it.
- Rates: CARLA ticks at 20 Hz and calls `run_step` every tick; the policy and its world-model filters run at the
  control rate of the model's training data (10 Hz). The driver acts on the first tick and then whenever a control
  period (1 / control_hz of simulated time, from `timestamp`) has passed since its last action, and returns the
  held control in between — at 20 Hz: act on every other tick, hold one. The world-model filters step at their
  own 2 Hz inside the policy agent (one filter per phase; crispdrive.policy.agent).
- Control: (steer, throttle_brake) in [-1, 1] -> carla.VehicleControl by crispdrive.data.bench2drive.action_to_carla
  (the importer's inverse mapping), steer scaled by the hero's wheel max steer angle.
- `record_metric(info)`: the hero's `get_metric_info()` per tick, written to SAVE_PATH/<save_name>/metric_info.json
  (what Bench2Drive's tools/efficiency_smoothness_benchmark.py reads), every `flush_every` ticks and on `destroy`.

The agent config (`AgentConfig.from_file`) is a JSON file; Bench2Drive appends '+<save_name>' to its path, once
more for every route (`split_conf_path`).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from ...data.bench2drive import (CARLA_MAX_STEER_DEG, action_to_carla, bgra_resized_to_rgb, jpeg_roundtrip,
                                 resize_rgb)
from ...core.agent import CameraObservation
from ...sim.labels import to_ego_frame
from .geo import DEFAULT_LAT_REF, DEFAULT_LON_REF, GeoReference, RoutePlanner, fit_geo_reference
from .rig import camera_size, check_geometry, sensor_suite, trained_geometry

WORLD_HZ = 20.0  # Bench2Drive's synchronous world


@dataclass(frozen=True)
class AgentConfig:
    """The agent config file's fields (JSON). `run` is resolved against the file's directory."""

    run: str
    style: float = 0.5  # s in [0, 1]: 0 conservative, 1 aggressive
    stage: str = "newest"  # newest | ppo | grpo
    device: str = "cpu"
    camera_width: int = 1600  # frame width; the height follows the trained aspect (rig.camera_size)
    jpeg_quality: int | None = None  # 20 reproduces Bench2Drive's stored frames (models trained on imported clips)
    lat_ref: float = DEFAULT_LAT_REF  # used only when the route gives no world coordinates to fit it from
    lon_ref: float = DEFAULT_LON_REF
    max_steer_deg: float = CARLA_MAX_STEER_DEG  # the hero's wheel max steer angle (read from the hero when known)
    flush_every: int = 20  # ticks between writes of metric_info.json

    def __post_init__(self) -> None:
        from ...core.style import check_style

        if not isinstance(self.run, str) or not self.run:
            raise ValueError(f"agent config: run={self.run!r} must name a run directory")
        object.__setattr__(self, "style", check_style(self.style))
        if self.stage not in ("newest", "ppo", "grpo"):
            raise ValueError(f"agent config: stage={self.stage!r}; allowed: newest, ppo, grpo")
        if self.device != "cpu":
            raise ValueError(f"agent config: device={self.device!r}; the camera-only policy agent runs on cpu (about "
                             "7 ms per control step on one core, BENCHMARKS.md)")
        if not isinstance(self.camera_width, int) or self.camera_width < 2 or self.camera_width % 2:
            raise ValueError(f"agent config: camera_width={self.camera_width!r} must be an even integer >= 2")
        if self.jpeg_quality is not None and not (isinstance(self.jpeg_quality, int) and 1 <= self.jpeg_quality <= 95):
            raise ValueError(f"agent config: jpeg_quality={self.jpeg_quality!r} must be null or an integer in [1, 95]")
        if not (isinstance(self.max_steer_deg, (int, float)) and 0 < self.max_steer_deg < 90):
            raise ValueError(f"agent config: max_steer_deg={self.max_steer_deg!r} must be in (0, 90) degrees")
        if not (isinstance(self.flush_every, int) and self.flush_every >= 1):
            raise ValueError(f"agent config: flush_every={self.flush_every!r} must be an integer >= 1")

    @staticmethod
    def from_file(path: str | Path) -> "AgentConfig":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"agent config {path}: no such file (a JSON object with at least 'run')")
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"agent config {path}: not valid JSON ({e})") from None
        if not isinstance(d, dict):
            raise ValueError(f"agent config {path}: expected a JSON object, got {type(d).__name__}")
        known = {f.name for f in fields(AgentConfig)}
        extra = sorted(set(d) - known)
        if extra:
            raise ValueError(f"agent config {path}: unknown keys {extra}; allowed: {sorted(known)}")
        if "run" in d and isinstance(d["run"], str) and not Path(d["run"]).is_absolute():
            d["run"] = str((path.parent / d["run"]).resolve())
        return AgentConfig(**d)


def split_conf_path(path_to_conf_file: str) -> tuple[str, str | None]:
    """(config path, save_name). Bench2Drive's evaluator appends '+<save_name>' to the --agent-config string before
    each route's setup, and keeps the appended string, so route k passes 'CONFIG+NAME1+...+NAMEk': the config is
    the longest '+'-joined prefix that is a file (else the part before the first '+'), the save name the last part.
    The upstream leaderboard passes the path alone (save_name None)."""
    s = str(path_to_conf_file)
    parts = s.split("+")
    for i in range(len(parts), 0, -1):
        conf = "+".join(parts[:i])
        if Path(conf).is_file():
            return conf, (parts[-1] or None) if i < len(parts) else None
    return parts[0], (parts[-1] or None) if len(parts) > 1 else None


class Bench2DriveDriver:
    def __init__(self, config: AgentConfig, save_name: str | None = None, metric_dir: str | Path | None = None):
        from ...policy.agent import PolicyAgent

        self.config = config
        run = Path(config.run)
        if not run.is_dir():
            raise FileNotFoundError(f"agent config: run {run}: no such run directory")
        self.geometry = trained_geometry(run)
        self.policy = PolicyAgent(run, config.stage)
        self.policy.setup(config.style)
        self.policy.reset(save_name or "bench2drive", 0)
        self.control_hz = float(self.policy.model.control_hz)
        self.width, self.height = camera_size(self.geometry, config.camera_width)
        self._sensors = sensor_suite(self.width, self.height)
        check_geometry(self.geometry, self._sensors)
        self.camera_ids = self.geometry.names
        self.max_steer_deg = float(config.max_steer_deg)
        self.geo = GeoReference(config.lat_ref, config.lon_ref)
        self.planner: RoutePlanner | None = None
        self._route_yaw = 0.0
        self._compass: float | None = None
        self._last_act_t: float | None = None
        self._held = None
        self.steps = 0  # run_step calls
        self.acted = 0  # policy steps
        self.save_name = save_name
        base = metric_dir if metric_dir is not None else os.environ.get("SAVE_PATH")
        self.metric_path = Path(base) / save_name / "metric_info.json" if base and save_name else None
        self.metrics: dict[str, Any] = {}

    # ------------------------------------------------------------------------------------------ leaderboard API
    def sensors(self) -> list[dict]:
        return [dict(s) for s in self._sensors]

    def set_global_plan(self, gps_route: list, world_route: list | None = None) -> None:
        """`gps_route`: [({'lat', 'lon', 'z'}, RoadOption)]; `world_route`: [(carla.Transform, RoadOption)] or None."""
        if not gps_route:
            raise ValueError("set_global_plan: the GPS route is empty")
        latlon = np.array([[float(g["lat"]), float(g["lon"])] for g, _ in gps_route])
        options = [o for _, o in gps_route]
        if world_route:
            xy = np.array([[float(t.location.x), float(t.location.y)] for t, _ in world_route])
            if len(xy) == len(latlon):
                fitted = fit_geo_reference(latlon, xy)
                if fitted is not None:
                    self.geo = fitted
        pts = self.geo.to_xy(latlon[:, 0], latlon[:, 1])
        self.planner = RoutePlanner(pts, options, lookahead=self.geometry.target_point_distance)
        if len(pts) > 1:
            d = pts[1] - pts[0]
            self._route_yaw = math.atan2(d[1], d[0])

    def run_step(self, input_data: dict, timestamp: float, metric_info: dict | None = None):
        """carla.VehicleControl for this tick (a new action at the control rate, the held one in between)."""
        import carla

        if self.planner is None:
            raise RuntimeError("run_step before set_global_plan: the agent needs the route")
        if metric_info is not None:
            self.record_metric(metric_info)
        self.steps += 1
        t = float(timestamp)
        period = 1.0 / self.control_hz
        if self._held is None or self._last_act_t is None or t - self._last_act_t >= period - 1e-3:
            obs = self.observation(input_data, t)
            action = self.policy.act(obs)
            self._held = action_to_carla(action, self.max_steer_deg)
            self._last_act_t = t
            self.acted += 1
        steer, throttle, brake = self._held
        return carla.VehicleControl(throttle=float(throttle), steer=float(steer), brake=float(brake))

    def destroy(self) -> None:
        self.flush_metrics()
        self.policy.close()

    # ---------------------------------------------------------------------------------------------- internals
    def observation(self, input_data: dict, timestamp: float) -> CameraObservation:
        images = np.stack([self._camera(input_data, cid) for cid in self.camera_ids])
        gps = np.asarray(self._reading(input_data, "GPS"), np.float64).reshape(-1)
        imu = np.asarray(self._reading(input_data, "IMU"), np.float64).reshape(-1)
        if gps.size < 2 or imu.size < 7:
            raise ValueError(f"input_data: GPS must hold [lat, lon, alt] and IMU 7 values, got {gps.size} and "
                             f"{imu.size}")
        ego = self.geo.to_xy(gps[0], gps[1])
        yaw = self._heading(float(imu[6]))
        speed = self._reading(input_data, "SPEED")
        v = speed.get("speed") if isinstance(speed, dict) else None
        v = float(v) if v is not None and math.isfinite(float(v)) else 0.0  # the speedometer may give None
        target_xy, command = self.planner.step(ego)
        target = to_ego_frame(target_xy[None], ego, yaw)[0].astype(np.float32)
        return CameraObservation(images=images, extrinsics=self.geometry.extrinsics.astype(np.float32),
                                 intrinsics=self.geometry.intrinsics.astype(np.float32), speed=v, command=command,
                                 target_point=target, timestamp=timestamp)

    def _reading(self, input_data: dict, sid: str):
        if sid not in input_data:
            raise ValueError(f"input_data has no sensor {sid!r} (it holds {sorted(input_data)})")
        return input_data[sid][1]

    def _camera(self, input_data: dict, cid: str) -> np.ndarray:
        img = np.asarray(self._reading(input_data, cid))
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 4 or img.shape[:2] != (self.height, self.width):
            raise ValueError(f"camera {cid!r}: expected uint8 BGRA ({self.height}, {self.width}, 4) as sensors() asks, "
                             f"got {img.dtype} {img.shape}")
        if self.config.jpeg_quality is None:
            return bgra_resized_to_rgb(img, self.geometry.image_hw)
        return resize_rgb(jpeg_roundtrip(img[:, :, 2::-1], self.config.jpeg_quality), self.geometry.image_hw)

    def _heading(self, compass: float) -> float:
        """Yaw (rad, CARLA's: 0 = +x, towards +y) from the compass; NaN -> the last finite compass or the route."""
        if math.isfinite(compass):
            self._compass = compass
        if self._compass is None:
            return self._route_yaw
        return self._compass - math.pi / 2.0

    def record_metric(self, info: dict) -> None:
        self.metrics[str(self.steps)] = info
        if self.metric_path is not None and len(self.metrics) % self.config.flush_every == 0:
            self.flush_metrics()

    def flush_metrics(self) -> None:
        if self.metric_path is None or not self.metrics:
            return
        from ...utils.atomic import atomic_write_text

        self.metric_path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.metric_path, json.dumps(self.metrics, indent=1))
