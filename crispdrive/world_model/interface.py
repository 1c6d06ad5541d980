"""The world-model interface the policy stage reads (`PolicyWorldModel`): PPO's start states and imagination, the
driving agent's filter, GRPO's rollouts and the export all go through these members only, so a new world model
(another architecture, a baseline) plugs into every policy stage by implementing them. `WorldModel` (model.py) and
the single-branch baseline (`baselines.SingleBranchWorldModel`) both do; tests/world_model/test_interface.py checks
both, and that the policy package uses nothing else of a world model.

    observe_batch(batch) -> trajectory           the posterior filter over dataset windows
    observed_states(trajectory) -> states        posterior means (+ prior means) of every observed step, compact
    filter_step(prev_states | None, v, a) -> states   one posterior update (the driving agent, per control step)
    states.trajectory()                          a time-major trajectory to imagine from
    decision_features(trajectory | states)       (T, B, d_e) the features of each step, from its causal prefix
    imagine(trajectory, start, horizon, policy=|actions=, context=) -> object with .features (horizon, B, d_e)
    policy_input(features, kind), policy_input_dim(kind)   the policy's world-model input
    reward(features, c), cont(features)          the heads imagination scores with; style_embedding(alpha) -> c
    encoder                                      the multi-camera encoder (latents, extrinsics, ...) -> v
    cfg, d_e, latent_hw, control_hz              its config, feature width, latent map size, data's control rate
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from torch import Tensor, nn

from .config import WorldModelConfig

__all__ = ["PolicyWorldModel", "POLICY_MEMBERS"]


@runtime_checkable
class PolicyWorldModel(Protocol):
    cfg: WorldModelConfig
    d_e: int
    latent_hw: int
    control_hz: float
    encoder: nn.Module
    reward: nn.Module
    cont: nn.Module
    # the lead / nearest readout of the features (None unless alpha_lead > 0; road_users.py): the imagined-proximity
    # penalty reads the imagined gap from it
    road_head: nn.Module | None
    # the measurement readout of the features (None without use_measurements; measurements.py): speed first — the
    # kinematic imagined gap moves the ego at the imagined speed it decodes
    meas_head: nn.Module | None

    def observe_batch(self, batch: dict) -> Any: ...

    def observed_states(self, traj: Any) -> Any: ...

    def filter_step(self, prev: Any | None, v: Tensor, prev_action: Tensor | None) -> Any: ...

    def decision_features(self, traj: Any) -> Tensor: ...

    def imagine(self, traj: Any, start: int, horizon: int, policy=None, actions: Tensor | None = None,
                context: int = 1) -> Any: ...

    def policy_input(self, features: Tensor, kind: str) -> Tensor: ...

    def policy_input_dim(self, kind: str) -> int: ...

    def style_embedding(self, alpha_norm: Tensor) -> Tensor: ...


# The members of the interface (besides nn.Module's own: parameters(), to(), eval(), ...), read off the Protocol.
POLICY_MEMBERS = frozenset(PolicyWorldModel.__annotations__) | frozenset(
    name for name, v in vars(PolicyWorldModel).items() if callable(v) and not name.startswith("_"))
