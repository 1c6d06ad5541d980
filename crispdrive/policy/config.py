"""Typed configuration of the policy stage (PPO in imagination, then GRPO in closed loop), with named presets."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

from ..utils.sections import SectionedConfig, install_flat_aliases, nested_kwargs, unknown_keys
from ..world_model.config import POLICY_INPUT_KINDS as POLICY_INPUTS  # the kinds the world model provides

PPO_VARIANTS = ("ppo", "ppo_longer", "trajectory_return")  # Table 6 rows before GRPO
START_STATES = ("samples", "means")  # how PPO's start states are filtered (StartStates.build)
BC_STYLES = ("auto", "random")  # the style the expert-action term conditions an expert step on
BC_DIMS = ("both", "steer")
LEAD_GAPS = ("readout", "kinematic", "ego")  # where the imagined-proximity penalty reads the gap (imagine_batch)
# the observed measurements the policy reads in imagination: the start step's held, or the kinematic ego's
# (crispdrive.policy.kinematics)
MEASUREMENT_CARRIES = ("held", "kinematic")


def uses_kinematic_ego(measurements: str, route_penalty: float, lead_penalty: float, lead_gap: str) -> bool:
    """Whether imagination carries the kinematic ego (crispdrive.policy.kinematics) — and the start states need
    their routes: the policy reads its measurements, the route penalty charges its deviation, or the proximity
    penalty reads its gap."""
    return measurements == "kinematic" or route_penalty > 0 or (lead_penalty > 0 and lead_gap == "ego")


@dataclass(frozen=True)
class PPOSection:
    """Stage 1: PPO on rollouts imagined by the world model."""

    horizon: int = 6  # tau, imagined steps per rollout (Table 9: 3, 6, 9, 12)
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
    # loss.alpha_lead > 0) of that step — the heads barely see the rare collisions, the readout sees every gap. 0 = the
    # paper
    lead_penalty: float = 0.0
    lead_margin: float = 10.0  # m, centre to centre: the penalty starts below it (a car is ~4.5 m long)
    # the gap the penalty reads (LEAD_GAPS): "readout" = the lead readout of each imagined step; "kinematic" = the
    # readout of the observed steps carried forward, the lead at its observed speed and the ego at its imagined speed
    # (losses.kinematic_lead_gap: the imagined frames answer the pedal backwards, the imagined speed does not); "ego" =
    # the same with the kinematic ego's motion (its bicycle's progress along the route; no lead once it has moved a
    # corridor half-width sideways: losses.ego_lead_gap, docs/design.md "Kinematic ego in imagination")
    lead_gap: str = "readout"
    # Kinematic ego (NOT in the paper; docs/design.md "Kinematic ego in imagination", crispdrive.policy.kinematics): the
    # imagined world all but ignores the steering, so the ego's own motion is carried by the simulator's bicycle model
    # under the imagined actions along the recorded route. measurements (MEASUREMENT_CARRIES): what the policy's
    # observed m_t is at an imagined step (needs obs_measurements) — "held" = the start step's (the demo before), or
    # "kinematic" = the carried ego's speed and route target point. route_penalty: each imagined step's reward is
    # lowered by route_penalty * sum over its control steps of (|d| - 0.5)+, d the carried ego's offset from the
    # nearest lane centre along the route (the paper's r_dev with alpha_dev = route_penalty, charged on the ego's
    # physics instead of the imagined frames); 0 = off
    measurements: str = "held"
    route_penalty: float = 0.0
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
    variant: str = "ppo"  # PPO_VARIANTS
    longer_factor: float = 2.0  # PPO-longer: this many times the updates


@dataclass(frozen=True)
class BCSection:
    """Expert-action regularisation of the actor during PPO (NOT in the paper; docs/design.md): adds
    -w_k * log pi(a_expert | h) on observed dataset steps, w_k linear from `coef` to `final` over the updates, each
    step in the style `style` says. coef = final = 0 is the paper."""

    coef: float = 0.0
    final: float = 0.0  # the expert-action weight decays linearly from coef to this over the PPO updates
    # expert steps of the term are drawn with probability ~ 1 + turn_weight * |expert steer|, so the rare turning
    # steps (junctions, exits) weigh more; 0 = uniform (docs/design.md)
    turn_weight: float = 0.0
    # ... and ~ + keyframe_weight * |a_t - a_{t-1}|_1 (the expert's label against its previous model step's): the steps
    # where the expert changes what it does — starts of a lane change, of braking — which a policy that reads the
    # executed-action history can otherwise fit by copying the last action (keyframe-focused imitation, Wen et al.
    # 2021; docs/design.md). 0 = off
    keyframe_weight: float = 0.0
    dims: str = "both"  # BC_DIMS; "steer": the term imitates the steering only (speed from the rewards)
    min_speed: float = 0.5  # m/s: expert steps at standstill (waiting, ~96 % braking) are left out (docs/design.md)
    # keep the slow steps where the expert pulls away (throttle > 0): the only examples of starting from rest
    keep_starts: bool = False
    # the expert's labels are clipped to [-label_clip, label_clip] before the term scores them: a saturated label
    # (full brake, -1) has Beta log-density (alpha - 1) log 1e-4 and drags the fitted mode towards braking in every
    # state the network cannot tell apart (losses.clip_expert_labels, docs/design.md). 1 = no clip
    label_clip: float = 0.95
    # the style each expert step is imitated in (BC_STYLES): "auto" = the style its episode's expert drove in where
    # the data records one (collected with expert_styles="uniform"), else drawn at random; "random" = always random
    style: str = "auto"


@dataclass(frozen=True)
class GRPOSection:
    """Stage 2: GRPO in closed loop."""

    updates: int = 20
    groups_per_update: int = 4  # (style, scenario-seed) groups per update
    group_size: int = 6  # K rollouts from identical initial states
    epochs: int = 2
    lr: float = 5e-5
    clip_eps: float = 0.2
    beta_kl: float = 0.05  # 0 = "GRPO w/o KL"
    kl_estimator: str = "analytic"  # "analytic" (Beta KL) or "k3" (Schulman's sample estimator)
    max_steps: int = 300  # control steps per closed-loop rollout (10 Hz)


@install_flat_aliases
@dataclass(frozen=True)
class PolicyConfig(SectionedConfig):
    """The policy stages: the network and its input (top level), PPO in imagination (`ppo`), its expert-action term
    (`bc`) and GRPO in closed loop (`grpo`). `--set section.field=value` (or a flat name of `FLAT_KEYS`)."""

    # networks: actor pi(a | h) and critic V(h), h = [world-model feature; c_alpha]
    # "features" = [e~; h_ego; z_ego; h_env; z_env] (what the heads read), "features_meas" = those and the measurement
    # head's decoding of them (speed, target point, command; docs/design.md), "features_road" = the features and the
    # world model's lead readout of them (needs loss.alpha_lead > 0; not in the paper, docs/design.md), or "e_tilde"
    # alone
    policy_input: str = "features"
    # append the observed ego measurements m_t (speed, target point, command: what every Bench2Drive agent gets) to
    # the policy input; in imagination the start step's m_t is held over the horizon (crispdrive.policy.inputs)
    obs_measurements: bool = False
    hidden: int = 256
    layers: int = 2
    d_style: int = 16
    context: int = 8  # observed steps opening the causal prefix of e~ (the agent keeps as many)
    # datasets the world model did not train on, filtered by it (frozen) and joined to its own start-state table: PPO's
    # imagined rollouts start from their states too and the expert-action term imitates their expert labels. With
    # `crispdrive collect --agent RUN#ppo` data (a camera-only agent drives, the expert labels the states it reaches)
    # this is a DAgger iteration (Ross et al. 2011; NOT in the paper; docs/design.md "Aggregated on-policy data").
    # Encoded once with the world model's VAE into RUN/policy/extra-latents (world_model.checkpoint)
    extra_data: tuple[str, ...] = ()
    ppo: PPOSection = field(default_factory=PPOSection)
    bc: BCSection = field(default_factory=BCSection)
    grpo: GRPOSection = field(default_factory=GRPOSection)
    workers: int = 2
    # misc
    seed: int = 0
    checkpoint_every: int = 50

    # the flat names of before the sections (stored runs, --set lines, scripts), in the old flat order
    FLAT_KEYS: ClassVar[dict[str, tuple[str | None, str]]] = {
        "policy_input": (None, "policy_input"), "obs_measurements": (None, "obs_measurements"),
        "hidden": (None, "hidden"), "layers": (None, "layers"), "d_style": (None, "d_style"),
        "horizon": ("ppo", "horizon"), "context": (None, "context"), "batch": ("ppo", "batch"),
        "start_states": ("ppo", "start_states"), "weight_by_continuation": ("ppo", "weight_by_continuation"),
        "lead_penalty": ("ppo", "lead_penalty"), "lead_margin": ("ppo", "lead_margin"), "lead_gap": ("ppo", "lead_gap"),
        "measurements": ("ppo", "measurements"), "route_penalty": ("ppo", "route_penalty"),
        "gamma": ("ppo", "gamma"),
        "lam": ("ppo", "lam"), "clip_eps": ("ppo", "clip_eps"), "epochs": ("ppo", "epochs"),
        "minibatches": ("ppo", "minibatches"), "lr": ("ppo", "lr"), "entropy_coef": ("ppo", "entropy_coef"),
        "value_coef": ("ppo", "value_coef"), "value_clip": ("ppo", "value_clip"), "grad_clip": ("ppo", "grad_clip"),
        "updates": ("ppo", "updates"), "adv_norm": ("ppo", "adv_norm"), "bc_coef": ("bc", "coef"),
        "bc_final": ("bc", "final"), "bc_turn_weight": ("bc", "turn_weight"),
        "bc_keyframe_weight": ("bc", "keyframe_weight"), "bc_dims": ("bc", "dims"),
        "bc_min_speed": ("bc", "min_speed"), "bc_keep_starts": ("bc", "keep_starts"),
        "bc_label_clip": ("bc", "label_clip"), "bc_style": ("bc", "style"), "variant": ("ppo", "variant"),
        "longer_factor": ("ppo", "longer_factor"), "grpo_updates": ("grpo", "updates"),
        "groups_per_update": ("grpo", "groups_per_update"), "group_size": ("grpo", "group_size"),
        "grpo_epochs": ("grpo", "epochs"), "grpo_lr": ("grpo", "lr"), "grpo_clip_eps": ("grpo", "clip_eps"),
        "beta_kl": ("grpo", "beta_kl"), "kl_estimator": ("grpo", "kl_estimator"),
        "grpo_max_steps": ("grpo", "max_steps"), "workers": (None, "workers"), "seed": (None, "seed"),
        "checkpoint_every": (None, "checkpoint_every"), "extra_data": (None, "extra_data"),
    }

    def __post_init__(self) -> None:
        self._coerce_sections()
        extra = (self.extra_data,) if isinstance(self.extra_data, (str, bytes)) else tuple(self.extra_data)
        if any(not isinstance(d, str) or not d.strip() for d in extra):
            raise ValueError(f"PolicyConfig.extra_data={self.extra_data!r}: each entry must be a dataset directory")
        object.__setattr__(self, "extra_data", tuple(d.strip() for d in extra))  # a stored record's list, or one path
        p, b, g = self.ppo, self.bc, self.grpo
        for name, value, allowed in (("ppo.variant", p.variant, PPO_VARIANTS), ("policy_input", self.policy_input,
                                                                               POLICY_INPUTS),
                                     ("grpo.kl_estimator", g.kl_estimator, ("analytic", "k3")),
                                     ("ppo.adv_norm", p.adv_norm, ("batch", "dreamer")),
                                     ("ppo.start_states", p.start_states, START_STATES), ("bc.dims", b.dims, BC_DIMS),
                                     ("ppo.lead_gap", p.lead_gap, LEAD_GAPS),
                                     ("ppo.measurements", p.measurements, MEASUREMENT_CARRIES),
                                     ("bc.style", b.style, BC_STYLES)):
            if value not in allowed:
                raise ValueError(f"PolicyConfig.{name}={value!r}; allowed: {', '.join(allowed)}")
        for name, value in (("hidden", self.hidden), ("layers", self.layers), ("d_style", self.d_style),
                            ("ppo.horizon", p.horizon), ("context", self.context), ("ppo.batch", p.batch),
                            ("ppo.epochs", p.epochs), ("ppo.minibatches", p.minibatches), ("ppo.updates", p.updates),
                            ("grpo.updates", g.updates), ("grpo.groups_per_update", g.groups_per_update),
                            ("grpo.epochs", g.epochs), ("grpo.max_steps", g.max_steps), ("workers", self.workers),
                            ("checkpoint_every", self.checkpoint_every)):
            if int(value) < 1:
                raise ValueError(f"PolicyConfig.{name}={value!r} must be >= 1")
        if g.group_size < 2:
            raise ValueError(f"PolicyConfig.grpo.group_size={g.group_size}: a group needs K >= 2 rollouts")
        for name, value in (("ppo.gamma", p.gamma), ("ppo.lam", p.lam)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"PolicyConfig.{name}={value} must be in [0, 1]")
        if b.coef < 0 or b.final < 0 or b.turn_weight < 0 or b.keyframe_weight < 0:
            raise ValueError(f"PolicyConfig.bc.coef={b.coef}, bc.final={b.final}, bc.turn_weight={b.turn_weight} and "
                             f"bc.keyframe_weight={b.keyframe_weight} must be >= 0")
        if not 0.0 < b.label_clip <= 1.0:
            raise ValueError(f"PolicyConfig.bc.label_clip={b.label_clip} must be in (0, 1]")
        if g.beta_kl < 0 or p.clip_eps <= 0 or g.clip_eps <= 0:
            raise ValueError("PolicyConfig: grpo.beta_kl must be >= 0 and the clip ranges (ppo.clip_eps, "
                             "grpo.clip_eps) > 0")
        if not (math.isfinite(p.lead_penalty) and p.lead_penalty >= 0):
            raise ValueError(f"PolicyConfig.ppo.lead_penalty={p.lead_penalty!r} must be a finite weight >= 0 (0 = off)")
        if not (math.isfinite(p.lead_margin) and p.lead_margin > 0):
            raise ValueError(f"PolicyConfig.ppo.lead_margin={p.lead_margin!r} must be a finite distance > 0 (m)")
        if not (math.isfinite(p.route_penalty) and p.route_penalty >= 0):
            raise ValueError(f"PolicyConfig.ppo.route_penalty={p.route_penalty!r} must be a finite weight >= 0 (0 = off)")
        if p.measurements == "kinematic" and not self.obs_measurements:
            raise ValueError("PolicyConfig.ppo.measurements='kinematic' carries the observed measurements the policy "
                             "reads; it needs obs_measurements=true (or ppo.measurements='held')")
        if not p.value_clip >= 0:
            raise ValueError(f"PolicyConfig.ppo.value_clip={p.value_clip} must be >= 0 (0 = no value clipping)")
        if p.batch % p.minibatches:
            raise ValueError(f"PolicyConfig.ppo.batch={p.batch} must be divisible by ppo.minibatches={p.minibatches}")

    @property
    def kinematic_ego(self) -> bool:
        p = self.ppo
        return uses_kinematic_ego(p.measurements, p.route_penalty, p.lead_penalty, p.lead_gap)

    @property
    def ppo_updates(self) -> int:
        return int(round(self.ppo.updates * self.ppo.longer_factor)) if self.ppo.variant == "ppo_longer" \
            else self.ppo.updates

    @classmethod
    def from_dict(cls, d: dict[str, Any], what: str = "a policy config") -> "PolicyConfig":
        """The config a checkpoint stored (nested, or flat as runs made before the sections stored it); a clear error
        for fields this version does not know."""
        bad = unknown_keys(cls, d)
        if bad:
            raise ValueError(f"{what} has options this version of crispdrive does not know: {bad} (written by "
                             "another version; train again, or use the version that wrote it)")
        return cls.from_record(d)

    def override(self, **kw: Any) -> "PolicyConfig":
        """A copy with `kw` set: top-level names, `section.field` keys (`**{"ppo.lr": 1e-4}`), flat names
        (`bc_coef=1`) or a section name with a dict of its fields. Unknown keys are refused by name."""
        if not kw:
            return self
        return replace(self, **nested_kwargs(type(self), kw, base=self, what="policy"))


# The fields that define the policy's network and its input: GRPO takes them from its PPO policy, and a checkpoint is
# resumed only with the same values (crispdrive.policy.lineage.check_same_network).
NETWORK_FIELDS = ("policy_input", "obs_measurements", "context", "hidden", "layers", "d_style")

PRESETS: dict[str, PolicyConfig] = {
    "debug": PolicyConfig().override(hidden=32, d_style=8, context=4, ppo=PPOSection(batch=32, minibatches=2, epochs=2, updates=3),
                          grpo=GRPOSection(updates=1, groups_per_update=1, group_size=2, epochs=1, max_steps=15),
                          workers=1, checkpoint_every=2),
    # demo: the expert-action term and the observed measurements (not in the paper; docs/design.md, BENCHMARKS.md)
    "demo": PolicyConfig().override(obs_measurements=True, ppo=PPOSection(batch=512, updates=100),
                         bc=BCSection(coef=1.0, final=1.0),
                         grpo=GRPOSection(updates=6, groups_per_update=3, group_size=4, max_steps=200),
                         checkpoint_every=25),
    # The paper: 100,000 imagined episodes at tau = 6 (~100 updates of 1024), K = 6 closed-loop rollouts per group,
    # the policy reading h = [e~; c] (policy_input="e_tilde": the relevance decomposition is the policy's bottleneck).
    "paper": PolicyConfig().override(policy_input="e_tilde", ppo=PPOSection(batch=1024, updates=100),
                          grpo=GRPOSection(updates=200, groups_per_update=8, group_size=6, max_steps=1000), workers=8),
}

# bench: the demo with the readout penalty in imagination (ppo.lead_penalty; docs/design.md, BENCHMARKS.md "The bench
# preset"); it needs a world model with the lead readout (every world-model preset but paper trains one)
PRESETS["bench"] = PRESETS["demo"].override(lead_penalty=4.0)


def get_preset(name: str) -> PolicyConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; known presets: {', '.join(PRESETS)}") from None
