"""Fréchet distance against closed forms: 1-D Gaussians, commuting covariances, identical sets, shifted means."""

from __future__ import annotations

import numpy as np
import pytest

from crispdrive.eval.frechet import feature_stats, frechet_distance, frechet_features


def _psd_sqrt(a):
    w, v = np.linalg.eigh(a)
    return (v * np.sqrt(np.clip(w, 0, None))) @ v.T


def _reference(mu1, s1, mu2, s2):
    """tr((S1^1/2 S2 S1^1/2)^1/2) by symmetric eigendecompositions (an independent route to the same number)."""
    r1 = _psd_sqrt(s1)
    return float(np.sum((mu1 - mu2) ** 2) + np.trace(s1) + np.trace(s2) - 2 * np.trace(_psd_sqrt(r1 @ s2 @ r1)))


@pytest.mark.parametrize("m1,sd1,m2,sd2", [(0.0, 1.0, 0.0, 1.0), (1.0, 2.0, -0.5, 0.5), (3.0, 0.1, 3.0, 4.0)])
def test_one_dimensional_closed_form(m1, sd1, m2, sd2):
    d = frechet_distance(np.array([m1]), np.array([[sd1 ** 2]]), np.array([m2]), np.array([[sd2 ** 2]]))
    assert d == pytest.approx((m1 - m2) ** 2 + (sd1 - sd2) ** 2, abs=1e-9)
    # scalars work for one dimension
    assert frechet_distance(m1, sd1 ** 2, m2, sd2 ** 2) == pytest.approx(d)


def test_diagonal_covariances_closed_form():
    a, b = np.array([1.0, 4.0, 0.25]), np.array([9.0, 1.0, 0.25])
    mu1, mu2 = np.array([0.0, 1.0, 2.0]), np.array([1.0, 1.0, 0.0])
    want = np.sum((mu1 - mu2) ** 2) + np.sum((np.sqrt(a) - np.sqrt(b)) ** 2)
    assert frechet_distance(mu1, np.diag(a), mu2, np.diag(b)) == pytest.approx(want, abs=1e-9)


def test_full_covariances_match_reference():
    rng = np.random.default_rng(0)
    d = 6
    m1, m2 = rng.normal(size=(d, d)), rng.normal(size=(d, d))
    s1, s2 = m1 @ m1.T + 0.1 * np.eye(d), m2 @ m2.T + 0.1 * np.eye(d)
    mu1, mu2 = rng.normal(size=d), rng.normal(size=d)
    assert frechet_distance(mu1, s1, mu2, s2) == pytest.approx(_reference(mu1, s1, mu2, s2), rel=1e-6)


def test_identical_sets_are_near_zero_and_shift_gives_mean_term():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(500, 8))
    same = frechet_features(x, x.copy())
    assert same["value"] == pytest.approx(0.0, abs=1e-6)
    assert (same["n_real"], same["n_fake"], same["dim"], same["rank_deficient"]) == (500, 500, 8, False)
    shift = np.arange(8) * 0.5
    shifted = frechet_features(x, x + shift)
    assert shifted["value"] == pytest.approx(float(shift @ shift), rel=1e-6)


def test_singular_covariances_are_finite():
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(5, 32)), rng.normal(size=(5, 32))  # fewer samples than dimensions: rank 4 covariances
    out = frechet_features(a, b)
    assert np.isfinite(out["value"]) and out["value"] >= 0 and out["rank_deficient"]
    assert frechet_features(a, a)["value"] == pytest.approx(0.0, abs=1e-3)


def test_feature_stats_and_bad_inputs():
    mu, s = feature_stats(np.array([[0.0, 1.0], [2.0, 3.0]]))
    np.testing.assert_allclose(mu, [1.0, 2.0])
    np.testing.assert_allclose(s, [[2.0, 2.0], [2.0, 2.0]])
    with pytest.raises(ValueError, match="at least 2"):
        feature_stats(np.zeros((1, 3)))
    with pytest.raises(ValueError, match=r"\(N, D\)"):
        feature_stats(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        feature_stats(np.array([[0.0], [np.nan]]))
    with pytest.raises(ValueError, match="sigma1"):
        frechet_distance(np.zeros(2), np.eye(3), np.zeros(2), np.eye(2))
    with pytest.raises(ValueError, match="dimensions"):
        frechet_distance(np.zeros(2), np.eye(2), np.zeros(3), np.eye(3))
    with pytest.raises(ValueError, match="dimensions"):
        frechet_features(np.zeros((4, 2)), np.zeros((4, 3)))
