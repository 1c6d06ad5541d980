"""Typed configuration of the policy stage (PPO in imagination, then GRPO in closed loop), with named presets."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from ..world_model.config import POLICY_INPUT_KINDS as POLICY_INPUTS  # the kinds the world model provides

PPO_VARIANTS = ("ppo", "ppo_longer", "trajectory_return")  # Table 6 rows before GRPO
START_STATES = ("samples", "means")  # how PPO's start states are filtered (StartStates.build)
BC_STYLES = ("auto", "random")  # the style the expert-action term conditions an expert step on
BC_DIMS = ("both", "steer")  # the action dimensions the expert-action term imitates (losses.expert_action_nll)


@dataclass(frozen=True)
class PolicyConfig:
    # networks: actor pi(a | h) and critic V(h), h = [world-model feature; c_alpha]
    # "features" = [e~; h_ego; z_ego; h_env; z_env] (what the heads read), "features_meas" = those and the measurement
    # head's decoding of them (speed, target point, command; docs/design.md), "features_road" = the features and the
    # world model's lead readout of them (needs alpha_lead > 0; not in the paper, docs/design.md), or "e_tilde" alone
    policy_input: str = "features"
    # append the observed ego measurements m_t (speed, target point, command: what every Bench2Drive agent gets) to
    # the policy input; in imagination the start step's m_t is held over the horizon (crispdrive.policy.inputs)
    obs_measurements: bool = False
    hidden: int = 256
    layers: int = 2
    d_style: int = 16
    # imagination (stage 1)
    horizon: int = 6  # tau, imagined steps per rollout (Table 9: 3, 6, 9, 12)
    context: int = 8  # observed steps opening the causal prefix of e~ (the agent keeps as many)
    batch: int = 1024  # imagined rollouts per update
    # how the observed start states are filtered: "samples" = the world model's training filter (recurrence driven by
    # posterior samples), "means" = the driving agent's filter (posterior means), docs/design.md
    start_states: str = "samples"
    # weight each imagined step's actor, critic and entropy terms by the predicted probability that it is reached
    # (the product of the predicted continuations before it): steps after a predicted end count for nothing
    # (losses.continuation_weights; False = every step weighs 1)
    weight_by_continuation: bool = True
    # Imagined-proximity penalty (NOT in the paper; docs/design.md "Imagined proximity penalty"): each imagined step
    # is charged lead_penalty * max(0, 1 - d_lead / lead_margin), d_lead (m) the world model's lead readout (needs
    # alpha_lead > 0) of that step — the heads barely see the rare collisions, the readout sees every gap. 0 = the paper
    lead_penalty: float = 0.0
    lead_margin: float = 10.0  # m, centre to centre: the penalty starts below it (a car is ~4.5 m long)
    gamma: float = 0.99
    lam: float = 0.95
    clip_eps: float = 0.2
    epochs: int = 4
    minibatches: int = 4
    lr: float = 3e-4
    entropy_coef: float = 1e-3
    value_coef: float = 0.5
    # PPO value clipping: the critic's change per update limited to +-value_clip (in return units) around its values
    # at rollout time; 0 = an unclipped squared error (docs/design.md "Value clipping")
    value_clip: float = 0.2
    grad_clip: float = 1.0
    updates: int = 300
    # "batch": advantages standardised per batch (classic PPO); "dreamer": divided by max(1, P95 - P5 of the
    # lambda-returns) as DreamerV3 does, so small, noisy imagined reward differences are not blown up to unit scale.
    adv_norm: str = "dreamer"
    # Expert-action regularisation of the actor during PPO (NOT in the paper; docs/design.md): adds
    # -w_k * log pi(a_expert | h) on observed dataset steps, w_k linear from bc_coef to bc_final over the updates, each
    # step in the style `bc_style` says. 0 = the paper.
    bc_coef: float = 0.0
    bc_final: float = 0.0  # the expert-action weight decays linearly from bc_coef to this over the PPO updates
    # expert steps of the expert-action term are drawn with probability ~ 1 + bc_turn_weight * |expert steer|, so the
    # rare turning steps (junctions, exits) weigh more; 0 = uniform (docs/design.md)
    bc_turn_weight: float = 0.0
    bc_dims: str = "both"  # "steer": the expert-action term imitates the steering only (speed from the rewards)
    bc_min_speed: float = 0.5  # m/s: expert steps at standstill (waiting, ~96 % braking) are left out (docs/design.md)
    # keep the slow steps where the expert pulls away (throttle > 0): the only examples of starting from rest
    bc_keep_starts: bool = False
    # the expert's labels are clipped to [-bc_label_clip, bc_label_clip] before the term scores them: a saturated
    # label (full brake, -1) has Beta log-density (alpha - 1) log 1e-4 and drags the fitted mode towards braking in
    # every state the network cannot tell apart (losses.clip_expert_labels, docs/design.md). 1 = no clip
    bc_label_clip: float = 0.95
    # the style each expert step is imitated in: "auto" = the style its episode's expert drove in where the data
    # records one (collected with expert_styles="uniform"), else drawn at random; "random" = always drawn at random
    bc_style: str = "auto"
    variant: str = "ppo"
    longer_factor: float = 2.0  # PPO-longer: this many times the updates
    # GRPO (stage 2)
    grpo_updates: int = 20
    groups_per_update: int = 4  # (style, scenario-seed) groups per update
    group_size: int = 6  # K rollouts from identical initial states
    grpo_epochs: int = 2
    grpo_lr: float = 5e-5
    grpo_clip_eps: float = 0.2
    beta_kl: float = 0.05  # 0 = "GRPO w/o KL"
    kl_estimator: str = "analytic"  # "analytic" (Beta KL) or "k3" (Schulman's sample estimator)
    grpo_max_steps: int = 300  # control steps per closed-loop rollout (10 Hz)
    workers: int = 2
    # misc
    seed: int = 0
    checkpoint_every: int = 50

    def __post_init__(self) -> None:
        for name, allowed in (("variant", PPO_VARIANTS), ("policy_input", POLICY_INPUTS),
                              ("kl_estimator", ("analytic", "k3")), ("adv_norm", ("batch", "dreamer")),
                              ("start_states", START_STATES), ("bc_dims", BC_DIMS),
                              ("bc_style", BC_STYLES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"PolicyConfig.{name}={getattr(self, name)!r}; allowed: {', '.join(allowed)}")
        for name in ("hidden", "layers", "d_style", "horizon", "context", "batch", "epochs", "minibatches",
                     "updates", "grpo_updates", "groups_per_update", "grpo_epochs", "grpo_max_steps", "workers",
                     "checkpoint_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"PolicyConfig.{name}={getattr(self, name)!r} must be >= 1")
        if self.group_size < 2:
            raise ValueError(f"PolicyConfig.group_size={self.group_size}: a group needs K >= 2 rollouts")
        for name in ("gamma", "lam"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"PolicyConfig.{name}={getattr(self, name)} must be in [0, 1]")
        if self.bc_coef < 0 or self.bc_final < 0 or self.bc_turn_weight < 0:
            raise ValueError(f"PolicyConfig.bc_coef={self.bc_coef}, bc_final={self.bc_final} and "
                             f"bc_turn_weight={self.bc_turn_weight} must be >= 0")
        if not 0.0 < self.bc_label_clip <= 1.0:
            raise ValueError(f"PolicyConfig.bc_label_clip={self.bc_label_clip} must be in (0, 1]")
        if self.beta_kl < 0 or self.clip_eps <= 0 or self.grpo_clip_eps <= 0:
            raise ValueError("PolicyConfig: beta_kl must be >= 0 and the clip ranges > 0")
        if not (math.isfinite(self.lead_penalty) and self.lead_penalty >= 0):
            raise ValueError(f"PolicyConfig.lead_penalty={self.lead_penalty!r} must be a finite weight >= 0 (0 = off)")
        if not (math.isfinite(self.lead_margin) and self.lead_margin > 0):
            raise ValueError(f"PolicyConfig.lead_margin={self.lead_margin!r} must be a finite distance > 0 (m)")
        if not self.value_clip >= 0:
            raise ValueError(f"PolicyConfig.value_clip={self.value_clip} must be >= 0 (0 = no value clipping)")
        if self.batch % self.minibatches:
            raise ValueError(f"PolicyConfig.batch={self.batch} must be divisible by minibatches={self.minibatches}")

    @property
    def ppo_updates(self) -> int:
        return int(round(self.updates * self.longer_factor)) if self.variant == "ppo_longer" else self.updates

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], what: str = "a policy config") -> "PolicyConfig":
        """The config a checkpoint stored; a clear error for fields this version does not know."""
        known = {f.name for f in fields(cls)}
        bad = sorted(set(d) - known)
        if bad:
            raise ValueError(f"{what} has options this version of crispdrive does not know: {bad} (written by "
                             "another version; train again, or use the version that wrote it)")
        return cls(**d)

    def override(self, **kw: Any) -> "PolicyConfig":
        known = {f.name for f in fields(self)}
        bad = set(kw) - known
        if bad:
            raise ValueError(f"unknown policy options {sorted(bad)}; known: {sorted(known)}")
        return replace(self, **kw)


# The fields that define the policy's network and its input: GRPO takes them from its PPO policy, and a checkpoint is
# resumed only with the same values (crispdrive.policy.lineage.check_same_network).
NETWORK_FIELDS = ("policy_input", "obs_measurements", "context", "hidden", "layers", "d_style")

PRESETS: dict[str, PolicyConfig] = {
    "debug": PolicyConfig(hidden=32, d_style=8, context=4, batch=32, minibatches=2, epochs=2, updates=3,
                          grpo_updates=1, groups_per_update=1, group_size=2, grpo_epochs=1, grpo_max_steps=15,
                          workers=1, checkpoint_every=2),
    # demo: the expert-action term and the observed measurements (not in the paper; docs/design.md, BENCHMARKS.md)
    "demo": PolicyConfig(batch=512, updates=100, bc_coef=1.0, bc_final=1.0, obs_measurements=True, grpo_updates=6,
                         groups_per_update=3, group_size=4, grpo_max_steps=200, checkpoint_every=25),
    # The paper: 100,000 imagined episodes at tau = 6 (~100 updates of 1024), K = 6 closed-loop rollouts per group,
    # the policy reading h = [e~; c] (policy_input="e_tilde": the relevance decomposition is the policy's bottleneck).
    "paper": PolicyConfig(policy_input="e_tilde", batch=1024, updates=100, grpo_updates=200, groups_per_update=8,
                          group_size=6, grpo_max_steps=1000, workers=8),
}


def get_preset(name: str) -> PolicyConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; known presets: {', '.join(PRESETS)}") from None
