"""The two-branch RSSM (paper eqs. for h^ego/h^env and two_branch_prior_posterior), after Iso-Dream++.

    h_ego_t = GRU_ego(h_ego_{t-1}, [z_ego_{t-1}; a_{t-1}])      (the action enters the controllable branch only)
    h_env_t = GRU_env(h_env_{t-1}, [z_ego_{t-1}; z_env_{t-1}])  (its effect on the scene goes through z_ego)
    prior:     z^_ego ~ p(. | h_ego),        z^_env ~ p(. | h_env)
    posterior: z_ego  ~ q(. | v_t, h_ego),   z_env  ~ q(. | v_t, h_env)

All four are diagonal Gaussians from branch-specific MLPs, sampled with the reparameterisation trick.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import WorldModelConfig
from .state import BranchState, Gaussian, RSSMState


class GaussianHead(nn.Module):
    def __init__(self, d_in: int, d_out: int, hidden: int, min_std: float):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d_in, hidden), nn.LayerNorm(hidden), nn.SiLU(), nn.Linear(hidden, 2 * d_out))
        self.min_std = min_std

    def forward(self, x: Tensor) -> Gaussian:
        mean, raw = self.net(x).chunk(2, -1)
        return Gaussian(mean, F.softplus(raw) + self.min_std)

    def leading_part(self, x_lead: Tensor) -> Tensor:
        """The first layer's share of the leading k inputs x_lead (..., k), bias included: for an input [x_lead;
        x_rest] whose x_lead is known for every step in advance (the posterior's observation v), computed for all
        steps in one product outside a recurrence; `from_leading` finishes the head."""
        return F.linear(x_lead, self.net[0].weight[:, :x_lead.shape[-1]], self.net[0].bias)

    def from_leading(self, lead: Tensor, x_rest: Tensor) -> Gaussian:
        """`forward([x_lead; x_rest])` from `leading_part(x_lead)` (the same function)."""
        k = self.net[0].in_features - x_rest.shape[-1]
        mean, raw = self.net[1:](lead + F.linear(x_rest, self.net[0].weight[:, k:])).chunk(2, -1)
        return Gaussian(mean, F.softplus(raw) + self.min_std)


class Recurrent(nn.Module):
    """A GRU cell behind a small input layer (shared shape of both branches)."""

    def __init__(self, d_in: int, d_h: int, hidden: int):
        super().__init__()
        self.inp = nn.Sequential(nn.Linear(d_in, hidden), nn.LayerNorm(hidden), nn.SiLU())
        self.cell = nn.GRUCell(hidden, d_h)

    def forward(self, h: Tensor, x: Tensor) -> Tensor:
        return self.cell(self.inp(x), h)


class TwoBranchRSSM(nn.Module):
    def __init__(self, cfg: WorldModelConfig):
        super().__init__()
        self.cfg = cfg
        hid = cfg.head_hidden
        self.rec_ego = Recurrent(cfg.d_ego + cfg.d_action, cfg.d_h_ego, hid)
        self.rec_env = Recurrent(cfg.d_ego + cfg.d_env, cfg.d_h_env, hid)
        self.prior_ego = GaussianHead(cfg.d_h_ego, cfg.d_ego, hid, cfg.min_std)
        self.prior_env = GaussianHead(cfg.d_h_env, cfg.d_env, hid, cfg.min_std)
        self.post_ego = GaussianHead(cfg.d_v + cfg.d_h_ego, cfg.d_ego, hid, cfg.min_std)
        self.post_env = GaussianHead(cfg.d_v + cfg.d_h_env, cfg.d_env, hid, cfg.min_std)

    def initial(self, batch: int, device: torch.device | str = "cpu") -> RSSMState:
        c = self.cfg

        def zeros(d):
            return torch.zeros(batch, d, device=device)

        return RSSMState(
            BranchState(zeros(c.d_h_ego), zeros(c.d_ego), Gaussian(zeros(c.d_ego), torch.ones(batch, c.d_ego, device=device))),
            BranchState(zeros(c.d_h_env), zeros(c.d_env), Gaussian(zeros(c.d_env), torch.ones(batch, c.d_env, device=device))),
        )

    def deterministic(self, h_ego: Tensor, h_env: Tensor, z_ego: Tensor, z_env: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """One recurrent step from the previous stochastic states and action."""
        return (self.rec_ego(h_ego, torch.cat([z_ego, action], -1)),
                self.rec_env(h_env, torch.cat([z_ego, z_env], -1)))

    def prior(self, h_ego: Tensor, h_env: Tensor) -> tuple[Gaussian, Gaussian]:
        return self.prior_ego(h_ego), self.prior_env(h_env)

    def posterior(self, h_ego: Tensor, h_env: Tensor, v: Tensor) -> tuple[Gaussian, Gaussian]:
        return self.post_ego(torch.cat([v, h_ego], -1)), self.post_env(torch.cat([v, h_env], -1))

    def posterior_inputs(self, v: Tensor) -> tuple[Tensor, Tensor]:
        """The observation's share of both posterior heads' first layers, for encoded observations v (..., d_v) of
        many steps at once (`posterior_from` finishes each step's posterior)."""
        return self.post_ego.leading_part(v), self.post_env.leading_part(v)

    def posterior_from(self, h_ego: Tensor, h_env: Tensor, pv: tuple[Tensor, Tensor]) -> tuple[Gaussian, Gaussian]:
        """`posterior(h_ego, h_env, v)` from `posterior_inputs(v)` (the same function)."""
        return self.post_ego.from_leading(pv[0], h_ego), self.post_env.from_leading(pv[1], h_env)
