"""Actors added to highway-env by crispdrive: rule-following traffic, the ego, pedestrians, static obstacles.

Background vehicles are highway-env IDM/MOBIL vehicles extended with: traffic-light and stop-sign compliance
(via the road's `TrafficRules`), a speed floor at zero, scripted overrides (hard braking, cut-ins, lane invasion)
and a cheaper lane-membership update. Everything is deterministic given the scenario seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING, Callable

import numpy as np
from highway_env import utils
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

if TYPE_CHECKING:  # pragma: no cover
    from .world import CrispRoad


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else float(x)


class ActorClass(IntEnum):
    """Actor classes as recorded in `agents` arrays and infraction events."""

    VEHICLE = 0
    PEDESTRIAN = 1
    STATIC = 2
    EMERGENCY = 3


def idm_acceleration(speed: float, target_speed: float, gap: float | None, lead_speed: float = 0.0,
                     a_max: float = 3.0, b_comf: float = 5.0, s0: float = 2.0, time_gap: float = 1.5,
                     delta: float = 4.0) -> float:
    """Intelligent Driver Model acceleration towards `target_speed` behind a leader `gap` metres ahead
    (bumper to bumper) moving at `lead_speed`; `gap=None` means a free road."""
    v = max(speed, 0.0)
    free = a_max * (1.0 - (v / max(target_speed, 0.1)) ** delta)
    if gap is None:
        return free
    dv = v - lead_speed
    s_star = s0 + max(0.0, v * time_gap + v * dv / (2.0 * np.sqrt(a_max * b_comf)))
    return free - a_max * (s_star / max(gap, 0.1)) ** 2


@dataclass
class Script:
    """A scripted override of a background vehicle, decided every control step by `update`.

    `update(vehicle, t)` may set `vehicle.forced_accel` (m/s², None = IDM), `vehicle.lateral_offset` (m, positive
    = right of the lane centre) or `vehicle.target_lane_index`. Scenarios build scripts from small closures.
    """

    update: Callable[["TrafficVehicle", float], None]


class TrafficVehicle(IDMVehicle):
    """A background vehicle: IDM longitudinal, MOBIL lateral, obeying lights and stop signs."""

    ACC_MAX = 4.0
    COMFORT_ACC_MAX = 2.0
    COMFORT_ACC_MIN = -4.0
    LANE_CHANGE_DELAY = 1.5
    actor_class = ActorClass.VEHICLE

    def __init__(self, road: "CrispRoad", position, heading: float = 0.0, speed: float = 0.0,
                 target_lane_index=None, target_speed: float | None = None, route=None,
                 enable_lane_change: bool = True, *, actor_id: int = -1, color=(0.75, 0.75, 0.78),
                 ignore_lights: bool = False, ignore_signs: bool = False, length: float = 4.6,
                 width: float = 1.9, height: float = 1.5, script: Script | None = None):
        self.LENGTH, self.WIDTH = length, width
        super().__init__(road, position, heading, speed, target_lane_index, target_speed, route,
                         enable_lane_change, timer=0.0)
        self.height = height
        self.actor_id = actor_id
        self.color = tuple(color)
        self.ignore_lights = ignore_lights
        self.ignore_signs = ignore_signs
        self.script = script
        self.forced_accel: float | None = None
        self.ignore_speed_limit = False
        self.ignores_crossing = False  # True: does not brake for actors crossing its lane (priority takers)
        self.lateral_offset = 0.0
        self.stop_served: dict[int, float] = {}  # stop-sign id -> time it was served (stopped at the line)
        self.diagonal = float(np.hypot(length, width))

    # --- lane membership: search the current, next and side lanes before falling back to all lanes -------------
    def on_state_update(self) -> None:
        if not self.road:
            return
        net = self.road.network
        candidates = {self.lane_index, self.target_lane_index} if self.lane_index else set()
        if self.route:
            candidates.update(tuple(r) for r in self.route[:2] if r[2] is not None)
        best, best_d = None, np.inf
        for idx in candidates:
            if idx is None:
                continue
            try:
                lane = net.get_lane(idx)
            except (KeyError, IndexError):
                continue
            d = lane.distance_with_heading(self.position, self.heading)
            if d < best_d:
                best, best_d = idx, d
        if best is None or best_d > 3.0:
            best = net.get_closest_lane_index(self.position, self.heading)
        self.lane_index = best
        self.lane = net.get_lane(best)

    def act(self, action=None) -> None:
        if self.crashed:
            Vehicle.act(self, {"steering": 0.0, "acceleration": -min(self.speed, 8.0) * 2.0})
            return
        if self.script is not None:
            self.script.update(self, self.road.time)
        super().act()
        accel = self.action["acceleration"]
        rule_gap = self.road.rules.stop_gap(self)
        if rule_gap is not None:
            accel = min(accel, idm_acceleration(self.speed, self.target_speed, rule_gap, 0.0,
                                                a_max=self.COMFORT_ACC_MAX, b_comf=-self.COMFORT_ACC_MIN))
        if self.forced_accel is not None:
            accel = self.forced_accel
        # Never reverse: background vehicles stop at zero speed.
        dt = 1.0 / self.road.sim_hz
        accel = max(accel, -self.speed / dt, -9.0)
        self.action["acceleration"] = float(accel)

    def acceleration(self, ego_vehicle, front_vehicle=None, rear_vehicle=None) -> float:
        """highway-env's IDM, except that vehicles with `ignore_speed_limit` (an ambulance, a scripted car keeping
        pace with the ego) keep their own target speed instead of being capped at the lane's speed limit."""
        if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
            return 0.0
        target = getattr(ego_vehicle, "target_speed", 0.0)
        limit = ego_vehicle.lane.speed_limit if ego_vehicle.lane is not None else None
        if limit is not None and not getattr(ego_vehicle, "ignore_speed_limit", False):
            target = min(max(target, 0.0), limit)
        accel = self.COMFORT_ACC_MAX * (1.0 - (max(ego_vehicle.speed, 0.0) / abs(utils.not_zero(target))) ** self.DELTA)
        if front_vehicle:
            d = ego_vehicle.lane_distance_to(front_vehicle)
            accel -= self.COMFORT_ACC_MAX * (self.desired_gap(ego_vehicle, front_vehicle) / utils.not_zero(d)) ** 2
        return float(accel)

    def steering_control(self, target_lane_index) -> float:
        """highway-env's lane-following cascade, with an optional lateral offset from the lane centre."""
        lane = self.road.network.get_lane(target_lane_index)
        s, lat = lane.local_coordinates(self.position)
        lat = lat - self.lateral_offset
        future_heading = lane.heading_at(s + self.speed * self.TAU_PURSUIT)
        lat_speed_cmd = -self.KP_LATERAL * lat
        heading_cmd = math.asin(_clamp(lat_speed_cmd / utils.not_zero(self.speed), -1.0, 1.0))
        heading_ref = future_heading + _clamp(heading_cmd, -math.pi / 4, math.pi / 4)
        rate_cmd = self.KP_HEADING * utils.wrap_to_pi(heading_ref - self.heading)
        slip = math.asin(_clamp(self.LENGTH / 2 / utils.not_zero(self.speed) * rate_cmd, -1.0, 1.0))
        return _clamp(math.atan(2 * math.tan(slip)), -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE)

    def step(self, dt: float) -> None:
        super().step(dt)
        if self.speed < 0.0:
            self.speed = 0.0


EGO_LENGTH, EGO_WIDTH = 4.6, 1.9  # m: the ego's box, and the bicycle model's length (crispdrive.policy.kinematics)


class EgoVehicle(Vehicle):
    """The ego: highway-env's kinematic bicycle driven by (steer, throttle/brake) in [-1, 1]."""

    MAX_SPEED = 30.0
    MIN_SPEED = 0.0
    actor_class = ActorClass.VEHICLE

    def __init__(self, road, position, heading: float, speed: float, *, max_steer: float, max_accel: float,
                 max_brake: float, length: float = EGO_LENGTH, width: float = EGO_WIDTH):
        self.LENGTH, self.WIDTH = length, width
        super().__init__(road, position, heading, speed)
        self.diagonal = float(np.hypot(length, width))
        self.height = 1.5
        self.actor_id = 0
        self.color = (0.1, 0.8, 0.2)
        self.max_steer, self.max_accel, self.max_brake = max_steer, max_accel, max_brake
        self.control = np.zeros(2, np.float32)
        self.act({"steering": 0.0, "acceleration": 0.0})

    def apply_control(self, steer: float, throttle_brake: float) -> None:
        self.control = np.array([steer, throttle_brake], np.float32)
        accel = throttle_brake * (self.max_accel if throttle_brake >= 0 else self.max_brake)
        self.act({"steering": float(steer) * self.max_steer, "acceleration": float(accel)})

    def clip_actions(self) -> None:
        super().clip_actions()
        dt = 1.0 / self.road.sim_hz
        if self.speed + self.action["acceleration"] * dt < 0.0:
            self.action["acceleration"] = -self.speed / dt

    def on_state_update(self) -> None:
        if self.road:
            self.lane_index = self.road.closest_lane_index(self.position, self.heading, near=self.lane_index)
            self.lane = self.road.network.get_lane(self.lane_index)

    def step(self, dt: float) -> None:
        super().step(dt)
        self.speed = max(self.speed, 0.0)
        self.crashed = False  # the ego keeps driving; collisions are events, not a frozen state


class Pedestrian(RoadObject):
    """A pedestrian walking a straight line at constant speed once `start_time` is reached (or triggered)."""

    actor_class = ActorClass.PEDESTRIAN

    def __init__(self, road, position, heading: float, walk_speed: float, *, actor_id: int,
                 start_time: float | None = None, stop_after: float | None = None):
        self.LENGTH, self.WIDTH = 0.6, 0.6
        super().__init__(road, position, heading, 0.0)
        self.diagonal = float(np.hypot(0.6, 0.6))
        self.height = 1.75
        self.walk_speed = walk_speed
        self.actor_id = actor_id
        self.color = (0.85, 0.25, 0.2)
        self.start_time = start_time
        self.stop_after = stop_after  # metres walked after which the pedestrian stops
        self.walked = 0.0
        self.check_collisions = False

    def step(self, dt: float) -> None:
        t = self.road.time
        active = self.start_time is not None and t >= self.start_time
        if self.stop_after is not None and self.walked >= self.stop_after:
            active = False
        self.speed = self.walk_speed if active else 0.0
        d = self.speed * dt
        self.position = self.position + d * np.array([np.cos(self.heading), np.sin(self.heading)])
        self.walked += d


class StaticObstacle(RoadObject):
    """A parked car, a crashed car, a cone or a barrier: any box that never moves."""

    actor_class = ActorClass.STATIC

    def __init__(self, road, position, heading: float, *, actor_id: int, length: float, width: float,
                 height: float, color, kind: str = "obstacle", semantic: int | None = None):
        self.LENGTH, self.WIDTH = length, width
        super().__init__(road, position, heading, 0.0)
        self.diagonal = float(np.hypot(length, width))
        self.height = height
        self.actor_id = actor_id
        self.color = tuple(color)
        self.kind = kind
        self.semantic = semantic
        self.check_collisions = False

    def step(self, dt: float) -> None:  # never moves
        return
