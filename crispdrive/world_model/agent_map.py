"""The road-user map: a privileged training-time target that makes the world model's state hold the other road users.

Per camera and per cell of the VAE latent map (h x w; 8 x 8 cells of 8 x 8 pixels at the demo size) the target is 1
where the camera's semantic mask (``crispdrive collect --semantic``) shows a road user (``ROAD_USER_CLASSES``:
vehicles, pedestrians) in that cell, else 0. The world model's latent-map decoder draws one more channel, the map's
logits, from the same features e_t as the latent map (``heads.LatentMapDecoder``), and two terms use the target
(docs/design.md "The road-user map"):

    L_agents  = mean_(t,b) sum_(n,cell) BCE(map_logit, y)                       weight alpha_agent_map
    L_recon  <- mean_(t,b) sum_(n,c,cell) (1 + agent_recon_weight * y) (lat^ - lat)^2

The first asks the state where each road user is in each view (on the posterior path: where it is; on the prior path:
where it will be); the second makes an error on a road user's cells cost more than one on the asphalt beside it,
which a plain squared error, summed over 3 072 latent numbers of which a car covers a handful, does not. Both are 0
in the paper's L_w (``alpha_agent_map = agent_recon_weight = 0``). The agent still drives from the cameras and the
ego measurements only: the masks are read in training, never when driving.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..sim.scene import ROAD_USER_CLASSES
from .masked import masked_mean

__all__ = ["SEMANTIC_KEY", "road_user_lut", "agent_cells", "agent_map_bce", "cell_weights"]

SEMANTIC_KEY = "semantic"  # the step key of the cameras' semantic masks (T, N_cam, H, W) uint8 Semantic ids


def road_user_lut(device: torch.device | str = "cpu") -> Tensor:
    """(256,) bool: which uint8 Semantic ids are road users."""
    lut = np.zeros(256, bool)
    lut[[int(c) for c in ROAD_USER_CLASSES]] = True
    return torch.as_tensor(lut, device=device)


def agent_cells(semantic: Tensor, hw: int) -> Tensor:
    """Semantic masks (..., H, W) uint8 -> (..., hw, hw) float: 1 where a cell holds a road-user pixel.

    H and W must be multiples of hw (the VAE's latent map tiles the frame exactly)."""
    if semantic.dtype != torch.uint8:
        raise ValueError(f"semantic masks must be uint8 Semantic ids, got {semantic.dtype}")
    h, w = semantic.shape[-2:]
    if h % hw or w % hw:
        raise ValueError(f"semantic masks of {h}x{w} pixels do not tile into the {hw}x{hw} latent map (each side must be "
                         f"a multiple of {hw}); record the masks at the VAE's image size or a multiple of it")
    lead = semantic.shape[:-2]
    hit = road_user_lut(semantic.device)[semantic.long()].float().reshape(-1, 1, h, w)
    return F.max_pool2d(hit, (h // hw, w // hw)).reshape(*lead, hw, hw)


def agent_map_bce(logits: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Binary cross-entropy of the map logits (T, B, N, h, w) against the cells (T, B, N, h, w), summed over cameras
    and cells, averaged over the (T, B) steps `mask` marks real."""
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    return masked_mean(bce.flatten(2).sum(-1), mask)


def cell_weights(target: Tensor, agent_recon_weight: float) -> Tensor:
    """(T, B, N, 1, h, w) weights of the latent reconstruction: 1 + agent_recon_weight on cells with a road user."""
    return (1.0 + agent_recon_weight * target).unsqueeze(-3)
