"""Efficiency, comfort and benchmark aggregates on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crispdrive.eval.criteria import INFRACTION_KEYS, RouteRecord, is_success, penalty_of, score_route
from crispdrive.eval.metrics import aggregate
from crispdrive.eval.route_metrics import (COMFORT_BOUNDS, comfort_chunks, comfort_signals, is_comfortable,
                                           route_comfort, route_efficiency, segment_efficiency)
from tests.eval.test_criteria import DT, collision, event, make_log

# ------------------------------------------------------------------------------------------------ efficiency


def test_efficiency_faster_than_background():
    assert route_efficiency(make_log(speed=10.0, background=5.0)) == pytest.approx(200.0)


def test_efficiency_no_background_is_100():
    assert route_efficiency(make_log(speed=10.0)) == 100.0


def test_efficiency_drops_segment_above_1000():
    # 200 steps at 10 m/s over 200 m: 10 steps per 10 m segment; the first segment's background is almost stopped
    bg = np.full(200, 5.0)
    bg[:10] = 0.005  # ratio 200000 % -> dropped
    assert route_efficiency(make_log(T=200, speed=10.0, background=bg)) == pytest.approx(200.0)


def test_efficiency_is_mean_over_segments_not_steps():
    # first half of the route at 10 m/s (ratio 200), second half at 5 m/s (ratio 100, twice as many steps)
    speed = np.r_[np.full(50, 10.0), np.full(100, 5.0)]  # 50 m + 50 m
    log = make_log(T=150, speed=speed, background=5.0)
    assert log.route_length == pytest.approx(100.0)
    assert route_efficiency(log) == pytest.approx(150.0)  # a per-step mean would give 133.3


def test_efficiency_mixes_segments_with_and_without_background():
    bg = np.r_[np.full(50, 5.0), np.full(50, np.nan)]
    assert route_efficiency(make_log(speed=10.0, background=bg)) == pytest.approx(150.0)


def test_efficiency_nanmean_within_segment():
    bg = np.full(100, 5.0)
    bg[::2] = np.nan  # every segment still has some background samples
    assert route_efficiency(make_log(speed=10.0, background=bg)) == pytest.approx(200.0)


def test_efficiency_only_reached_segments_count():
    speed = np.r_[np.full(50, 5.0), np.full(50, 10.0)]  # 25 m slow, then 50 m fast: 75 m of a 990 m route
    log = make_log(speed=speed, route_length=990.0, background=5.0)  # segments of 49.5 m: only 0 and 1 reached
    seg0 = 100.0 * (50 * 5.0 + 24 * 10.0) / 74 / 5.0  # 50 slow steps + the fast steps at 26..49 m
    seg1 = 200.0  # steps at 50..75 m
    assert route_efficiency(log) == pytest.approx((seg0 + seg1) / 2)


def test_segment_efficiency_edge_cases():
    assert segment_efficiency(np.array([3.0]), np.array([np.nan])) == 100.0
    assert segment_efficiency(np.array([0.0]), np.array([0.0])) is None  # undefined ratio: dropped
    assert segment_efficiency(np.array([10.0]), np.array([1.0])) == pytest.approx(1000.0)  # kept (not above 1000)
    assert segment_efficiency(np.array([10.1]), np.array([1.0])) is None
    assert route_efficiency(make_log(speed=10.0, background=0.0)) == 100.0  # everything dropped


# ------------------------------------------------------------------------------------------------ comfort


def test_constant_speed_straight_is_comfortable():
    log = make_log(T=100, speed=10.0)
    assert route_comfort(log, "bench2drive") == 1.0
    assert route_comfort(log, "corrected") == 1.0


def _turning_log(T: int = 100, v: float = 5.0, omega: float = 0.5):
    t = np.arange(T) * DT
    heading = omega * t
    acc = v * omega * np.stack([-np.sin(heading), np.cos(heading), np.zeros(T)], axis=1)  # centripetal, 2.5 m/s^2
    ang = np.zeros((T, 3))
    ang[:, 2] = omega
    return make_log(T=T, speed=v, heading=heading, acceleration=acc, angular_velocity=ang)


def test_constant_yaw_rate_corrected_vs_bench2drive():
    log = _turning_log()
    assert route_comfort(log, "corrected") == 1.0  # 0.5 rad/s < 0.95, yaw acceleration 0
    assert route_comfort(log, "bench2drive") == 0.0  # 28.6 deg/s checked against 0.95 and 1.93
    a, w, f, r = log.acceleration[:20], log.angular_velocity[:20], log.forward[:20], log.right[:20]
    b2d = comfort_signals(a, w, f, r, DT, "bench2drive")
    cor = comfort_signals(a, w, f, r, DT, "corrected")
    np.testing.assert_allclose(b2d["yaw_rate"], np.degrees(0.5))
    np.testing.assert_allclose(b2d["yaw_acc"], np.degrees(0.5))
    np.testing.assert_allclose(cor["yaw_rate"], 0.5)
    np.testing.assert_allclose(cor["yaw_acc"], 0.0, atol=1e-9)
    np.testing.assert_allclose(np.abs(cor["lat_acc"]), 2.5, atol=1e-9)
    np.testing.assert_allclose(cor["lon_acc"], 0.0, atol=1e-9)


def test_hard_braking_in_one_chunk_of_three():
    acc = np.zeros((60, 3))
    acc[20:40, 0] = -5.0  # forward is +x
    log = make_log(T=60, acceleration=acc)
    assert route_comfort(log, "corrected") == pytest.approx(2 / 3)
    assert route_comfort(log, "bench2drive") == pytest.approx(2 / 3)


def test_incomplete_last_chunk_is_dropped():
    acc = np.zeros((65, 3))
    acc[20:40, 0] = -5.0
    acc[60:, 0] = -9.0  # only in the dropped 5-step tail
    log = make_log(T=65, acceleration=acc)
    assert comfort_chunks(65) == [(0, 20), (20, 40), (40, 60)]
    assert route_comfort(log, "corrected") == pytest.approx(2 / 3)


@pytest.mark.parametrize("T", [1, 2, 5, 7, 15, 20])
def test_short_episode_scored_once(T):
    assert comfort_chunks(T) == [(0, T)]
    assert route_comfort(make_log(T=T), "corrected") == 1.0
    acc = np.zeros((T, 3))
    acc[:, 0] = -6.0
    assert route_comfort(make_log(T=T, acceleration=acc), "corrected") == 0.0
    assert route_comfort(make_log(T=T, acceleration=acc), "bench2drive") == 0.0


def test_short_episode_is_one_chunk_not_a_share():
    acc = np.zeros((15, 3))
    acc[7:, 0] = -6.0  # only the second half brakes hard: the whole episode is uncomfortable (not 0.5)
    assert route_comfort(make_log(T=15, acceleration=acc), "corrected") == 0.0


def test_jerk_is_the_vector_magnitude():
    # a vertical acceleration ramp: lon/lat accelerations are 0, only the jerk vector sees it
    t = np.arange(20) * DT
    for slope, ok in ((10.0, False), (8.0, True)):
        acc = np.zeros((20, 3))
        acc[:, 2] = slope * (t - t.mean())
        sig = comfort_signals(acc, np.zeros((20, 3)), np.tile([1.0, 0, 0], (20, 1)), np.tile([0, 1.0, 0], (20, 1)),
                              DT, "corrected")
        np.testing.assert_allclose(sig["jerk"], slope, rtol=1e-9)
        np.testing.assert_allclose(sig["lon_jerk"], 0.0, atol=1e-9)
        assert is_comfortable(sig) is ok


def test_longitudinal_jerk():
    t = np.arange(7) * DT  # 0.6 s, one window
    for slope, ok in ((5.0, False), (4.0, True)):
        acc = np.zeros((7, 3))
        acc[:, 0] = slope * (t - t.mean())
        assert route_comfort(make_log(T=7, acceleration=acc), "corrected") == (1.0 if ok else 0.0)


def test_bounds_are_strict():
    n = 5
    base = {k: np.zeros(n) for k in COMFORT_BOUNDS}
    assert is_comfortable(base)
    for name, value in [("lon_acc", 2.40), ("lon_acc", -4.05), ("lat_acc", -4.89), ("jerk", 8.37),
                        ("lon_jerk", 4.13), ("yaw_acc", -1.93), ("yaw_rate", 0.95)]:
        sig = dict(base)
        sig[name] = np.r_[np.zeros(n - 1), value]
        assert not is_comfortable(sig), name
    sig = dict(base)
    sig["lon_acc"] = np.full(n, -4.0)
    assert is_comfortable(sig)


def test_bad_mode_raises():
    with pytest.raises(ValueError, match="carla.*bench2drive"):
        route_comfort(make_log(), "carla")
    with pytest.raises(ValueError, match="mode"):
        aggregate([score_route(make_log())], mode="carla")


# ------------------------------------------------------------------------------------------------ aggregates


def record(rid: str, status: str, rc: float, abilities, infractions=None, junction_completion=None,
           efficiency=100.0, comfort=(1.0, 1.0)) -> RouteRecord:
    infr = {k: [] for k in INFRACTION_KEYS}
    for k, n in (infractions or {}).items():
        infr[k] = [f"{k} #{i}" for i in range(n)]
    p = penalty_of(infr)
    return RouteRecord(route_id=rid, status=status, infractions=infr,
                       scores={"score_route": rc, "score_penalty": p, "score_composed": rc * p},
                       meta={"abilities": list(abilities), "junction_completion": junction_completion,
                             "efficiency": efficiency, "comfort_bench2drive": comfort[0],
                             "comfort_corrected": comfort[1]},
                       num_infractions=sum(len(v) for v in infr.values()))


def hand_records() -> list[RouteRecord]:
    return [
        record("r1", "Perfect", 100.0, ["merging"], efficiency=120.0, comfort=(0.5, 1.0)),
        record("r2", "Completed", 100.0, ["traffic_sign", "emergency_brake"], {"red_light": 1},
               junction_completion=40.0, efficiency=200.0, comfort=(0.0, 0.5)),  # 70, no partial credit
        record("r3", "Failed - Agent got blocked", 60.0, ["traffic_sign"], {"vehicle_blocked": 1},
               junction_completion=40.0, efficiency=80.0),  # 60, past the junction: partial credit
        record("r4", "Failed - Agent collided", 30.0, ["traffic_sign", "merging"], {"collisions_vehicle": 1},
               junction_completion=40.0),  # 18, not past the junction
        record("r5", "Completed", 100.0, ["give_way"], {"scenario_timeouts": 1}),  # 70
        record("r6", "Perfect", 100.0, ["overtaking"], {"min_speed_infractions": 2}),  # 100, a success
    ]


def test_aggregate_hand_made():
    out = aggregate(hand_records(), mode="bench2drive")
    assert out["driving_score"] == pytest.approx((100 + 70 + 60 + 18 + 70 + 100) / 6)
    assert out["success_rate"] == pytest.approx(100 * 2 / 6)
    ab = out["abilities"]
    assert ab["merging"] == pytest.approx(50.0)
    assert ab["overtaking"] == pytest.approx(100.0)
    assert ab["emergency_brake"] == pytest.approx(0.0)
    assert ab["give_way"] == pytest.approx(0.0)
    assert ab["traffic_sign"] == pytest.approx(100 / 3)  # r3 by partial credit only
    assert ab["mean"] == pytest.approx((50 + 100 + 0 + 0 + 100 / 3) / 5)
    assert out["efficiency"] == pytest.approx((120 + 200 + 80 + 100 + 100 + 100) / 6)
    assert out["comfort"] == pytest.approx((0.5 + 0 + 1 + 1 + 1 + 1) / 6)
    assert out["mode"] == "bench2drive" and out["num_routes"] == 6 and out["num_records"] == 6
    assert aggregate(hand_records(), mode="corrected")["comfort"] == pytest.approx((1 + 0.5 + 4) / 6)


def test_traffic_sign_partial_credit_needs_no_stop_infraction_and_a_junction():
    recs = [record("a", "Failed - Agent got blocked", 60.0, ["traffic_sign"], {"stop_infraction": 1},
                   junction_completion=40.0),
            record("b", "Failed - Agent got blocked", 60.0, ["traffic_sign"], junction_completion=None),
            record("c", "Failed - Agent got blocked", 40.0, ["traffic_sign"], junction_completion=40.0)]  # not >
    assert aggregate(recs)["abilities"]["traffic_sign"] == 0.0
    # partial credit is for the traffic_sign ability only
    rec = record("d", "Failed - Agent got blocked", 60.0, ["traffic_sign", "merging"], junction_completion=40.0)
    out = aggregate([rec])
    assert out["abilities"]["traffic_sign"] == 100.0 and out["abilities"]["merging"] == 0.0
    assert out["success_rate"] == 0.0


def test_missing_routes_count_zero():
    out = aggregate(hand_records(), n_routes=10)
    assert out["driving_score"] == pytest.approx(418 / 10)
    assert out["success_rate"] == pytest.approx(20.0)
    assert out["num_routes"] == 10 and out["num_records"] == 6
    assert out["abilities"]["overtaking"] == 100.0  # abilities over the records present


def test_ability_without_routes_is_none_and_excluded():
    out = aggregate([record("x", "Perfect", 100.0, ["merging"]), record("y", "Completed", 100.0, ["give_way"],
                                                                         {"red_light": 1})])
    ab = out["abilities"]
    assert ab["overtaking"] is None and ab["emergency_brake"] is None and ab["traffic_sign"] is None
    assert ab["mean"] == pytest.approx(50.0)


def test_aggregate_from_scored_logs_and_leaderboard_dicts():
    logs = [make_log(route_id="a", route_length=200.0, events=[event(99, "agent_blocked")],
                     end_reason="agent_blocked", background=5.0),  # RC 50, P 1
            make_log(route_id="b", events=[collision(50, "pedestrian")], background=5.0)]  # 100 * 0.5
    recs = [score_route(log) for log in logs]
    out = aggregate([r.to_leaderboard_dict() for r in recs], n_routes=4)
    assert out["driving_score"] == pytest.approx((50.0 + 50.0) / 4)
    assert out["success_rate"] == 0.0
    assert out["efficiency"] == pytest.approx(200.0)
    assert out == aggregate(recs, n_routes=4)


def test_aggregate_validation():
    recs = hand_records()
    with pytest.raises(ValueError, match="n_routes"):
        aggregate(recs, n_routes=3)
    with pytest.raises(ValueError, match="r1"):
        aggregate(recs + [recs[0]])
    styled = [record("s", "Perfect", 100.0, []), record("s", "Perfect", 50.0, [])]
    styled[0].meta["style"], styled[1].meta["style"] = "cautious", "aggressive"
    assert aggregate(styled)["driving_score"] == pytest.approx(75.0)  # same route, two styles: not duplicates
    styled[1].meta["style"] = "cautious"
    with pytest.raises(ValueError, match="cautious"):
        aggregate(styled)
    with pytest.raises(ValueError, match="no routes"):
        aggregate([])
    with pytest.raises(ValueError, match="flying"):
        aggregate([record("z", "Perfect", 100.0, ["flying"])])
    partial = hand_records()
    del partial[2].meta["efficiency"]
    with pytest.raises(ValueError, match="efficiency"):
        aggregate(partial)
    bare = [record("q", "Perfect", 100.0, [])]
    for k in ("efficiency", "comfort_bench2drive", "comfort_corrected"):
        del bare[0].meta[k]
    out = aggregate(bare)
    assert out["efficiency"] is None and out["comfort"] is None and out["abilities"]["mean"] is None


# ------------------------------------------------------------------------------------------------ properties

_KIND = st.sampled_from([None, "vehicle", "pedestrian", "static", "red_light", "stop_sign", "scenario_timeout",
                         "yield_emergency_vehicle"])
_END = st.sampled_from(["route_completed", "collision", "route_deviation", "agent_blocked", "route_timeout",
                        "tick_cap", "max_steps"])


@st.composite
def scored_logs(draw, i: int = 0):
    T = draw(st.integers(1, 45))
    speed = np.array(draw(st.lists(st.floats(0.0, 20.0), min_size=T, max_size=T)))
    rc = draw(st.floats(0.0, 100.0))
    n_out = draw(st.integers(0, T))
    kinds = draw(st.lists(_KIND, max_size=3))
    evs = []
    for j, k in enumerate(kinds):
        if k in ("vehicle", "pedestrian", "static"):
            evs.append(collision(min(j, T - 1), k, actor_id=j))
        elif k is not None:
            evs.append(event(min(j, T - 1), k))
    return make_log(T=T, speed=speed, route_length=100.0, completion=np.linspace(0.0, rc, T),
                    outside=np.arange(T) < n_out, events=evs, end_reason=draw(_END),
                    abilities=draw(st.lists(st.sampled_from(["merging", "traffic_sign", "give_way"]), max_size=2,
                                            unique=True)),
                    junction_completion=draw(st.one_of(st.none(), st.floats(0.0, 100.0))),
                    background=draw(st.sampled_from([np.nan, 5.0])))


@settings(max_examples=40, deadline=None)
@given(logs=st.lists(scored_logs(), min_size=1, max_size=5), extra=st.integers(0, 5))
def test_aggregate_properties(logs, extra):
    for i, log in enumerate(logs):
        log.route_id = f"route/{i}"
    recs = [score_route(log) for log in logs]
    out = aggregate(recs, n_routes=len(recs) + extra)
    n = len(recs) + extra
    assert 0.0 <= out["driving_score"] <= 100.0
    completed = sum(r.status in ("Completed", "Perfect") for r in recs)
    assert out["success_rate"] <= 100.0 * completed / n + 1e-9
    assert out["success_rate"] == pytest.approx(100.0 * sum(is_success(r) for r in recs) / n)
    for v in out["abilities"].values():
        assert v is None or 0.0 <= v <= 100.0
    assert 0.0 <= out["comfort"] <= 1.0


def test_aggregate_does_not_depend_on_the_records_order():
    # a resumed evaluation appends routes in another order; its summary must equal the uninterrupted run's to the bit
    rng = np.random.default_rng(3)
    recs = []
    for i in range(15):
        r = record(f"r{i}", "Completed", float(rng.uniform(0, 100)), ["merging"], {},
                   junction_completion=float(rng.uniform(0, 100)))
        r.meta["efficiency"], r.meta["comfort_bench2drive"] = float(rng.uniform(0, 300)), float(rng.uniform(0, 1))
        recs.append(r)
    ref = aggregate(recs)
    for seed in range(20):
        perm = [recs[i] for i in np.random.default_rng(seed).permutation(len(recs))]
        assert aggregate(perm) == ref
