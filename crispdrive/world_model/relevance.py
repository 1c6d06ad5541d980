"""Relevance decomposition of the interactive state (paper eqs. semantic_consistency, soft_relevance,
refined_attention, state_decomposition; the variants of paper Table 4 behind one interface), the
interaction-relevance loss, and the decision representation ẽ over causal prefixes (paper eq. et_method).

Latent map. The interactive state z̃_env (B, d_env) is read as N_reg regions of d_reg features,
``z_env.view(B, N_reg, d_reg)`` (d_env = N_reg · d_reg), region j = row-major cell j of the simulator's BEV label
grid (8×8 = 64 by default: row 0 far front, column 0 far left), so label ``y[:, j]`` supervises ρ[:, j]. All
region projections (W_K, W_V, W_S^env) are shared across regions and no positional embedding is added, so every
variant is permutation-equivariant over regions (permuting the regions permutes A, ξ, ρ, Â^r, Â^n and leaves z_r,
z_n unchanged); where a region is in space is whatever the RSSM writes into slot j, which the per-slot labels teach.

Interface. ``RelevanceModule.forward(z_ego (B, d_ego), z_env (B, d_env)) -> RelevanceOutput`` with ``z_r`` (B, d_out),
``z_n`` (B, d_out) or None, ``attention`` A_t (B, N_reg), and ``rho``, ``xi``, ``w_r`` (Â^r), ``w_n`` (Â^n) (B, N_reg)
or None. Variants (``make_relevance(kind, ...)``):

* ``undivided`` (Table 4 (a)): z_r = MLP(z_env) (Linear d_env -> d_out, SiLU, Linear d_out -> d_out), one undivided
  summary; A uniform (no spatial weighting), everything else None.
* ``split`` ((b), ego/env split only): z_r = mean_j z_env_j W_V; A uniform; everything else None.
* ``attention`` ((c), unsupervised spatial attention): A = Softmax(z_ego W_Q (z_env W_K)^T / sqrt(d)),
  z_r = Σ_j A_j z_env_j W_V; z_n, ρ, ξ, Â None.
* ``decomposed`` ((d)-(g): the full module; these rows differ only in the labels fed to the loss): A as above,
  ξ_j = ½(⟨u, v_j⟩ / (‖u‖‖v_j‖ + ε_ξ) + 1) with u = z_ego W_S^ego, v_j = z_env_j W_S^env, ρ = σ((ξ − κ)/τ_s),
  Â^r = Aρ / (Σ Aρ + ε_A), Â^n = A(1 − ρ) / (Σ A(1 − ρ) + ε_A), z_r = Σ_j Â^r_j z_env_j W_V,
  z_n = Σ_j Â^n_j z_env_j W_V.

The paper's d (feature dimension of the attention) is d_out here: W_Q, W_K, W_S^ego, W_S^env, W_V all map to d_out.
No biases in W_Q, W_K, W_S (pure projections as written), W_V has one.

Interaction-relevance loss. ``relevance_bce(rho, labels, mask)`` = −mean[y log ρ + (1 − y) log(1 − ρ)] over the
(masked) entries — the paper's 1/(T N) Σ form. Numerical safety: ρ is clamped to [1e-6, 1 − 1e-6] before the logs,
so the loss is finite (at most −log 1e-6 ≈ 13.8 per entry) even at ρ ∈ {0, 1}. The clamp never binds for the
paper's ρ in practice: ξ ∈ [0, 1] bounds the logit (ξ − κ)/τ_s to [−κ/τ_s, (1 − κ)/τ_s] (±5 for κ = 0.5,
τ_s = 0.1), i.e. ρ ∈ [0.0067, 0.9933], where the gradient is exact; it only binds for τ_s ≲ 0.04.

Decision representation (eq. et_method). For imagined steps k = 0..T−1, with prefixes Z_r[0:k+1], Z_n[0:k+1]:
ẽ_k = Softmax(s^r_k) Z_r[0:k+1] + logNorm(s^n_k) Z_n[0:k+1] + z̃_ego_k, with scores s_{k,j} = z̃_ego_k · z_j / sqrt(d)
for j ≤ k. Choices:

* logNorm is not defined in the paper. We read it as "log-normalised": where Softmax weights each element by e^s
  and normalises, logNorm weights each by log(1 + e^s) (softplus, the log of Softmax's shifted weight 1 + e^s) and
  normalises, w_j = log(1 + e^{s_j}) / Σ_{l ≤ k} log(1 + e^{s_l}). Why: (i) bounded — the weights are positive and
  sum to 1, so the irrelevant term is a convex combination of the Z_n prefix and cannot blow up ẽ; (ii) always
  defined — softplus > 0, so the denominator never vanishes (unlike log(1 + x) on raw scores, which needs x ≥ 0);
  it is evaluated as Softmax(log softplus(s)) over the prefix, so it does not underflow to 0 / 0 for very negative
  scores either (there it tends to Softmax(s)); (iii) trains stably — softplus' derivative σ(s) is bounded by 1
  and, unlike a ReLU-type clamp, nowhere exactly 0, so no step is cut off from the gradient; (iv) it is flatter than
  Softmax (linear, not exponential, growth in the score), so the ego-irrelevant context enters as a broad summary
  in which no single irrelevant step dominates, while the relevant term keeps the sharp Softmax selection. (When
  ``z_n_seq`` is None, e.g. variants without a decomposition, the logNorm term is omitted.)
* The scores are scaled by 1/sqrt(d) (deviation: the paper writes unscaled dot products) so that the Softmax does
  not saturate as d grows.
* d(z_ego) must equal d(z_r) (= d(z_n)): the sum in eq. et_method needs it; project z̃_ego beforehand (or choose
  d_out = d_ego).
* Causality: a (T, T) lower-triangular mask; future scores are set to −inf before both normalisations, so their
  weights are exactly 0 and ẽ[:k+1] does not depend on z_*[k+1:] at all — values or gradients. Vectorised over T
  (no Python loop over time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import RELEVANCE_KINDS
from .temporal import _check_shape

BCE_CLAMP = 1e-6
LOGNORM_ASYMPTOTE = 15.0
# ‖v_j‖² below this (0, or a rounding-negative quadratic form) is taken as this before the square root: finite, and
# no gradient through a norm of 0 (where v.norm() has none either)
NORM_SQ_FLOOR = 1e-24


@dataclass
class RelevanceOutput:
    """Summaries of the interactive state and the per-region weights behind them (None where a variant has none)."""

    z_r: Tensor  # (B, d_out) ego-relevant summary (the only summary for the undecomposed variants)
    z_n: Tensor | None  # (B, d_out) ego-irrelevant summary
    attention: Tensor  # (B, N_reg) spatial attention A_t (uniform where the variant has none)
    rho: Tensor | None = None  # (B, N_reg) soft relevance ρ
    xi: Tensor | None = None  # (B, N_reg) semantic consistency ξ
    w_r: Tensor | None = None  # (B, N_reg) Â^r
    w_n: Tensor | None = None  # (B, N_reg) Â^n


class RelevanceModule(nn.Module):
    """Base class: validates inputs and reshapes z_env to the latent map (B, N_reg, d_reg)."""

    kind: str = ""

    def __init__(self, d_ego: int, n_reg: int, d_reg: int, d_out: int = 64):
        super().__init__()
        if min(d_ego, n_reg, d_reg, d_out) <= 0:
            raise ValueError(f"d_ego, n_reg, d_reg, d_out must be positive, got {d_ego}, {n_reg}, {d_reg}, {d_out}")
        self.d_ego = d_ego
        self.n_reg = n_reg
        self.d_reg = d_reg
        self.d_out = d_out

    @property
    def d_env(self) -> int:
        return self.n_reg * self.d_reg

    def forward(self, z_ego: Tensor, z_env: Tensor) -> RelevanceOutput:
        _check_shape("z_ego", z_ego, (None, self.d_ego), f"(B, {self.d_ego})")
        B = z_ego.shape[0]
        _check_shape("z_env", z_env, (B, self.d_env),
                     f"({B}, {self.d_env}) = (B, n_reg * d_reg = {self.n_reg} * {self.d_reg})")
        return self._forward(z_ego, z_env.reshape(B, self.n_reg, self.d_reg))

    def _forward(self, z_ego: Tensor, regions: Tensor) -> RelevanceOutput:
        raise NotImplementedError

    def _uniform(self, regions: Tensor) -> Tensor:
        return regions.new_full(regions.shape[:2], 1.0 / self.n_reg)


class UndividedRelevance(RelevanceModule):
    """``undivided``: z_r = MLP(flatten z_env); no decomposition."""

    kind = "undivided"

    def __init__(self, d_ego: int, n_reg: int, d_reg: int, d_out: int = 64):
        super().__init__(d_ego, n_reg, d_reg, d_out)
        self.mlp = nn.Sequential(nn.Linear(n_reg * d_reg, d_out), nn.SiLU(), nn.Linear(d_out, d_out))

    def _forward(self, z_ego: Tensor, regions: Tensor) -> RelevanceOutput:
        return RelevanceOutput(self.mlp(regions.flatten(1)), None, self._uniform(regions))


class SplitRelevance(RelevanceModule):
    """``split``: z_r = mean_j z_env_j W_V (uniform attention)."""

    kind = "split"

    def __init__(self, d_ego: int, n_reg: int, d_reg: int, d_out: int = 64):
        super().__init__(d_ego, n_reg, d_reg, d_out)
        self.w_v = nn.Linear(d_reg, d_out)

    def _forward(self, z_ego: Tensor, regions: Tensor) -> RelevanceOutput:
        return RelevanceOutput(self.w_v(regions.mean(1)), None, self._uniform(regions))  # W_V is affine: mean first


class AttentionRelevance(RelevanceModule):
    """``attention``: A = Softmax(z_ego W_Q (z_env W_K)^T / sqrt(d)), z_r = A · z_env W_V."""

    kind = "attention"

    def __init__(self, d_ego: int, n_reg: int, d_reg: int, d_out: int = 64):
        super().__init__(d_ego, n_reg, d_reg, d_out)
        self.w_q = nn.Linear(d_ego, d_out, bias=False)
        self.w_k = nn.Linear(d_reg, d_out, bias=False)
        self.w_v = nn.Linear(d_reg, d_out)

    def spatial_attention(self, z_ego: Tensor, regions: Tensor) -> Tensor:
        """A_t (B, N_reg). The score q · (W_K z_env_j) is computed as (W_K^T q) · z_env_j (the same number): the
        key projection of each of the N_reg regions is never formed."""
        q = self.w_q(z_ego) @ self.w_k.weight  # (B, d_reg)
        return (torch.einsum("bc,bnc->bn", q, regions) / math.sqrt(self.d_out)).softmax(-1)

    def pooled_values(self, weights: Tensor, regions: Tensor) -> Tensor:
        """Σ_j w_j (z_env_j W_V + b_V) (B, d_out) for weights (B, N_reg), computed as (Σ_j w_j z_env_j) W_V +
        (Σ_j w_j) b_V: W_V is affine, so the regions are pooled before the one projection."""
        pooled = torch.einsum("bn,bnc->bc", weights, regions)
        return F.linear(pooled, self.w_v.weight) + weights.sum(-1, keepdim=True) * self.w_v.bias

    def _forward(self, z_ego: Tensor, regions: Tensor) -> RelevanceOutput:
        a = self.spatial_attention(z_ego, regions)
        return RelevanceOutput(self.pooled_values(a, regions), None, a)


class DecomposedRelevance(AttentionRelevance):
    """``decomposed`` (paper): spatial attention × soft semantic relevance -> relevant / irrelevant summaries."""

    kind = "decomposed"

    def __init__(self, d_ego: int, n_reg: int, d_reg: int, d_out: int = 64, kappa: float = 0.5,
                 tau_s: float = 0.1, eps_xi: float = 1e-6, eps_a: float = 1e-6):
        super().__init__(d_ego, n_reg, d_reg, d_out)
        if not 0.0 <= kappa <= 1.0:
            raise ValueError(f"kappa must lie in [0, 1], got {kappa}")
        if tau_s <= 0.0:
            raise ValueError(f"tau_s must be positive, got {tau_s}")
        if eps_xi < 0.0 or eps_a < 0.0:
            raise ValueError(f"eps_xi and eps_a must be non-negative, got {eps_xi}, {eps_a}")
        self.kappa = kappa
        self.tau_s = tau_s
        self.eps_xi = eps_xi
        self.eps_a = eps_a
        self.w_s_ego = nn.Linear(d_ego, d_out, bias=False)
        self.w_s_env = nn.Linear(d_reg, d_out, bias=False)

    def consistency(self, z_ego: Tensor, regions: Tensor) -> Tensor:
        """ξ (B, N_reg) in [0, 1], exactly eq. semantic_consistency (ε_ξ added to the product of the norms).

        With W = W_S^env, v_j = W z_env_j is never formed: ⟨u, v_j⟩ = (W^T u) · z_env_j and
        ‖v_j‖² = z_env_j^T (W^T W) z_env_j, a d_reg × d_reg quadratic form (the same numbers, d_out / d_reg times
        fewer operations per region)."""
        u = self.w_s_ego(z_ego)  # (B, d)
        w = self.w_s_env.weight  # (d, d_reg)
        dot = torch.einsum("bc,bnc->bn", u @ w, regions)
        sq = ((regions @ (w.t() @ w)) * regions).sum(-1)  # ‖v_j‖² (B, N)
        norms = u.norm(dim=-1, keepdim=True) * sq.clamp_min(NORM_SQ_FLOOR).sqrt()
        return 0.5 * (dot / (norms + self.eps_xi) + 1.0)

    def _forward(self, z_ego: Tensor, regions: Tensor) -> RelevanceOutput:
        a = self.spatial_attention(z_ego, regions)
        xi = self.consistency(z_ego, regions)
        rho = torch.sigmoid((xi - self.kappa) / self.tau_s)
        ar, an = a * rho, a * (1.0 - rho)
        w_r = ar / (ar.sum(-1, keepdim=True) + self.eps_a)
        w_n = an / (an.sum(-1, keepdim=True) + self.eps_a)
        z_r, z_n = self.pooled_values(w_r, regions), self.pooled_values(w_n, regions)
        return RelevanceOutput(z_r, z_n, a, rho=rho, xi=xi, w_r=w_r, w_n=w_n)


def make_relevance(kind: str, d_ego: int, n_reg: int, d_reg: int, d_out: int = 64, kappa: float = 0.5,
                   tau_s: float = 0.1, eps_xi: float = 1e-6, eps_a: float = 1e-6) -> RelevanceModule:
    """Build a relevance module; ``kind`` ∈ {"undivided", "split", "attention", "decomposed"} (paper Table 4)."""
    if kind == "undivided":
        return UndividedRelevance(d_ego, n_reg, d_reg, d_out)
    if kind == "split":
        return SplitRelevance(d_ego, n_reg, d_reg, d_out)
    if kind == "attention":
        return AttentionRelevance(d_ego, n_reg, d_reg, d_out)
    if kind == "decomposed":
        return DecomposedRelevance(d_ego, n_reg, d_reg, d_out, kappa, tau_s, eps_xi, eps_a)
    raise ValueError(f"unknown relevance kind {kind!r}; expected one of {RELEVANCE_KINDS}")


def relevance_bce(rho: Tensor, labels: Tensor, mask: Tensor | None = None) -> Tensor:
    """Interaction-relevance loss −mean[y log ρ + (1 − y) log(1 − ρ)] (scalar).

    ``rho`` (..., N_reg) soft relevance in [0, 1] (typically (B, N_reg) or (T, B, N_reg)); ``labels`` the same shape
    with values in [0, 1] (the paper's pseudo-labels are {0, 1}; soft labels are accepted); ``mask`` (same shape,
    bool or float weights) selects the entries that count — the mean is over them (0 if none). ρ is clamped to
    [1e-6, 1 − 1e-6], so the loss is finite even at ρ ∈ {0, 1}.
    """
    if not isinstance(rho, Tensor) or rho.dim() < 1:
        raise ValueError(f"rho: expected a tensor of shape (B, N_reg), got {getattr(rho, 'shape', type(rho))}")
    names = f"{tuple(rho.shape)} (the shape of rho)"
    _check_shape("labels", labels, tuple(rho.shape), names)
    y = labels.to(rho.dtype)
    if bool(((y < 0) | (y > 1)).any()):
        raise ValueError("labels: expected values in [0, 1]")
    r = rho.clamp(BCE_CLAMP, 1.0 - BCE_CLAMP)
    nll = -(y * torch.log(r) + (1.0 - y) * torch.log1p(-r))
    if mask is None:
        return nll.mean()
    _check_shape("mask", mask, tuple(rho.shape), names)
    w = mask.to(rho.dtype)
    return (nll * w).sum() / w.sum().clamp_min(1.0)


def _lognorm_weights(scores: Tensor, causal: Tensor) -> Tensor:
    """logNorm: w_j = softplus(s_j) / Σ_{l allowed} softplus(s_l) over the allowed (causal) entries, 0 elsewhere.

    Computed in log space, as Softmax(log softplus(s)), so that nothing underflows: softplus(s) is 0 in float32 for
    s < −104, and a prefix of such scores would give 0 / 0. Below s = −LOGNORM_ASYMPTOTE, log softplus(s) is
    replaced by s, its asymptote (relative error < e^−15 / 2); the clamp keeps the unused branch's gradient finite.
    """
    log_sp = torch.where(scores < -LOGNORM_ASYMPTOTE, scores,
                         torch.log(F.softplus(scores.clamp_min(-LOGNORM_ASYMPTOTE))))
    return log_sp.masked_fill(~causal, float("-inf")).softmax(-1)


def decision_representation(z_ego_seq: Tensor, z_r_seq: Tensor, z_n_seq: Tensor | None = None,
                            valid: Tensor | None = None, last_only: bool = False) -> Tensor:
    """ẽ (T, B, d) over causal prefixes, eq. et_method (see the module docstring for logNorm and the scaling).

    ``z_ego_seq``, ``z_r_seq``, ``z_n_seq`` (T, B, d), time first; ẽ_k depends only on steps 0..k.
    ``valid`` (T,) or (T, B) bool: the steps that hold states (None: all). A fixed-size window that is not yet full
    (the exported agent's, crispdrive.deploy) pads its oldest slots with invalid steps, which no step attends to; a
    step's ẽ then equals that of the window without the padding (an invalid step attends only to itself).
    ``last_only``: ẽ of the last step alone (1, B, d) — the last row of the full result, at the cost of one row; then
    ``z_ego_seq`` may be that step's (1, B, d) alone (the other rows are never read).
    """
    _check_shape("z_ego_seq", z_ego_seq, (None, None, None), "(T, B, d)")
    if last_only:
        z_ego_seq = z_ego_seq[-1:]
        T, B, d = z_r_seq.shape
        _check_shape("z_ego_seq", z_ego_seq, (1, B, d), f"(T, {B}, {d}) (d must equal d(z_r))")
        if z_n_seq is not None:
            _check_shape("z_n_seq", z_n_seq, (T, B, d), f"({T}, {B}, {d})")
        return _prefix_attention(z_ego_seq, z_r_seq, z_n_seq, _causal(T, valid, z_r_seq)[..., -1:, :])
    T, B, d = z_ego_seq.shape
    _check_shape("z_r_seq", z_r_seq, (T, B, d), f"({T}, {B}, {d}) (d must equal d(z_ego): project beforehand)")
    if z_n_seq is not None:
        _check_shape("z_n_seq", z_n_seq, (T, B, d), f"({T}, {B}, {d}) (d must equal d(z_ego): project beforehand)")
    return _prefix_attention(z_ego_seq, z_r_seq, z_n_seq, _causal(T, valid, z_ego_seq))


def _causal(T: int, valid: Tensor | None, like: Tensor) -> Tensor:
    """(T, T) or (B or 1, T, T) bool: [k, j] step k attends to step j (j <= k, and j holds a state)."""
    B = like.shape[1]
    causal = torch.ones(T, T, dtype=torch.bool, device=like.device).tril()  # [k, j]: j <= k
    if valid is not None:
        if valid.dtype != torch.bool or valid.shape not in ((T,), (T, B)):
            raise ValueError(f"valid must be a bool tensor of shape ({T},) or ({T}, {B}), got {valid.dtype} "
                             f"{tuple(valid.shape)}")
        steps = torch.arange(T, device=like.device)
        eye = steps[:, None] == steps[None, :]  # (not torch.eye: onnxruntime has no bool EyeLike)
        attend = valid.reshape(T, -1).transpose(0, 1)[:, None, :]  # (B or 1, 1, T): [., k, j] step j holds a state
        causal = causal & (attend | eye)  # (B or 1, T, T)
    return causal


def _prefix_attention(z_ego_q: Tensor, z_r_seq: Tensor, z_n_seq: Tensor | None, causal: Tensor) -> Tensor:
    """ẽ of the query steps z_ego_q (R, B, d) over the prefix z_r_seq, z_n_seq (T, B, d); causal (.., R, T)."""
    d = z_r_seq.shape[-1]
    q = z_ego_q.transpose(0, 1)  # (B, R, d)
    zr = z_r_seq.transpose(0, 1)  # (B, T, d)
    scale = 1.0 / math.sqrt(d)
    s_r = (q @ zr.transpose(1, 2)) * scale  # (B, R, T)
    e = s_r.masked_fill(~causal, float("-inf")).softmax(-1) @ zr
    if z_n_seq is not None:
        zn = z_n_seq.transpose(0, 1)
        s_n = (q @ zn.transpose(1, 2)) * scale
        e = e + _lognorm_weights(s_n, causal) @ zn
    return (e + q).transpose(0, 1)
