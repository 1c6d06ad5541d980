"""Baselines of the world model: a plain single-branch RSSM ("Base WM") of the same width as the two-branch model.

The single-branch RSSM follows DreamerV3's RSSM (Hafner et al., 2023) with diagonal Gaussian instead of categorical
latents, and with the encoder, heads and loss terms of the Crisp-Drive world model, so that what differs from
`crispdrive.world_model.model.WorldModel` is only the dynamics:

    h_t = GRU(h_{t-1}, [z_{t-1}; a_{t-1}])        one recurrent state, d_h = d_h_ego + d_h_env
    prior:     z^_t ~ p(. | h_t)                   one stochastic state, d_z = d_ego + d_env
    posterior: z_t  ~ q(. | v_t, h_t)

- no split into an ego (action-driven) and an environment branch: the action enters the one recurrence;
- no temporal refinement of the priors (the prior path reads the raw prior samples z^_t);
- no relevance decomposition and no decision representation e~: the heads (reward with the style embedding,
  continuation, latent-map decoder, measurements) read the model state [h_t; z_t].

The loss (`single_branch_loss`) mirrors `world_model_loss` term by term — reconstruction of the cached VAE latents,
reward rescored from the raw reward quantities under a style sampled per sequence, continuation, measurements, on the
posterior path and on the prior path with the config's head weights — with one KL(q || p) under the free-nats floor
(weight beta_1; beta_1 = beta_2 in every preset). There is no relevance term. Like the two-branch model (and unlike
DreamerV3) there is no KL balancing, symlog or two-hot reward: the comparison isolates the dynamics.

Trained by `crispdrive train-world-model --set architecture=single_branch` (world_model/train.py), on the latent
path or the pixel path (`single_branch_loss(..., recon=PixelRecon(vae))`). It implements the policy interface of
`model.WorldModel` (see model.py's docstring), so PPO, GRPO and the camera-only agent run on it ("Base WM + PPO",
paper Table 3): the policy reads the model state [h; z] (there is no e~; docs/design.md, "Policy feature").
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ..core.style import StyleSpace
from .config import POLICY_INPUT_KINDS, WorldModelConfig
from .encoder import MultiCameraEncoder
from .heads import ContinuationHead, LatentMapDecoder, MeasurementHead, RewardHead, StyleEncoder
from .losses import (LatentRecon, LossOutput, batch_agent_cells, batch_measurements, head_terms, kl_with_free_nats,
                     lead_targets, reward_targets, step_mask, weighted_heads)
from .measurements import D_MEAS
from .road_users import D_ROAD
from .model import TensorFields, readout_width, with_readout
from .rssm import GaussianHead, Recurrent
from .state import Gaussian


def _stack_gauss(gs: list[Gaussian]) -> Gaussian:
    return Gaussian(torch.stack([g.mean for g in gs]), torch.stack([g.std for g in gs]))


@dataclass
class SingleTrajectory:
    """Per-step states of an observed window, stacked time-major (T, B, ...)."""

    h: Tensor  # (T, B, d_h) deterministic states
    post: Gaussian  # q(z_t | v_t, h_t), (T, B, d_z)
    prior: Gaussian  # p(z_t | h_t)
    z: Tensor  # posterior samples
    z_prior: Tensor  # prior samples z^ (the prior path of the loss)


@dataclass
class SingleImagined:
    """The imagined steps 1..horizon of a rollout (time-major)."""

    h: Tensor  # (H, B, d_h)
    z: Tensor  # (H, B, d_z) prior samples
    features: Tensor  # (H, B, d_h + d_z): [h; z], what the heads read


@dataclass
class SingleObservedStates(TensorFields):
    """What the policy stage keeps of observed steps of the single-branch model, (..., d) each (the counterpart of
    `model.ObservedStates`): the deterministic state, the posterior mean and the prior mean."""

    h: Tensor
    z: Tensor  # posterior means
    prior: Tensor  # prior means

    def trajectory(self) -> SingleTrajectory:
        """A SingleTrajectory of these (time-major) states: posterior means as samples, prior means as prior samples,
        unit stds."""
        return SingleTrajectory(self.h, Gaussian(self.z, torch.ones_like(self.z)),
                                Gaussian(self.prior, torch.ones_like(self.prior)), self.z, self.prior)


class SingleBranchRSSM(nn.Module):
    """One GRU over [z; a], one prior head p(z | h), one posterior head q(z | [v; h]); Gaussian latents."""

    def __init__(self, cfg: WorldModelConfig):
        super().__init__()
        self.cfg = cfg
        self.d_h = cfg.d_h_ego + cfg.d_h_env
        self.d_z = cfg.d_ego + cfg.d_env
        hid = cfg.head_hidden
        self.rec = Recurrent(self.d_z + cfg.d_action, self.d_h, hid)
        self.prior_head = GaussianHead(self.d_h, self.d_z, hid, cfg.min_std)
        self.post_head = GaussianHead(cfg.d_v + self.d_h, self.d_z, hid, cfg.min_std)

    def initial(self, batch: int, device: torch.device | str = "cpu") -> tuple[Tensor, Tensor]:
        """(h_0, z_0): zeros."""
        return torch.zeros(batch, self.d_h, device=device), torch.zeros(batch, self.d_z, device=device)

    def deterministic(self, h: Tensor, z: Tensor, action: Tensor) -> Tensor:
        """h_t = GRU(h_{t-1}, [z_{t-1}; a_{t-1}])."""
        return self.rec(h, torch.cat([z, action], -1))

    def prior(self, h: Tensor) -> Gaussian:
        return self.prior_head(h)

    def posterior(self, h: Tensor, v: Tensor) -> Gaussian:
        return self.post_head(torch.cat([v, h], -1))


class SingleBranchWorldModel(nn.Module):
    """Encoder -> single-branch RSSM -> heads on [h; z]. The same encoder and heads as `WorldModel`."""

    def __init__(self, cfg: WorldModelConfig, latent_hw: int):
        super().__init__()
        self.cfg = cfg
        self.latent_hw = latent_hw
        self.encoder = MultiCameraEncoder(cfg, latent_hw)
        self.rssm = SingleBranchRSSM(cfg)
        self.d_e = self.rssm.d_h + self.rssm.d_z
        self.style = StyleEncoder(cfg.d_style)
        self.reward = RewardHead(self.d_e, cfg.d_style, cfg.head_hidden)
        self.cont = ContinuationHead(self.d_e, cfg.head_hidden)
        self.decoder = LatentMapDecoder(cfg, self.d_e, latent_hw)
        self.meas_head = MeasurementHead(self.d_e, cfg.head_hidden, D_MEAS) if cfg.use_measurements else None
        self.road_head = MeasurementHead(self.d_e, cfg.head_hidden, D_ROAD) if cfg.alpha_lead > 0 else None

    # ------------------------------------------------------------------------------------------ observe
    def observe(self, latents: Tensor, extrinsics: Tensor, prev_action: Tensor, is_first: Tensor,
                meas: Tensor | None = None) -> SingleTrajectory:
        """latents (B, T, N, C, h, w), extrinsics (B, N, 3, 4) or (N, 3, 4), prev_action (B, T, 2), is_first (B, T)
        bool, meas (B, T, 9) ego measurements (when cfg.use_measurements)."""
        v = self.encoder.encode_window(latents, extrinsics, prev_action, is_first, meas)
        return self.filter(v, prev_action, is_first)

    def observe_batch(self, batch: dict) -> SingleTrajectory:
        """`observe` on a batch of windows as the dataset gives them (lat_mean, extrinsics, prev_action, is_first and,
        when cfg.use_measurements, speed, command, target_point)."""
        meas = batch_measurements(batch) if self.cfg.use_measurements else None
        return self.observe(batch["lat_mean"].float(), batch["extrinsics"].float(), batch["prev_action"].float(),
                            batch["is_first"].bool(), meas)

    def filter(self, v: Tensor, prev_action: Tensor, is_first: Tensor) -> SingleTrajectory:
        """The recurrence over encoded observations v (B, T, d_v), driven by posterior samples; the state is reset
        where is_first."""
        b, t = v.shape[:2]
        h, z = self.rssm.initial(b, v.device)
        hs, posts, priors, zs, zps = [], [], [], [], []
        for k in range(t):
            keep = (~is_first[:, k]).float()[:, None]
            h, z = h * keep, z * keep
            h = self.rssm.deterministic(h, z, prev_action[:, k] * keep)
            pr = self.rssm.prior(h)
            po = self.rssm.posterior(h, v[:, k])
            zps.append(pr.rsample())
            z = po.rsample()
            hs.append(h), posts.append(po), priors.append(pr), zs.append(z)
        return SingleTrajectory(torch.stack(hs), _stack_gauss(posts), _stack_gauss(priors), torch.stack(zs),
                                torch.stack(zps))

    @staticmethod
    def features(h: Tensor, z: Tensor) -> Tensor:
        """What the heads read: [h; z]."""
        return torch.cat([h, z], -1)

    def style_embedding(self, alpha_norm: Tensor) -> Tensor:
        return self.style(alpha_norm)

    # ------------------------------------------------------------------------------------------ policy interface
    def observed_states(self, traj: SingleTrajectory) -> SingleObservedStates:
        """The compact states of an observed trajectory's steps (T, B, d): h, posterior means, prior means."""
        return SingleObservedStates(traj.h, traj.post.mean, traj.prior.mean)

    def filter_step(self, prev: SingleObservedStates | None, v: Tensor,
                    prev_action: Tensor | None) -> SingleObservedStates:
        """One posterior update from the previous step's states (B, d) (None: the first step of an episode, zero
        state and zero action), the encoded observation v (B, d_v) and the previous action (B, 2); driven by
        posterior means (deterministic driving)."""
        if prev is None:
            h, z = self.rssm.initial(v.shape[0], v.device)
            prev_action = torch.zeros(v.shape[0], self.cfg.d_action, device=v.device)
        else:
            h, z = prev.h, prev.z
        h = self.rssm.deterministic(h, z, prev_action)
        return SingleObservedStates(h, self.rssm.posterior(h, v).mean, self.rssm.prior(h).mean)

    def decision_features(self, traj: SingleTrajectory | SingleObservedStates) -> Tensor:
        """(T, B, d_e): the features [h; z] of each observed step (posterior states). There is no causal-prefix
        representation: a step's features are its own state."""
        return self.features(traj.h, traj.z)

    def policy_input_dim(self, kind: str) -> int:
        """Width of `policy_input(features, kind)`: d_e, plus the readout's when the kind asks for one."""
        return readout_width(_check_policy_kind(kind), self.d_e, self.meas_head, self.road_head)

    def policy_input(self, features: Tensor, kind: str) -> Tensor:
        """The policy's world-model input: the model state [h; z]. The single-branch model has no e~, so
        kind="e_tilde" is refused."""
        return with_readout(features, _check_policy_kind(kind), self.meas_head, self.road_head)

    # ------------------------------------------------------------------------------------------ imagine
    def imagine(self, traj: SingleTrajectory, start: int, horizon: int, policy=None,
                actions: Tensor | None = None, context: int = 1) -> SingleImagined:
        """Prior-only rollout from the posterior state at step `start` of an observed window.

        The action a_k is taken from the features of step k (`policy(features_k) -> (B, 2)`, the start state for
        k = 0) or from `actions[k]` ((horizon, B, 2), open loop), and only then is step k+1 generated. Returns the
        imagined steps 1..horizon.

        `context` mirrors `WorldModel.imagine` (the observed steps start-context+1 .. start that open e~'s causal
        prefix there); it is checked the same way but changes nothing here: a step's features are its own state.
        """
        if not 1 <= context <= start + 1:
            raise ValueError(f"imagine: context={context} must be in 1..start+1={start + 1}")
        if (policy is None) == (actions is None):
            raise ValueError("imagine needs exactly one of policy= or actions=")
        h, z = traj.h[start], traj.z[start]
        hs, zs = [], []
        for k in range(horizon):
            a = policy(self.features(h, z)) if policy is not None else actions[k]
            h = self.rssm.deterministic(h, z, a)
            z = self.rssm.prior(h).rsample()
            hs.append(h), zs.append(z)
        h_all, z_all = torch.stack(hs), torch.stack(zs)
        return SingleImagined(h_all, z_all, self.features(h_all, z_all))


def _check_policy_kind(kind: str) -> str:
    if kind == "e_tilde":
        raise ValueError("policy_input='e_tilde': the single-branch world model (architecture=single_branch) has no "
                         "decision representation e~; its policy reads the model state [h; z]: use "
                         "policy_input=features")
    if kind not in POLICY_INPUT_KINDS:
        raise ValueError(f"policy_input={kind!r}; allowed: {', '.join(POLICY_INPUT_KINDS)}")
    return kind


def single_branch_loss(model: SingleBranchWorldModel, batch: dict, style: StyleSpace,
                       generator: torch.Generator | None = None, recon: LatentRecon | None = None) -> LossOutput:
    """The single-branch counterpart of `world_model_loss` for one batch of windows (B, T, ...):

        L = sum over paths (posterior z_t, prior z^_t) of w_path [alpha_o ||D(h, z) - x||^2 + alpha_r (r^ - r)^2
            - log p(gamma | h, z) + alpha_m ||m^ - m||^2]  +  beta_1 max(KL[q || p], free_nats)

    `recon` is the reconstruction path, as in `world_model_loss`: None or `LatentRecon()` for a batch of the latent
    cache, a `pixels.PixelRecon` (holding the trainable VAE) for a batch of raw `images`."""
    cfg = model.cfg
    recon = recon if recon is not None else LatentRecon()
    lat, recon_target = recon.observations(batch)
    b, t = lat.shape[:2]
    ext = batch["extrinsics"].float()
    meas = batch_measurements(batch) if cfg.use_measurements else None
    road, road_w = lead_targets(cfg, batch, lat.device)
    cells = batch_agent_cells(batch, model.latent_hw, lat.device) if cfg.uses_agent_map else None
    traj = model.observe(lat, ext, batch["prev_action"].float(), batch["is_first"].bool(), meas)
    alpha_norm, r_target, cont_target = reward_targets(batch, style, b, lat.device, generator)
    c_alpha = model.style_embedding(alpha_norm)[None].expand(t, -1, -1)
    e_ext = model.encoder.ext(ext[0] if ext.dim() == 4 else ext)
    mask = step_mask(batch)
    terms: dict[str, Tensor] = {}
    total = torch.zeros((), device=lat.device)
    for path, weight in (("post", cfg.posterior_head_weight), ("prior", cfg.prior_head_weight)):
        if weight <= 0:
            continue
        feats = model.features(traj.h, traj.z if path == "post" else traj.z_prior)
        heads = head_terms(model, feats, e_ext, recon.render, recon_target, c_alpha, r_target, cont_target, meas,
                           road, mask, cells, road_w)
        terms.update({f"{path}/{k}": v for k, v in heads.items()})
        total = total + weight * weighted_heads(cfg, heads)
    kl = kl_with_free_nats(traj.post, traj.prior, cfg.free_nats, mask)
    terms["kl"] = kl
    total = total + cfg.beta_1 * kl
    terms["total"] = total
    return LossOutput(total, {k: v.detach() for k, v in terms.items()})
