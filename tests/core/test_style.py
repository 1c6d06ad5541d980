"""The style (crispdrive.core.style): the one validator, g_style, normalisation, and torch rescoring equal to the
simulator's terms."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crispdrive.core.reward import reward_from_raw
from crispdrive.core.style import StyleSpace
from crispdrive.world_model.heads import StyleEncoder
from crispdrive.core.reward import RAW_NAMES, total_reward


def test_anchors_and_geometric_moderate():
    sp = StyleSpace()
    np.testing.assert_allclose(sp.alpha(0.0), sp.conservative)
    np.testing.assert_allclose(sp.alpha(1.0), sp.aggressive)
    np.testing.assert_allclose(sp.alpha(0.5), np.sqrt(np.multiply(sp.conservative, sp.aggressive)))
    # Aggressive values collisions and lane deviation less, progress more: monotone in s.
    a = sp.alpha(np.linspace(0, 1, 11))
    assert np.all(np.diff(a[:, 0]) < 0) and np.all(np.diff(a[:, 1]) < 0)
    assert np.all(np.diff(a[:, 2]) > 0) and np.all(np.diff(a[:, 3]) > 0)


@pytest.mark.parametrize("bad", [-0.1, 1.2, float("nan")])
def test_bad_style_rejected(bad):
    with pytest.raises(ValueError, match="style"):
        StyleSpace().alpha(bad)


def test_normalisation_in_unit_interval_and_log_for_col_dev():
    sp = StyleSpace()
    n = sp.normalise(sp.alpha(np.array([0.0, 0.5, 1.0])))
    assert n.shape == (3, 5) and np.all(n >= -1e-9) and np.all(n <= 1 + 1e-9)
    # log min-max: the geometric-mean point sits in the middle for col and dev
    np.testing.assert_allclose(n[1, 1:3], 0.5, atol=1e-6)
    np.testing.assert_allclose(n[0, 1:3], 1.0, atol=1e-9)  # conservative has the largest col/dev


def test_torch_rescoring_matches_simulator_terms():
    rng = np.random.default_rng(0)
    T = 50
    raw = {k: rng.uniform(0, 3, T) for k in RAW_NAMES}
    raw["collision"] = (rng.random(T) < 0.1).astype(float)
    raw["dest_reached"] = (rng.random(T) < 0.05).astype(float)
    raw["n_pass"] = rng.integers(0, 3, T).astype(float)
    raw["v_perp"] = rng.normal(0, 1, T)
    sp = StyleSpace()
    for s in (0.0, 0.3, 1.0):
        w = sp.weights(s)
        ref = total_reward(raw, w)
        got = reward_from_raw({k: torch.tensor(v)[None] for k, v in raw.items()},
                              torch.tensor(sp.alpha(s))[None], sp.shared)[0].numpy()
        np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-6)


def test_style_encoder_shape():
    enc = StyleEncoder(8)
    assert enc(torch.zeros(3, 5)).shape == (3, 8)


def _expert_like_raw(n: int = 300, speed: float = 8.0) -> dict:
    """Steps driven at `speed` on a route with checkpoints every 5 m, a third of them > 0.5 m off the lane centre
    (lane changes, junctions): the mean excess 0.2 m of the demo expert's moving steps (BENCHMARKS.md)."""
    d_perp = np.where(np.arange(n) % 3 == 0, 1.1, 0.2)
    return {"n_pass": np.full(n, speed * 0.1 / 5.0), "dest_reached": np.zeros(n), "v_parallel": np.full(n, speed),
            "v_perp": np.zeros(n), "d_perp": d_perp, "collision": np.zeros(n), "collision_speed": np.zeros(n)}


def test_every_style_earns_more_driving_than_standing_still():
    from crispdrive.core.style import driving_margin

    raw = _expert_like_raw()
    speed = raw["v_parallel"]
    styles = np.linspace(0, 1, 11)
    assert np.all(driving_margin(raw, speed, styles) > 0.05)
    # the anchors before the calibration fail it: their conservative end is better off standing still
    legacy = StyleSpace.legacy()
    assert driving_margin(raw, speed, np.array([0.0]), legacy)[0] < 0
    with pytest.raises(ValueError, match="min_speed"):
        driving_margin(raw, np.zeros_like(speed), styles)


def test_only_the_aggressive_end_gains_from_speed_above_target():
    sp = StyleSpace()
    fast, at = _expert_like_raw(speed=sp.shared.v_tgt + 4.0), _expert_like_raw(speed=sp.shared.v_tgt)
    gain = [float(np.mean(total_reward(fast, sp.weights(s))) - np.mean(total_reward(at, sp.weights(s))))
            for s in (0.0, 0.5, 1.0)]
    assert gain[0] < gain[1] < 0 < gain[2]


def test_world_model_of_another_style_space_is_refused():
    from crispdrive.core.style import check_style_space

    check_style_space(StyleSpace().record(), "w")  # its own record passes
    with pytest.raises(ValueError, match="style space conservative=\\[5.0, 2.0, 5.0, 0.3\\].*train the world model"):
        check_style_space(None, "the world model in X")  # older checkpoint: the legacy anchors
    other = {**StyleSpace().record(), "aggressive": [0.2, 0.1, 20.0, 3.0]}
    with pytest.raises(ValueError, match="the world model in Y"):
        check_style_space(other, "the world model in Y")


@pytest.mark.parametrize("good,expected", [(None, 0.5), (0, 0.0), (1, 1.0), (0.25, 0.25), (np.float32(0.5), 0.5),
                                           (np.int64(1), 1.0), (np.array(0.75), 0.75)])
def test_check_style_accepts_numbers_in_the_unit_interval(good, expected):
    from crispdrive.core.style import check_style

    s = check_style(good)
    assert type(s) is float and s == expected


@pytest.mark.parametrize("bad,msg", [(-0.1, "must be finite and in"), (1.5, "must be finite and in"),
                                     (float("nan"), "must be finite"), (float("inf"), "must be finite"),
                                     (True, "must be a number"), ("0.5", "must be a number"),
                                     ([0.5], "must be a number")])
def test_check_style_refuses_naming_the_value(bad, msg):
    from crispdrive.core.style import check_style

    with pytest.raises(ValueError, match=rf"^the thing {bad!r}".replace("[", "\\[").replace("(", "\\(") + ".*" + msg):
        check_style(bad, "the thing")


def test_every_style_boundary_uses_the_one_validator(monkeypatch):
    """The expert, the evaluation's --style, StyleSpace.alpha, the learned and the exported agents all refuse a bad
    style through crispdrive.core.style.check_style (one message for all)."""
    from crispdrive.deploy import runtime
    from crispdrive.eval.runner import parse_style
    from crispdrive.policy import agent
    from crispdrive.sim.expert import ExpertConfig, driving_style

    for call in (lambda: driving_style(1.5), lambda: ExpertConfig(style=1.5), lambda: parse_style("1.5"),
                 lambda: StyleSpace().alpha(np.array([0.2, 1.5])), lambda: runtime.check_style(1.5),
                 lambda: agent.check_style(1.5)):
        with pytest.raises(ValueError, match=r"1\.5.* must be finite and in \[0, 1\] \(0 conservative, 1 aggressive\)"):
            call()
    from crispdrive.core import style

    assert runtime.check_style is agent.check_style is style.check_style
