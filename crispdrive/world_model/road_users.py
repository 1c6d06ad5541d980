"""The lead and nearest road-user distances: an optional privileged auxiliary target of the world model.

The probes (`eval/probes.py`, BENCHMARKS.md "What the world model's state knows about the other road users") found
that the features the policy drives on recover the distance to the car ahead poorly (held-out R² ≈ 0.3) although
the VAE latents hold more of it: nothing in L_w asks the state to keep it. With `WorldModelConfig.alpha_lead > 0`
a small head reads these two numbers from the heads' features and its squared error joins L_w:

    L_lead = || Road(e_t) - [d_lead / 40; d_near / 30] ||²,   weighted by alpha_lead on both head paths

d_lead is the nearest road user ahead in the ego's corridor (0 < x < 40 m, |y| < 2.5 m in the ego frame; 40 m when
there is none), d_near the nearest road user's centre distance, clipped at 30 m. With `loss.lead_static_weight`
= w > 0 each step's term is weighted 1 + w when that lead is a static road user (a parked or crashed car, a barrier,
a cone: `ActorClass.STATIC`), so the few steps on which the expert's data holds a blocker in the lane are not drowned
by the many with a car ahead (BENCHMARKS.md "Where the collisions are"; w = 0 weighs every step alike). Like the
relevance labels these come from the episode's ground truth and are used at training time only; the agent still
drives from the cameras (docs/design.md, "auxiliary lead readout"). alpha_lead = 0 is the paper's L_w.

`policy_input="features_road"` (a policy option, not in the paper) appends the head's prediction to the policy's
input — the same readout of the same features in imagination and in closed loop (`with_road_readout`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..sim.actors import ActorClass

LEAD_MAX, NEAR_MAX, HALF_WIDTH = 40.0, 30.0, 2.5
ROAD_KEYS = ("ego", "agents", "agents_mask")
D_ROAD = 2


def _check_shapes(ego: Tensor, agents: Tensor, mask: Tensor, what: str) -> None:
    if ego.shape[-1] < 3 or agents.dim() != ego.dim() + 1 or agents.shape[-1] < 4 \
            or agents.shape[:-2] != ego.shape[:-1] or mask.shape != agents.shape[:-1]:
        raise ValueError(f"{what}: ego {tuple(ego.shape)}, agents {tuple(agents.shape)} and mask "
                         f"{tuple(mask.shape)} do not describe the same steps (ego (..., >=3), agents (..., A, >=4), "
                         "mask (..., A))")


def _ego_frame(ego: Tensor, agents: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Each agent row's ego-frame x (forward), y and whether it is in the lead corridor ahead."""
    ego, agents, mask = ego.float(), agents.float(), mask.bool()
    dx, dy = agents[..., 2] - ego[..., None, 0], agents[..., 3] - ego[..., None, 1]
    c, s = torch.cos(ego[..., 2])[..., None], torch.sin(ego[..., 2])[..., None]
    fx, fy = c * dx + s * dy, -s * dx + c * dy  # ego frame, x forward (sim.labels.to_ego_frame, vectorised)
    return fx, fy, mask & (fx > 0) & (fx < LEAD_MAX) & (fy.abs() < HALF_WIDTH)


def lead_and_nearest(ego: Tensor, agents: Tensor, mask: Tensor) -> Tensor:
    """(..., 2): [d_lead / 40, d_near / 30] per step. `ego` (..., ≥3) world x, y, yaw; `agents` (..., A, ≥4) with world
    x, y in columns 2, 3 (`sim.env.AGENT_FEATURES`); `mask` (..., A) the valid rows."""
    _check_shapes(ego, agents, mask, "lead_and_nearest")
    fx, fy, ahead = _ego_frame(ego, agents, mask)
    # a padding column at the far value keeps amin defined when there are no agent rows at all
    pad = fx.new_ones(*fx.shape[:-1], 1)
    lead = torch.cat([torch.where(ahead, fx, LEAD_MAX), LEAD_MAX * pad], -1).amin(-1)
    near = torch.cat([torch.where(mask.bool(), torch.hypot(fx, fy), NEAR_MAX), NEAR_MAX * pad], -1).amin(-1)
    return torch.stack([lead / LEAD_MAX, near.clamp(max=NEAR_MAX) / NEAR_MAX], -1)


def static_lead(ego: Tensor, agents: Tensor, mask: Tensor) -> Tensor:
    """(...) bool: the step's lead (the nearest road user in the corridor, as in `lead_and_nearest`) is a static road
    user (`agents` column 1, the class, == `ActorClass.STATIC`). False where nothing is ahead."""
    _check_shapes(ego, agents, mask, "static_lead")
    if agents.shape[-2] == 0:
        return torch.zeros(ego.shape[:-1], dtype=torch.bool, device=ego.device)
    fx, _, ahead = _ego_frame(ego, agents, mask)
    nearest = torch.where(ahead, fx, float("inf")).argmin(-1, keepdim=True)
    is_static = agents[..., 1].round().long() == int(ActorClass.STATIC)
    return ahead.any(-1) & is_static.gather(-1, nearest).squeeze(-1)


def lead_step_weights(batch: dict, static_weight: float) -> Tensor | None:
    """(T, B) weights of the lead term: 1 + static_weight where the lead is static (`static_lead`), 1 elsewhere;
    None when static_weight is 0 (every step alike)."""
    if static_weight <= 0:
        return None
    blocked = static_lead(batch["ego"], batch["agents"], batch["agents_mask"]).transpose(0, 1)
    return 1.0 + float(static_weight) * blocked.float()


def road_targets(batch: dict) -> Tensor:
    """The auxiliary targets of a batch of windows (B, T, ...) -> (T, B, 2), time-major like the heads' features."""
    missing = [k for k in ROAD_KEYS if k not in batch]
    if missing:
        raise ValueError(f"alpha_lead > 0 needs {missing} in the data (recorded by crispdrive collect); "
                         "or set alpha_lead=0")
    return lead_and_nearest(batch["ego"], batch["agents"], batch["agents_mask"]).transpose(0, 1)


def with_road_readout(features: Tensor, head: torch.nn.Module | None) -> Tensor:
    """policy_input="features_road": the head features followed by the lead readout's prediction from them
    ([d_lead / 40, d_near / 30]), so the policy reads the distance to the car ahead explicitly (docs/design.md)."""
    if head is None:
        raise ValueError("policy_input='features_road' needs a world model trained with alpha_lead > 0 (its lead "
                         "readout predicts the distances the policy would read)")
    return torch.cat([features, head(features)], -1)
