"""The code paths of the world model before issue 25 (2026-12-17), kept for the speed benchmarks' ratios and for the
tests that the faster paths compute the same function (tests/benchmarks/test_reference_paths.py).

`use_reference(model)` gives a view of a `WorldModel` (the same modules and weights) that runs them:

- `reference_filter`: the step-by-step recurrence, the prior and its temporal refinement inside the loop, the
  temporal module re-projecting all m raw history entries at every step (`TemporalRefiner.forward`);
- `reference_imagine`: ẽ and the head features recomputed over the whole causal prefix at every imagined step
  (`WorldModel.decide`), the raw history as above;
- the temporal module on its per-branch operators at every batch size (never the composed weights of its
  small-batch inference path, `crispdrive.world_model.temporal.FUSED_MAX_BATCH`);
- the relevance module with its region projections formed (`W_K z_env_j`, `W_S z_env_j`, `W_V z_env_j` for each
  of the N_reg regions), as eqs. soft_relevance / semantic_consistency read.

Not imported by the package: benchmarks/ is no package; scripts put this folder on sys.path.
"""

from __future__ import annotations

import copy
import math
import types

import torch
from torch import Tensor

from crispdrive.world_model.model import Decision, Trajectory, WorldModel, _stack_gauss, _stack_rel
from crispdrive.world_model.relevance import (AttentionRelevance, DecomposedRelevance, RelevanceOutput,
                                              SplitRelevance)
from crispdrive.world_model.temporal import PriorHistory


def _raw_history(self: WorldModel) -> PriorHistory:
    """The history of raw prior means (d_ego + d_env wide) the earlier paths kept."""
    return PriorHistory(self.cfg.history, self.cfg.d_ego + self.cfg.d_env)


def reference_filter(self: WorldModel, v: Tensor, prev_action: Tensor, is_first: Tensor) -> Trajectory:
    """`WorldModel.filter` as it was before issue 25."""
    b, t = v.shape[:2]
    st = self.rssm.initial(b, v.device)
    h_ego, h_env, z_ego, z_env = st.ego.h, st.env.h, st.ego.z, st.env.z
    raw = _raw_history(self)
    buf, mask = raw.init(b, v.device)
    out: dict[str, list] = {k: [] for k in ("h_ego", "h_env", "post_ego", "post_env", "prior_ego", "prior_env",
                                            "z_ego", "z_env", "zr_ego", "zr_env", "gate")}
    for k in range(t):
        keep = (~is_first[:, k]).float()[:, None]
        h_ego, h_env, z_ego, z_env = h_ego * keep, h_env * keep, z_ego * keep, z_env * keep
        mask = mask & (keep > 0)
        a = prev_action[:, k] * keep
        h_ego, h_env = self.rssm.deterministic(h_ego, h_env, z_ego, z_env, a)
        pr_ego, pr_env = self.rssm.prior(h_ego, h_env)
        po_ego, po_env = self.rssm.posterior(h_ego, h_env, v[:, k])
        zp_ego, zp_env = pr_ego.rsample(), pr_env.rsample()
        ref = self.temporal(zp_ego, zp_env, buf, mask)
        buf, mask = raw.push(buf, mask, torch.cat([pr_ego.mean, pr_env.mean], -1))
        z_ego, z_env = po_ego.rsample(), po_env.rsample()
        for name, val in (("h_ego", h_ego), ("h_env", h_env), ("post_ego", po_ego), ("post_env", po_env),
                          ("prior_ego", pr_ego), ("prior_env", pr_env), ("z_ego", z_ego), ("z_env", z_env),
                          ("zr_ego", ref.z_ego), ("zr_env", ref.z_env), ("gate", ref.gate)):
            out[name].append(val)
    gate = torch.stack(out["gate"]) if out["gate"][0] is not None else None
    return Trajectory(
        torch.stack(out["h_ego"]), torch.stack(out["h_env"]), _stack_gauss(out["post_ego"]),
        _stack_gauss(out["post_env"]), _stack_gauss(out["prior_ego"]), _stack_gauss(out["prior_env"]),
        torch.stack(out["z_ego"]), torch.stack(out["z_env"]), torch.stack(out["zr_ego"]),
        torch.stack(out["zr_env"]), gate,
    )


def reference_imagine(self: WorldModel, traj, start: int, horizon: int, policy=None, actions=None,
                      context: int = 1) -> Decision:
    """`WorldModel.imagine` as it was before issue 25 (same results to float tolerance, more work per step)."""
    h_ego, h_env = traj.h_ego[start], traj.h_env[start]
    z_ego, z_env = traj.z_ego[start], traj.z_env[start]
    b = h_ego.shape[0]
    raw = _raw_history(self)
    buf, mask = raw.init(b, h_ego.device)
    push = raw.push
    for k in range(max(0, start - self.cfg.history + 1), start + 1):
        buf, mask = push(buf, mask, torch.cat([traj.prior_ego.mean[k], traj.prior_env.mean[k]], -1))
    c0 = start + 1 - context
    seq_ego, seq_env = list(traj.z_ego[c0:start + 1]), list(traj.z_env[c0:start + 1])
    seq_he, seq_hv = list(traj.h_ego[c0:start + 1]), list(traj.h_env[c0:start + 1])
    rels = [self.relevance(ze, zv) for ze, zv in zip(seq_ego, seq_env)]
    for k in range(horizon):
        if policy is not None:
            dec = self.decide(torch.stack(seq_ego), torch.stack(seq_env), torch.stack(seq_he), torch.stack(seq_hv),
                              _stack_rel(rels))
            a = policy(dec.features[-1])
        else:
            a = actions[k]
        h_ego, h_env = self.rssm.deterministic(h_ego, h_env, z_ego, z_env, a)
        pr_ego, pr_env = self.rssm.prior(h_ego, h_env)
        zp_ego, zp_env = pr_ego.rsample(), pr_env.rsample()
        ref = self.temporal(zp_ego, zp_env, buf, mask)  # re-projects all m raw entries
        buf, mask = push(buf, mask, torch.cat([pr_ego.mean, pr_env.mean], -1))
        z_ego, z_env = ref.z_ego, ref.z_env
        seq_ego.append(z_ego), seq_env.append(z_env), seq_he.append(h_ego), seq_hv.append(h_env)
        if policy is not None:
            rels.append(self.relevance(z_ego, z_env))
    dec = self.decide(torch.stack(seq_ego), torch.stack(seq_env), torch.stack(seq_he), torch.stack(seq_hv),
                      _stack_rel(rels) if policy is not None else None)
    return Decision(dec.e_tilde[context:], dec.features[context:], dec.attention[context:],
                    None if dec.rho is None else dec.rho[context:])


def _attention_formed(self: AttentionRelevance, z_ego: Tensor, regions: Tensor) -> Tensor:
    q = self.w_q(z_ego)
    k = self.w_k(regions)  # (B, N, d): every region's key
    return (torch.einsum("bd,bnd->bn", q, k) / math.sqrt(self.d_out)).softmax(-1)


def _consistency_formed(self: DecomposedRelevance, z_ego: Tensor, regions: Tensor) -> Tensor:
    u = self.w_s_ego(z_ego)
    v = self.w_s_env(regions)  # (B, N, d)
    dot = torch.einsum("bd,bnd->bn", u, v)
    return 0.5 * (dot / (u.norm(dim=-1, keepdim=True) * v.norm(dim=-1) + self.eps_xi) + 1.0)


def _pooled_formed(self: AttentionRelevance, weights: Tensor, regions: Tensor) -> Tensor:
    return torch.einsum("bn,bnd->bd", weights, self.w_v(regions))  # every region's value


def _split_formed(self: SplitRelevance, z_ego: Tensor, regions: Tensor) -> RelevanceOutput:
    return RelevanceOutput(self.w_v(regions).mean(1), None, self._uniform(regions))


def reference_relevance(module):
    """A shallow copy of a relevance module (same weights) that forms its region projections."""
    ref = copy.copy(module)
    if isinstance(module, AttentionRelevance):
        ref.spatial_attention = types.MethodType(_attention_formed, ref)
        ref.pooled_values = types.MethodType(_pooled_formed, ref)
    if isinstance(module, DecomposedRelevance):
        ref.consistency = types.MethodType(_consistency_formed, ref)
    if isinstance(module, SplitRelevance):
        ref._forward = types.MethodType(_split_formed, ref)
    return ref


def reference_temporal(module):
    """A shallow copy of a temporal module (same weights) that never runs on composed weights."""
    ref = copy.copy(module)
    ref._fused = lambda x: False
    return ref


def use_reference(model: WorldModel) -> WorldModel:
    """A shallow copy of `model` (the same modules and weights) whose filter, imagination and relevance module run
    the code paths before issue 25. Training it trains `model`'s parameters."""
    ref = copy.copy(model)
    ref._modules = dict(model._modules)  # own module table: replacing the relevance leaves `model` as it is
    ref._modules["relevance"] = reference_relevance(model.relevance)
    ref._modules["temporal"] = reference_temporal(model.temporal)
    ref.filter = types.MethodType(reference_filter, ref)
    ref.imagine = types.MethodType(reference_imagine, ref)
    return ref
