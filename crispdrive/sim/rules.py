"""Traffic control that highway-env lacks: timed traffic lights with stop lines, and stop signs.

`TrafficRules.stop_gap(vehicle)` is what background vehicles consult every control step: the bumper-to-line gap
to the nearest stop line that currently binds them, or None. The ego is never forced; its infractions (running a red
light, rolling through a stop sign) are detected by the environment from the same objects.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from highway_env.road.road import LaneIndex

GREEN, YELLOW, RED = "green", "yellow", "red"


@dataclass
class TrafficLight:
    """A light controlling one incoming lane: green for `green` s, yellow for `yellow` s, then red, repeating
    every `cycle` s, shifted by `offset` s. `head_xy` is where the light head stands (for rendering)."""

    light_id: int
    lane_index: LaneIndex
    s_stop: float
    green: float
    yellow: float
    cycle: float
    offset: float
    head_xy: np.ndarray

    def state(self, t: float) -> str:
        local = (t - self.offset) % self.cycle
        if local < self.green:
            return GREEN
        if local < self.green + self.yellow:
            return YELLOW
        return RED

    def time_to_green(self, t: float) -> float:
        local = (t - self.offset) % self.cycle
        return 0.0 if local < self.green else self.cycle - local


@dataclass
class StopSign:
    """A stop sign on one incoming lane: vehicles must stop before `s_stop`, then yield to `priority_lanes`."""

    sign_id: int
    lane_index: LaneIndex
    s_stop: float
    head_xy: np.ndarray
    priority_lanes: list[LaneIndex] = field(default_factory=list)
    conflict_xy: np.ndarray | None = None  # where the priority lanes cross (to judge gaps)


@dataclass
class TrafficRules:
    lights: list[TrafficLight] = field(default_factory=list)
    signs: list[StopSign] = field(default_factory=list)
    stop_wait: float = 1.0  # seconds a vehicle waits at a stop sign
    gap_time: float = 4.5  # seconds of clear priority traffic needed to proceed after stopping
    _by_lane: dict[LaneIndex, list] | None = None

    def _index(self) -> dict[LaneIndex, list]:
        if self._by_lane is None:
            self._by_lane = {}
            for obj in [*self.lights, *self.signs]:
                self._by_lane.setdefault(obj.lane_index, []).append(obj)
        return self._by_lane

    def on_lane(self, lane_index: LaneIndex) -> list:
        return self._index().get(lane_index, [])

    def priority_clear(self, sign: StopSign, road, exclude=None) -> bool:
        """True when no vehicle on the sign's priority lanes will reach the conflict point within `gap_time`."""
        if sign.conflict_xy is None:
            return True
        for v in road.vehicles:
            if v is exclude or v.lane_index not in sign.priority_lanes:
                continue
            to_conflict = sign.conflict_xy - v.position
            dist = float(np.linalg.norm(to_conflict))
            closing = float(np.dot(v.velocity, to_conflict) / max(dist, 1e-3))
            if dist < 8.0 or (closing > 0.5 and dist / closing < self.gap_time):
                return False
        return True

    def stop_gap(self, vehicle) -> float | None:
        """Gap (m, bumper to line) to the nearest stop line binding `vehicle` now, or None."""
        objs = self.on_lane(vehicle.lane_index)
        if not objs:
            return None
        lane = vehicle.lane
        s = lane.local_coordinates(vehicle.position)[0]
        t = vehicle.road.time
        best = None
        for obj in objs:
            gap = obj.s_stop - s - vehicle.LENGTH / 2
            if gap < -1.0:
                continue
            binding = False
            if isinstance(obj, TrafficLight):
                if vehicle.ignore_lights:
                    continue
                st = obj.state(t)
                binding = st == RED or (st == YELLOW and gap > vehicle.speed ** 2 / (2 * 3.0))
            else:
                if vehicle.ignore_signs:
                    continue
                served = vehicle.stop_served.get(obj.sign_id)
                if served is None:
                    if gap < 3.0 and vehicle.speed < 0.3:
                        vehicle.stop_served[obj.sign_id] = t
                    binding = True
                else:
                    binding = (t - served) < self.stop_wait or not self.priority_clear(obj, vehicle.road, vehicle)
            if binding and (best is None or gap < best):
                best = max(gap, 0.0)
        return best
