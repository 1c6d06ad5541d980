"""`CrispRoad`: the cached neighbour search against highway-env's own, lane lookup, OBB overlap, contacts."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from highway_env.road.road import Road

from crispdrive.sim import make_env
from crispdrive.sim.actors import ActorClass, EgoVehicle, Pedestrian, StaticObstacle, TrafficVehicle
from crispdrive.sim.expert import Expert
from crispdrive.sim.roads import exit_road, four_way_junction, merge_road, straight_road, two_way_road
from crispdrive.sim.rules import TrafficRules
from crispdrive.sim.world import Contact, CrispRoad, _obb_overlap


def ids(pair) -> tuple:
    return tuple(None if v is None else int(v.actor_id) for v in pair)


def _wrap(x: float) -> float:
    return (x + np.pi) % (2 * np.pi) - np.pi


def reference_neighbours(road, vehicle, lane_index, *, footprint: bool, geometric: bool):
    """highway-env 1.12.1's `Road.neighbour_vehicles` (connected lanes on) written out long-hand, with switches for
    CrispRoad's two documented departures from it:

    footprint    an actor is on a lane when |lat| <= width/2 + 0.3 + its half width (highway-env: width/2 + 1)
    geometric    a connected lane is the lane of the next (previous) road that starts (ends) within 1 m of where
                 the queried lane ends (starts); highway-env takes the lane with the same id (or lane 0), which
                 links on-ramps to the leftmost highway lane and lanes to the opposite lane through a shared node
    """
    lane_index = lane_index or vehicle.lane_index
    net = road.network
    lane = net.get_lane(lane_index)
    _from, _to, _id = lane_index

    def endpoint(l, at_start: bool):
        return l.position(0.0, 0.0) if at_start else l.position(l.length, 0.0)

    def pick(lanes, anchor, at_start: bool):
        if not geometric:
            return lanes[_id] if _id < len(lanes) else lanes[0]
        best = min(lanes, key=lambda l: np.linalg.norm(endpoint(l, at_start) - anchor))
        return best if np.linalg.norm(endpoint(best, at_start) - anchor) < 1.0 else None

    searched = [(lane, 0.0)]
    for lanes in net.graph.get(_to, {}).values():
        if lanes:
            nl = pick(lanes, lane.position(lane.length, 0.0), at_start=True)
            if nl is not None:
                searched.append((nl, lane.length))
    for to_dict in net.graph.values():
        if _from in to_dict and to_dict[_from]:
            pl = pick(to_dict[_from], lane.position(0.0, 0.0), at_start=False)
            if pl is not None:
                searched.append((pl, -pl.length))
    s = lane.local_coordinates(vehicle.position)[0]
    s_front = s_rear = v_front = v_rear = None
    for v in road.vehicles + road.objects:
        if v is vehicle:
            continue
        for search_lane, offset in searched:
            s_v, lat_v = search_lane.local_coordinates(v.position)
            margin = 0.3 + v.WIDTH / 2 if footprint else 1.0
            on = abs(lat_v) <= search_lane.width_at(s_v) / 2 + margin and -5.0 <= s_v < search_lane.length + 5.0
            if not on:
                continue
            s_v += offset
            if s <= s_v and (s_front is None or s_v <= s_front):
                s_front, v_front = s_v, v
            if s_v < s and (s_rear is None or s_v > s_rear):
                s_rear, v_rear = s_v, v
            break
    return v_front, v_rear


# ----------------------------------------------------------------------------------------------------------------
# neighbour_vehicles on real scenario states


@dataclass
class Query:
    scenario: str
    step: int
    vehicle: int
    lane: tuple
    crisp: tuple  # CrispRoad.neighbour_vehicles
    highway: tuple  # highway_env Road.neighbour_vehicles on the same road
    ref_highway: tuple  # reference_neighbours with highway-env's rules
    ref_documented: tuple  # reference_neighbours with the two documented differences


SAMPLE_STEPS = tuple(range(0, 121, 10))


def run_queries(scenario: str, seed: int = 0) -> list[Query]:
    env = make_env(scenario, render_cameras=False)
    env.reset(seed=seed)
    world = env.unwrapped.world
    expert = Expert()
    expert.reset(world, 0)
    road = world.road
    assert isinstance(road, CrispRoad)
    road.neighbour_vehicles_connected_lanes = True
    out: list[Query] = []
    for step in range(SAMPLE_STEPS[-1] + 1):
        if step in SAMPLE_STEPS:
            for v in list(road.vehicles):
                lanes = [v.lane_index] + list(road.network.side_lanes(v.lane_index))
                for li in dict.fromkeys(lanes):
                    out.append(Query(
                        scenario, step, int(v.actor_id), li,
                        ids(road.neighbour_vehicles(v, li)),
                        ids(Road.neighbour_vehicles(road, v, li)),
                        ids(reference_neighbours(road, v, li, footprint=False, geometric=False)),
                        ids(reference_neighbours(road, v, li, footprint=True, geometric=True)),
                    ))
        _, _, terminated, truncated, _ = env.step(expert.act(world))
        if terminated or truncated:
            break
    env.close()
    return out


_CACHE: dict[str, list[Query]] = {}


def queries(scenario: str) -> list[Query]:
    if scenario not in _CACHE:
        _CACHE[scenario] = run_queries(scenario)
    return _CACHE[scenario]


AGREE = ("LaneChangeSlowTraffic", "HardBrake", "CutIn")
DISAGREE = ("HighwayMerge", "HighwayExit")


@pytest.mark.parametrize("scenario", AGREE + DISAGREE)
def test_reference_reproduces_highway_env(scenario):
    """The long-hand reference is faithful: it gives highway-env's answer for every query."""
    qs = queries(scenario)
    assert len(qs) > 50
    bad = [q for q in qs if q.ref_highway != q.highway]
    assert not bad, bad[:5]


def assert_agrees_except_documented(qs: list[Query]) -> None:
    """Each answer is highway-env's, unless a documented difference (footprint margin, continuation) changes it, in which
    case it is the answer with that difference applied."""
    bad = []
    for q in qs:
        if q.ref_documented == q.highway:  # documented differences do not matter for this query
            ok = q.crisp == q.highway
        else:
            ok = q.crisp == q.ref_documented
        if not ok:
            bad.append(q)
    assert not bad, f"{len(bad)} of {len(qs)} queries disagree, e.g. {bad[:3]}"


@pytest.mark.parametrize("scenario", AGREE + DISAGREE)
def test_neighbour_vehicles_matches_highway_env(scenario):
    qs = queries(scenario)
    assert_agrees_except_documented(qs)
    # Not vacuous: most queries are answered identically by both and many find real neighbours.
    same = [q for q in qs if q.crisp == q.highway]
    assert len(same) >= (0.8 if scenario in DISAGREE else 0.9) * len(qs)
    assert sum(q.crisp[0] is not None for q in same) >= 20
    assert sum(q.crisp[1] is not None for q in same) >= 20
    assert len({q.step for q in qs}) >= 5  # several times of the episode
    if scenario in DISAGREE:
        # On the ramp and exit networks the lane-id continuation is what differs (why it was replaced).
        assert any(q.ref_documented != q.highway for q in qs)


# ----------------------------------------------------------------------------------------------------------------
# neighbour_vehicles on hand-made roads


def bare_road(layout) -> CrispRoad:
    road = CrispRoad(layout.network, TrafficRules(), sim_hz=20.0)
    road.neighbour_vehicles_connected_lanes = True
    return road


def car(road, xy, heading=0.0, speed=5.0, actor_id=1, **kw) -> TrafficVehicle:
    v = TrafficVehicle(road, np.asarray(xy, float), heading, speed, actor_id=actor_id, **kw)
    road.vehicles.append(v)
    return v


def both(road, v, lane=None) -> tuple[tuple, tuple]:
    return ids(road.neighbour_vehicles(v, lane)), ids(Road.neighbour_vehicles(road, v, lane))


def test_neighbours_on_a_plain_lane():
    road = bare_road(straight_road(2, 200.0, 10.0))
    me = car(road, [50.0, 4.0], actor_id=1)
    car(road, [80.0, 4.0], actor_id=2)
    car(road, [65.0, 4.0], actor_id=3)
    car(road, [30.0, 4.3], actor_id=4)
    car(road, [10.0, 4.0], actor_id=5)
    car(road, [55.0, 0.0], actor_id=6)  # other lane
    crisp, hw = both(road, me)
    assert crisp == hw == (3, 4)
    crisp, hw = both(road, me, ("s0", "s1", 0))  # projected onto the neighbour lane
    assert crisp == hw == (6, None)
    crisp, hw = both(road, road.vehicles[5])  # the car on lane 0 has nobody ahead or behind on its own lane
    assert crisp == hw == (None, None)


def test_objects_are_neighbours():
    road = bare_road(straight_road(2, 200.0, 10.0))
    me = car(road, [50.0, 4.0], actor_id=1)
    car(road, [65.0, 4.0], actor_id=3)
    road.objects.append(StaticObstacle(road, np.array([58.0, 4.0]), 0.0, actor_id=9, length=4.0, width=2.0,
                                       height=1.5, color=(1, 1, 1)))
    road.objects.append(Pedestrian(road, np.array([40.0, 4.5]), np.pi / 2, 1.2, actor_id=10))
    assert both(road, me) == ((9, 10), (9, 10))


def test_actor_added_after_a_query_is_seen():
    road = bare_road(straight_road(2, 200.0, 10.0))
    me = car(road, [50.0, 4.0], actor_id=1)
    car(road, [80.0, 4.0], actor_id=2)
    assert ids(road.neighbour_vehicles(me)) == (2, None)
    car(road, [60.0, 4.0], actor_id=3)  # spawned by a hook between two queries of one tick
    assert ids(Road.neighbour_vehicles(road, me)) == (3, None)
    assert ids(road.neighbour_vehicles(me)) == (3, None)


def test_neighbours_across_segment_boundaries():
    road = bare_road(straight_road(1, 300.0, 10.0, segments=3))  # edges of 100 m
    me = car(road, [95.0, 0.0], actor_id=1)
    assert me.lane_index == ("s0", "s1", 0)
    car(road, [130.0, 0.0], actor_id=2)  # 30 m into the next edge
    car(road, [40.0, 0.0], actor_id=3)
    mid = car(road, [150.0, 0.0], actor_id=4)
    assert both(road, me) == ((2, 3), (2, 3))
    assert both(road, mid) == ((None, 2), (None, 2))


def test_documented_difference_footprint_margin():
    road = bare_road(straight_road(2, 200.0, 10.0))
    me = car(road, [50.0, 4.0], actor_id=1)
    # A 1.9 m wide car at y = 0.9 is 3.1 m off lane 1's centre: its side is 0.15 m inside lane 1's edge + 0.3 m
    # (CrispRoad: on the lane) but its centre is more than 1 m outside the lane (highway-env: not on it).
    car(road, [60.0, 0.9], actor_id=2)
    assert both(road, me) == ((2, None), (None, None))
    assert ids(reference_neighbours(road, me, None, footprint=True, geometric=True)) == (2, None)
    # A pedestrian (0.6 m wide) 2.8 m off the centre: within highway-env's 1 m, outside CrispRoad's 0.3 m + 0.3 m.
    road.objects.append(Pedestrian(road, np.array([45.0, 4.0 - 2.8]), 0.0, 1.0, actor_id=3))
    assert both(road, me) == ((2, None), (None, 3))
    # Far outside both margins: nobody.
    car(road, [70.0, 0.6], actor_id=4)  # 3.4 m off, side 2.45 m off: outside 2 + 0.3
    assert both(road, me) == ((2, None), (None, 3))


def test_documented_difference_u_turn_through_a_shared_node():
    lay = four_way_junction(10.0)
    road = bare_road(lay)
    j = lay.junctions[0]
    lin = lay.lane(j.incoming[0])  # "o0" -> "ir0": from x = 110 towards the centre, heading -x
    lout = lay.lane(j.outgoing[0])  # "il0" -> "o0": away from the centre, ends at x = 110: shares node "o0"
    me = car(road, lin.position(3.0, 0.0), heading=lin.heading_at(3.0), actor_id=1)
    assert me.lane_index == j.incoming[0]
    car(road, lout.position(lout.length - 2.0, 0.0), heading=lout.heading_at(0.0), actor_id=2)
    # highway-env treats the opposite lane ending at "o0" as leading into ours and finds a rear vehicle; it is
    # a U-turn, not a continuation, so CrispRoad does not.
    assert both(road, me) == ((None, None), (None, 2))


def test_leader_just_past_the_next_edge_is_found():
    road = bare_road(straight_road(1, 60.0, 10.0, segments=3))  # edges of 20 m
    me = car(road, [5.0, 0.0], actor_id=1)
    car(road, [43.0, 0.0], actor_id=2)  # same lane line, 38 m ahead, 3 m into the edge after next
    assert ids(Road.neighbour_vehicles(road, me)) == (2, None)
    assert ids(road.neighbour_vehicles(me)) == (2, None)


def test_neighbour_cache_is_refreshed_every_step():
    road = bare_road(straight_road(1, 200.0, 10.0))
    me = car(road, [50.0, 0.0], speed=0.0, actor_id=1)
    other = car(road, [70.0, 0.0], speed=0.0, actor_id=2)
    assert ids(road.neighbour_vehicles(me)) == (2, None)
    other.position = np.array([30.0, 0.0])
    road.step(0.05)
    assert ids(road.neighbour_vehicles(me)) == ids(Road.neighbour_vehicles(road, me)) == (None, 2)


def test_no_lane_index_gives_nothing():
    road = bare_road(straight_road(1, 200.0, 10.0))
    me = car(road, [50.0, 0.0])
    me.lane_index = None
    assert road.neighbour_vehicles(me) == (None, None)


# ----------------------------------------------------------------------------------------------------------------
# closest_lane_index


LAYOUTS = {
    "straight": lambda: straight_road(3, 200.0, 10.0, segments=2),
    "junction": lambda: four_way_junction(10.0),
    "merge": lambda: merge_road(18.0),
    "exit": lambda: exit_road(18.0),
    "two_way": lambda: two_way_road(200.0, 10.0),
}


@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_closest_lane_index_matches_highway_env(name):
    lay = LAYOUTS[name]()
    road = bare_road(lay)
    net = lay.network
    lanes = [((f, t, i), l) for f, d in net.graph.items() for t, ls in d.items() for i, l in enumerate(ls)]
    rng = np.random.default_rng(1234)
    same = 0
    n = 0
    for _ in range(250):
        _, lane = lanes[int(rng.integers(len(lanes)))]
        s = float(rng.uniform(-4.0, lane.length + 4.0))
        p = lane.position(s, float(rng.uniform(-3.0, 3.0)))
        for heading in (None, lane.heading_at(float(np.clip(s, 0, lane.length))) + float(rng.normal(0.0, 0.3))):
            mine = road.closest_lane_index(p, heading)
            theirs = net.get_closest_lane_index(p, heading)
            d_mine = net.get_lane(mine).distance_with_heading(p, heading)
            d_theirs = net.get_lane(theirs).distance_with_heading(p, heading)
            # Same lane, or an equally close one (ties, e.g. where two edges meet).
            assert d_mine == pytest.approx(d_theirs, abs=1e-9), (p, heading, mine, theirs)
            same += mine == theirs
            n += 1
    assert same >= 0.8 * n


def test_closest_lane_index_hand_cases():
    lay = straight_road(3, 200.0, 10.0)
    road = bare_road(lay)
    assert road.closest_lane_index(np.array([50.0, 0.4])) == ("s0", "s1", 0)
    assert road.closest_lane_index(np.array([50.0, 6.1])) == ("s0", "s1", 2)
    assert road.closest_lane_index(np.array([50.0, 5.9])) == ("s0", "s1", 1)
    lay = two_way_road(200.0, 10.0)
    road = bare_road(lay)
    # Half-way between the two directions the heading decides.
    assert road.closest_lane_index(np.array([50.0, -2.0]), 0.0) == ("f0", "f1", 0)
    assert road.closest_lane_index(np.array([50.0, -2.0]), np.pi) == ("b1", "b0", 0)
    # Even a bit closer to the opposite lane, driving forward keeps the forward lane.
    assert road.closest_lane_index(np.array([50.0, -2.5]), 0.1) == ("f0", "f1", 0)


# ----------------------------------------------------------------------------------------------------------------
# _obb_overlap


def obb(c1, h1, s1, c2, h2, s2) -> bool:
    a = _obb_overlap(np.asarray(c1, float), h1, s1, np.asarray(c2, float), h2, s2)
    b = _obb_overlap(np.asarray(c2, float), h2, s2, np.asarray(c1, float), h1, s1)
    assert a == b  # symmetric
    return a


def test_obb_axis_aligned():
    assert obb([0, 0], 0.0, (4.0, 2.0), [3.9, 0.0], 0.0, (4.0, 2.0))
    assert not obb([0, 0], 0.0, (4.0, 2.0), [4.1, 0.0], 0.0, (4.0, 2.0))
    assert obb([0, 0], 0.0, (4.0, 2.0), [4.0, 0.0], 0.0, (4.0, 2.0))  # touching end to end counts
    assert obb([0, 0], 0.0, (4.0, 2.0), [0.0, 2.0], 0.0, (4.0, 2.0))  # touching side by side
    assert not obb([0, 0], 0.0, (4.0, 2.0), [0.0, 2.05], 0.0, (4.0, 2.0))
    assert obb([0, 0], 0.0, (4.0, 2.0), [0.5, 0.2], 0.0, (1.0, 1.0))  # contained


def test_obb_clearly_separated():
    assert not obb([0, 0], 0.3, (4.6, 1.9), [30.0, -12.0], 2.0, (4.6, 1.9))
    assert not obb([0, 0], np.pi / 2, (4.0, 2.0), [2.5, 0.0], np.pi / 2, (4.0, 2.0))  # rotated: 2 m wide along x


def test_obb_rotated_45():
    r = math.sqrt(2.0)
    # A 2 x 2 square rotated 45 deg reaches sqrt(2) along x: against an axis-aligned 2 x 2 square the gap closes
    # at centre distance 1 + sqrt(2).
    assert obb([0, 0], 0.0, (2.0, 2.0), [1.0 + r - 0.05, 0.0], np.pi / 4, (2.0, 2.0))
    assert not obb([0, 0], 0.0, (2.0, 2.0), [1.0 + r + 0.05, 0.0], np.pi / 4, (2.0, 2.0))
    # Diagonal approach: only the rotated square's own axis separates them (axis-aligned bounding boxes overlap).
    assert not obb([0, 0], 0.0, (2.0, 2.0), [1.9, 1.9], np.pi / 4, (2.0, 2.0))
    assert obb([0, 0], 0.0, (2.0, 2.0), [1.6, 1.6], np.pi / 4, (2.0, 2.0))


def test_obb_long_thin_crossing():
    # Two 10 x 0.5 boards crossing at right angles overlap; parallel 1 m apart they do not.
    assert obb([0, 0], 0.0, (10.0, 0.5), [2.0, 0.0], np.pi / 2, (10.0, 0.5))
    assert not obb([0, 0], 0.0, (10.0, 0.5), [0.0, 1.0], 0.0, (10.0, 0.5))
    # The end of a rotated board pokes into the other's corner region.
    assert obb([0, 0], 0.0, (10.0, 0.5), [5.0 + 4.9 * math.cos(0.5), 4.9 * math.sin(0.5)], 0.5, (10.0, 0.5))


# ----------------------------------------------------------------------------------------------------------------
# contacts


def ego_road(ego_xy=(50.0, 0.0), ego_speed=6.0):
    road = bare_road(straight_road(2, 200.0, 10.0))
    ego = EgoVehicle(road, np.asarray(ego_xy, float), 0.0, ego_speed, max_steer=0.5, max_accel=4.0, max_brake=8.0)
    road.vehicles.append(ego)
    road.ego = ego
    return road, ego


def test_collision_produces_exactly_one_contact():
    road, ego = ego_road(ego_speed=6.0)
    other = car(road, [56.0, 0.0], speed=0.0, actor_id=5)  # ego front bumper at 52.3, other's rear at 53.7
    dt = 0.05
    new = []
    for _ in range(30):
        road.step(dt)
        new.append(list(road.new_contacts))
    counts = [len(c) for c in new]
    assert sum(counts) == 1, counts
    first = next(c for c in new if c)[0]
    k = counts.index(1)
    assert k >= 1  # not at the first tick: 1.4 m apart at 6 m/s
    assert isinstance(first, Contact)
    assert first.actor_id == 5 and first.actor_class == ActorClass.VEHICLE
    assert first.ego_speed == pytest.approx(6.0, abs=0.3)
    assert first.position[0] == pytest.approx(50.0 + 6.0 * dt * (k + 1), abs=0.2)
    assert other.crashed
    assert not ego.crashed  # the ego keeps driving
    # Still overlapping at the end: no repeated contact while the overlap lasts.
    assert 5 in road._in_contact


def test_contact_again_after_separating():
    road, ego = ego_road(ego_speed=0.0)
    obstacle = StaticObstacle(road, np.array([53.0, 0.0]), 0.0, actor_id=8, length=2.0, width=2.0, height=1.0,
                              color=(1, 1, 1))
    road.objects.append(obstacle)  # overlaps the ego (front bumper at 52.3)
    road.step(0.05)
    assert [(c.actor_id, c.actor_class) for c in road.new_contacts] == [(8, ActorClass.STATIC)]
    road.step(0.05)
    assert road.new_contacts == []
    ego.position = np.array([40.0, 0.0])  # separated
    road.step(0.05)
    assert road.new_contacts == [] and road._in_contact == set()
    ego.position = np.array([50.0, 0.0])  # touching again: a new contact
    road.step(0.05)
    assert [c.actor_id for c in road.new_contacts] == [8]
    assert road.new_contacts[0].ego_speed == 0.0


def test_contacts_between_background_actors_are_not_ego_contacts():
    road, ego = ego_road(ego_xy=(10.0, 0.0), ego_speed=0.0)
    a = car(road, [100.0, 4.0], speed=0.0, actor_id=2)
    b = car(road, [103.0, 4.0], speed=0.0, actor_id=3)  # overlapping a
    c = car(road, [140.0, 4.0], speed=0.0, actor_id=4)
    road.step(0.05)
    assert road.new_contacts == []
    # Background-background contacts are ignored by design (see CrispRoad._detect_collisions).
    assert not (a.crashed or b.crashed or c.crashed)


def test_two_simultaneous_contacts():
    road, ego = ego_road(ego_speed=0.0)
    car(road, [54.0, 0.0], speed=0.0, actor_id=2)  # front
    car(road, [46.0, 0.0], speed=0.0, actor_id=3)  # rear
    road.step(0.05)
    assert sorted(c.actor_id for c in road.new_contacts) == [2, 3]
    road.step(0.05)
    assert road.new_contacts == []


def test_env_collision_event_once():
    """Through the environment: drive the ego into a stopped car; one collision event, not one per step."""
    env = make_env("HardBrake", render_cameras=False, collision_ends_episode=False)
    env.reset(seed=0)
    w = env.unwrapped.world
    ego = w.ego
    lane = ego.lane
    s, _ = lane.local_coordinates(ego.position)
    # Park a car 8 m ahead of the ego on its lane, remove everything else.
    w.road.vehicles[:] = [ego]
    w.road.objects[:] = []
    w.hooks[:] = []
    blocker = car(w.road, lane.position(s + 8.0, 0.0), heading=lane.heading_at(s + 8.0), speed=0.0, actor_id=77)
    events = []
    for _ in range(15):
        _, _, terminated, _, info = env.step(np.array([0.0, 0.3]))
        events += [e for e in info.get("events", []) if e["type"] == "collision"]
        assert not terminated or events
    env.close()
    assert len(events) == 1, events
    assert events[0]["actor_id"] == 77 and events[0]["actor_class"] == "vehicle"
    assert blocker.crashed
