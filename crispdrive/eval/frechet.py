"""Fréchet distance between two Gaussians fitted to feature sets (the statistic behind FID and FVD).

    d^2((mu1, S1), (mu2, S2)) = |mu1 - mu2|^2 + tr(S1) + tr(S2) - 2 tr((S1 S2)^(1/2))

This is the squared 2-Wasserstein distance between N(mu1, S1) and N(mu2, S2). ``feature_stats`` fits (mu, S) to a
set of feature vectors (unbiased covariance, ddof=1); ``frechet_distance`` evaluates the formula; ``frechet_features``
does both for two sets and returns the sample counts beside the number.

Numerics (``scipy.linalg.sqrtm`` of a product of two PSD matrices, which is not symmetric):
- when the square root is not finite (S1 S2 singular or ill-conditioned, typical with fewer samples than feature
  dimensions), ``eps`` is added to both diagonals and the root recomputed;
- a complex result whose imaginary parts are tiny (round-off) is replaced by its real part; a large imaginary part
  also triggers one retry with ``eps`` on the diagonals, and if it persists the real part is still used (a warning
  says how large the imaginary part was);
- a result below zero by round-off is clipped to 0.

Bias: the Fréchet distance estimated from N samples is biased upwards by roughly O(D / N) for D-dimensional
features (it is not zero for two finite samples of the same distribution). Compare numbers only at equal sample
counts and report the counts beside them (``frechet_features`` returns them).
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy import linalg

__all__ = ["feature_stats", "frechet_distance", "frechet_features"]

_IMAG_TOL = 1e-3  # |imaginary part| below this (relative to the trace scale) is round-off


def feature_stats(feats, name: str = "feats") -> tuple[np.ndarray, np.ndarray]:
    """Features (N, D) -> (mean (D,), covariance (D, D)), float64; the covariance is unbiased (ddof=1).

    Raises ValueError naming ``name`` for a wrong shape, fewer than 2 samples or non-finite values."""
    x = np.asarray(feats, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"{name} must have shape (N, D), got {x.shape}")
    if x.shape[0] < 2:
        raise ValueError(f"{name} has {x.shape[0]} sample(s); a covariance needs at least 2")
    if x.shape[1] < 1:
        raise ValueError(f"{name} has no feature dimensions (shape {x.shape})")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} contains NaN or Inf")
    mu = x.mean(axis=0)
    sigma = np.atleast_2d(np.cov(x, rowvar=False, ddof=1))
    return mu, sigma


def _check_gaussian(mu, sigma, which: str) -> tuple[np.ndarray, np.ndarray]:
    mu = np.atleast_1d(np.asarray(mu, dtype=np.float64))
    sigma = np.atleast_2d(np.asarray(sigma, dtype=np.float64))
    if mu.ndim != 1:
        raise ValueError(f"mu{which} must be a vector (D,), got shape {mu.shape}")
    d = mu.shape[0]
    if sigma.shape != (d, d):
        raise ValueError(f"sigma{which} must have shape ({d}, {d}) to match mu{which}, got {sigma.shape}")
    if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(sigma))):
        raise ValueError(f"mu{which} / sigma{which} contain NaN or Inf")
    return mu, sigma


def _sqrtm_trace(a: np.ndarray, b: np.ndarray, eps: float) -> tuple[float, float]:
    """tr((a b)^(1/2)) and the largest |imaginary part| on the root's diagonal (after the eps retry if needed)."""
    scale = max(float(np.trace(a)), float(np.trace(b)), 1e-12)

    def root(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # scipy's "singular matrix" notes: handled below
            return linalg.sqrtm(x @ y)

    cov = root(a, b)
    bad = not np.all(np.isfinite(cov))
    imag = float(np.max(np.abs(np.imag(np.diagonal(cov))))) if np.iscomplexobj(cov) and not bad else 0.0
    if bad or imag > _IMAG_TOL * scale:
        off = np.eye(a.shape[0]) * eps
        cov = root(a + off, b + off)
        if not np.all(np.isfinite(cov)):
            raise ValueError("frechet_distance: the matrix square root is not finite even with eps on the diagonal "
                             "(covariances far from positive semi-definite?)")
        imag = float(np.max(np.abs(np.imag(np.diagonal(cov))))) if np.iscomplexobj(cov) else 0.0
        if imag > _IMAG_TOL * scale:
            warnings.warn(f"frechet_distance: sqrtm has imaginary parts up to {imag:.3g} (trace scale {scale:.3g}); "
                          "using the real part", RuntimeWarning, stacklevel=3)
    return float(np.real(np.trace(cov))), imag


def frechet_distance(mu1, sigma1, mu2, sigma2, eps: float = 1e-6) -> float:
    """Fréchet distance (squared 2-Wasserstein) between N(mu1, sigma1) and N(mu2, sigma2); see the module docstring.

    1-D inputs may be given as scalars / shape (1,) means and (1, 1) covariances. Raises ValueError for mismatched
    shapes or non-finite inputs."""
    if not (eps >= 0 and np.isfinite(eps)):
        raise ValueError(f"eps={eps} must be a finite number >= 0")
    mu1, sigma1 = _check_gaussian(mu1, sigma1, "1")
    mu2, sigma2 = _check_gaussian(mu2, sigma2, "2")
    if mu1.shape != mu2.shape:
        raise ValueError(f"mu1 has {mu1.shape[0]} dimensions, mu2 has {mu2.shape[0]}")
    diff = mu1 - mu2
    tr_cov, _ = _sqrtm_trace(sigma1, sigma2, eps)
    d = float(diff @ diff + np.trace(sigma1) + np.trace(sigma2) - 2.0 * tr_cov)
    return max(d, 0.0)


def frechet_features(real, fake, eps: float = 1e-6) -> dict:
    """Fréchet distance between Gaussians fitted to two feature sets (N1, D) and (N2, D).

    Returns ``{"value", "n_real", "n_fake", "dim", "rank_deficient"}``; ``rank_deficient`` is True when a set has
    no more samples than dimensions (its covariance is singular and the estimate strongly biased)."""
    mu1, s1 = feature_stats(real, "real features")
    mu2, s2 = feature_stats(fake, "fake features")
    if mu1.shape != mu2.shape:
        raise ValueError(f"real features have {mu1.shape[0]} dimensions, fake features {mu2.shape[0]}")
    n1, n2, dim = int(np.shape(real)[0]), int(np.shape(fake)[0]), int(mu1.shape[0])
    return {"value": frechet_distance(mu1, s1, mu2, s2, eps=eps), "n_real": n1, "n_fake": n2, "dim": dim,
            "rank_deficient": bool(min(n1, n2) <= dim)}
