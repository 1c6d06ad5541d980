"""The style configuration space: g_style, normalisation, and torch rescoring equal to the simulator's terms."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crispdrive.policy.style import StyleEncoder, StyleSpace, reward_from_raw
from crispdrive.sim.reward import RAW_NAMES, total_reward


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
