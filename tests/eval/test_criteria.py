"""Per-route criteria: infractions, penalties, de-duplication, status, leaderboard record layout."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from crispdrive.eval.criteria import (INFRACTION_KEYS, PENALTY, RouteRecord, from_leaderboard_dict, is_success,
                                      score_route)
from crispdrive.eval.log import RouteLog

DT = 0.1


def make_log(T: int = 100, speed=10.0, *, route_length: float | None = None, completion=None, events=(),
             end_reason: str = "route_completed", outside=None, background=np.nan, acceleration=None,
             angular_velocity=None, heading=0.0, junction_completion=None, abilities=("merging",),
             route_id: str = "test/S/1000000", scenario: str = "S", seed: int = 1000000) -> RouteLog:
    """A straight route driven at `speed` (scalar or (T,)); completion = driven distance / route length."""
    speed = np.broadcast_to(np.asarray(speed, dtype=float), (T,)).copy()
    step = speed * DT
    distance = np.cumsum(step)
    if route_length is None:
        route_length = float(distance[-1]) if T and distance[-1] > 0 else 1.0
    if completion is None:
        completion = np.clip(100.0 * distance / route_length, 0.0, 100.0)
    heading = np.broadcast_to(np.asarray(heading, dtype=float), (T,))
    fwd = np.stack([np.cos(heading), np.sin(heading), np.zeros(T)], axis=1)
    right = np.stack([-np.sin(heading), np.cos(heading), np.zeros(T)], axis=1)
    return RouteLog(
        route_id=route_id, scenario=scenario, seed=seed, abilities=tuple(abilities), route_length=route_length,
        control_dt=DT, completion=np.broadcast_to(np.asarray(completion, dtype=float), (T,)).copy(),
        distance=distance, speed=speed,
        acceleration=np.zeros((T, 3)) if acceleration is None else np.asarray(acceleration, dtype=float),
        angular_velocity=np.zeros((T, 3)) if angular_velocity is None else np.asarray(angular_velocity, dtype=float),
        forward=fwd, right=right,
        outside_lane=np.zeros(T, bool) if outside is None else np.asarray(outside, dtype=bool),
        step_length=step, background_speed=np.broadcast_to(np.asarray(background, dtype=float), (T,)).copy(),
        events=list(events), end_reason=end_reason, junction_completion=junction_completion)


def collision(step: int, actor_class: str = "vehicle", actor_id: int = 12, x: float = 10.0, y: float = 2.0,
              ego_speed: float = 4.0) -> dict:
    return {"step": step, "type": "collision", "actor_class": actor_class, "actor_id": actor_id,
            "ego_speed": ego_speed, "x": x, "y": y, "time": (step + 1) * DT}


def event(step: int, kind: str, **fields) -> dict:
    return {"step": step, "type": kind, "time": (step + 1) * DT, **fields}


# ------------------------------------------------------------------------------------------------ clean route

def test_clean_route_is_perfect():
    rec = score_route(make_log())
    assert rec.status == "Perfect"
    assert rec.scores == {"score_route": 100.0, "score_penalty": 1.0, "score_composed": 100.0}
    assert set(rec.infractions) == set(INFRACTION_KEYS)
    assert all(v == [] for v in rec.infractions.values())
    assert rec.num_infractions == 0
    assert is_success(rec)
    assert rec.meta["scenario"] == "S" and rec.meta["seed"] == 1000000 and rec.meta["abilities"] == ["merging"]
    assert rec.meta["duration_s"] == pytest.approx(10.0)
    assert rec.meta["end_reason"] == "route_completed"
    assert rec.meta["efficiency"] == 100.0  # no background vehicles
    assert rec.meta["comfort_bench2drive"] == 1.0 and rec.meta["comfort_corrected"] == 1.0


# ------------------------------------------------------------------------------------------------ collisions

def test_vehicle_collision_ends_route():
    log = make_log(completion=np.linspace(0.3, 30.0, 100), events=[collision(99, ego_speed=4.0)],
                   end_reason="collision")
    rec = score_route(log)
    assert rec.scores["score_penalty"] == pytest.approx(0.6)
    assert rec.scores["score_route"] == pytest.approx(30.0)
    assert rec.scores["score_composed"] == pytest.approx(18.0)
    assert rec.status == "Failed - Agent collided"
    assert rec.infractions["collisions_vehicle"] == [
        "Agent collided against object with type=vehicle and id=12 at (x=10.000, y=2.000) with ego speed=4.00 m/s"]
    assert rec.num_infractions == 1
    assert not is_success(rec)


@pytest.mark.parametrize("actor_class, key, coef", [
    ("pedestrian", "collisions_pedestrian", 0.5),
    ("static", "collisions_layout", 0.65),
    ("vehicle", "collisions_vehicle", 0.6),
    ("emergency", "collisions_vehicle", 0.6),  # an emergency vehicle counts as a vehicle
])
def test_collision_coefficients(actor_class, key, coef):
    rec = score_route(make_log(events=[collision(50, actor_class)]))
    assert rec.scores["score_penalty"] == pytest.approx(coef)
    assert rec.scores["score_composed"] == pytest.approx(100.0 * coef)
    assert len(rec.infractions[key]) == 1
    assert f"type={actor_class}" in rec.infractions[key][0]
    assert rec.status == "Completed"  # the route reached its end, with an infraction
    assert sum(len(v) for v in rec.infractions.values()) == 1


def test_two_collisions_multiply():
    rec = score_route(make_log(events=[collision(10, actor_id=1), collision(12, actor_id=2)]))
    assert rec.scores["score_penalty"] == pytest.approx(0.36)
    assert len(rec.infractions["collisions_vehicle"]) == 2


@pytest.mark.parametrize("dstep, dx, expected", [
    (20, 0.0, 1),  # same actor, 2 s later, same place: duplicate
    (20, 20.0, 1),  # 2 s later but 20 m away: still within 5 s -> duplicate
    (100, 0.0, 1),  # 10 s later but within 5 m -> duplicate
    (100, 20.0, 2),  # 10 s later and 20 m away: a new collision
])
def test_collision_deduplication(dstep, dx, expected):
    log = make_log(T=150, events=[collision(10, x=0.0, y=0.0), collision(10 + dstep, x=dx, y=0.0)])
    rec = score_route(log)
    assert len(rec.infractions["collisions_vehicle"]) == expected
    assert rec.scores["score_penalty"] == pytest.approx(0.6 ** expected)


def test_dedup_is_per_actor():
    # a different actor at the same place and time is always a new collision
    rec = score_route(make_log(events=[collision(10, actor_id=1), collision(10, actor_id=2)]))
    assert rec.scores["score_penalty"] == pytest.approx(0.36)


def test_dedup_compares_with_registered_collisions_only():
    # t=1.1 registered, t=4.1 skipped (3 s), t=7.1: 6 s after the registered one, 20 m from it -> registered;
    # comparing with the skipped t=4.1 contact instead would have dropped it.
    evs = [collision(10, x=0.0), collision(40, x=10.0), collision(70, x=20.0)]
    rec = score_route(make_log(events=evs))
    assert len(rec.infractions["collisions_vehicle"]) == 2


def test_unknown_actor_class_raises():
    with pytest.raises(ValueError, match="actor_class"):
        score_route(make_log(events=[collision(3, actor_class="bicycle")]))


# ------------------------------------------------------------------------------------------------ rules

def test_red_light():
    rec = score_route(make_log(events=[event(30, "red_light", light_id=3, x=31.0, y=0.0)]))
    assert rec.scores["score_penalty"] == pytest.approx(0.7)
    assert rec.infractions["red_light"] == ["Agent ran a red light 3 at (x=31.000, y=0.000)"]
    assert rec.status == "Completed"
    assert not is_success(rec)


def test_stop_sign_roll_through():
    rec = score_route(make_log(events=[event(30, "stop_sign", sign_id=5, x=31.0, y=0.0)]))
    assert rec.scores["score_penalty"] == pytest.approx(0.8)
    assert rec.infractions["stop_infraction"] == ["Agent ran a stop with id=5 at (x=31.000, y=0.000)"]
    assert not is_success(rec)


def test_yield_emergency_vehicle():
    rec = score_route(make_log(events=[event(70, "yield_emergency_vehicle", actor_id=9)]))
    assert rec.scores["score_penalty"] == pytest.approx(0.7)
    assert len(rec.infractions["yield_emergency_vehicle_infractions"]) == 1
    assert "id=9" in rec.infractions["yield_emergency_vehicle_infractions"][0]


def test_scenario_timeout_fails_success_but_keeps_rc():
    rec = score_route(make_log(events=[event(60, "scenario_timeout")]))
    assert rec.scores["score_route"] == 100.0
    assert rec.scores["score_penalty"] == pytest.approx(0.7)
    assert rec.scores["score_composed"] == pytest.approx(70.0)
    assert rec.status == "Completed"
    assert not is_success(rec)


def test_penalties_of_different_kinds_multiply():
    evs = [collision(5, "pedestrian"), event(20, "red_light"), event(40, "stop_sign"), event(60, "scenario_timeout")]
    rec = score_route(make_log(events=evs))
    assert rec.scores["score_penalty"] == pytest.approx(0.5 * 0.7 * 0.8 * 0.7)


# ------------------------------------------------------------------------------------------------ route end

def test_half_route_blocked():
    log = make_log(route_length=200.0, events=[event(40, "red_light"), event(99, "agent_blocked")],
                   end_reason="agent_blocked")  # 100 steps at 10 m/s = 100 m of a 200 m route
    rec = score_route(log)
    assert rec.scores["score_route"] == pytest.approx(50.0)
    assert rec.status == "Failed - Agent got blocked"
    assert rec.scores["score_composed"] == pytest.approx(50.0 * 0.7)
    assert len(rec.infractions["vehicle_blocked"]) == 1
    assert rec.infractions["vehicle_blocked"][0].startswith("Agent got blocked")
    assert not is_success(rec)


@pytest.mark.parametrize("end_reason, status, key", [
    ("route_deviation", "Failed - Agent deviated from the route", "route_dev"),
    ("agent_blocked", "Failed - Agent got blocked", "vehicle_blocked"),
    ("route_timeout", "Failed - Agent timed out", "route_timeout"),
    ("tick_cap", "Failed - Agent timed out", "route_timeout"),
    ("max_steps", "Failed", None),
])
def test_failed_statuses(end_reason, status, key):
    for evs in ([event(99, end_reason)], []):  # with the event, and derived from end_reason alone
        rec = score_route(make_log(route_length=400.0, events=evs, end_reason=end_reason))
        assert rec.status == status
        assert rec.scores["score_route"] == pytest.approx(25.0)
        assert rec.scores["score_penalty"] == 1.0  # route-ending events carry no coefficient
        if key is not None:
            assert len(rec.infractions[key]) == 1
        assert rec.num_infractions == (0 if key is None else 1)


def test_completed_on_the_timeout_step_is_not_a_success():
    rec = score_route(make_log(events=[event(99, "route_completed"), event(99, "route_timeout")],
                               end_reason="route_timeout"))
    assert rec.scores["score_route"] == 100.0
    assert rec.status == "Completed"  # RC == 100
    assert rec.infractions["route_timeout"]
    assert not is_success(rec)


def test_unknown_end_reason_raises():
    with pytest.raises(ValueError, match="end_reason"):
        score_route(make_log(end_reason="crashed"))


# ------------------------------------------------------------------------------------------------ outside lanes

def test_outside_lane_share_of_distance():
    outside = np.zeros(100, bool)
    outside[:25] = True
    rec = score_route(make_log(outside=outside))
    assert rec.meta["outside_lane_pct"] == pytest.approx(25.0)
    assert rec.scores["score_penalty"] == pytest.approx(0.75)
    assert rec.infractions["outside_route_lanes"] == [
        "Agent went outside its route lanes for about 25.000 percent of the route"]
    assert rec.status == "Completed"


def test_outside_lane_is_distance_weighted_not_step_weighted():
    # half of the steps are outside, but they cover 100 m of 400 m driven -> 25 %
    speed = np.r_[np.full(50, 2.0), np.full(50, 6.0)]
    outside = np.r_[np.ones(50, bool), np.zeros(50, bool)]
    rec = score_route(make_log(speed=speed, outside=outside, events=[event(5, "red_light")]))
    assert rec.meta["outside_lane_pct"] == pytest.approx(25.0)
    assert rec.scores["score_penalty"] == pytest.approx(0.7 * 0.75)


def test_no_outside_message_when_inside():
    rec = score_route(make_log())
    assert rec.infractions["outside_route_lanes"] == []


# ------------------------------------------------------------------------------------------------ success

def test_min_speed_key_present_and_ignored_by_success():
    rec = score_route(make_log())
    assert rec.infractions["min_speed_infractions"] == []
    d = rec.to_leaderboard_dict()
    d["infractions"]["min_speed_infractions"] = ["Average agent speed is 20.0% of the surrounding traffic's one"]
    d["num_infractions"] = 1
    assert is_success(from_leaderboard_dict(d))
    d["infractions"]["red_light"] = ["Agent ran a red light 1 at (x=0.000, y=0.000)"]
    assert not is_success(from_leaderboard_dict(d))


def test_failed_route_without_infractions_is_no_success():
    rec = score_route(make_log(route_length=400.0, end_reason="max_steps"))
    assert rec.num_infractions == 0 and not is_success(rec)


# ------------------------------------------------------------------------------------------------ record layout

def test_leaderboard_dict_round_trip_and_json():
    rec = score_route(make_log(events=[collision(10), event(30, "red_light")], junction_completion=40.0))
    d = rec.to_leaderboard_dict()
    assert list(d) == ["index", "route_id", "status", "infractions", "scores", "meta", "num_infractions"]
    again = from_leaderboard_dict(json.loads(json.dumps(d)))
    assert again == rec
    assert isinstance(again, RouteRecord)
    assert again.meta["junction_completion"] == 40.0


def test_from_leaderboard_dict_accepts_extra_infraction_keys_and_missing_index():
    d = score_route(make_log()).to_leaderboard_dict()
    del d["index"]
    d["infractions"]["some_future_key"] = []
    rec = from_leaderboard_dict(d)
    assert rec.index == 0 and "some_future_key" in rec.infractions


def _good_dict() -> dict:
    return score_route(make_log(T=30)).to_leaderboard_dict()


@pytest.mark.parametrize("field", ["route_id", "status", "infractions", "scores", "meta", "num_infractions"])
def test_missing_top_level_field(field):
    d = _good_dict()
    del d[field]
    with pytest.raises(ValueError, match=field):
        from_leaderboard_dict(d)


@pytest.mark.parametrize("path, value", [
    (("route_id",), 3),
    (("status",), None),
    (("num_infractions",), -1),
    (("num_infractions",), 1.5),
    (("index",), "0"),
    (("infractions",), []),
    (("infractions", "red_light"), "ran a light"),
    (("infractions", "collisions_vehicle"), [1, 2]),
    (("scores",), None),
    (("scores", "score_route"), "100"),
    (("scores", "score_route"), 120.0),
    (("scores", "score_penalty"), 1.5),
    (("scores", "score_composed"), float("nan")),
    (("scores", "score_composed"), True),
    (("meta",), "meta"),
])
def test_bad_field_value(path, value):
    d = _good_dict()
    target = d
    for p in path[:-1]:
        target = target[p]
    target[path[-1]] = value
    with pytest.raises(ValueError, match=path[-1]):
        from_leaderboard_dict(d)


def test_not_a_mapping():
    with pytest.raises(ValueError, match="record"):
        from_leaderboard_dict(["route_id"])


_NESTED = [("infractions", k) for k in INFRACTION_KEYS] + [("scores", k) for k in
                                                          ("score_route", "score_penalty", "score_composed")]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(path=st.sampled_from([(f,) for f in ("route_id", "status", "infractions", "scores", "meta",
                                             "num_infractions")] + _NESTED),
       drop=st.booleans(),
       bad=st.sampled_from([None, -7, "x", [1], {"a": 1}, float("inf")]))
def test_malformed_dicts_raise_naming_field(path, drop, bad):
    d = _good_dict()
    target = d
    for p in path[:-1]:
        target = target[p]
    if drop:
        del target[path[-1]]
    else:
        if path == ("meta",) and isinstance(bad, dict):
            bad = None  # a dict is a valid meta
        if path[-1] in ("route_id", "status") and bad == "x":
            bad = 5  # any non-empty string is a valid id / status
        target[path[-1]] = bad
    with pytest.raises(ValueError, match=path[-1]):
        from_leaderboard_dict(d)


# ------------------------------------------------------------------------------------------------ properties

_PENALISED = [("collision", "vehicle", 0.6), ("collision", "pedestrian", 0.5), ("collision", "static", 0.65),
              ("collision", "emergency", 0.6), ("red_light", None, 0.7), ("stop_sign", None, 0.8),
              ("scenario_timeout", None, 0.7), ("yield_emergency_vehicle", None, 0.7)]


def _events_for(kinds) -> list[dict]:
    evs = []
    for i, (kind, cls, _) in enumerate(kinds):
        step = min(2 * i, 99)
        if kind == "collision":
            evs.append(collision(step, cls, actor_id=100 + i))  # distinct actors: never de-duplicated
        else:
            evs.append(event(step, kind))
    return evs


@settings(max_examples=40, deadline=None)
@given(kinds=st.lists(st.sampled_from(_PENALISED), max_size=6), extra=st.sampled_from(_PENALISED),
       n_out=st.integers(0, 100), rc=st.floats(0.0, 100.0))
def test_penalties_multiply(kinds, extra, n_out, rc):
    outside = np.arange(100) < n_out
    completion = np.linspace(0.0, rc, 100)
    end = "route_completed" if rc == 100.0 else "agent_blocked"
    base = score_route(make_log(completion=completion, outside=outside, events=_events_for(kinds), end_reason=end))
    expected = math.prod(c for _, _, c in kinds) * (1.0 - n_out / 100.0)
    assert base.scores["score_penalty"] == pytest.approx(expected, abs=1e-12)
    assert base.scores["score_composed"] == pytest.approx(rc * expected, abs=1e-9)
    assert 0.0 <= base.scores["score_composed"] <= 100.0
    more = score_route(make_log(completion=completion, outside=outside, events=_events_for(kinds + [extra]),
                                end_reason=end))
    assert more.scores["score_composed"] <= base.scores["score_composed"] + 1e-12
    assert more.scores["score_penalty"] == pytest.approx(expected * extra[2], abs=1e-12)
    assert not is_success(more)


def test_penalty_table_matches_protocol():
    assert PENALTY == {"collisions_pedestrian": 0.5, "collisions_vehicle": 0.6, "collisions_layout": 0.65,
                       "red_light": 0.7, "stop_infraction": 0.8, "scenario_timeouts": 0.7,
                       "yield_emergency_vehicle_infractions": 0.7}


def test_empty_log_and_runner_duration():
    empty = np.zeros(0)
    log = RouteLog("r/0", "S", 1, ("merging",), 100.0, DT, empty, empty, empty, empty, empty, empty, empty,
                   np.zeros(0, bool), empty, empty, end_reason="max_steps")
    rec = score_route(log)
    assert rec.status == "Failed" and rec.scores["score_composed"] == 0.0
    log = make_log()
    log.meta = {"duration_s": 10.05, "style": np.array([0.5, 1.0])}
    rec = score_route(log)
    assert rec.meta["duration_s"] == 10.05 and rec.meta["style"] == [0.5, 1.0]
    json.dumps(rec.to_leaderboard_dict())
