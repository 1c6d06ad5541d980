"""The shared style-conditioned actor pi_theta(a | h) and critic V_omega(h), h = [e~; c] (eq. conditioned_policy_feature).

c = f_psi(normalised alpha) is the policy's own style encoder (two-layer SiLU MLP, `StyleEncoder`), trained with the
actor; the frozen world model keeps its own style encoder for the reward head, so updating the policy never changes
the rewards it is trained on (docs/design.md). The action distribution is an independent Beta per action dimension
on [-1, 1] (`BetaAction`).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .distributions import RAW_DIM, BetaAction
from ..core.style import StyleSpace
from ..world_model.heads import StyleEncoder


def _mlp(d_in: int, hidden: int, d_out: int, layers: int) -> nn.Sequential:
    mods: list[nn.Module] = [nn.LayerNorm(d_in)]  # world-model features have arbitrary scales
    d = d_in
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.SiLU()]
        d = hidden
    mods.append(nn.Linear(d, d_out))
    return nn.Sequential(*mods)


class ActorCritic(nn.Module):
    def __init__(self, d_feature: int, hidden: int = 256, layers: int = 2, d_style: int = 16):
        super().__init__()
        self.d_feature = d_feature
        self.style = StyleEncoder(d_style)
        self.actor = _mlp(d_feature + d_style, hidden, RAW_DIM, layers)
        self.critic = _mlp(d_feature + d_style, hidden, 1, layers)
        with torch.no_grad():  # start near a broad, centred Beta(2, 2)-like distribution
            self.actor[-1].weight.mul_(0.01)
            self.actor[-1].bias.fill_(0.5413)  # softplus^-1(1) -> concentration 2

    def policy_feature(self, feature: Tensor, alpha_norm: Tensor) -> Tensor:
        """h = [feature; f_psi(alpha_norm)]; feature (..., d_feature), alpha_norm (..., 5) broadcastable."""
        if feature.shape[-1] != self.d_feature:
            raise ValueError(f"policy feature has {feature.shape[-1]} dims; this policy was built for "
                             f"{self.d_feature} (another world model?)")
        c = self.style(alpha_norm)
        c = c.expand(*feature.shape[:-1], c.shape[-1])
        return torch.cat([feature, c], -1)

    def dist(self, h: Tensor) -> BetaAction:
        return BetaAction.from_raw(self.actor(h))

    def value(self, h: Tensor) -> Tensor:
        return self.critic(h).squeeze(-1)


def style_tensor(space: StyleSpace, s: Tensor | float) -> tuple[Tensor, Tensor]:
    """Scalar style(s) s in [0, 1] -> (alpha (..., 4), normalised alpha (..., 5)) as float32 tensors."""
    s_np = torch.as_tensor(s, dtype=torch.float64).numpy()
    alpha = space.alpha(s_np)
    return (torch.as_tensor(alpha, dtype=torch.float32),
            torch.as_tensor(space.normalise(alpha), dtype=torch.float32))
