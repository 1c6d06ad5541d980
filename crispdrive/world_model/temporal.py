"""Temporal consistency of the prior: refine the current prior sample with the last m prior samples (paper eqs.
history_cross_attention and history_refined_states; the variants of paper Table 5 behind one interface).

Interface. ``TemporalRefiner.forward(z_ego (B, d_ego), z_env (B, d_env), history (B, m, d_ego + d_env),
history_mask (B, m) bool) -> TemporalOutput``. ``history[:, k]`` is the RAW prior sample [ẑ_ego; ẑ_env] of an
earlier step, oldest first (newest at ``k = m - 1``); ``history_mask[:, k]`` is False for padding (the start of an
episode, or before a training window). Which prior samples go into the history (and whether they are detached) is
the caller's choice; ``PriorHistory`` builds it for rollouts (``push``) and for teacher-forced sequences
(``windows``).

Encoded history (the same function, computed once per entry). Every variant treats a history entry first by maps of
that entry alone — ψ, and for the attention variants the key and value projections — so ``forward`` is
``refine_encoded(z_ego, z_env, encode(history), history_mask)``. A rollout that keeps its history encoded
(``PriorHistory(m, refiner.entry_dim)``, pushing ``encode(entry)``) projects each entry once, when it is pushed,
instead of m times (once per later step that reads it); the world model's filter and imagination do so. ``encode``
of the ``none`` variant is the identity.

Small-batch inference (the attention variants, issue 25): with gradients off and at most ``FUSED_MAX_BATCH`` rows —
the driving agent's and a single rollout's case, where a step costs what its operators cost to launch, not their
arithmetic — ``encode`` and ``_refine`` run on weights composed from the module's own parameters (ψ folded into the
key and value projections; the two query projections, scaled by 1/√dh, in one block-diagonal map, beside the gate
MLPs' ẑ parts; the output projections beside the gate MLPs' a parts; the gates' second layers block-diagonal), so
a step of the module (refine + encode, the mask check included) runs 16 operators besides views instead of
30 (counted with torch.profiler). The same function to float rounding (a test holds it to 1e-5);
composed weights are rebuilt whenever a parameter changes (``torch``'s version counter). Larger batches and
training keep the per-branch operators, which do less arithmetic.

Shared rules (enforced in the base class, so every variant obeys them):

* Masked entries cannot influence the output: they are zeroed before any projection and get exactly zero weight
  (attention scores set to -inf, excluded from the mean, skipped by the GRU), so even NaN padding is harmless.
* A row with no valid history returns its prior unchanged (bit-identical), and its gate (if any) is 1. Internally
  such a row attends over zeroed, unmasked padding so that nothing is NaN — not even the gradient of the unused
  branch — and the result is then replaced by the raw prior.
* ψ (``psi``) is one learnable linear projection R^{d_ego + d_env} -> R^{d_model}, as in the paper's P_{t-m:t-1}. No
  positional (age) embedding is added, following the paper: the attention variants are invariant to the order of
  the valid history entries; ``gru`` is the order-aware variant.

Variants (``make_temporal(kind, ...)``):

* ``none``: identity, z̃ = ẑ.
* ``mean``: P̄ = mean of ψ(valid history entries); z̃_b = ẑ_b + W_b P̄ per branch b ∈ {ego, env} (residual, no gate).
* ``gru``: a GRU cell runs over ψ(history) oldest -> newest, updating its hidden state only at valid entries (so the
  final state is the hidden after the last valid entry, wherever the padding is); z̃_b = ẑ_b + W_b h_last.
* ``xattn``: cross-attention. Queries are the two tokens [W_qe ẑ_ego, W_qv ẑ_env] (both branches projected to
  d_model), keys/values P = ψ(history) (with the usual per-head key/value projections), ``n_heads`` heads, scaled
  dot-product. Token 0's output is projected to a_ego (d_ego), token 1's to a_env (d_env) (these projections also
  merge the heads). z̃ = ẑ + a (residual, no gate).
* ``gated_xattn`` (the paper): the same a, then per branch G_b = σ(φ_b([ẑ_b; a_b])) with φ_b a 2-layer MLP
  (SiLU hidden layer of width d_model), and z̃_b = G_b ⊙ ẑ_b + (1 − G_b) ⊙ a_b, so every element of z̃ lies between
  ẑ and a. The last bias of each φ_b is initialised to +2: σ(2) ≈ 0.88, so an untrained module returns ≈ 0.88 ẑ +
  0.12 a — close to the raw prior, so the random attention output does not disturb the KL / reconstruction
  training of the RSSM early on — while the gate is far from saturation (σ'(2) ≈ 0.10) and can still learn to open.
  ``TemporalOutput.gate`` is [G_ego; G_env] (B, d_ego + d_env).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .config import TEMPORAL_KINDS

GATE_BIAS_INIT = 2.0
# rows up to which the attention variants' inference runs on composed weights (module docstring); above it the
# composed block-diagonal maps would do ~1.7 x the arithmetic of the per-branch ones
FUSED_MAX_BATCH = 64


@dataclass
class TemporalOutput:
    """Refined prior samples, and the gate G_t (weight on the raw prior) for logging where the variant has one."""

    z_ego: Tensor  # (B, d_ego)
    z_env: Tensor  # (B, d_env)
    gate: Tensor | None = None  # (B, d_ego + d_env)


def _check_shape(name: str, x: Tensor, expected: tuple[int | None, ...], names: str) -> None:
    """Raise a ValueError naming the tensor unless ``x.shape`` matches ``expected`` (None = any size)."""
    if not isinstance(x, Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor of shape {names}, got {type(x).__name__}")
    ok = x.dim() == len(expected) and all(e is None or s == e for s, e in zip(x.shape, expected))
    if not ok:
        raise ValueError(f"{name}: expected shape {names}, got {tuple(x.shape)}")


class TemporalRefiner(nn.Module):
    """Base class: validates inputs, hides masked history, returns the raw prior where no history is valid.

    Subclasses implement ``encode`` (per entry) and ``_refine`` on encoded inputs where masked history entries are
    zeroed and every row has at least one valid (possibly zeroed) entry.
    """

    kind: str = ""
    has_gate: bool = False

    def __init__(self, d_ego: int, d_env: int):
        super().__init__()
        if d_ego <= 0 or d_env <= 0:
            raise ValueError(f"d_ego and d_env must be positive, got {d_ego}, {d_env}")
        self.d_ego = d_ego
        self.d_env = d_env

    @property
    def d_state(self) -> int:
        return self.d_ego + self.d_env

    def _validate(self, z_ego: Tensor, z_env: Tensor, history: Tensor, history_mask: Tensor, width: int) -> None:
        _check_shape("z_ego", z_ego, (None, self.d_ego), f"(B, {self.d_ego})")
        B = z_ego.shape[0]
        _check_shape("z_env", z_env, (B, self.d_env), f"({B}, {self.d_env})")
        _check_shape("history", history, (B, None, width), f"({B}, m, {width})")
        m = history.shape[1]
        _check_shape("history_mask", history_mask, (B, m), f"({B}, {m})")
        if history_mask.dtype != torch.bool:
            raise ValueError(f"history_mask: expected dtype torch.bool, got {history_mask.dtype}")

    @property
    def entry_dim(self) -> int:
        """Width of one encoded history entry (`encode`)."""
        return self.d_state

    def encode(self, entries: Tensor) -> Tensor:
        """The per-entry part of the module: raw history entries (..., d_state) -> encoded (..., entry_dim)."""
        return entries

    def forward(self, z_ego: Tensor, z_env: Tensor, history: Tensor, history_mask: Tensor) -> TemporalOutput:
        self._validate(z_ego, z_env, history, history_mask, self.d_state)
        if history.shape[1] and not bool(history_mask.all()):
            history = history.masked_fill(~history_mask[..., None], 0.0)  # zeroed before any projection
        return self._refine_checked(z_ego, z_env, self.encode(history), history_mask)

    def refine_encoded(self, z_ego: Tensor, z_env: Tensor, encoded: Tensor, history_mask: Tensor) -> TemporalOutput:
        """`forward` on a history already encoded (B, m, entry_dim); masked entries are ignored as in `forward`."""
        self._validate(z_ego, z_env, encoded, history_mask, self.entry_dim)
        return self._refine_checked(z_ego, z_env, encoded, history_mask)

    def _refine_checked(self, z_ego: Tensor, z_env: Tensor, history: Tensor, history_mask: Tensor) -> TemporalOutput:
        if history.shape[1] == 0:
            gate = z_ego.new_ones(z_ego.shape[0], self.d_state) if self.has_gate else None
            return TemporalOutput(z_ego, z_env, gate)
        if bool(history_mask.all()):  # the usual case once m steps have passed: nothing to hide or fall back from
            return self._refine(z_ego, z_env, history, None)
        has = history_mask.any(1)  # (B,)
        history = history.masked_fill(~history_mask[..., None], 0.0)  # (encoded) padding: finite, whatever it held
        safe_mask = history_mask | ~has[:, None]  # rows without history attend over zeroed padding (no NaN)
        out = self._refine(z_ego, z_env, history, safe_mask)
        keep = has[:, None]
        gate = None
        if out.gate is not None:
            gate = torch.where(keep, out.gate, torch.ones_like(out.gate))
        return TemporalOutput(torch.where(keep, out.z_ego, z_ego), torch.where(keep, out.z_env, z_env), gate)

    def _refine(self, z_ego: Tensor, z_env: Tensor, history: Tensor, mask: Tensor | None) -> TemporalOutput:
        """The refinement on an encoded history; ``mask`` None when every entry is valid."""
        raise NotImplementedError


class IdentityRefiner(TemporalRefiner):
    """``none``: z̃ = ẑ (no temporal refinement)."""

    kind = "none"

    def _refine_checked(self, z_ego: Tensor, z_env: Tensor, history: Tensor, history_mask: Tensor) -> TemporalOutput:
        return TemporalOutput(z_ego, z_env, None)


class _ResidualRefiner(TemporalRefiner):
    """ψ, and per-branch output projections for the residual variants: z̃_b = ẑ_b + W_b(summary)."""

    def __init__(self, d_ego: int, d_env: int, d_model: int):
        super().__init__(d_ego, d_env)
        self.d_model = d_model
        self.psi = nn.Linear(d_ego + d_env, d_model)
        self.out_ego = nn.Linear(d_model, d_ego)
        self.out_env = nn.Linear(d_model, d_env)

    @property
    def entry_dim(self) -> int:
        return self.d_model

    def encode(self, entries: Tensor) -> Tensor:
        return self.psi(entries)

    def _summary(self, p: Tensor, mask: Tensor | None) -> Tensor:
        raise NotImplementedError

    def _refine(self, z_ego: Tensor, z_env: Tensor, history: Tensor, mask: Tensor | None) -> TemporalOutput:
        s = self._summary(history, mask)  # (B, d_model); history holds ψ(entries)
        return TemporalOutput(z_ego + self.out_ego(s), z_env + self.out_env(s), None)


class MeanRefiner(_ResidualRefiner):
    """``mean``: z̃_b = ẑ_b + W_b · mean_k ψ(valid history_k)."""

    kind = "mean"

    def _summary(self, p: Tensor, mask: Tensor | None) -> Tensor:
        if mask is None:
            return p.mean(1)
        w = mask.to(p.dtype)[..., None]
        return (p * w).sum(1) / w.sum(1).clamp_min(1.0)


class GRURefiner(_ResidualRefiner):
    """``gru``: a GRU cell over ψ(history), oldest first, stepping only at valid entries; z̃_b = ẑ_b + W_b h_last."""

    kind = "gru"

    def __init__(self, d_ego: int, d_env: int, d_model: int):
        super().__init__(d_ego, d_env, d_model)
        self.cell = nn.GRUCell(d_model, d_model)

    def _summary(self, p: Tensor, mask: Tensor | None) -> Tensor:
        h = p.new_zeros(p.shape[0], self.d_model)
        for k in range(p.shape[1]):  # m is small (a handful of steps)
            h = self.cell(p[:, k], h) if mask is None else torch.where(mask[:, k, None], self.cell(p[:, k], h), h)
        return h


class CrossAttentionRefiner(TemporalRefiner):
    """``xattn``: a = CrossAtt(Q = [W_qe ẑ_ego, W_qv ẑ_env], K = V = ψ(history)); z̃ = ẑ + a."""

    kind = "xattn"

    def __init__(self, d_ego: int, d_env: int, d_model: int = 64, n_heads: int = 2):
        super().__init__(d_ego, d_env)
        if d_model % n_heads:
            raise ValueError(f"d_model ({d_model}) must be divisible by n_heads ({n_heads})")
        self.d_model = d_model
        self.n_heads = n_heads
        self.psi = nn.Linear(d_ego + d_env, d_model)
        self.q_ego = nn.Linear(d_ego, d_model)
        self.q_env = nn.Linear(d_env, d_model)
        self.k_proj = nn.Linear(d_model, d_model)
        self.v_proj = nn.Linear(d_model, d_model)
        self.out_ego = nn.Linear(d_model, d_ego)
        self.out_env = nn.Linear(d_model, d_env)

    @property
    def entry_dim(self) -> int:
        return 2 * self.d_model

    def encode(self, entries: Tensor) -> Tensor:
        """[K; V] of each entry: the key and value projections of ψ(entry)."""
        if self._fused(entries):
            w = self._composed()
            return nn.functional.linear(entries, w["kv_w"], w["kv_b"])
        p = self.psi(entries)
        return torch.cat([self.k_proj(p), self.v_proj(p)], -1)

    @staticmethod
    def _fused(x: Tensor) -> bool:
        """The small-batch inference path (module docstring): gradients off, at most FUSED_MAX_BATCH rows."""
        return not torch.is_grad_enabled() and x.numel() <= FUSED_MAX_BATCH * x.shape[-1]

    def _composed(self) -> dict[str, Tensor]:
        """The composed weights of the small-batch path, cached until any parameter changes (moved, loaded, stepped)."""
        # The parameter list is taken once (walking the module tree each call cost more than the module's operators);
        # a parameter *replaced* afterwards is not seen — load_state_dict, .to() and optimisers update in place.
        # (Inference tensors — parameters made under torch.inference_mode — keep no version: only their storage.)
        params = self.__dict__.get("_composed_params")
        if params is None:
            params = self.__dict__["_composed_params"] = list(self.parameters())
        key = tuple((p.data_ptr(), None if p.is_inference() else p._version) for p in params)
        if self.__dict__.get("_composed_key") != key:
            with torch.no_grad():
                self.__dict__["_composed_cache"] = self._compose()
            self.__dict__["_composed_key"] = key
        return self.__dict__["_composed_cache"]

    def _compose(self) -> dict[str, Tensor]:
        wk, wv = self.k_proj.weight @ self.psi.weight, self.v_proj.weight @ self.psi.weight
        bk = self.k_proj.weight @ self.psi.bias + self.k_proj.bias
        bv = self.v_proj.weight @ self.psi.bias + self.v_proj.bias
        return {"kv_w": torch.cat([wk, wv], 0), "kv_b": torch.cat([bk, bv], 0)}

    def attend(self, z_ego: Tensor, z_env: Tensor, history: Tensor, mask: Tensor | None) -> tuple[Tensor, Tensor]:
        """The attended history (a_ego (B, d_ego), a_env (B, d_env)) from the encoded history (B, m, 2 d_model).
        ``mask`` must have a valid entry per row; None: every entry is valid.

        With 2 query tokens and m ≤ a handful of keys per row, the per-head products are written as broadcast
        multiply-and-sum (B·heads tiny matrix products are slower on a CPU than one pass over (B, 2, m, h, dh))."""
        B, m, _ = history.shape
        h, dh = self.n_heads, self.d_model // self.n_heads
        q = torch.stack([self.q_ego(z_ego), self.q_env(z_env)], 1).view(B, 2, 1, h, dh)
        k = history[..., :self.d_model].reshape(B, 1, m, h, dh)
        v = history[..., self.d_model:].reshape(B, 1, m, h, dh)
        scores = (q * k).sum(-1) / math.sqrt(dh)  # (B, 2, m, h)
        if mask is not None:
            scores = scores.masked_fill(~mask[:, None, :, None], float("-inf"))
        o = (scores.softmax(2)[..., None] * v).sum(2).reshape(B, 2, self.d_model)  # heads merged by out_*
        return self.out_ego(o[:, 0]), self.out_env(o[:, 1])

    def _refine(self, z_ego: Tensor, z_env: Tensor, history: Tensor, mask: Tensor | None) -> TemporalOutput:
        a_ego, a_env = self.attend(z_ego, z_env, history, mask)
        return TemporalOutput(z_ego + a_ego, z_env + a_env, None)


def _gate_mlp(d_branch: int, d_hidden: int) -> nn.Sequential:
    mlp = nn.Sequential(nn.Linear(2 * d_branch, d_hidden), nn.SiLU(), nn.Linear(d_hidden, d_branch))
    nn.init.constant_(mlp[-1].bias, GATE_BIAS_INIT)
    return mlp


def _blend(z: Tensor, a: Tensor, g: Tensor) -> Tensor:
    """G ⊙ ẑ + (1 − G) ⊙ a: one fused op (a + G ⊙ (ẑ − a)) where the three share a dtype; under autocast
    (bf16 projections beside float32 states) the promoting formula."""
    if z.dtype == a.dtype == g.dtype:
        return torch.lerp(a, z, g)
    return g * z + (1.0 - g) * a


class GatedCrossAttentionRefiner(CrossAttentionRefiner):
    """``gated_xattn`` (paper): G_b = σ(φ_b([ẑ_b; a_b])), z̃_b = G_b ⊙ ẑ_b + (1 − G_b) ⊙ a_b."""

    kind = "gated_xattn"
    has_gate = True

    def __init__(self, d_ego: int, d_env: int, d_model: int = 64, n_heads: int = 2):
        super().__init__(d_ego, d_env, d_model, n_heads)
        self.phi_ego = _gate_mlp(d_ego, d_model)
        self.phi_env = _gate_mlp(d_env, d_model)

    def _refine(self, z_ego: Tensor, z_env: Tensor, history: Tensor, mask: Tensor | None) -> TemporalOutput:
        if self._fused(z_env):
            return self._refine_composed(z_ego, z_env, history, mask)
        a_ego, a_env = self.attend(z_ego, z_env, history, mask)
        g_ego = torch.sigmoid(self.phi_ego(torch.cat([z_ego, a_ego], -1)))
        g_env = torch.sigmoid(self.phi_env(torch.cat([z_env, a_env], -1)))
        return TemporalOutput(_blend(z_ego, a_ego, g_ego), _blend(z_env, a_env, g_env), torch.cat([g_ego, g_env], -1))

    def _compose(self) -> dict[str, Tensor]:
        """With z = [ẑ_ego; ẑ_env] and o = [o_ego; o_env] (the attention's two tokens, heads concatenated):
        [q / √dh; φ's ẑ parts] = W_z z + b_z, [a; φ's a parts] = W_o o + b_o (a = the output projections, composed
        into φ's first layers), gates σ(W_2 SiLU(·) + b_2) — every map block-diagonal over the branches."""
        out = super()._compose()
        de, dv, dm = self.d_ego, self.d_env, self.d_model
        scale = 1.0 / math.sqrt(dm // self.n_heads)
        w1e, b1e, w2e, b2e = self.phi_ego[0].weight, self.phi_ego[0].bias, self.phi_ego[2].weight, self.phi_ego[2].bias
        w1v, b1v, w2v, b2v = self.phi_env[0].weight, self.phi_env[0].bias, self.phi_env[2].weight, self.phi_env[2].bias
        zeros = w1e.new_zeros
        # z -> [q_ego, q_env, hidden_ego (from z_ego), hidden_env (from z_env)]
        w_z = torch.cat([torch.block_diag(self.q_ego.weight, self.q_env.weight) * scale,
                         torch.block_diag(w1e[:, :de], w1v[:, :dv])], 0)
        b_z = torch.cat([torch.cat([self.q_ego.bias, self.q_env.bias]) * scale, zeros(2 * dm)])
        # o -> [a_ego, a_env, hidden_ego (from a_ego), hidden_env (from a_env)]
        woe, boe, wov, bov = self.out_ego.weight, self.out_ego.bias, self.out_env.weight, self.out_env.bias
        w_o = torch.cat([torch.block_diag(woe, wov), torch.block_diag(w1e[:, de:] @ woe, w1v[:, dv:] @ wov)], 0)
        b_o = torch.cat([boe, bov, w1e[:, de:] @ boe + b1e, w1v[:, dv:] @ bov + b1v])
        out.update(z_w=w_z, z_b=b_z, o_w=w_o, o_b=b_o, g_w=torch.block_diag(w2e, w2v), g_b=torch.cat([b2e, b2v]))
        return out

    def _refine_composed(self, z_ego: Tensor, z_env: Tensor, history: Tensor, mask: Tensor | None) -> TemporalOutput:
        """`_refine` on the composed weights: the same function to float rounding, in half the operators."""
        w = self._composed()
        B, m, _ = history.shape
        h, dh, dm, ds = self.n_heads, self.d_model // self.n_heads, self.d_model, self.d_state
        z = torch.cat([z_ego, z_env], -1)
        zq = nn.functional.linear(z, w["z_w"], w["z_b"])  # [q (2 dm, scaled); hidden from z (2 dm)]
        q = zq[:, :2 * dm].reshape(B, 2, 1, h, dh)
        kv = history.view(B, 1, m, 2, h, dh)
        scores = (q * kv[:, :, :, 0]).sum(-1)  # (B, 2, m, h)
        if mask is not None:
            scores = scores.masked_fill(~mask[:, None, :, None], float("-inf"))
        o = (scores.softmax(2)[..., None] * kv[:, :, :, 1]).sum(2).reshape(B, 2 * dm)
        ao = nn.functional.linear(o, w["o_w"], w["o_b"])  # [a (d_state); hidden from a (2 dm)]
        a = ao[:, :ds]
        g = torch.sigmoid(nn.functional.linear(nn.functional.silu(ao[:, ds:] + zq[:, 2 * dm:]), w["g_w"], w["g_b"]))
        zt = _blend(z, a, g)
        return TemporalOutput(zt[:, :self.d_ego], zt[:, self.d_ego:], g)


def make_temporal(kind: str, d_ego: int, d_env: int, d_model: int = 64, n_heads: int = 2) -> TemporalRefiner:
    """Build a temporal refiner; ``kind`` ∈ {"none", "mean", "gru", "xattn", "gated_xattn"} (paper Table 5)."""
    if kind == "none":
        return IdentityRefiner(d_ego, d_env)
    if kind == "mean":
        return MeanRefiner(d_ego, d_env, d_model)
    if kind == "gru":
        return GRURefiner(d_ego, d_env, d_model)
    if kind == "xattn":
        return CrossAttentionRefiner(d_ego, d_env, d_model, n_heads)
    if kind == "gated_xattn":
        return GatedCrossAttentionRefiner(d_ego, d_env, d_model, n_heads)
    raise ValueError(f"unknown temporal kind {kind!r}; expected one of {TEMPORAL_KINDS}")


class PriorHistory:
    """Fixed-length history of the last ``m`` prior samples (each of size ``dim`` = d_ego + d_env), oldest first.

    All methods are pure: they return new tensors and never modify their arguments.
    """

    def __init__(self, m: int, dim: int):
        if m < 0 or dim <= 0:
            raise ValueError(f"PriorHistory: need m >= 0 and dim > 0, got m={m}, dim={dim}")
        self.m = m
        self.dim = dim

    def init(self, batch_size: int, device: torch.device | str | None = None,
             dtype: torch.dtype = torch.float32) -> tuple[Tensor, Tensor]:
        """An empty history: buffer (B, m, dim) of zeros, mask (B, m) all False."""
        return (torch.zeros(batch_size, self.m, self.dim, device=device, dtype=dtype),
                torch.zeros(batch_size, self.m, dtype=torch.bool, device=device))

    def _check(self, buffer: Tensor, mask: Tensor) -> int:
        _check_shape("buffer", buffer, (None, self.m, self.dim), f"(B, {self.m}, {self.dim})")
        B = buffer.shape[0]
        _check_shape("mask", mask, (B, self.m), f"({B}, {self.m})")
        return B

    def push(self, buffer: Tensor, mask: Tensor, z: Tensor) -> tuple[Tensor, Tensor]:
        """Append z (B, dim) as the newest (valid) entry and drop the oldest."""
        B = self._check(buffer, mask)
        _check_shape("z", z, (B, self.dim), f"({B}, {self.dim})")
        if self.m == 0:
            return buffer, mask
        new_buffer = torch.cat([buffer[:, 1:], z[:, None].to(buffer.dtype)], 1)
        new_mask = torch.cat([mask[:, 1:], mask.new_ones(B, 1)], 1)
        return new_buffer, new_mask

    def reset(self, buffer: Tensor, mask: Tensor, done: Tensor) -> tuple[Tensor, Tensor]:
        """Empty the rows where ``done`` (B,) bool is True (a new episode starts there)."""
        B = self._check(buffer, mask)
        _check_shape("done", done, (B,), f"({B},)")
        done = done.bool()
        return buffer.masked_fill(done[:, None, None], 0.0), mask & ~done[:, None]

    def windows(self, seq: Tensor, is_first: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Histories for every step of a sequence at once (teacher forcing), same result as pushing step by step.

        ``seq`` (T, B, dim) are the prior samples of steps 0..T-1; returns ``history`` (T, B, m, dim) with
        ``history[t, :, k] = seq[t - m + k]`` and ``mask`` (T, B, m), valid where that step exists (``t - m + k >= 0``)
        and lies in the same episode as step t (no ``is_first`` (T, B) in between). Step t's own sample is excluded.
        """
        _check_shape("seq", seq, (None, None, self.dim), f"(T, B, {self.dim})")
        T, B, _ = seq.shape
        m = self.m
        episode = torch.zeros(T, B, dtype=torch.long, device=seq.device)
        if is_first is not None:
            _check_shape("is_first", is_first, (T, B), f"({T}, {B})")
            episode = is_first.long().cumsum(0)
        padded = torch.cat([seq.new_zeros(m, B, self.dim), seq], 0)  # padded[i] = seq[i - m]
        padded_ep = torch.cat([episode.new_full((m, B), -1), episode], 0)
        idx = torch.arange(T, device=seq.device)[:, None] + torch.arange(m, device=seq.device)[None, :]  # (T, m)
        history = padded[idx].permute(0, 2, 1, 3)  # (T, B, m, dim)
        mask = (padded_ep[idx].permute(0, 2, 1) == episode[:, :, None])  # (T, B, m)
        history = history.masked_fill(~mask[..., None], 0.0)
        return history, mask
