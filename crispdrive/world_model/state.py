"""Small typed containers for the world model's latent states (no string-keyed dicts)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..utils.distributed import batch_randn


@dataclass
class Gaussian:
    """A diagonal Gaussian over the last dimension."""

    mean: Tensor
    std: Tensor

    def rsample(self) -> Tensor:
        # torch.randn_like in one process; this rank's rows of the global batch's noise under torchrun
        # (crispdrive.utils.distributed.batch_shard), so N ranks draw what one process would
        return self.mean + self.std * batch_randn(self.std)

    def kl(self, other: "Gaussian") -> Tensor:
        """KL(self || other), summed over the last dimension."""
        var_ratio = (self.std / other.std) ** 2
        t1 = ((self.mean - other.mean) / other.std) ** 2
        return 0.5 * (var_ratio + t1 - 1.0 - torch.log(var_ratio)).sum(-1)

    def detach(self) -> "Gaussian":
        return Gaussian(self.mean.detach(), self.std.detach())


@dataclass
class BranchState:
    """One RSSM branch at one time step: deterministic state h, stochastic sample z and its distribution."""

    h: Tensor  # (B, d_h)
    z: Tensor  # (B, d_z)
    dist: Gaussian


@dataclass
class RSSMState:
    """The two-branch state s_t = [h_ego; z_ego; h_env; z_env]."""

    ego: BranchState
    env: BranchState

    def features(self) -> Tensor:
        return torch.cat([self.ego.h, self.ego.z, self.env.h, self.env.z], -1)
