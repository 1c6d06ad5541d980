"""The scenario interface and helpers shared by every scenario type.

A scenario type builds, from a seeded RNG, a `ScenarioInstance`: the road layout, traffic rules, the ego's start
and route, the actors, per-step hooks (pedestrian triggers, traffic sources, scripted events) and hints for the
privileged expert. A route is (scenario type, seed): everything is a deterministic function of both.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from highway_env.road.road import LaneIndex

from ..actors import Pedestrian, StaticObstacle, TrafficVehicle
from ..roads import RoadLayout
from ..route import Command, RouteSegment
from ..rules import StopSign, TrafficRules
from ..scene import Semantic

ABILITIES = ("merging", "overtaking", "emergency_brake", "give_way", "traffic_sign")

Hook = Callable[["object", float], None]  # (env world, time) -> None


@dataclass
class YieldPoint:
    """Where the ego must give way before entering a junction: the line on its route lane, the lanes with
    priority and their conflict point. `must_stop` marks a stop sign (full stop first)."""

    lane_index: LaneIndex
    s_line: float
    priority_lanes: list[LaneIndex]
    conflict_xy: np.ndarray
    must_stop: bool = False
    sign_id: int | None = None


@dataclass
class ExpertHints:
    overtake_lane_offset: float | None = None  # metres (negative = left) to pass static blockers; None = never
    overtake_opposite: bool = False  # the overtaking lane carries oncoming traffic
    yield_points: list[YieldPoint] = field(default_factory=list)
    cruise_speed: float | None = None


@dataclass
class ScenarioInstance:
    name: str
    seed: int
    abilities: tuple[str, ...]
    layout: RoadLayout
    rules: TrafficRules
    ego_lane: LaneIndex
    ego_s: float
    ego_speed: float
    route: list[RouteSegment]
    populate: Callable[["object", np.random.Generator], None]  # adds actors to the road
    hooks: list[Hook] = field(default_factory=list)
    extra_route_lanes: list[LaneIndex] = field(default_factory=list)  # not "outside route lanes" (two-way passes)
    emergency_vehicle_id: int | None = None
    hints: ExpertHints = field(default_factory=ExpertHints)
    scenario_distance: float | None = None  # route distance to pass within `scenario_timeout` s
    scenario_timeout: float = 60.0
    description: str = ""


class ScenarioType:
    """Base class: subclasses set `name`, `abilities`, `bench2drive` (analog names) and implement `build`."""

    name: str = ""
    abilities: tuple[str, ...] = ()
    bench2drive: tuple[str, ...] = ()
    description: str = ""

    def build(self, rng: np.random.Generator, seed: int) -> ScenarioInstance:  # pragma: no cover - abstract
        raise NotImplementedError


# ------------------------------------------------------------------------------------------------ actor helpers
CAR_COLORS = [
    (0.75, 0.75, 0.78), (0.15, 0.2, 0.55), (0.6, 0.1, 0.1), (0.9, 0.9, 0.9), (0.2, 0.2, 0.22),
    (0.55, 0.45, 0.3), (0.1, 0.4, 0.3), (0.85, 0.6, 0.1),
]


def spawn_vehicle(world, lane_index: LaneIndex, s: float, speed: float, *, rng: np.random.Generator,
                  target_speed: float | None = None, route: list[LaneIndex] | None = None, lateral: float = 0.0,
                  enable_lane_change: bool = False, **kw) -> TrafficVehicle:
    road = world.road
    lane = road.network.get_lane(lane_index)
    pos = lane.position(s, lateral)
    color = kw.pop("color", CAR_COLORS[int(rng.integers(len(CAR_COLORS)))])
    v = TrafficVehicle(road, pos, lane.heading_at(s), speed, target_lane_index=lane_index,
                       target_speed=speed if target_speed is None else target_speed,
                       route=list(route) if route else None, enable_lane_change=enable_lane_change,
                       actor_id=world.ids(), color=color, **kw)
    v.lane_index = lane_index
    v.lane = lane
    road.vehicles.append(v)
    return v


def spawn_flow(world, lane_index: LaneIndex, s_from: float, s_to: float, speed: float, rng: np.random.Generator,
               gap=(20.0, 40.0), route_fn: Callable[[], list[LaneIndex]] | None = None,
               keep_clear: tuple[float, float] | None = None, **kw) -> list[TrafficVehicle]:
    """Vehicles along a lane at random gaps; `keep_clear` = (s0, s1) interval left empty (e.g. around the ego)."""
    out = []
    s = s_from + float(rng.uniform(0, gap[0]))
    while s < s_to:
        if keep_clear is None or not (keep_clear[0] <= s <= keep_clear[1]):
            v_speed = speed * float(rng.uniform(0.9, 1.1))
            out.append(spawn_vehicle(world, lane_index, s, v_speed, rng=rng,
                                     route=route_fn() if route_fn else None, **kw))
        s += float(rng.uniform(*gap))
    return out


def spawn_obstacle(world, xy, heading: float, *, length: float, width: float, height: float, color,
                   kind: str, semantic: Semantic = Semantic.OBSTACLE) -> StaticObstacle:
    o = StaticObstacle(world.road, np.asarray(xy, float), heading, actor_id=world.ids(), length=length, width=width,
                       height=height, color=color, kind=kind, semantic=int(semantic))
    world.road.objects.append(o)
    return o


def spawn_pedestrian(world, xy, heading: float, speed: float, **kw) -> Pedestrian:
    p = Pedestrian(world.road, np.asarray(xy, float), heading, speed, actor_id=world.ids(), **kw)
    world.road.objects.append(p)
    return p


class FlowSource:
    """A hook that keeps feeding a lane: spawns a vehicle at `s` whenever the lane start is clear, every
    `gap_time` seconds (randomised), until `until` seconds."""

    def __init__(self, lane_index: LaneIndex, s: float, speed: float, rng: np.random.Generator,
                 gap_time=(2.0, 4.0), until: float = 120.0, route: list[LaneIndex] | None = None, **kw):
        self.lane_index, self.s, self.speed, self.rng = lane_index, s, speed, rng
        self.gap_time, self.until, self.route, self.kw = gap_time, until, route, kw
        self.next_time = float(rng.uniform(*gap_time))

    def __call__(self, world, t: float) -> None:
        if t < self.next_time or t > self.until:
            return
        lane = world.road.network.get_lane(self.lane_index)
        start = lane.position(self.s, 0)
        for v in world.road.vehicles:
            if np.linalg.norm(v.position - start) < 12.0:
                self.next_time = t + 0.5
                return
        kw = dict(self.kw)
        ignores_crossing = kw.pop("ignores_crossing", False)
        v = spawn_vehicle(world, self.lane_index, self.s, self.speed * float(self.rng.uniform(0.9, 1.1)),
                          rng=self.rng, route=self.route, **kw)
        v.ignores_crossing = ignores_crossing
        self.next_time = t + float(self.rng.uniform(*self.gap_time))


def stop_sign_at(rules: TrafficRules, sign_id: int, layout: RoadLayout, lane_index: LaneIndex,
                 priority_lanes: list[LaneIndex], conflict_xy) -> StopSign:
    lane = layout.lane(lane_index)
    s_stop = lane.length - 1.0
    head = lane.position(s_stop, lane.width_at(s_stop) / 2 + 1.2)
    sign = StopSign(sign_id, lane_index, s_stop, head, list(priority_lanes), np.asarray(conflict_xy, float))
    rules.signs.append(sign)
    layout.stop_lines.append((lane_index, s_stop))
    return sign


TURN_COMMAND = {"straight": Command.STRAIGHT, "left": Command.LEFT, "right": Command.RIGHT}


def junction_route(layout: RoadLayout, arm_in: int, arm_out: int, s_in: float, s_out: float) -> list[RouteSegment]:
    j = layout.junctions[0]
    conn = j.connector(arm_in, arm_out)
    return [
        RouteSegment(j.incoming[arm_in], s_in, layout.lane(j.incoming[arm_in]).length),
        RouteSegment(conn, 0.0, layout.lane(conn).length, TURN_COMMAND[j.turn(arm_in, arm_out)]),
        RouteSegment(j.outgoing[arm_out], 0.0, s_out),
    ]
