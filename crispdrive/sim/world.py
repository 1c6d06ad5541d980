"""The simulated world: highway-env's `Road` with a clock, traffic rules, a fast neighbour search and our own
collision detection.

Why override highway-env here: its `neighbour_vehicles` projects every vehicle onto the queried lane in Python
for every query (O(N²) lane projections per step) and `get_closest_lane_index` scans every lane of the network for
every vehicle. Both dominated the step time. `CrispRoad` caches, once per simulation step, every actor's
position and, per lane, the vectorised lane coordinates of all actors (straight and circular lanes in closed form),
so a neighbour query costs a few NumPy operations. Two deliberate differences from highway-env (tested in
tests/sim/test_world.py): lane continuations are found by geometry, not by lane id (see `_connected`), and an actor
is on a lane when its footprint reaches within 0.3 m of the lane edge (highway-env: its centre within 1 m).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, SineLane, StraightLane
from highway_env.road.road import LaneIndex, Road, RoadNetwork

from .actors import ActorClass, EgoVehicle, Pedestrian, StaticObstacle, TrafficVehicle
from .rules import TrafficRules


@dataclass
class Contact:
    """A new ego contact with another actor in this simulation step."""

    actor_id: int
    actor_class: ActorClass
    ego_speed: float
    position: np.ndarray


def _lane_coords(lane: AbstractLane, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised `lane.local_coordinates` for many points (K, 2) -> (s, lat)."""
    if isinstance(lane, StraightLane) and not isinstance(lane, SineLane):
        d = pts - lane.start
        return d @ lane.direction, d @ lane.direction_lateral
    if isinstance(lane, CircularLane):
        delta = pts - lane.center
        phi = np.arctan2(delta[:, 1], delta[:, 0])
        phi = lane.start_phase + _wrap(phi - lane.start_phase)
        r = np.linalg.norm(delta, axis=1)
        return lane.direction * (phi - lane.start_phase) * lane.radius, lane.direction * (lane.radius - r)
    out = np.array([lane.local_coordinates(p) for p in pts]) if len(pts) else np.zeros((0, 2))
    return out[:, 0], out[:, 1]


def _wrap(x: float) -> float:
    return (x + np.pi) % (2 * np.pi) - np.pi


def _obb_overlap(c1, h1, s1, c2, h2, s2) -> bool:
    """Separating-axis test for two oriented rectangles (centre, heading, (length, width))."""
    axes = []
    for h in (h1, h2):
        axes.append(np.array([np.cos(h), np.sin(h)]))
        axes.append(np.array([-np.sin(h), np.cos(h)]))
    d = c2 - c1
    for ax in axes:
        r1 = 0.5 * (s1[0] * abs(np.cos(h1) * ax[0] + np.sin(h1) * ax[1])
                    + s1[1] * abs(-np.sin(h1) * ax[0] + np.cos(h1) * ax[1]))
        r2 = 0.5 * (s2[0] * abs(np.cos(h2) * ax[0] + np.sin(h2) * ax[1])
                    + s2[1] * abs(-np.sin(h2) * ax[0] + np.cos(h2) * ax[1]))
        if abs(float(d @ ax)) > r1 + r2:
            return False
    return True


class CrispRoad(Road):
    """highway-env `Road` + simulation clock, traffic rules, cached neighbour search, ego contact detection."""

    def __init__(self, network: RoadNetwork, rules: TrafficRules, sim_hz: float, np_random=None,
                 decision_every: int = 1):
        super().__init__(network=network, vehicles=[], road_objects=[], np_random=np_random, record_history=False)
        self.rules = rules
        self.sim_hz = float(sim_hz)
        self.decision_every = int(decision_every)  # background vehicles decide every k-th simulation step
        self.time = 0.0
        self.ego: EgoVehicle | None = None
        self._cache_tick: tuple = ()
        self._tick = 0
        self._entities: list = []
        self._pos = np.zeros((0, 2))
        self._lane_cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._next_lanes: dict[LaneIndex, list[tuple[AbstractLane, float]]] = {}
        self._prev_lanes: dict[LaneIndex, list[tuple[AbstractLane, float]]] = {}
        self._all_lanes: list[tuple[LaneIndex, AbstractLane]] = [
            ((f, t, i), lane) for f, d in network.graph.items() for t, lanes in d.items() for i, lane in enumerate(lanes)
        ]
        self._lane_index_of = {id(lane): idx for idx, lane in self._all_lanes}
        self._in_contact: set[int] = set()
        self.new_contacts: list[Contact] = []

    # ------------------------------------------------------------------------------------------ lane queries
    def closest_lane_index(self, position: np.ndarray, heading: float | None = None,
                           near: LaneIndex | None = None) -> LaneIndex:
        """Same answer as `RoadNetwork.get_closest_lane_index` (vectorised over straight lanes). With `near`, the
        lane, its continuations and side lanes are tried first; the full search runs only when none is close."""
        p = np.asarray(position)[None, :]

        def score(idx, lane):
            s, lat = _lane_coords(lane, p)
            s, lat = float(s[0]), float(lat[0])
            d = abs(lat) + max(s - lane.length, 0) + max(0 - s, 0)
            if heading is not None:
                d += 1.0 * abs(_wrap(lane.heading_at(min(max(s, 0.0), lane.length)) - heading))
            return d

        if near is not None:
            cands = {near: self.network.get_lane(near)}
            for lane, _ in self._connected(near)[1:]:
                cands[self._lane_index_of[id(lane)]] = lane
            for idx in self.network.side_lanes(near):
                cands[idx] = self.network.get_lane(idx)
            best = min(cands, key=lambda i: score(i, cands[i]))
            lane = cands[best]
            if score(best, lane) < 0.5 * lane.width_at(0):
                # Accept only if no other lane could be closer: inside the lane and aligned with it.
                return best
        best, best_d = None, np.inf
        for idx, lane in self._all_lanes:
            d = score(idx, lane)
            if d < best_d:
                best, best_d = idx, d
        return best

    def _refresh(self) -> None:
        key = (self._tick, len(self.vehicles), len(self.objects))  # hooks may add actors within a tick
        if self._cache_tick == key:
            return
        self._entities = [v for v in self.vehicles] + [o for o in self.objects]
        self._pos = np.array([e.position for e in self._entities]) if self._entities else np.zeros((0, 2))
        self._half_widths = np.array([e.WIDTH / 2 for e in self._entities]) if self._entities else np.zeros(0)
        self._index_of = {id(e): k for k, e in enumerate(self._entities)}
        self._lane_cache = {}
        self._cache_tick = key

    def _coords_on(self, lane: AbstractLane) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        key = id(lane)
        hit = self._lane_cache.get(key)
        if hit is None:
            s, lat = _lane_coords(lane, self._pos)
            # An actor is on the lane when its footprint reaches within 0.3 m of the lane's edge.
            half = lane.width_at(0) / 2 + 0.3 + self._half_widths
            on = (np.abs(lat) <= half) & (s >= -5.0) & (s < lane.length + 5.0)
            hit = (s, lat, on)
            self._lane_cache[key] = hit
        return hit

    def _connected(self, lane_index: LaneIndex) -> list[tuple[AbstractLane, float]]:
        """The lane, the lanes that continue it and the lanes that lead into it, with longitudinal offsets into
        its frame. A continuation is chosen by geometry — on each next (previous) road, the lane that starts (ends)
        where this one ends (starts), within 1 m — not by lane id as highway-env does, which links an on-ramp to
        the highway's leftmost lane and, through a shared node, a lane to the opposite lane (a U-turn)."""
        if lane_index not in self._next_lanes:
            _from, _to, _id = lane_index
            lane = self.network.get_lane(lane_index)
            end, start = lane.position(lane.length, 0.0), lane.position(0.0, 0.0)
            nxt, prv = [], []
            for lanes in self.network.graph.get(_to, {}).values():
                d = [np.linalg.norm(nl.position(0.0, 0.0) - end) for nl in lanes]
                k = int(np.argmin(d))
                if d[k] < 1.0:
                    nxt.append((lanes[k], lane.length))
            for to_dict in self.network.graph.values():
                lanes = to_dict.get(_from)
                if not lanes:
                    continue
                d = [np.linalg.norm(pl.position(pl.length, 0.0) - start) for pl in lanes]
                k = int(np.argmin(d))
                if d[k] < 1.0:
                    prv.append((lanes[k], -lanes[k].length))
            self._next_lanes[lane_index] = nxt
            self._prev_lanes[lane_index] = prv
        return [(self.network.get_lane(lane_index), 0.0)] + self._next_lanes[lane_index] + self._prev_lanes[lane_index]

    def neighbour_vehicles(self, vehicle, lane_index: LaneIndex = None):
        """Preceding and following actor of `vehicle` on `lane_index` (default: its lane), searching the lane and
        the lanes connected to it, as highway-env does with `neighbour_vehicles_connected_lanes`."""
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        self._refresh()
        lane = self.network.get_lane(lane_index)
        s_ego = float(_lane_coords(lane, np.asarray(vehicle.position)[None, :])[0][0])
        n = len(self._entities)
        s_best = np.full(n, np.nan)
        for search_lane, offset in self._connected(lane_index):
            s, _, on = self._coords_on(search_lane)
            take = on & np.isnan(s_best)
            s_best[take] = s[take] + offset
        v_front = v_rear = None
        valid = ~np.isnan(s_best)
        k_self = self._index_of.get(id(vehicle))
        if k_self is not None:
            valid[k_self] = False
        if getattr(vehicle, "ignores_crossing", False) and valid.any():
            # A priority-taking driver does not brake for actors crossing its lane (they must give way).
            h = lane.heading_at(0.0)
            for k in np.flatnonzero(valid):
                e = self._entities[k]
                if e.speed > 0.5 and abs(_wrap(e.heading - h)) > np.pi / 3:
                    valid[k] = False
        if valid.any():
            ahead = valid & (s_best >= s_ego)
            behind = valid & (s_best < s_ego)
            if ahead.any():
                v_front = self._entities[int(np.flatnonzero(ahead)[np.argmin(s_best[ahead])])]
            if behind.any():
                v_rear = self._entities[int(np.flatnonzero(behind)[np.argmax(s_best[behind])])]
        return v_front, v_rear

    # ------------------------------------------------------------------------------------------ stepping
    def act(self) -> None:
        """Background decisions (IDM/MOBIL, rules, scripts); the last decision is held between decision steps."""
        if self._tick % self.decision_every:
            return
        for v in self.vehicles:
            if not isinstance(v, EgoVehicle):
                v.act()

    def step(self, dt: float) -> None:
        for v in self.vehicles:
            v.step(dt)
        for o in self.objects:
            if isinstance(o, Pedestrian):
                o.step(dt)
        self.time += dt
        self._tick += 1
        self._detect_collisions()

    def _detect_collisions(self) -> None:
        ents = [e for e in self.vehicles + self.objects]
        if len(ents) < 2:
            return
        pos = np.array([e.position for e in ents])
        diag = np.array([e.diagonal for e in ents])
        dist = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)
        close = dist < (diag[:, None] + diag[None, :]) / 2
        ii, jj = np.nonzero(np.triu(close, 1))
        contacts_now: set[int] = set()
        self.new_contacts = []
        for i, j in zip(ii, jj):
            a, b = ents[i], ents[j]
            if isinstance(a, StaticObstacle) and isinstance(b, StaticObstacle):
                continue
            if not _obb_overlap(a.position, a.heading, (a.LENGTH, a.WIDTH), b.position, b.heading, (b.LENGTH, b.WIDTH)):
                continue
            if a is self.ego or b is self.ego:
                other = b if a is self.ego else a
                contacts_now.add(other.actor_id)
                if other.actor_id not in self._in_contact:
                    cls = getattr(other, "actor_class", ActorClass.STATIC)
                    self.new_contacts.append(Contact(other.actor_id, cls, float(self.ego.speed), self.ego.position.copy()))
                if isinstance(other, TrafficVehicle):
                    other.crashed = True
            # Contacts between background actors are ignored: they are scripted traffic, and a conflict between
            # two of them is an artefact of the traffic model that would otherwise block the road for good.
        self._in_contact = contacts_now


class IdAllocator:
    """Hands out actor ids (the ego is 0)."""

    def __init__(self, start: int = 1):
        self.next = start

    def __call__(self) -> int:
        k = self.next
        self.next += 1
        return k


class World:
    """Everything the simulator knows about one episode: the road, the ego, the scenario, hooks and the clock.

    This is privileged state: only the expert and the environment's bookkeeping may read it.
    """

    def __init__(self, road: CrispRoad, scenario, ego: EgoVehicle, route, tracker):
        self.road = road
        self.scenario = scenario
        self.ego = ego
        self.route = route
        self.tracker = tracker
        self.ids = IdAllocator(1)
        self.hooks: list = []

    @property
    def time(self) -> float:
        return self.road.time

    def actors(self) -> list:
        """Every actor but the ego: vehicles first, then objects (pedestrians, obstacles)."""
        return [v for v in self.road.vehicles if v is not self.ego] + list(self.road.objects)
