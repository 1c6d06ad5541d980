"""A tiny synthetic Bench2Drive-base clip, in the dataset's layout (anno/%05d.json.gz, camera/rgb_*/%05d.jpg).

The ego drives east (+x) at 5 m/s along y = 50 from x = 100; a car 12 m ahead in its lane drives at 2 m/s; a car
parked at (110, 56), 6 m to the right of the lane (+y: CARLA's frame is left-handed, y points right of +x); a walker 40 m ahead; a parked
car on the lane at x = 100 + 0.5 * COLLIDE_AT + 4.6, which the ego's front reaches at frame COLLIDE_AT. Frame
NAN_AT has a NaN theta. The route's near waypoints lie every 10 m along the lane, command LANEFOLLOW (4).
"""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path

import numpy as np

CAMS = {"CAM_FRONT": (0.80, 0.0, 0.0, 70.0), "CAM_FRONT_LEFT": (0.27, -0.55, -55.0, 70.0),
        "CAM_FRONT_RIGHT": (0.27, 0.55, 55.0, 70.0), "CAM_BACK": (-2.0, 0.0, 180.0, 110.0),
        "CAM_BACK_LEFT": (-0.32, -0.55, -110.0, 70.0), "CAM_BACK_RIGHT": (-0.32, 0.55, 110.0, 70.0)}
COLLIDE_AT = 14
NAN_AT = 5


def carla_matrix(x, y, z, pitch, roll, yaw):
    """CARLA's transform matrix (UE axes) of a pose, degrees — written from CARLA's documented rotation order."""
    cy, sy = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    cr, sr = math.cos(math.radians(roll)), math.sin(math.radians(roll))
    cp, sp = math.cos(math.radians(pitch)), math.sin(math.radians(pitch))
    return [[cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr, x],
            [sy * cp, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr, y],
            [sp, -cp * sr, cp * cr, z], [0.0, 0.0, 0.0, 1.0]]


def box(cls, bid, x, y, yaw_deg, length, width, speed=0.0, type_id="vehicle.tesla.model3"):
    return {"class": cls, "id": bid, "type_id": type_id, "location": [x, y, 0.0], "center": [x, y, 0.8],
            "rotation": [0.0, 0.0, yaw_deg], "extent": [length / 2, width / 2, 0.8], "speed": speed,
            "semantic_tags": [14], "distance": 0.0, "road_id": 1, "lane_id": -1, "section_id": 0}


def write_clip(root: Path, frames: int = 20, size: tuple[int, int] = (320, 180), name: str | None = None) -> Path:
    from PIL import Image

    clip = Path(root) / (name or "ParkedObstacle_Town03_Route101_Weather23")
    (clip / "anno").mkdir(parents=True)
    w, h = size
    rng = np.random.default_rng(0)
    for cam in CAMS:
        (clip / "camera" / ("rgb_" + cam[4:].lower())).mkdir(parents=True)
    for t in range(frames):
        x = 100.0 + 0.5 * t
        sensors = {}
        for cam, (cx, cyy, yaw, fov) in CAMS.items():
            f = w / (2.0 * math.tan(math.radians(fov) / 2.0))
            sensors[cam] = {"location": [x + cx, 50.0 + cyy, 1.6], "rotation": [0.0, 0.0, yaw],
                            "intrinsic": [[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]],
                            "world2cam": np.eye(4).tolist(), "cam2ego": carla_matrix(cx, cyy, 1.6, 0.0, 0.0, yaw),
                            "fov": fov, "image_size_x": w, "image_size_y": h}
            img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
            Image.fromarray(img).save(clip / "camera" / ("rgb_" + cam[4:].lower()) / f"{t:05d}.jpg", quality=20)
        near = 10.0 * math.ceil((x + 4.0) / 10.0)
        anno = {"x": x, "y": 50.0, "throttle": 0.5, "steer": 0.05, "brake": 0.0, "reverse": False,
                "theta": float("nan") if t == NAN_AT else math.pi / 2, "speed": 5.0,
                "x_command_far": near + 20.0, "y_command_far": 50.0, "command_far": 4,
                "x_command_near": near, "y_command_near": 50.0, "command_near": 4,
                "should_brake": 0, "only_ap_brake": 0, "x_target": 10.0, "y_target": 0.0, "next_command": 4,
                "weather": {}, "acceleration": [0.0, 0.0, 0.0], "angular_velocity": [0.0, 0.0, 0.0],
                "sensors": sensors,
                "bounding_boxes": [
                    box("ego_vehicle", 1, x, 50.0, 0.0, 4.9, 2.1, 5.0, "vehicle.lincoln.mkz_2020"),
                    box("vehicle", 7, 112.0 + 0.2 * t, 50.0, 0.0, 4.5, 1.9, 2.0),
                    box("vehicle", 8, 110.0, 56.0, 0.0, 4.5, 1.9, 0.0),
                    box("walker", 9, 140.0, 47.0, 90.0, 0.6, 0.6, 0.0, "walker.pedestrian.0001"),
                    box("vehicle", 10, 100.0 + 0.5 * COLLIDE_AT + 4.6, 50.0, 0.0, 4.5, 1.9, 0.0),
                    {"class": "traffic_light", "id": 20, "location": [150.0, 45.0, 0.0], "state": 2,
                     "affects_ego": False},
                ]}
        with gzip.open(clip / "anno" / f"{t:05d}.json.gz", "wt", encoding="utf-8") as fh:
            json.dump(anno, fh)
    return clip
