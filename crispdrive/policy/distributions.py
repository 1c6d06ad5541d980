"""The actor's action distribution: an independent Beta per action dimension.

Actions are a = (steer, throttle_brake) in [-1, 1]^2. Each dimension is modelled as x = (a + 1) / 2 ~ Beta(alpha, beta)
on [0, 1], with concentrations alpha = 1 + softplus(raw_alpha), beta = 1 + softplus(raw_beta) > 1, so the density is
unimodal and vanishes at the bounds.

Why Beta rather than a tanh-squashed Gaussian:
- The support is exactly the bounded action box, so no probability mass is wasted outside it and nothing is clipped.
- log-densities need no tanh Jacobian, whose log(1 - tanh^2) term is numerically fragile near saturation.
- Actions stored at exactly +-1 (e.g. by an expert or a clipped controller) can be re-scored: a squashed Gaussian needs
  atanh(+-1) = +-inf, while here x is only clamped to [1e-4, 1 - 1e-4].
- Entropy and KL between two policies are analytic (KL is invariant to the shared affine map a = 2x - 1).

Exact log-density of an action a in [-1, 1]^2 (d indexes the 2 dimensions, B is the Beta function):

    x_d = clamp((a_d + 1) / 2, 1e-4, 1 - 1e-4)
    log p(a) = sum_d [ (alpha_d - 1) log x_d + (beta_d - 1) log(1 - x_d) - log B(alpha_d, beta_d) ] - 2 log 2

where -2 log 2 = sum_d log |dx_d / da_d| is the Jacobian of the affine map. Likewise the entropy of a is
H(a) = sum_d [ H_Beta(alpha_d, beta_d) + log 2 ].
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.distributions import Beta, kl_divergence

ACTION_DIM = 2
RAW_DIM = 2 * ACTION_DIM
X_EPS = 1e-4
_LOG2 = math.log(2.0)


class BetaAction:
    """Independent Beta over the last dim (size 2) on actions in [-1, 1]; batch shape is everything before it."""

    def __init__(self, alpha: Tensor, beta: Tensor) -> None:
        if alpha.shape != beta.shape or alpha.ndim < 1 or alpha.shape[-1] != ACTION_DIM:
            raise ValueError(
                f"BetaAction: alpha and beta must both have shape (..., {ACTION_DIM}), got {tuple(alpha.shape)} "
                f"and {tuple(beta.shape)}"
            )
        self.alpha = alpha
        self.beta = beta
        self.base = Beta(alpha, beta)

    @classmethod
    def from_raw(cls, raw: Tensor) -> BetaAction:
        """raw (..., 4): raw[..., :2] -> alpha, raw[..., 2:] -> beta, each as 1 + softplus(raw)."""
        if raw.ndim < 1 or raw.shape[-1] != RAW_DIM:
            raise ValueError(f"BetaAction.from_raw: raw must have shape (..., {RAW_DIM}), got {tuple(raw.shape)}")
        conc = 1.0 + F.softplus(raw)
        return cls(conc[..., :ACTION_DIM], conc[..., ACTION_DIM:])

    @property
    def batch_shape(self) -> torch.Size:
        return self.alpha.shape[:-1]

    def sample(self) -> Tensor:
        """(..., 2) actions in [-1, 1], without gradient."""
        with torch.no_grad():
            return 2.0 * self.base.sample() - 1.0

    def rsample(self) -> Tensor:
        """(..., 2) reparameterised actions in [-1, 1] (implicit-gradient Beta sampling)."""
        return 2.0 * self.base.rsample() - 1.0

    def log_prob(self, action: Tensor) -> Tensor:
        """(...): log-density of a in [-1, 1]^2 (see the module docstring for the formula)."""
        return self.log_prob_dims(action).sum(-1)

    def log_prob_dims(self, action: Tensor) -> Tensor:
        """(..., 2): the log-density of each action dimension (steer, throttle/brake); they sum to log_prob."""
        if action.ndim < 1 or action.shape[-1] != ACTION_DIM:
            raise ValueError(f"BetaAction.log_prob: action must have shape (..., {ACTION_DIM}), got {tuple(action.shape)}")
        x = ((action + 1.0) * 0.5).clamp(X_EPS, 1.0 - X_EPS)
        return self.base.log_prob(x) - _LOG2

    def entropy(self) -> Tensor:
        """(...): differential entropy of a, sum_d H_Beta + 2 log 2."""
        return self.base.entropy().sum(-1) + ACTION_DIM * _LOG2

    def mean(self) -> Tensor:
        """(..., 2): E[a] = 2 alpha / (alpha + beta) - 1."""
        return 2.0 * self.base.mean - 1.0

    def mode(self) -> Tensor:
        """(..., 2): argmax of the density, 2 (alpha - 1) / (alpha + beta - 2) - 1 where alpha, beta > 1, else the mean."""
        a, b = self.alpha, self.beta
        defined = (a > 1.0) & (b > 1.0)
        x_mode = (a - 1.0) / torch.where(defined, a + b - 2.0, torch.ones_like(a))
        return torch.where(defined, 2.0 * x_mode - 1.0, self.mean())

    def kl(self, other: BetaAction) -> Tensor:
        """(...): analytic KL(self || other) summed over dims (unchanged by the affine map to [-1, 1])."""
        return kl_divergence(self.base, other.base).sum(-1)
