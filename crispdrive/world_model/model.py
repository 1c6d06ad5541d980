"""The Crisp-Drive world model: encoder -> two-branch RSSM -> temporal refinement of priors -> relevance
decomposition -> decision representation e~ over causal prefixes -> heads (reward(alpha), continuation, decoder).

Two paths through the same modules (docs/design.md, "which states the heads read"):
- posterior path: z_t ~ q(. | v_t, h_t) — what the agent believes after seeing o_t;
- refined-prior path: z~_t = refine(z^_t, last m priors) — what the model predicts before seeing o_t; the path
  imagination runs on, and the one the paper's loss reads.
The recurrence is driven by posterior samples while observing and by refined priors while imagining.

The policy stage (crispdrive.policy) reads any world model through one small interface, `interface.PolicyWorldModel`,
which `WorldModel` and the single-branch baseline (`baselines.SingleBranchWorldModel`) both implement.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Callable

import torch
from torch import Tensor, nn

from .config import POLICY_INPUT_KINDS, WorldModelConfig
from .encoder import MultiCameraEncoder
from .heads import ContinuationHead, LatentMapDecoder, MeasurementHead, RewardHead, StyleEncoder
from .measurements import D_MEAS, with_decoded_measurements
from .road_users import D_ROAD, with_road_readout
from .relevance import RelevanceOutput, decision_representation, make_relevance
from .rssm import TwoBranchRSSM
from .state import Gaussian
from .temporal import PriorHistory, make_temporal
from ..utils.distributed import batch_randn


@dataclass
class Trajectory:
    """Per-step states of a window, stacked time-major (T, B, ...)."""

    h_ego: Tensor
    h_env: Tensor
    post_ego: Gaussian
    post_env: Gaussian
    prior_ego: Gaussian
    prior_env: Gaussian
    z_ego: Tensor  # posterior samples
    z_env: Tensor
    zr_ego: Tensor  # refined prior samples z~
    zr_env: Tensor
    gate: Tensor | None


@dataclass
class Decision:
    """The decision representation of one path and the relevance quantities behind it (T, B, ...)."""

    e_tilde: Tensor  # (T, B, d_rel)
    features: Tensor  # (T, B, d_e): [e~; h_ego; z_ego; h_env; z_env], what the heads read
    attention: Tensor  # (T, B, N_reg)
    rho: Tensor | None  # (T, B, N_reg)


class TensorFields:
    """Mixin for dataclasses whose fields are all tensors with the same leading dimensions."""

    def map(self, fn: Callable[[Tensor], Tensor]):
        return type(self)(*(fn(getattr(self, f.name)) for f in fields(self)))

    def to(self, device: torch.device | str):
        return self.map(lambda x: x.to(device))

    @classmethod
    def stack(cls, items: list):
        """Per-step states (B, d) -> time-major states (T, B, d)."""
        return cls(*(torch.stack([getattr(it, f.name) for it in items]) for f in fields(cls)))

    @classmethod
    def cat(cls, items: list):
        """Concatenation along the leading dimension."""
        return cls(*(torch.cat([getattr(it, f.name) for it in items]) for f in fields(cls)))


@dataclass
class ObservedStates(TensorFields):
    """What the policy stage keeps of observed steps of the two-branch model, (..., d) each: the deterministic states
    and the posterior means (the agent acts on means: deterministic driving), and the raw prior means (imagination
    seeds the temporal history with them)."""

    h_ego: Tensor
    h_env: Tensor
    z_ego: Tensor  # posterior means
    z_env: Tensor
    prior_ego: Tensor  # prior means
    prior_env: Tensor

    def trajectory(self) -> Trajectory:
        """A Trajectory of these (time-major) states: posterior means as samples and as refined priors, unit stds."""
        def unit(x: Tensor) -> Gaussian:
            return Gaussian(x, torch.ones_like(x))

        return Trajectory(self.h_ego, self.h_env, unit(self.z_ego), unit(self.z_env), unit(self.prior_ego),
                          unit(self.prior_env), self.z_ego, self.z_env, self.z_ego, self.z_env, None)


def _stack_gauss(gs: list[Gaussian]) -> Gaussian:
    return Gaussian(torch.stack([g.mean for g in gs]), torch.stack([g.std for g in gs]))


def _stack_rel(rels: list[RelevanceOutput]) -> RelevanceOutput:
    """Per-step relevance outputs (B, ...) -> one time-major RelevanceOutput (T, B, ...)."""
    return RelevanceOutput(*(None if getattr(rels[0], f.name) is None else torch.stack([getattr(r, f.name) for r in rels])
                             for f in fields(rels[0])))


class WorldModel(nn.Module):
    def __init__(self, cfg: WorldModelConfig, latent_hw: int):
        super().__init__()
        self.cfg = cfg
        self.latent_hw = latent_hw
        self.encoder = MultiCameraEncoder(cfg, latent_hw)
        self.rssm = TwoBranchRSSM(cfg)
        self.temporal = make_temporal(cfg.temporal.kind, cfg.d_ego, cfg.d_env, d_model=cfg.temporal.d)
        self.relevance = make_relevance(cfg.relevance.kind, cfg.d_ego, cfg.n_reg, cfg.d_reg, d_out=cfg.d_rel,
                                        kappa=cfg.kappa, tau_s=cfg.tau_s)
        self.ego_proj = nn.Linear(cfg.d_ego, cfg.d_rel)  # z~_ego to the width of Z~^{env,r} for eq. et_method
        self.d_e = cfg.d_rel + cfg.d_h_ego + cfg.d_ego + cfg.d_h_env + cfg.d_env
        self.style = StyleEncoder(cfg.d_style)
        self.reward = RewardHead(self.d_e, cfg.d_style, cfg.head_hidden)
        self.cont = ContinuationHead(self.d_e, cfg.head_hidden)
        self.decoder = LatentMapDecoder(cfg, self.d_e, latent_hw)
        self.meas_head = MeasurementHead(self.d_e, cfg.head_hidden, D_MEAS) if cfg.use_measurements else None
        self.road_head = MeasurementHead(self.d_e, cfg.head_hidden, D_ROAD) if cfg.alpha_lead > 0 else None
        # the history holds the temporal module's encoding of each raw prior mean, computed once when it is pushed
        self.history = PriorHistory(cfg.history, self.temporal.entry_dim)

    # ------------------------------------------------------------------------------------------ observe
    def observe(self, latents: Tensor, extrinsics: Tensor, prev_action: Tensor, is_first: Tensor,
                meas: Tensor | None = None) -> Trajectory:
        """latents (B, T, N, C, h, w), extrinsics (B, N, 3, 4), prev_action (B, T, 2), is_first (B, T) bool,
        meas (B, T, 9) ego measurements (when cfg.use_measurements)."""
        v = self.encoder.encode_window(latents, extrinsics, prev_action, is_first, meas)
        return self.filter(v, prev_action, is_first)

    def observe_batch(self, batch: dict) -> Trajectory:
        """`observe` on a batch of windows as the dataset gives them (lat_mean, extrinsics, prev_action, is_first and,
        when cfg.use_measurements, speed, command, target_point)."""
        from .losses import batch_measurements

        meas = batch_measurements(batch) if self.cfg.use_measurements else None
        return self.observe(batch["lat_mean"].float(), batch["extrinsics"].float(), batch["prev_action"].float(),
                            batch["is_first"].bool(), meas)

    def push_prior(self, buf: Tensor, mask: Tensor, mean_ego: Tensor, mean_env: Tensor) -> tuple[Tensor, Tensor]:
        """The prior history with a step's raw prior means [mean_ego; mean_env] appended (encoded once, here)."""
        return self.history.push(buf, mask, self.temporal.encode(torch.cat([mean_ego, mean_env], -1)))

    def filter(self, v: Tensor, prev_action: Tensor, is_first: Tensor) -> Trajectory:
        """The recurrence over encoded observations v (B, T, d_v): posterior updates and refined priors.

        Only the deterministic state and the posterior feed the recurrence; the prior of a step (and its temporal
        refinement, which reads the priors of earlier steps alone) does not. So the loop runs the recurrence and
        the prior and its refinement run after it, over all T·B steps at once (`PriorHistory.windows`: the same
        histories as pushing step by step), and the observations' share of the posterior is computed for all steps
        before it — the same function, in larger and fewer matrix products. The prior samples' noise is drawn inside
        the loop, where the step-by-step recurrence drew it, so a seed gives the same numbers."""
        b, t = v.shape[:2]
        st = self.rssm.initial(b, v.device)
        h_ego, h_env, z_ego, z_env = st.ego.h, st.env.h, st.ego.z, st.env.z
        resets = is_first.any(0).tolist()  # the steps where some row starts an episode
        pv_ego, pv_env = self.rssm.posterior_inputs(v)  # the observations' share of the posterior, every step at once
        out: dict[str, list] = {k: [] for k in ("h_ego", "h_env", "post_ego", "post_env", "z_ego", "z_env",
                                                "eps_ego", "eps_env")}
        for k in range(t):
            a = prev_action[:, k]
            if resets[k]:
                keep = (~is_first[:, k]).float()[:, None]
                h_ego, h_env, z_ego, z_env, a = h_ego * keep, h_env * keep, z_ego * keep, z_env * keep, a * keep
            h_ego, h_env = self.rssm.deterministic(h_ego, h_env, z_ego, z_env, a)
            po_ego, po_env = self.rssm.posterior_from(h_ego, h_env, (pv_ego[:, k], pv_env[:, k]))
            eps_ego = batch_randn(h_ego.new_empty(b, self.cfg.d_ego))  # the prior samples' noise, in stream order
            eps_env = batch_randn(h_env.new_empty(b, self.cfg.d_env))
            z_ego, z_env = po_ego.rsample(), po_env.rsample()
            for name, val in (("h_ego", h_ego), ("h_env", h_env), ("post_ego", po_ego), ("post_env", po_env),
                              ("z_ego", z_ego), ("z_env", z_env), ("eps_ego", eps_ego), ("eps_env", eps_env)):
                out[name].append(val)
        hs_ego, hs_env = torch.stack(out["h_ego"]), torch.stack(out["h_env"])
        pr_ego, pr_env = self.rssm.prior(hs_ego, hs_env)  # (T, B, d), every step at once
        zp_ego = pr_ego.mean + pr_ego.std * torch.stack(out["eps_ego"])
        zp_env = pr_env.mean + pr_env.std * torch.stack(out["eps_env"])
        # the history holds raw prior *means*, in training as in imagination and driving (docs/design.md)
        entries = self.temporal.encode(torch.cat([pr_ego.mean, pr_env.mean], -1))
        hist, mask = self.history.windows(entries, is_first.transpose(0, 1))
        ref = self.temporal.refine_encoded(zp_ego.flatten(0, 1), zp_env.flatten(0, 1), hist.flatten(0, 1),
                                           mask.flatten(0, 1))
        gate = None if ref.gate is None else ref.gate.view(t, b, -1)
        return Trajectory(
            hs_ego, hs_env, _stack_gauss(out["post_ego"]), _stack_gauss(out["post_env"]), pr_ego, pr_env,
            torch.stack(out["z_ego"]), torch.stack(out["z_env"]), ref.z_ego.view(t, b, -1), ref.z_env.view(t, b, -1),
            gate,
        )

    # ------------------------------------------------------------------------------------------ policy interface
    def observed_states(self, traj: Trajectory) -> ObservedStates:
        """The compact states of an observed trajectory's steps (T, B, d): h, posterior means, prior means."""
        return ObservedStates(traj.h_ego, traj.h_env, traj.post_ego.mean, traj.post_env.mean, traj.prior_ego.mean,
                              traj.prior_env.mean)

    def filter_step(self, prev: ObservedStates | None, v: Tensor, prev_action: Tensor | None) -> ObservedStates:
        """One posterior update: the state of the new step from the previous step's states (B, d) (None: the first
        step of an episode, zero state and zero action), the encoded observation v (B, d_v) and the action taken
        after the previous step (B, 2). The recurrence is driven by posterior means (deterministic driving)."""
        if prev is None:
            st = self.rssm.initial(v.shape[0], v.device)
            h_ego, h_env, z_ego, z_env = st.ego.h, st.env.h, st.ego.z, st.env.z
            prev_action = torch.zeros(v.shape[0], self.cfg.d_action, device=v.device)
        else:
            h_ego, h_env, z_ego, z_env = prev.h_ego, prev.h_env, prev.z_ego, prev.z_env
        h_ego, h_env = self.rssm.deterministic(h_ego, h_env, z_ego, z_env, prev_action)
        po_ego, po_env = self.rssm.posterior(h_ego, h_env, v)
        pr_ego, pr_env = self.rssm.prior(h_ego, h_env)
        return ObservedStates(h_ego, h_env, po_ego.mean, po_env.mean, pr_ego.mean, pr_env.mean)

    def decision_features(self, traj: Trajectory | ObservedStates) -> Tensor:
        """(T, B, d_e): the head features of each step of an observed prefix (its posterior states), e~ over the causal
        prefix up to that step — what the policy reads there."""
        return self.decide(traj.z_ego, traj.z_env, traj.h_ego, traj.h_env).features

    def policy_input_dim(self, kind: str) -> int:
        """Width of `policy_input(features, kind)`."""
        kind = _policy_kind(kind)
        if kind == "e_tilde":
            return self.cfg.d_rel
        return readout_width(kind, self.d_e, self.meas_head, self.road_head)

    def policy_input(self, features: Tensor, kind: str) -> Tensor:
        """The policy's world-model input: all head features ("features"), those and the measurement head's
        ("features_meas") or the lead readout's ("features_road") decoding of them, or e~ alone ("e_tilde", their
        first d_rel numbers)."""
        kind = _policy_kind(kind)
        if kind == "e_tilde":
            return features[..., :self.cfg.d_rel]
        return with_readout(features, kind, self.meas_head, self.road_head)

    # ------------------------------------------------------------------------------------------ decision
    def decide(self, z_ego: Tensor, z_env: Tensor, h_ego: Tensor, h_env: Tensor,
               rel: RelevanceOutput | None = None, valid: Tensor | None = None) -> Decision:
        """Relevance decomposition per step and e~ over causal prefixes (eq. et_method); inputs (T, B, ...).

        `rel` (time-major fields (T, B, ...)) reuses per-step relevance outputs already computed — the decomposition
        of a step does not depend on the others, so imagination computes it once per new step. `valid` (T,) bool
        marks the steps of a padded fixed-size window that hold states (`decision_representation`)."""
        t, b = z_ego.shape[:2]
        if rel is None:
            flat = self.relevance(z_ego.flatten(0, 1), z_env.flatten(0, 1))
            rel = RelevanceOutput(*(None if x is None else x.view(t, b, *x.shape[1:])
                                    for x in (getattr(flat, f.name) for f in fields(flat))))
        e_tilde = decision_representation(self.ego_proj(z_ego), rel.z_r, rel.z_n, valid)
        feats = torch.cat([e_tilde, h_ego, z_ego, h_env, z_env], -1)
        return Decision(e_tilde, feats, rel.attention, rel.rho)

    def decide_last(self, z_ego: Tensor, z_env: Tensor, h_ego: Tensor, h_env: Tensor, rel: RelevanceOutput,
                    z_r: Tensor, z_n: Tensor | None) -> Decision:
        """`decide`'s last step alone, as one-step fields (1, B, ...): the newest step's state (B, ...) and relevance
        output `rel` (B, ...), and the relevance summaries z_r, z_n (T, B, d_rel) of its whole causal prefix, newest
        last. Imagination calls it once per step instead of recomputing every earlier row of the prefix."""
        e_tilde = decision_representation(self.ego_proj(z_ego)[None], z_r, z_n, last_only=True)
        feats = torch.cat([e_tilde[0], h_ego, z_ego, h_env, z_env], -1)[None]
        return Decision(e_tilde, feats, rel.attention[None], None if rel.rho is None else rel.rho[None])

    def style_embedding(self, alpha_norm: Tensor) -> Tensor:
        return self.style(alpha_norm)

    # ------------------------------------------------------------------------------------------ imagine
    def imagine(self, traj: Trajectory, start: int, horizon: int, policy=None, actions: Tensor | None = None,
                context: int = 1) -> Decision:
        """Prior-only rollout from the posterior state at step `start` of an observed window.

        At imagined step k the decision representation e~ is computed from the causal prefix of refined priors
        (eq. et_method), the action a_k is taken from it (`policy(features_k) -> (B, 2)`) or from `actions[k]`
        (open-loop evaluation with logged actions, (horizon, B, 2)), and only then is step k+1 generated — so no
        action depends on a later state. Returns the Decision of the imagined steps 1..horizon (time-major).

        `context` observed steps (start-context+1 .. start, posterior samples) open the causal prefix over which e~
        is computed, so imagined decisions see the same kind of prefix as a driving agent that keeps its recent
        posterior states (crispdrive.policy.agent); context=1 starts the prefix at the start state.
        """
        if not 1 <= context <= start + 1:
            raise ValueError(f"imagine: context={context} must be in 1..start+1={start + 1}")
        if (policy is None) == (actions is None):
            raise ValueError("imagine needs exactly one of policy= or actions=")
        h_ego, h_env = traj.h_ego[start], traj.h_env[start]
        z_ego, z_env = traj.z_ego[start], traj.z_env[start]
        b = h_ego.shape[0]
        buf, mask = self.history.init(b, h_ego.device)
        lo = max(0, start - self.cfg.history + 1)
        for k in range(lo, start + 1):  # the history holds the raw priors of the observed steps
            buf, mask = self.push_prior(buf, mask, traj.prior_ego.mean[k], traj.prior_env.mean[k])
        # the relevance summaries of the causal prefix: the context steps', then one per new step
        c0 = start + 1 - context
        rel_ctx = self.relevance(traj.z_ego[c0:start + 1].flatten(0, 1), traj.z_env[c0:start + 1].flatten(0, 1))
        z_r = list(rel_ctx.z_r.view(context, b, -1))
        z_n = None if rel_ctx.z_n is None else list(rel_ctx.z_n.view(context, b, -1))
        rel = RelevanceOutput(*(None if x is None else x.view(context, b, *x.shape[1:])[-1]
                                for x in (getattr(rel_ctx, f.name) for f in fields(rel_ctx))))

        def last() -> Decision:
            return self.decide_last(z_ego, z_env, h_ego, h_env, rel, torch.stack(z_r),
                                    None if z_n is None else torch.stack(z_n))

        out: list[Decision] = []
        for k in range(horizon):
            if policy is not None:  # the newest step's decision: the start's, then the one the last step appended
                a = policy((out[-1] if out else last()).features[0])
            else:
                a = actions[k]
            h_ego, h_env = self.rssm.deterministic(h_ego, h_env, z_ego, z_env, a)
            pr_ego, pr_env = self.rssm.prior(h_ego, h_env)
            zp_ego, zp_env = pr_ego.rsample(), pr_env.rsample()
            ref = self.temporal.refine_encoded(zp_ego, zp_env, buf, mask)
            buf, mask = self.push_prior(buf, mask, pr_ego.mean, pr_env.mean)
            z_ego, z_env = ref.z_ego, ref.z_env
            rel = self.relevance(z_ego, z_env)  # once per new step: a step's decomposition is its own
            z_r.append(rel.z_r)
            if z_n is not None:
                z_n.append(rel.z_n)
            out.append(last())
        return Decision(*(None if getattr(out[0], f.name) is None else torch.cat([getattr(d, f.name) for d in out])
                          for f in fields(Decision)))


READOUT_WIDTH = {"features": 0, "features_meas": D_MEAS, "features_road": D_ROAD}


def with_readout(features: Tensor, kind: str, meas_head: nn.Module | None, road_head: nn.Module | None) -> Tensor:
    """The head features, followed for "features_meas" / "features_road" by the measurement head's / the lead
    readout's decoding of them (a model without that head is refused, naming the option). Both world models."""
    if kind == "features_meas":
        return with_decoded_measurements(features, meas_head)
    if kind == "features_road":
        return with_road_readout(features, road_head)
    return features


def readout_width(kind: str, d_e: int, meas_head: nn.Module | None, road_head: nn.Module | None) -> int:
    """Width of `with_readout(features, kind, ...)` for d_e-wide features; refuses a missing head the same way."""
    if {"features_meas": meas_head, "features_road": road_head}.get(kind, True) is None:
        with_readout(torch.zeros(0, d_e), kind, None, None)  # raises, naming the option
    return d_e + READOUT_WIDTH[kind]


def _policy_kind(kind: str) -> str:
    if kind not in POLICY_INPUT_KINDS:
        raise ValueError(f"policy_input={kind!r}; allowed: {', '.join(POLICY_INPUT_KINDS)}")
    return kind
