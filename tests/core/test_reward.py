"""Reward terms as pure functions of logged raw quantities (crispdrive.core.reward), `RewardWeights` validation,
and the one formula giving the numbers of the NumPy and torch formulas it replaced, bit for bit."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st


import torch

from crispdrive.core.reward import (RAW_NAMES, TERM_NAMES, RawRewardQuantities, RewardWeights, reward_from_raw,
                                    reward_terms, total_reward)
from crispdrive.core.style import StyleSpace

# Weights chosen so that every term has a distinct, non-default, hand-computable value.
W = RewardWeights(alpha_wpt=0.7, alpha_dest=12.0, alpha_time=0.1, alpha_smooth=0.03, v_tgt=9.0, alpha_col=2.0,
                  alpha_dev=0.6)


def raw(**kw) -> dict:
    """Neutral raw quantities (nothing happens, driving at v_tgt on the lane centre), overridden by `kw`."""
    base = dict(n_pass=0.0, dest_reached=0.0, v_parallel=9.0, v_perp=0.0, d_perp=0.0, collision=0.0,
                collision_speed=0.0)
    unknown = set(kw) - set(base)
    assert not unknown, unknown
    base.update(kw)
    return base


def test_names():
    assert TERM_NAMES == ("r_wpt", "r_dest", "r_time", "r_smooth", "r_col", "r_dev")
    assert set(RAW_NAMES) == {"n_pass", "dest_reached", "v_parallel", "v_perp", "d_perp", "collision",
                              "collision_speed"}
    t = reward_terms(raw(), W)
    assert set(t) == set(TERM_NAMES)


def test_neutral_step_values():
    # At v_tgt on the centre line with nothing happening: only r_time and the full smoothness bonus.
    t = reward_terms(raw(), W)
    assert t["r_wpt"] == 0.0
    assert t["r_dest"] == 0.0
    assert t["r_time"] == pytest.approx(-0.1)
    assert t["r_smooth"] == pytest.approx(0.03 * 9.0)
    assert t["r_col"] == 0.0
    assert t["r_dev"] == 0.0
    assert total_reward(raw(), W) == pytest.approx(-0.1 + 0.27)


# ------------------------------------------------------------------------------------------------------ r_col
@pytest.mark.parametrize("speed, expected", [(7.0, -14.0), (-7.0, -14.0), (0.0, 0.0), (12.5, -25.0)])
def test_collision_penalty_scales_with_speed(speed, expected):
    t = reward_terms(raw(collision=1.0, collision_speed=speed), W)
    assert t["r_col"] == pytest.approx(expected)


def test_collision_speed_without_collision_flag_is_ignored():
    t = reward_terms(raw(collision=0.0, collision_speed=7.0), W)
    assert t["r_col"] == 0.0


def test_collision_uses_default_alpha_col():
    t = reward_terms(raw(collision=1.0, collision_speed=6.0), RewardWeights())
    assert t["r_col"] == pytest.approx(-1.0 * 6.0)


# ------------------------------------------------------------------------------------------------------ r_dev
@pytest.mark.parametrize("d_perp, expected", [
    (1.3, -0.6 * 0.8),
    (-1.3, -0.6 * 0.8),  # the sign of the offset does not matter
    (0.4, 0.0),
    (0.5, 0.0),  # the dead band includes 0.5 m
    (2.5, -0.6 * 2.0),
])
def test_deviation_penalty(d_perp, expected):
    assert reward_terms(raw(d_perp=d_perp), W)["r_dev"] == pytest.approx(expected)


def test_deviation_penalty_default_weight():
    assert reward_terms(raw(d_perp=1.3), RewardWeights())["r_dev"] == pytest.approx(-0.5 * 0.8)


# --------------------------------------------------------------------------------------------------- r_smooth
@pytest.mark.parametrize("v_par, v_perp, expected", [
    (6.0, 1.2, 0.03 * (9.0 - 3.0 - 2.0 * 0.7)),
    (6.0, 0.3, 0.03 * (9.0 - 3.0)),  # |v_perp| below 0.5 m/s is free
    (12.0, -0.9, 0.03 * (9.0 - 3.0 - 2.0 * 0.4)),  # overspeed is penalised like underspeed; |v_perp| is used
    (9.0, 0.5, 0.03 * 9.0),
    (0.0, 0.0, 0.0),  # standing still: v_tgt - |0 - v_tgt| = 0
    (25.0, 3.5, 0.03 * (9.0 - 16.0 - 6.0)),  # can be negative
])
def test_smoothness_term(v_par, v_perp, expected):
    assert reward_terms(raw(v_parallel=v_par, v_perp=v_perp), W)["r_smooth"] == pytest.approx(expected)


# ------------------------------------------------------------------------------------------ r_wpt / r_dest / r_time
@pytest.mark.parametrize("n_pass, expected", [(0, 0.0), (1, 0.7), (3, 2.1)])
def test_waypoint_reward(n_pass, expected):
    assert reward_terms(raw(n_pass=n_pass), W)["r_wpt"] == pytest.approx(expected)


def test_waypoint_reward_default_weight():
    assert reward_terms(raw(n_pass=3), RewardWeights())["r_wpt"] == pytest.approx(1.5)


@pytest.mark.parametrize("dest, expected", [(0.0, 0.0), (1.0, 12.0), (True, 12.0), (False, 0.0)])
def test_destination_reward(dest, expected):
    assert reward_terms(raw(dest_reached=dest), W)["r_dest"] == pytest.approx(expected)


def test_time_penalty_is_constant():
    for kw in (dict(), dict(n_pass=5), dict(collision=1.0, collision_speed=3.0), dict(dest_reached=1.0)):
        assert reward_terms(raw(**kw), W)["r_time"] == pytest.approx(-0.1)


def test_total_is_sum_of_terms_on_a_busy_step():
    r = raw(n_pass=2, dest_reached=1.0, v_parallel=5.0, v_perp=-1.5, d_perp=0.9, collision=1.0,
            collision_speed=4.0)
    expected = (0.7 * 2) + 12.0 - 0.1 + 0.03 * (9.0 - 4.0 - 2.0 * 1.0) - 2.0 * 4.0 - 0.6 * 0.4
    assert total_reward(r, W) == pytest.approx(expected)
    assert isinstance(total_reward(r, W), float)


# ------------------------------------------------------------------------------------------ scalars vs arrays
STEPS = [
    raw(),
    raw(collision=1.0, collision_speed=7.0),
    raw(d_perp=1.3),
    raw(d_perp=0.4, v_parallel=6.0, v_perp=1.2),
    raw(n_pass=3, dest_reached=1.0),
    raw(n_pass=1, v_parallel=12.0, v_perp=-0.9, d_perp=-2.0, collision=1.0, collision_speed=-3.0),
]


def stacked(steps: list[dict]) -> dict:
    return {k: np.array([s[k] for s in steps], np.float64) for k in RAW_NAMES}


def test_scalar_results_are_python_floats():
    t = reward_terms(STEPS[1], W)
    assert all(type(v) is float for v in t.values())


def test_numpy_scalars_behave_like_floats():
    r = {k: np.float32(v) for k, v in STEPS[5].items()}
    a, b = reward_terms(r, W), reward_terms(STEPS[5], W)
    for k in TERM_NAMES:
        assert a[k] == pytest.approx(b[k], rel=1e-6)


def test_arrays_give_the_same_numbers_as_scalars():
    arr = reward_terms(stacked(STEPS), W)
    for k in TERM_NAMES:
        assert isinstance(arr[k], np.ndarray) and arr[k].shape == (len(STEPS),), k
        for i, s in enumerate(STEPS):
            assert arr[k][i] == pytest.approx(reward_terms(s, W)[k]), (k, i)
    tot = total_reward(stacked(STEPS), W)
    np.testing.assert_allclose(tot, [total_reward(s, W) for s in STEPS])


def test_two_dimensional_arrays():
    arr = stacked(STEPS)
    arr2 = {k: np.stack([v, v[::-1]]) for k, v in arr.items()}  # (2, 6)
    t = reward_terms(arr2, W)
    assert t["r_time"].shape == (2, len(STEPS))
    np.testing.assert_allclose(t["r_col"][0], reward_terms(arr, W)["r_col"])
    np.testing.assert_allclose(t["r_col"][1], reward_terms(arr, W)["r_col"][::-1])


def test_raw_dataclass_round_trip():
    q = RawRewardQuantities(n_pass=3, dest_reached=0, v_parallel=6.0, v_perp=1.2, d_perp=1.3, collision=1,
                            collision_speed=7.0)
    d = q.as_dict()
    assert tuple(d) == RAW_NAMES
    t = reward_terms(d, W)
    assert t["r_wpt"] == pytest.approx(2.1)
    assert t["r_col"] == pytest.approx(-14.0)
    assert t["r_dev"] == pytest.approx(-0.48)
    assert t["r_smooth"] == pytest.approx(0.138)


# ------------------------------------------------------------------------------------------------ rescoring
WEIGHT_TO_TERMS = {
    "alpha_wpt": {"r_wpt"},
    "alpha_dest": {"r_dest"},
    "alpha_time": {"r_time"},
    "alpha_smooth": {"r_smooth"},
    "v_tgt": {"r_smooth"},
    "alpha_col": {"r_col"},
    "alpha_dev": {"r_dev"},
}


@pytest.mark.parametrize("name", sorted(WEIGHT_TO_TERMS))
def test_rescoring_changes_only_the_weighted_terms(name):
    arr = stacked(STEPS)
    before = reward_terms(arr, W)
    w2 = dataclasses.replace(W, **{name: getattr(W, name) * 3.0 + 1.0})
    after = reward_terms(arr, w2)
    for k in TERM_NAMES:
        if k in WEIGHT_TO_TERMS[name]:
            assert not np.allclose(after[k], before[k]), (name, k)
        else:
            np.testing.assert_array_equal(after[k], before[k], err_msg=f"{name} changed {k}")


def test_rescoring_style_weights_hand_values():
    arr = stacked(STEPS)
    aggressive = dataclasses.replace(W, alpha_col=0.5, alpha_dev=0.1, alpha_dest=20.0, alpha_wpt=1.0)
    t = reward_terms(arr, aggressive)
    np.testing.assert_allclose(t["r_col"], [0, -3.5, 0, 0, 0, -1.5])
    np.testing.assert_allclose(t["r_dev"], [0, 0, -0.08, 0, 0, -0.15])
    np.testing.assert_allclose(t["r_dest"], [0, 0, 0, 0, 20.0, 0])
    np.testing.assert_allclose(t["r_wpt"], [0, 0, 0, 0, 3.0, 1.0])
    # The raw arrays were not modified by scoring.
    np.testing.assert_array_equal(arr["collision_speed"], [0, 7.0, 0, 0, 0, -3.0])


# ------------------------------------------------------------------------------------------------ validation
def test_default_weights():
    w = RewardWeights()
    assert (w.alpha_wpt, w.alpha_dest, w.alpha_time, w.alpha_smooth, w.v_tgt, w.alpha_col, w.alpha_dev) == (
        0.5, 10.0, 0.05, 0.02, 8.0, 1.0, 0.5)


def test_zero_weights_are_allowed():
    w = RewardWeights(**{f.name: 0 for f in dataclasses.fields(RewardWeights)})
    t = reward_terms(raw(n_pass=3, collision=1.0, collision_speed=5.0, d_perp=2.0, dest_reached=1.0), w)
    assert all(v == 0.0 for v in t.values())


@pytest.mark.parametrize("field", [f.name for f in dataclasses.fields(RewardWeights)])
@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), "1.0", None])
def test_invalid_weight_raises_naming_the_field(field, bad):
    with pytest.raises(ValueError, match=rf"\b{field}\b"):
        RewardWeights(**{field: bad})


def test_invalid_weight_via_replace():
    with pytest.raises(ValueError, match="alpha_col"):
        dataclasses.replace(W, alpha_col=-1.0)


# --------------------------------------------------------------------------------------------------- property
STYLE = ("alpha_col", "alpha_dev", "alpha_dest", "alpha_wpt")
finite = st.floats(-30.0, 30.0, allow_nan=False)
raw_strategy = st.fixed_dictionaries({
    "n_pass": st.integers(0, 5).map(float),
    "dest_reached": st.sampled_from([0.0, 1.0]),
    "v_parallel": finite,
    "v_perp": st.floats(-5.0, 5.0),
    "d_perp": st.floats(-4.0, 4.0),
    "collision": st.sampled_from([0.0, 1.0]),
    "collision_speed": finite,
})
weight = st.floats(0.0, 50.0, allow_nan=False)


@settings(max_examples=150, deadline=None)
@given(r=raw_strategy, name=st.sampled_from(STYLE), a=weight, b=weight, lam=st.floats(-3.0, 3.0))
def test_total_reward_is_linear_in_each_style_weight(r, name, a, b, lam):
    def f(x: float) -> float:
        return total_reward(r, dataclasses.replace(W, **{name: x}))

    f0 = f(0.0)
    slope = f(1.0) - f0
    assert math.isclose(f(a), f0 + a * slope, rel_tol=1e-9, abs_tol=1e-9)
    # f(a + lam (b - a)) = f(a) + lam (f(b) - f(a)) for any lam that keeps the weight valid.
    c = a + lam * (b - a)
    if c >= 0:
        assert math.isclose(f(c), f(a) + lam * (f(b) - f(a)), rel_tol=1e-9, abs_tol=1e-7)


# ----------------------------------------------------------------------- one formula = the two it replaced, exactly
def _old_numpy_terms(raw: dict, w: RewardWeights) -> dict:
    """The NumPy formula of crispdrive.sim.reward before the reward moved to crispdrive.core (selects and maxima)."""
    n_pass = np.asarray(raw["n_pass"], np.float64)
    dest = np.asarray(raw["dest_reached"], np.float64)
    v_par = np.asarray(raw["v_parallel"], np.float64)
    v_perp = np.asarray(raw["v_perp"], np.float64)
    d_perp = np.abs(np.asarray(raw["d_perp"], np.float64))
    col = np.asarray(raw["collision"], np.float64)
    col_v = np.abs(np.asarray(raw["collision_speed"], np.float64))
    return {
        "r_wpt": np.where(n_pass > 0, w.alpha_wpt * n_pass, 0.0),
        "r_dest": np.where(dest > 0, w.alpha_dest, 0.0),
        "r_time": np.full(np.shape(n_pass), -w.alpha_time),
        "r_smooth": w.alpha_smooth * (w.v_tgt - np.abs(v_par - w.v_tgt) - 2.0 * np.maximum(np.abs(v_perp) - 0.5, 0.0)),
        "r_col": np.where(col > 0, -w.alpha_col * col_v, 0.0),
        "r_dev": np.where(d_perp > 0.5, -w.alpha_dev * (d_perp - 0.5), 0.0),
    }


def _old_torch_reward(raw: dict, alpha: torch.Tensor, shared: RewardWeights) -> torch.Tensor:
    """The torch formula of crispdrive.policy.style.reward_from_raw before the move (clamps and .float())."""
    col, dev, dest, wpt = (alpha[:, k:k + 1] for k in range(4))
    n_pass, dest_r = raw["n_pass"], raw["dest_reached"]
    v_par, v_perp, d_perp = raw["v_parallel"], raw["v_perp"], raw["d_perp"].abs()
    hit, hit_v = raw["collision"], raw["collision_speed"].abs()
    r = wpt * n_pass.clamp(min=0) + dest * (dest_r > 0).float() - shared.alpha_time
    r = r + shared.alpha_smooth * (shared.v_tgt - (v_par - shared.v_tgt).abs() - 2.0 * (v_perp.abs() - 0.5).clamp(min=0))
    return r - col * hit_v * (hit > 0).float() - dev * (d_perp - 0.5).clamp(min=0)


def _random_raw(rng: np.random.Generator, shape) -> dict:
    """Raw quantities over their whole range, with the cases at the kinks: 0 checkpoints, exactly 0.5 m / 0.5 m/s,
    flags 0 / 1, negative speeds and offsets."""
    raw = {"n_pass": rng.integers(-1, 4, shape).astype(float), "dest_reached": (rng.random(shape) < 0.3) * 1.0,
           "v_parallel": rng.normal(6.0, 6.0, shape), "v_perp": rng.normal(0.0, 1.0, shape),
           "d_perp": rng.normal(0.0, 1.5, shape), "collision": (rng.random(shape) < 0.3) * 1.0,
           "collision_speed": rng.normal(0.0, 8.0, shape)}
    kink = rng.random(shape) < 0.1
    raw["d_perp"] = np.where(kink, rng.choice([-0.5, 0.5], shape), raw["d_perp"])
    raw["v_perp"] = np.where(kink, rng.choice([-0.5, 0.5, 0.0], shape), raw["v_perp"])
    return raw


def _random_weights(rng: np.random.Generator) -> RewardWeights:
    return RewardWeights(**{f.name: float(rng.uniform(0.0, 20.0)) for f in dataclasses.fields(RewardWeights)})


@pytest.mark.parametrize("seed", range(5))
def test_numpy_path_is_bit_identical_to_the_old_formula(seed):
    rng = np.random.default_rng(seed)
    for shape in ((500,), (7, 30)):
        raw, w = _random_raw(rng, shape), _random_weights(rng)
        new, old = reward_terms(raw, w), _old_numpy_terms(raw, w)
        for k in TERM_NAMES:
            assert new[k].dtype == np.float64 and new[k].shape == shape
            # the same bits: equal values and equal signs of zero
            assert np.array_equal(new[k], old[k]) and np.array_equal(np.signbit(new[k]), np.signbit(old[k])), k
        assert np.array_equal(total_reward(raw, w), sum(old[k] for k in TERM_NAMES))
    for i in range(50):  # scalars: Python floats, the same values
        raw, w = {k: float(v[0]) for k, v in _random_raw(rng, (1,)).items()}, _random_weights(rng)
        new, old = reward_terms(raw, w), _old_numpy_terms(raw, w)
        assert all(type(new[k]) is float and new[k] == float(old[k]) for k in TERM_NAMES)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_torch_path_is_bit_identical_to_the_old_formula(dtype):
    rng = np.random.default_rng(11)
    sp = StyleSpace()
    raw = {k: torch.tensor(v, dtype=dtype) for k, v in _random_raw(rng, (6, 40)).items()}
    alpha = torch.tensor(sp.alpha(rng.random(6)), dtype=dtype)
    new, old = reward_from_raw(raw, alpha, sp.shared), _old_torch_reward(raw, alpha, sp.shared)
    assert new.dtype == dtype and new.shape == (6, 40)
    assert torch.equal(new, old)


def test_torch_and_numpy_paths_agree():
    """One formula, two libraries: R_t in torch (float64) equals the NumPy total for every style, exactly."""
    rng = np.random.default_rng(3)
    raw = _random_raw(rng, (200,))
    sp = StyleSpace()
    for s in (0.0, 0.3, 0.5, 1.0):
        ref = total_reward(raw, sp.weights(s))
        got = reward_from_raw({k: torch.tensor(v)[None] for k, v in raw.items()},
                              torch.tensor(sp.alpha(s))[None], sp.shared)[0].numpy()
        np.testing.assert_array_equal(got, ref)
