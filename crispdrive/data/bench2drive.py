"""Bench2Drive-base clips -> crispdrive episodes (`crispdrive import-bench2drive SRC --out DIR`).

Input layout (Bench2Drive's dataset, one directory per clip, extracted from its tar.gz)::

    <Scenario>_<Town>_Route<N>_Weather<M>/
      anno/00000.json.gz ...        one annotation per frame (10 Hz), 5-digit frame numbers from 00000, no gaps
      camera/rgb_front/00000.jpg    and rgb_front_left, rgb_front_right, rgb_back, rgb_back_left, rgb_back_right

      camera/semantic_front/00000.png ...   with --semantic: CARLA's semantic tag per pixel (the open-loop metrics'
                                            ground truth), one per camera and frame

SRC is one clip or a directory of clips. Other files (depth, instance, lidar, radar, expert_assessment) are not read.
Each problem is a `Bench2DriveFormatError` naming the file and what was expected.

What an episode gets, per frame t (crispdrive's keys, crispdrive.data.recorder):

- `images` (6, S, S, 3): the six RGB cameras in crispdrive's rig order (CAM_FRONT, CAM_FRONT_LEFT, CAM_FRONT_RIGHT,
  CAM_BACK, CAM_BACK_LEFT, CAM_BACK_RIGHT), each 1600 x 900 frame area-resized to S x S (`resize_rgb`; the
  leaderboard agent resizes the same way). static `extrinsics` from the annotations' `cam2ego` (CARLA's camera
  axes x forward, y right, z up turned into crispdrive's OpenCV camera axes), `intrinsics` the annotated K scaled to
  S x S (fx·S/W, fy·S/H: the resize is anisotropic, and the agent checks the same projection).
- Frames: CARLA's world is left-handed (x east, y south, yaw from +x towards +y), which is crispdrive's own world
  convention (crispdrive.sim.cameras: x forward, y right in the ego frame): positions and yaws are used as they
  are, with no flip. The ego heading is `theta - pi/2` (theta is the IMU compass: 0 at north, clockwise); a NaN theta
  is taken from the motion between neighbouring frames where the car moves (> 0.2 m), else from the nearest finite
  theta, else the route's first direction.
- `action` = (steer, throttle_brake) in [-1, 1] from the recorded control (`carla_to_action`), `expert_action` the
  same (the data's driver is Bench2Drive's expert), `prev_action` a_{t-1}, `speed`, `command` (command_near as a
  RoadOption, VOID -> LANEFOLLOW, minus 1), `target_point` 15 m ahead along the route in the ego frame.
- The route: the ego's start, then the distinct `command_near` waypoints in order, densified (RoutePlanner).
  Reward raw quantities from it: `n_pass` (5-m checkpoints of progress newly passed), `d_perp` (distance to the
  route), `v_parallel` / `v_perp` (velocity along / across the route), `dest_reached` (on the last frame, within
  5 m of the route's end), `collision` / `collision_speed` (the ego's footprint starts to overlap a vehicle's or
  walker's); `rt_<term>` the six terms for the default weights and `reward` their sum (0 at t = 0).
- `agents` / `agents_mask`: the 32 nearest vehicles and walkers (AGENT_FEATURES; velocity from each id's motion
  between frames — Bench2Drive's walker speeds are always 0 — else speed along its heading), `rel_dist` /
  `rel_ttc` and the BEV grids `rel_grid_dist` / `rel_grid_ttc` from crispdrive.sim.labels, `ego` (EGO_FEATURES;
  acceleration and yaw rate from differences), `route_completion`.

Meta: `scenario` (the clip's scenario type), `seed` = 100 * route + weather (one file per clip: a rerun skips the
clips already imported), `clip`, `town`, `route`, `weather`, `source: "bench2drive"`, `sim_config` (control rate
10 Hz, 6 cameras of S x S), `camera_names`, the column names. With `semantic=True` also `semantic` (6, S, S): the
CARLA tags (0.9.14+ numbering, Bench2Drive's 0.9.15) mapped onto crispdrive's classes (`CARLA_TAGS`: road, road
line -> lane marking, vehicles, walkers and riders, lights, signs, static / dynamic props -> obstacle, all else
background), resized nearest-neighbour.

Why one module of this length: it holds one external dataset layout — reading, validating and converting it — and
its checks and error messages must agree with the layout written above.
"""

from __future__ import annotations

import gzip
import io
import json
import math
import re
from pathlib import Path

import numpy as np

from ..core.reward import RewardWeights
from ..sim.config import RelevanceConfig, SimConfig
from ..sim.env import AGENT_FEATURES, EGO_FEATURES
from ..sim.labels import rasterize, relevance_labels, to_ego_frame
from ..core.reward import RAW_NAMES, TERM_NAMES, reward_terms
from ..sim.scene import Semantic
from .format import Episode, find_episode, open_dataset, update_dataset_info, write_episode

CAMERAS = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
CAMERA_DIRS = {c: "rgb_" + c[len("CAM_"):].lower() for c in CAMERAS}
CLIP_RE = re.compile(r"^(?P<scenario>[A-Za-z0-9]+)_(?P<town>Town\w+?)_Route(?P<route>\d+)_Weather(?P<weather>\d+)$")
FRAME_RE = re.compile(r"^(\d{5})\.json\.gz$")
CONTROL_HZ = 10.0
CARLA_MAX_STEER_DEG = 70.0  # CARLA's default wheel max_steer_angle (the agent reads the hero's own when it can)
SIM_MAX_STEER_RAD = SimConfig().max_steer  # crispdrive's |steer| = 1
EMERGENCY_TYPES = ("police", "ambulance", "firetruck")
ANNO_KEYS = ("x", "y", "theta", "speed", "throttle", "steer", "brake", "command_near", "x_command_near",
             "y_command_near", "bounding_boxes", "sensors")
# OpenCV camera axes (right, down, forward) written in CARLA's camera axes (x forward, y right, z up)
_CV_IN_CARLA = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
LANEFOLLOW = 4
# CARLA 0.9.14+ semantic tags (Bench2Drive's semantic_<cam>/%05d.png hold one per pixel) -> crispdrive's Semantic
CARLA_TAGS = {1: Semantic.ROAD, 24: Semantic.LANE_MARKING, 7: Semantic.TRAFFIC_LIGHT, 8: Semantic.TRAFFIC_SIGN,
              12: Semantic.PEDESTRIAN, 13: Semantic.PEDESTRIAN, 14: Semantic.VEHICLE, 15: Semantic.VEHICLE,
              16: Semantic.VEHICLE, 17: Semantic.VEHICLE, 18: Semantic.VEHICLE, 19: Semantic.VEHICLE,
              20: Semantic.OBSTACLE, 21: Semantic.OBSTACLE}
_TAG_LUT = np.zeros(256, np.uint8)
for _tag, _cls in CARLA_TAGS.items():
    _TAG_LUT[_tag] = int(_cls)


class Bench2DriveFormatError(ValueError):
    """The input is not in Bench2Drive's layout; the message names the file."""


# ------------------------------------------------------------------------------------------------ shared helpers
def carla_to_action(steer: float, throttle: float, brake: float,
                    max_steer_deg: float = CARLA_MAX_STEER_DEG) -> np.ndarray:
    """crispdrive's (steer, throttle_brake) in [-1, 1] of a CARLA control: the wheel angle steer·max_steer_deg over
    crispdrive's max steer (SimConfig.max_steer), and throttle - brake."""
    s = float(steer) * math.radians(max_steer_deg) / SIM_MAX_STEER_RAD
    return np.clip(np.array([s, float(throttle) - float(brake)]), -1.0, 1.0).astype(np.float32)


def action_to_carla(action, max_steer_deg: float = CARLA_MAX_STEER_DEG) -> tuple[float, float, float]:
    """(steer, throttle, brake) of crispdrive's action: the inverse of `carla_to_action`."""
    a = np.clip(np.asarray(action, np.float64).reshape(-1)[:2], -1.0, 1.0)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action {action!r} is not finite")
    steer = float(np.clip(a[0] * SIM_MAX_STEER_RAD / math.radians(max_steer_deg), -1.0, 1.0))
    return steer, float(max(a[1], 0.0)), float(max(-a[1], 0.0))


def resize_rgb(rgb: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 -> (h, w, 3) uint8 by area averaging (PIL's BOX filter)."""
    from PIL import Image

    h, w = int(hw[0]), int(hw[1])
    rgb = np.ascontiguousarray(rgb)
    if rgb.shape[:2] == (h, w):
        return rgb.copy()
    return np.asarray(Image.fromarray(rgb).resize((w, h), Image.BOX), np.uint8)


def bgra_resized_to_rgb(bgra: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """A CARLA camera frame (H, W, 4) uint8 BGRA -> (h, w, 3) RGB, area-resized: the same pixels as
    `resize_rgb(bgra[:, :, 2::-1], hw)`, resizing the 4-channel frame as PIL's RGBX (no alpha weighting) before the
    channel swap, so the full-size frame is never copied (faster at 1600 x 900: benchmarks/bench_bench2drive.py)."""
    from PIL import Image

    h, w = int(hw[0]), int(hw[1])
    bgra = np.ascontiguousarray(bgra)
    im = Image.frombuffer("RGBX", (bgra.shape[1], bgra.shape[0]), bgra, "raw", "RGBX", 0, 1)
    if (bgra.shape[0], bgra.shape[1]) != (h, w):
        im = im.resize((w, h), Image.BOX)
    return np.ascontiguousarray(np.asarray(im, np.uint8)[:, :, 2::-1])


def jpeg_roundtrip(rgb: np.ndarray, quality: int) -> np.ndarray:
    """The frame after JPEG encoding at `quality` and decoding (Bench2Drive stores its frames at quality 20)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb)).save(buf, format="JPEG", quality=int(quality))
    return np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"), np.uint8)


def road_option_to_command(option) -> int:
    """crispdrive's command (0..5) of a RoadOption (an enum or its int value): VOID (-1) -> LANEFOLLOW, then - 1."""
    v = int(getattr(option, "value", option))
    if v < 1 or v > 6:
        v = LANEFOLLOW
    return v - 1


class RoutePlanner:
    """Target point and command along a route given as world points (P, 2) with a RoadOption per point: the route
    densified at `spacing`, progress that only moves forward (to the nearest point within `window` metres of route
    ahead), the point `lookahead` metres ahead and the command of the segment it lies on (the option of the waypoint
    that ends the segment)."""

    def __init__(self, points: np.ndarray, options, lookahead: float = 15.0, spacing: float = 1.0,
                 window: float = 30.0):
        pts = np.asarray(points, np.float64).reshape(-1, 2)
        if len(pts) < 1 or not np.all(np.isfinite(pts)):
            raise ValueError(f"route points must be a non-empty finite (P, 2) array, got shape {pts.shape}")
        if len(options) != len(pts):
            raise ValueError(f"route has {len(pts)} points but {len(options)} road options")
        if not lookahead > 0:
            raise ValueError(f"lookahead={lookahead!r} must be > 0 metres")
        cmds = [road_option_to_command(o) for o in options]
        dense, dense_cmd = [pts[0]], [cmds[min(1, len(cmds) - 1)]]
        for i in range(1, len(pts)):
            seg = pts[i] - pts[i - 1]
            n = int(math.ceil(np.linalg.norm(seg) / spacing))
            for j in range(1, n + 1):
                dense.append(pts[i - 1] + seg * j / n)
                dense_cmd.append(cmds[i])
        self.points = np.asarray(dense)
        self.commands = np.asarray(dense_cmd, np.int64)
        self.cumdist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.points, axis=0), axis=1))])
        self.lookahead, self.window = float(lookahead), float(window)
        self.index = 0

    @property
    def length(self) -> float:
        return float(self.cumdist[-1])

    def progress(self, ego_xy: np.ndarray) -> int:
        """Advance and return the index of the route point nearest the ego (forward only)."""
        ego = np.asarray(ego_xy, np.float64)
        lo = self.index
        hi = max(int(np.searchsorted(self.cumdist, self.cumdist[lo] + self.window, side="right")), lo + 1)
        self.index = lo + int(np.argmin(np.linalg.norm(self.points[lo:hi] - ego, axis=1)))
        return self.index

    def step(self, ego_xy: np.ndarray) -> tuple[np.ndarray, int]:
        """(target point in world metres, command 0..5) for the ego at `ego_xy`."""
        i = self.progress(ego_xy)
        k = min(int(np.searchsorted(self.cumdist, self.cumdist[i] + self.lookahead, side="left")),
                len(self.points) - 1)
        return self.points[k].copy(), int(self.commands[k])

    def tangent(self, i: int) -> np.ndarray:
        j0, j1 = max(i - 1, 0), min(i + 1, len(self.points) - 1)
        d = self.points[j1] - self.points[j0]
        n = float(np.linalg.norm(d))
        return d / n if n > 1e-9 else np.array([1.0, 0.0])

    def distance(self, ego_xy: np.ndarray, i: int) -> float:
        """Distance from the ego to the route's segments next to point i."""
        p = np.asarray(ego_xy, np.float64)
        best = float(np.linalg.norm(self.points[i] - p))
        for a, b in ((i - 1, i), (i, i + 1)):
            if a < 0 or b >= len(self.points):
                continue
            ab = self.points[b] - self.points[a]
            t = float(np.clip(np.dot(p - self.points[a], ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0))
            best = min(best, float(np.linalg.norm(self.points[a] + t * ab - p)))
        return best


def carla_cam2ego_to_extrinsic(cam2ego) -> np.ndarray:
    """(3, 4) crispdrive camera-to-ego [R | t] (OpenCV camera axes) of Bench2Drive's 4x4 `cam2ego` (CARLA axes)."""
    m = np.asarray(cam2ego, np.float64)
    return np.concatenate([m[:3, :3] @ _CV_IN_CARLA, m[:3, 3:4]], axis=1)


# ---------------------------------------------------------------------------------------------------- reading
def _load_anno(path: Path) -> dict:
    try:
        with gzip.open(path, "rt", encoding="utf-8") as f:
            d = json.load(f)
    except (OSError, EOFError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise Bench2DriveFormatError(f"{path}: not a gzip-compressed JSON annotation ({e})") from None
    if not isinstance(d, dict):
        raise Bench2DriveFormatError(f"{path}: expected a JSON object, got {type(d).__name__}")
    missing = [k for k in ANNO_KEYS if k not in d]
    if missing:
        raise Bench2DriveFormatError(f"{path}: missing key(s) {missing} (Bench2Drive annotations hold "
                                     f"{list(ANNO_KEYS)})")
    for k in ("x", "y", "speed", "throttle", "steer", "brake"):
        if not isinstance(d[k], (int, float)) or not math.isfinite(d[k]):
            raise Bench2DriveFormatError(f"{path}: {k}={d[k]!r} must be a finite number")
    if d["theta"] is not None and not isinstance(d["theta"], (int, float)):
        raise Bench2DriveFormatError(f"{path}: theta={d['theta']!r} must be a number (NaN allowed)")
    if not isinstance(d["bounding_boxes"], list):
        raise Bench2DriveFormatError(f"{path}: bounding_boxes must be a list")
    return d


def _load_jpg(path: Path, size: tuple[int, int] | None) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise Bench2DriveFormatError(f"{path}: missing camera frame (every anno frame needs one per camera)")
    try:
        with Image.open(path) as im:
            rgb = np.asarray(im.convert("RGB"), np.uint8)
    except (OSError, UnidentifiedImageError) as e:
        raise Bench2DriveFormatError(f"{path}: not a readable image ({e})") from None
    if size is not None and (rgb.shape[1], rgb.shape[0]) != size:
        raise Bench2DriveFormatError(f"{path}: image is {rgb.shape[1]}x{rgb.shape[0]} but the annotation's sensors "
                                     f"say {size[0]}x{size[1]}")
    return rgb


def semantic_mask(path: Path, size: tuple[int, int] | None, S: int) -> np.ndarray:
    """(S, S) uint8 crispdrive Semantic ids of a Bench2Drive semantic PNG (CARLA tags; nearest-neighbour resize)."""
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise Bench2DriveFormatError(f"{path}: missing semantic frame (--semantic needs one per camera and frame)")
    try:
        with Image.open(path) as im:
            tags = np.asarray(im if im.mode in ("L", "P") else im.getchannel(0), np.uint8)
    except (OSError, UnidentifiedImageError, ValueError) as e:
        raise Bench2DriveFormatError(f"{path}: not a readable semantic image ({e})") from None
    if size is not None and (tags.shape[1], tags.shape[0]) != size:
        raise Bench2DriveFormatError(f"{path}: mask is {tags.shape[1]}x{tags.shape[0]} but the annotation's sensors "
                                     f"say {size[0]}x{size[1]}")
    small = np.asarray(Image.fromarray(tags).resize((S, S), Image.NEAREST), np.uint8)
    return _TAG_LUT[small]


def find_clips(src: str | Path) -> list[Path]:
    """The clip directories of SRC (SRC itself when it holds anno/)."""
    src = Path(src)
    if not src.is_dir():
        raise FileNotFoundError(f"SRC {src}: no such directory (a Bench2Drive clip or a directory of clips)")
    if (src / "anno").is_dir():
        return [src]
    clips = sorted(p for p in src.iterdir() if p.is_dir() and (p / "anno").is_dir())
    if not clips:
        tars = sorted(p.name for p in src.glob("*.tar.gz"))
        hint = f" (found {len(tars)} .tar.gz archives: extract them first)" if tars else ""
        raise Bench2DriveFormatError(f"SRC {src}: no Bench2Drive clips in it{hint}; expected directories "
                                     "<Scenario>_<Town>_Route<N>_Weather<M>/ holding anno/ and camera/rgb_*/")
    return clips


def clip_frames(clip: Path) -> list[Path]:
    anno = clip / "anno"
    files = sorted(anno.glob("*.json.gz"))
    if not files:
        raise Bench2DriveFormatError(f"{anno}: no annotation files (expected 00000.json.gz, 00001.json.gz, ...)")
    for i, f in enumerate(files):
        m = FRAME_RE.match(f.name)
        if not m:
            raise Bench2DriveFormatError(f"{f}: annotation names must be 5-digit frame numbers (00000.json.gz)")
        if int(m.group(1)) != i:
            raise Bench2DriveFormatError(f"{anno / f'{i:05d}.json.gz'}: missing frame (frames must run from "
                                         f"00000 without gaps; next found is {f.name})")
    return files


def _heading(annos: list[dict], xy: np.ndarray) -> np.ndarray:
    """Yaw per frame (CARLA's: 0 = +x, towards +y) from theta; NaN -> motion, nearest finite, route."""
    theta = np.array([np.nan if a["theta"] is None else float(a["theta"]) for a in annos])
    yaw = theta - np.pi / 2
    bad = ~np.isfinite(yaw)
    if bad.any():
        T = len(yaw)
        for t in np.flatnonzero(bad):
            a, b = max(t - 1, 0), min(t + 1, T - 1)
            d = xy[b] - xy[a]
            if np.hypot(*d) > 0.2:
                yaw[t] = math.atan2(d[1], d[0])
        good = np.flatnonzero(np.isfinite(yaw))
        for t in np.flatnonzero(~np.isfinite(yaw)):
            if good.size:
                yaw[t] = yaw[good[np.argmin(np.abs(good - t))]]
            else:
                route = np.array([[a["x_command_near"], a["y_command_near"]] for a in annos], float)
                d = route[0] - xy[0]
                yaw[t] = math.atan2(d[1], d[0]) if np.hypot(*d) > 1e-6 else 0.0
    return np.arctan2(np.sin(yaw), np.cos(yaw))


def _box_xy_yaw(b: dict, path: Path) -> tuple[np.ndarray, float, float, float]:
    try:
        loc = b.get("center") or b["location"]
        xy = np.array([float(loc[0]), float(loc[1])])
        yaw = math.radians(float(b["rotation"][2]))
        length, width = 2.0 * float(b["extent"][0]), 2.0 * float(b["extent"][1])
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise Bench2DriveFormatError(f"{path}: bounding box id={b.get('id')!r} lacks location/rotation/extent "
                                     f"({e!r})") from None
    return xy, yaw, length, width


def _footprints_overlap(a_xy, a_yaw, a_lw, b_xy, b_yaw, b_lw) -> bool:
    """Separating-axis test of two oriented rectangles (centre, yaw, (length, width))."""
    def corners(xy, yaw, lw):
        c, s = math.cos(yaw), math.sin(yaw)
        ax, ay = np.array([c, s]) * lw[0] / 2, np.array([-s, c]) * lw[1] / 2
        return np.array([xy + ax + ay, xy + ax - ay, xy - ax - ay, xy - ax + ay]), (ax, ay)

    ca, axa = corners(np.asarray(a_xy), a_yaw, a_lw)
    cb, axb = corners(np.asarray(b_xy), b_yaw, b_lw)
    for axis in (*axa, *axb):
        n = axis / max(np.linalg.norm(axis), 1e-9)
        pa, pb = ca @ n, cb @ n
        if pa.max() < pb.min() or pb.max() < pa.min():
            return False
    return True


def convert_clip(clip: Path, image_size: int = 64, max_frames: int | None = None, semantic: bool = False,
                 relevance: RelevanceConfig | None = None, weights: RewardWeights | None = None) -> Episode:
    """One Bench2Drive clip as a crispdrive Episode (see the module docstring)."""
    clip = Path(clip)
    m = CLIP_RE.match(clip.name)
    if not m:
        raise Bench2DriveFormatError(f"{clip}: clip directories are named <Scenario>_<Town>_Route<N>_Weather<M> "
                                     "(e.g. Accident_Town03_Route101_Weather23)")
    rel = relevance or RelevanceConfig()
    weights = weights or RewardWeights()
    files = clip_frames(clip)[:max_frames]
    annos = [_load_anno(f) for f in files]
    T = len(annos)
    S = int(image_size)

    # cameras: geometry from frame 0, frames resized to S x S
    sensors = annos[0]["sensors"]
    ext, intr, sizes = [], [], []
    for cam in CAMERAS:
        s = sensors.get(cam) if isinstance(sensors, dict) else None
        if not isinstance(s, dict) or "cam2ego" not in s or "intrinsic" not in s:
            raise Bench2DriveFormatError(f"{files[0]}: sensors[{cam!r}] with cam2ego and intrinsic is missing")
        c2e, k = np.asarray(s["cam2ego"], np.float64), np.asarray(s["intrinsic"], np.float64)
        if c2e.shape != (4, 4) or k.shape != (3, 3):
            raise Bench2DriveFormatError(f"{files[0]}: sensors[{cam!r}] cam2ego must be 4x4 and intrinsic 3x3, got "
                                         f"{c2e.shape} and {k.shape}")
        w, h = int(s.get("image_size_x", round(2 * k[0, 2]))), int(s.get("image_size_y", round(2 * k[1, 2])))
        ext.append(carla_cam2ego_to_extrinsic(c2e))
        intr.append(np.diag([S / w, S / h, 1.0]) @ k)
        sizes.append((w, h))
    images = np.zeros((T, len(CAMERAS), S, S, 3), np.uint8)
    masks = np.zeros((T, len(CAMERAS), S, S), np.uint8) if semantic else None
    for t, f in enumerate(files):
        stem = f.name[:-len(".json.gz")]
        for i, cam in enumerate(CAMERAS):
            rgb = _load_jpg(clip / "camera" / CAMERA_DIRS[cam] / f"{stem}.jpg", sizes[i])
            images[t, i] = resize_rgb(rgb, (S, S))
            if masks is not None:
                sem_dir = "semantic_" + cam[len("CAM_"):].lower()
                masks[t, i] = semantic_mask(clip / "camera" / sem_dir / f"{stem}.png", sizes[i], S)

    # ego
    xy = np.array([[a["x"], a["y"]] for a in annos], np.float64)
    yaw = _heading(annos, xy)
    speed = np.array([a["speed"] for a in annos], np.float64)
    vel = speed[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], 1)
    dt = 1.0 / CONTROL_HZ
    acc = np.zeros_like(vel)
    acc[1:] = (vel[1:] - vel[:-1]) / dt
    yaw_rate = np.zeros(T)
    yaw_rate[1:] = np.angle(np.exp(1j * (yaw[1:] - yaw[:-1]))) / dt
    action = np.stack([carla_to_action(a["steer"], a["throttle"], a["brake"]) for a in annos])
    prev_action = np.zeros_like(action)
    prev_action[1:] = action[:-1]

    # the route: the ego's start, then the distinct near waypoints in order, with their commands
    pts, opts = [xy[0]], [annos[0]["command_near"]]
    for a in annos:
        p = np.array([float(a["x_command_near"]), float(a["y_command_near"])])
        if not np.all(np.isfinite(p)):
            continue
        if np.linalg.norm(p - pts[-1]) > 0.5:
            pts.append(p)
            opts.append(a["command_near"])
    planner = RoutePlanner(np.array(pts), opts)
    command = np.zeros(T, np.int64)
    target = np.zeros((T, 2), np.float32)
    raw = {k: np.zeros(T) for k in RAW_NAMES}
    completion = np.zeros(T, np.float32)
    prev_cp = 0
    for t in range(T):
        tp, command[t] = planner.step(xy[t])
        target[t] = to_ego_frame(tp[None], xy[t], yaw[t])[0]
        i = planner.index
        s_t = float(planner.cumdist[i])
        cp = int(s_t // 5.0)
        raw["n_pass"][t] = max(cp - prev_cp, 0) if t else 0
        prev_cp = max(cp, prev_cp)
        tan = planner.tangent(i)
        raw["v_parallel"][t] = float(vel[t] @ tan)
        raw["v_perp"][t] = float(vel[t] @ np.array([-tan[1], tan[0]]))
        raw["d_perp"][t] = planner.distance(xy[t], i)
        completion[t] = s_t / max(planner.length, 1e-9)
    raw["dest_reached"][-1] = float(planner.length - float(planner.cumdist[planner.index]) <= 5.0)

    # road users
    A = rel.max_agents
    agents = np.zeros((T, A, len(AGENT_FEATURES)), np.float32)
    mask = np.zeros((T, A), bool)
    rel_d, rel_t = np.zeros((T, A), bool), np.zeros((T, A), bool)
    grid_d = np.zeros((T, rel.grid_size, rel.grid_size), np.uint8)
    grid_t = np.zeros_like(grid_d)
    ego_lw = (4.9, 2.1)
    last_pos: dict[int, np.ndarray] = {}
    touching: set[int] = set()
    for t, a in enumerate(annos):
        rows, now_touch, pos = [], set(), {}
        for b in a["bounding_boxes"]:
            if not isinstance(b, dict):
                raise Bench2DriveFormatError(f"{files[t]}: bounding_boxes entries must be objects")
            cls = b.get("class")
            if cls == "ego_vehicle":
                try:
                    ego_lw = (2.0 * float(b["extent"][0]), 2.0 * float(b["extent"][1]))
                except (KeyError, IndexError, TypeError, ValueError):
                    pass
                continue
            if cls not in ("vehicle", "walker"):
                continue
            bxy, byaw, bl, bw = _box_xy_yaw(b, files[t])
            bid = int(b.get("id", -1))
            if bid in last_pos:
                v = (bxy - last_pos[bid]) / dt
            else:
                v = float(b.get("speed") or 0.0) * np.array([math.cos(byaw), math.sin(byaw)])
            pos[bid] = bxy
            if cls == "walker":
                klass = 1
            else:
                klass = 3 if any(e in str(b.get("type_id", "")) for e in EMERGENCY_TYPES) else 0
            rows.append((bid, klass, bxy[0], bxy[1], byaw, float(np.hypot(*v)), v[0], v[1], bl, bw))
            if _footprints_overlap(xy[t], yaw[t], ego_lw, bxy, byaw, (bl, bw)):
                now_touch.add(bid)
        if now_touch - touching:
            raw["collision"][t] = 1.0
            raw["collision_speed"][t] = speed[t]
        touching, last_pos = now_touch, pos
        if rows:
            arr = np.asarray(rows, np.float32)
            d = np.hypot(arr[:, 2] - xy[t, 0], arr[:, 3] - xy[t, 1])
            keep = np.argsort(d, kind="stable")[:A]
            agents[t, :len(keep)] = arr[keep]
            mask[t, :len(keep)] = True
        ag = agents[t]
        dl, tl = relevance_labels(xy[t], vel[t], ag[:, 2:4], ag[:, 6:8], rel)
        rel_d[t], rel_t[t] = dl & mask[t], tl & mask[t]
        args = (ag[:, 2:4], ag[:, 4], ag[:, 8:10], xy[t], float(yaw[t]), rel)
        grid_d[t] = rasterize(rel_d[t], *args).astype(np.uint8)
        grid_t[t] = rasterize(rel_t[t], *args).astype(np.uint8)
    raw["collision"][0] = raw["collision_speed"][0] = 0.0

    terms = reward_terms(raw, weights)
    reward = np.sum([terms[k] for k in TERM_NAMES], axis=0).astype(np.float32)
    reward[0] = 0.0
    ego = np.stack([xy[:, 0], xy[:, 1], yaw, speed, vel[:, 0], vel[:, 1], acc[:, 0], acc[:, 1], yaw_rate,
                    action[:, 0], action[:, 1], raw["d_perp"]], 1).astype(np.float32)
    is_first = np.arange(T) == 0
    is_last = np.arange(T) == T - 1
    steps = {"images": images, "speed": speed.astype(np.float32), "command": command, "target_point": target,
             "action": action, "expert_action": action.copy(), "prev_action": prev_action, "reward": reward,
             "ego": ego, "agents": agents, "agents_mask": mask, "rel_dist": rel_d, "rel_ttc": rel_t,
             "rel_grid_dist": grid_d, "rel_grid_ttc": grid_t, "route_completion": completion,
             "is_first": is_first, "is_last": is_last, "is_terminal": np.zeros(T, bool)}
    if masks is not None:
        steps["semantic"] = masks
    for k in TERM_NAMES:
        steps[f"rt_{k}"] = np.asarray(terms[k], np.float32)
    for k in RAW_NAMES:
        steps[f"rt_{k}"] = raw[k].astype(np.float32)
    sim = SimConfig(num_cameras=len(CAMERAS), image_width=S, image_height=S, control_hz=CONTROL_HZ, relevance=rel,
                    rewards=weights)
    route, weather = int(m.group("route")), int(m.group("weather"))
    meta = {"scenario": m.group("scenario"), "seed": 100 * route + weather, "expert_style": None,
            "clip": clip.name, "town": m.group("town"), "route": route, "weather": weather, "source": "bench2drive",
            "frames": T, "route_completion": float(completion[-1]), "events": [],
            "camera_names": list(CAMERAS), "camera_source_size": [list(s) for s in sizes],
            "ego_features": list(EGO_FEATURES), "agent_features": list(AGENT_FEATURES),
            "reward_terms": list(TERM_NAMES), "reward_raw": list(RAW_NAMES), "sim_config": sim.to_dict()}
    static = {"extrinsics": np.stack(ext).astype(np.float32), "intrinsics": np.stack(intr).astype(np.float32),
              "route_points": planner.points.astype(np.float32)}
    return Episode(steps=steps, static=static, meta=meta).validate()


def import_bench2drive(src: str | Path, out: str | Path, image_size: int = 64, max_frames: int | None = None,
                       semantic: bool = False, progress: bool = True) -> list[dict]:
    """Convert every clip of SRC into an episode in OUT; clips already there are skipped. One summary per clip."""
    if not isinstance(image_size, int) or image_size < 8 or image_size % 2:
        raise ValueError(f"--image-size {image_size!r}: must be an even integer >= 8 (pixels)")
    if max_frames is not None and max_frames < 1:
        raise ValueError(f"--max-frames {max_frames}: must be at least 1")
    clips = find_clips(src)
    out = Path(out)
    settings = {"image_size": image_size, "max_frames": max_frames, "semantic": bool(semantic)}
    info = open_dataset(out, create=True, info={"kind": "bench2drive-import", "import": settings}).info
    recorded = info.get("import")
    if recorded is None:
        raise ValueError(f"--out {out}: holds a dataset that was not written by import-bench2drive; choose another "
                         "--out")
    if recorded != settings:
        diff = ", ".join(f"{k} {recorded.get(k)!r} there, {v!r} now" for k, v in settings.items()
                         if recorded.get(k) != v)
        raise ValueError(f"--out {out}: imported with other settings ({diff}); use the same --image-size / "
                         "--max-frames / --semantic or another --out")
    update_dataset_info(out, {**info, "kind": "bench2drive-import", "import": settings})
    results = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(clips), desc="import-bench2drive", unit="clip")
    try:
        for clip in clips:
            m = CLIP_RE.match(clip.name)
            if m and find_episode(out, {"scenario": m.group("scenario"),
                                        "seed": 100 * int(m.group("route")) + int(m.group("weather")),
                                        "expert_style": None}) is not None:
                results.append({"clip": clip.name, "skipped": True})
            else:
                ep = convert_clip(clip, image_size=image_size, max_frames=max_frames, semantic=semantic)
                path = write_episode(out, ep)
                results.append({"clip": clip.name, "skipped": False, "frames": ep.length, "path": str(path),
                                "collisions": int(ep.steps["rt_collision"].sum()),
                                "route_completion": ep.meta["route_completion"]})
            if bar:
                bar.update(1)
    finally:
        if bar:
            bar.close()
    return results
