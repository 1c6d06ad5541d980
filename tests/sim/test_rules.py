"""Traffic lights and stop signs: light cycles and the stop gaps that bind background vehicles."""

from __future__ import annotations

import numpy as np
import pytest
from highway_env.road.lane import StraightLane
from highway_env.road.road import RoadNetwork

from crispdrive.sim.actors import TrafficVehicle
from crispdrive.sim.rules import GREEN, RED, YELLOW, StopSign, TrafficLight, TrafficRules
from crispdrive.sim.world import CrispRoad

MAIN = ("s0", "s1", 0)  # along +x from (0, 0) to (200, 0)
CROSS = ("p0", "p1", 0)  # along +y at x = 104, crossing MAIN at (104, 0)
OTHER = ("q0", "q1", 0)  # parallel to MAIN at y = 30 (no rules)
LENGTH = 4.6  # TrafficVehicle default


def light(s_stop=100.0, lane=MAIN, green=10.0, yellow=3.0, cycle=30.0, offset=5.0, light_id=0) -> TrafficLight:
    return TrafficLight(light_id, lane, s_stop, green, yellow, cycle, offset, np.zeros(2))


def sign(s_stop=100.0, priority=(CROSS,), conflict=(104.0, 0.0), sign_id=7) -> StopSign:
    return StopSign(sign_id, MAIN, s_stop, np.zeros(2), list(priority),
                    None if conflict is None else np.asarray(conflict, float))


def make_road(rules: TrafficRules) -> CrispRoad:
    net = RoadNetwork()
    net.add_lane("s0", "s1", StraightLane([0.0, 0.0], [200.0, 0.0]))
    net.add_lane("p0", "p1", StraightLane([104.0, -100.0], [104.0, 100.0]))
    net.add_lane("q0", "q1", StraightLane([0.0, 30.0], [200.0, 30.0]))
    return CrispRoad(net, rules, sim_hz=20.0)


def add_vehicle(road: CrispRoad, xy, heading=0.0, speed=10.0, actor_id=1, **kw) -> TrafficVehicle:
    v = TrafficVehicle(road, np.asarray(xy, float), heading, speed, actor_id=actor_id, **kw)
    road.vehicles.append(v)
    return v


# ----------------------------------------------------------------------------------------------- light cycle
@pytest.mark.parametrize("t, state, ttg", [
    (5.0, GREEN, 0.0),  # offset: the cycle starts at t = 5
    (14.9, GREEN, 0.0),
    (15.0, YELLOW, 20.0),
    (17.9, YELLOW, 30.0 - 12.9),
    (18.0, RED, 17.0),
    (30.0, RED, 5.0),
    (34.9, RED, 0.1),
    (35.0, GREEN, 0.0),  # next cycle
    (4.0, RED, 1.0),  # before the offset: local time (4 - 5) mod 30 = 29
    (0.0, RED, 5.0),
    (65.0 + 11.0, YELLOW, 30.0 - 11.0),  # two cycles later
])
def test_light_cycle_with_offset(t, state, ttg):
    tl = light()
    assert tl.state(t) == state
    assert tl.time_to_green(t) == pytest.approx(ttg)


def test_light_fractions_over_a_cycle():
    tl = light(green=12.0, yellow=2.0, cycle=40.0, offset=-7.0)
    ts = np.arange(0.0, 40.0, 0.01)
    states = [tl.state(t) for t in ts]
    assert states.count(GREEN) == pytest.approx(1200, abs=1)
    assert states.count(YELLOW) == pytest.approx(200, abs=1)
    assert states.count(RED) == pytest.approx(2600, abs=1)
    # time_to_green is 0 exactly when green, positive otherwise, and counts down at 1 s/s while red.
    for t in ts[::37]:
        assert (tl.time_to_green(t) == 0.0) == (tl.state(t) == GREEN)
    t_red = 20.0  # local time (20 + 7) mod 40 = 27 s: red, 13 s to green
    assert tl.state(t_red) == RED and tl.time_to_green(t_red) == pytest.approx(13.0)
    assert tl.time_to_green(t_red + 4.0) == pytest.approx(9.0)


# ------------------------------------------------------------------------------------------------- lights
def test_red_binds_with_bumper_gap():
    rules = TrafficRules(lights=[light()])
    road = make_road(rules)
    v = add_vehicle(road, [60.0, 0.0])
    assert v.lane_index == MAIN
    road.time = 20.0  # red
    assert rules.stop_gap(v) == pytest.approx(100.0 - 60.0 - LENGTH / 2)


def test_green_does_not_bind():
    rules = TrafficRules(lights=[light()])
    road = make_road(rules)
    v = add_vehicle(road, [60.0, 0.0])
    road.time = 6.0
    assert rules.stop_gap(v) is None


@pytest.mark.parametrize("x, speed, binds", [
    (60.0, 10.0, True),  # gap 37.7 m > 10² / 6 = 16.7 m: can stop comfortably -> must stop
    (90.0, 10.0, False),  # gap 7.7 m < 16.7 m: too late to stop, go through
    (85.0, 7.0, True),  # gap 12.7 m > 49 / 6 = 8.2 m
    (85.0, 9.0, False),  # gap 12.7 m < 81 / 6 = 13.5 m
])
def test_yellow_binds_only_when_a_comfortable_stop_is_possible(x, speed, binds):
    rules = TrafficRules(lights=[light()])
    road = make_road(rules)
    v = add_vehicle(road, [x, 0.0], speed=speed)
    road.time = 16.0  # yellow
    gap = rules.stop_gap(v)
    if binds:
        assert gap == pytest.approx(100.0 - x - LENGTH / 2)
    else:
        assert gap is None


def test_red_after_the_line():
    rules = TrafficRules(lights=[light()])
    road = make_road(rules)
    road.time = 20.0
    v = add_vehicle(road, [98.5, 0.0])  # bumper 0.8 m past the line: still held, gap clamped to 0
    assert rules.stop_gap(v) == 0.0
    v2 = add_vehicle(road, [101.0, 0.0], actor_id=2)  # bumper 3.3 m past the line: not bound any more
    assert rules.stop_gap(v2) is None


def test_ignore_lights_is_never_bound():
    rules = TrafficRules(lights=[light()])
    road = make_road(rules)
    v = add_vehicle(road, [60.0, 0.0], ignore_lights=True)
    for t in (6.0, 16.0, 20.0, 30.0):
        road.time = t
        assert rules.stop_gap(v) is None


def test_lights_on_other_lanes_do_not_bind():
    rules = TrafficRules(lights=[light(lane=OTHER)])
    road = make_road(rules)
    v = add_vehicle(road, [60.0, 0.0])
    road.time = 20.0
    assert rules.stop_gap(v) is None
    assert rules.on_lane(OTHER) == rules.lights and rules.on_lane(MAIN) == []


def test_nearest_binding_line_wins():
    far_red = light(s_stop=150.0, light_id=1)
    near = light(s_stop=100.0, light_id=2, offset=20.0)  # at t = 20: local 0, green
    rules = TrafficRules(lights=[far_red, near])
    road = make_road(rules)
    v = add_vehicle(road, [60.0, 0.0])
    road.time = 20.0
    assert rules.stop_gap(v) == pytest.approx(150.0 - 60.0 - LENGTH / 2)  # the near light is green
    road.time = 48.0  # both red now (far: local 13 s, near: local 28 s)
    assert near.state(48.0) == RED and far_red.state(48.0) == RED
    assert rules.stop_gap(v) == pytest.approx(100.0 - 60.0 - LENGTH / 2)


def test_vehicle_length_enters_the_gap():
    rules = TrafficRules(lights=[light()])
    road = make_road(rules)
    v = add_vehicle(road, [60.0, 0.0], length=10.0)
    road.time = 20.0
    assert rules.stop_gap(v) == pytest.approx(35.0)


# ------------------------------------------------------------------------------------------------ stop signs
def test_stop_sign_binds_until_stopped_and_waited():
    rules = TrafficRules(signs=[sign()], stop_wait=1.0)
    road = make_road(rules)
    v = add_vehicle(road, [60.0, 0.0], speed=8.0)
    road.time = 3.0
    assert rules.stop_gap(v) == pytest.approx(100.0 - 60.0 - LENGTH / 2)
    assert v.stop_served == {}  # moving far from the line: not served
    # Stopped close to the line (gap 1.7 m, speed 0.1 m/s): served now, still bound.
    v.position = np.array([96.0, 0.0])
    v.speed = 0.1
    road.time = 10.0
    assert rules.stop_gap(v) == pytest.approx(1.7)
    assert v.stop_served == {7: 10.0}
    road.time = 10.9
    assert rules.stop_gap(v) == pytest.approx(1.7)  # waiting stop_wait
    road.time = 11.1
    assert rules.stop_gap(v) is None  # waited, priority lanes empty
    assert v.stop_served == {7: 10.0}  # served once, not re-stamped


def test_stop_sign_not_served_when_stopped_far_from_the_line():
    rules = TrafficRules(signs=[sign()])
    road = make_road(rules)
    v = add_vehicle(road, [85.0, 0.0], speed=0.0)  # gap 12.7 m
    for t in (1.0, 5.0, 60.0):
        road.time = t
        assert rules.stop_gap(v) == pytest.approx(12.7)
    assert v.stop_served == {}


def test_stop_sign_not_served_while_rolling():
    rules = TrafficRules(signs=[sign()])
    road = make_road(rules)
    v = add_vehicle(road, [96.0, 0.0], speed=0.5)  # gap 1.7 m but faster than 0.3 m/s
    road.time = 2.0
    assert rules.stop_gap(v) == pytest.approx(1.7)
    assert v.stop_served == {}


def test_ignore_signs_is_never_bound():
    rules = TrafficRules(signs=[sign()])
    road = make_road(rules)
    v = add_vehicle(road, [60.0, 0.0], ignore_signs=True)
    road.time = 1.0
    assert rules.stop_gap(v) is None


def served_vehicle(rules: TrafficRules, road: CrispRoad) -> TrafficVehicle:
    v = add_vehicle(road, [96.0, 0.0], speed=0.0)
    road.time = 10.0
    assert rules.stop_gap(v) == pytest.approx(1.7)
    road.time = 12.0  # stop_wait (1 s) is over
    return v


@pytest.mark.parametrize("xy, heading, speed, clear", [
    ((104.0, -50.0), np.pi / 2, 10.0, True),  # 50 m at 10 m/s: 5 s > gap_time 4.5 s
    ((104.0, -40.0), np.pi / 2, 10.0, False),  # 4 s < 4.5 s
    ((104.0, -80.0), np.pi / 2, 20.0, False),  # 4 s
    ((104.0, -7.0), np.pi / 2, 0.0, False),  # standing within 8 m of the conflict point
    ((104.0, -20.0), np.pi / 2, 0.3, True),  # creeping slower than 0.5 m/s, 20 m away
    ((104.0, 20.0), np.pi / 2, 10.0, True),  # moving away beyond 8 m
    ((104.0, 6.0), np.pi / 2, 10.0, False),  # moving away but still within 8 m
])
def test_stop_sign_priority_traffic(xy, heading, speed, clear):
    rules = TrafficRules(signs=[sign()], stop_wait=1.0, gap_time=4.5)
    road = make_road(rules)
    v = served_vehicle(rules, road)
    other = add_vehicle(road, xy, heading=heading, speed=speed, actor_id=2)
    assert other.lane_index == CROSS
    assert rules.priority_clear(rules.signs[0], road, exclude=v) is clear
    assert (rules.stop_gap(v) is None) is clear
    if not clear:
        assert rules.stop_gap(v) == pytest.approx(1.7)


def test_priority_ignores_vehicles_on_other_lanes():
    rules = TrafficRules(signs=[sign()])
    road = make_road(rules)
    v = served_vehicle(rules, road)
    add_vehicle(road, [110.0, 30.0], heading=np.pi, speed=15.0, actor_id=2)  # on OTHER, not a priority lane
    add_vehicle(road, [97.0, 0.0], speed=0.0, actor_id=3)  # on MAIN, 7 m from the conflict point
    assert rules.stop_gap(v) is None


def test_priority_clear_without_conflict_point():
    rules = TrafficRules(signs=[sign(conflict=None)])
    road = make_road(rules)
    add_vehicle(road, [104.0, -5.0], heading=np.pi / 2, speed=10.0, actor_id=2)
    assert rules.priority_clear(rules.signs[0], road)


def test_priority_excludes_the_vehicle_itself():
    s = sign(priority=(MAIN,), conflict=(100.0, 0.0))
    rules = TrafficRules(signs=[s])
    road = make_road(rules)
    v = add_vehicle(road, [96.0, 0.0], speed=0.0)
    assert not rules.priority_clear(s, road)  # v itself is on MAIN within 8 m
    assert rules.priority_clear(s, road, exclude=v)


def test_sign_and_light_on_one_lane():
    rules = TrafficRules(lights=[light(s_stop=150.0)], signs=[sign(s_stop=100.0)])
    road = make_road(rules)
    v = add_vehicle(road, [60.0, 0.0])
    road.time = 20.0  # light red, sign unserved: the sign is nearer
    assert rules.stop_gap(v) == pytest.approx(37.7)
    v.stop_served[7] = 0.0  # long served and no priority traffic: now the red light binds
    assert rules.stop_gap(v) == pytest.approx(150.0 - 60.0 - LENGTH / 2)
