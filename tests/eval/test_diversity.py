import numpy as np
import pytest

from crispdrive.eval.criteria import INFRACTION_KEYS
from crispdrive.eval.diversity import (pair_divergence, paired_style_difference, per_style_table, sign_test,
                                      style_diversity)


def _rec(route, style, traj, status="Completed", infractions=None, clearance=5.0, jerk=1.0):
    infr = {k: [] for k in INFRACTION_KEYS}
    infr.update(infractions or {})
    return {"index": 0, "route_id": route, "status": status, "infractions": infr,
            "scores": {"score_route": 100.0, "score_penalty": 1.0, "score_composed": 100.0},
            "num_infractions": sum(len(v) for v in infr.values()),
            "meta": {"style": style, "trajectory": np.asarray(traj, float).tolist(), "min_clearance_m": clearance,
                     "mean_abs_jerk": jerk}}


def test_pair_divergence_identical_zero_and_capped_at_one():
    a = np.stack([np.arange(10.0), np.zeros(10)], 1)
    assert pair_divergence(a, a) == 0.0
    far = a + [0.0, 100.0]
    assert pair_divergence(a, far, scale_m=10.0) == pytest.approx(1.0)
    half = a + [0.0, 5.0]
    assert pair_divergence(a, half, scale_m=10.0) == pytest.approx(0.5)


def test_pair_divergence_pads_the_shorter_with_its_last_position():
    a = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    b = a[:2]  # stopped at x = 1 after two samples
    # distances 0, 0, 1, 2 -> mean 0.75 / L
    assert pair_divergence(a, b, scale_m=10.0) == pytest.approx(0.075)


def test_pair_divergence_bad_input():
    with pytest.raises(ValueError, match="scale_m"):
        pair_divergence(np.zeros((2, 2)), np.zeros((2, 2)), scale_m=0)
    with pytest.raises(ValueError, match="at least one"):
        pair_divergence(np.zeros((0, 2)), np.zeros((2, 2)))


def test_style_diversity_over_routes_and_pairs():
    line = np.stack([np.arange(5.0), np.zeros(5)], 1)
    recs = [_rec("r1", "conservative", line), _rec("r1", "aggressive", line + [0, 10.0]),
            _rec("r2", "conservative", line), _rec("r2", "aggressive", line),
            _rec("r3", "moderate", line)]  # one style only: not counted
    d = style_diversity(recs, scale_m=10.0)
    assert d["routes"] == 2
    assert d["diversity"] == pytest.approx(0.5)  # route 1 -> 1, route 2 -> 0
    assert d["pairs"] == {"aggressive|conservative": pytest.approx(0.5)}


def test_style_diversity_without_trajectories_is_none():
    r = _rec("r1", "moderate", np.zeros((2, 2)))
    del r["meta"]["trajectory"]
    assert style_diversity([r])["diversity"] is None


def test_per_style_table_counts_collisions_and_success():
    line = np.zeros((3, 2))
    recs = [_rec("r1", "aggressive", line, infractions={"collisions_vehicle": ["hit"]}, clearance=1.0, jerk=3.0),
            _rec("r2", "aggressive", line, clearance=3.0, jerk=1.0),
            _rec("r1", "conservative", line, clearance=6.0, jerk=0.5)]
    t = per_style_table(recs)
    assert t["aggressive"]["routes"] == 2
    assert t["aggressive"]["collision_rate"] == pytest.approx(50.0)
    assert t["aggressive"]["success_rate"] == pytest.approx(50.0)
    assert t["aggressive"]["min_clearance_m"] == pytest.approx(2.0)
    assert t["conservative"]["collision_rate"] == 0.0
    assert t["conservative"]["success_rate"] == pytest.approx(100.0)


def test_paired_style_difference_skips_routes_either_style_collided_on():
    line = np.zeros((3, 2))
    hit = {"collisions_vehicle": ["hit"]}
    recs = [_rec("r1", "conservative", line, clearance=6.0), _rec("r1", "aggressive", line, clearance=4.0),
            _rec("r2", "conservative", line, clearance=5.0), _rec("r2", "aggressive", line, clearance=9.0),
            _rec("r3", "conservative", line, clearance=7.0), _rec("r3", "aggressive", line, clearance=6.5),
            _rec("r4", "conservative", line, clearance=3.0, infractions=hit), _rec("r4", "aggressive", line, clearance=8.0),
            _rec("r5", "conservative", line, clearance=8.0)]  # driven in one style only
    d = paired_style_difference(recs)
    assert d["routes"] == 3 and d["conservative_larger"] == 2 and d["aggressive_larger"] == 1
    assert d["median"] == pytest.approx(0.5) and d["mean"] == pytest.approx((2.0 - 4.0 + 0.5) / 3)
    assert d["sign_p"] == pytest.approx(1.0)  # 2 against 1 is no evidence
    every = paired_style_difference(recs, collision_free=False)
    assert every["routes"] == 4 and every["aggressive_larger"] == 2
    jerk = paired_style_difference(recs, quantity="mean_abs_jerk", a="aggressive", b="conservative")
    assert jerk["routes"] == 3 and jerk["median"] == 0.0 and jerk["sign_p"] == 1.0  # every route ties
    assert paired_style_difference(recs, a="moderate") is None


def test_sign_test_exact_values():
    assert sign_test(0, 0) == 1.0
    assert sign_test(10, 0) == pytest.approx(2 * 0.5 ** 10)
    assert sign_test(7, 3) == pytest.approx(sign_test(3, 7)) == pytest.approx(0.34375)
