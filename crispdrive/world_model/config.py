"""Typed configuration of the world model (stage 1), with named presets and command-line overrides."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

from ..utils.device import AMP_MODES
from ..utils.sections import SectionedConfig, install_flat_aliases, nested_kwargs

# The features the world model offers the policy (`policy_input`, crispdrive.world_model.model.policy_input):
# its decision feature, with the decoded measurements, with the road-user readout, or e~ alone.
POLICY_INPUT_KINDS = ("features", "features_meas", "features_road", "e_tilde")

TEMPORAL_KINDS = ("none", "mean", "gru", "xattn", "gated_xattn")
RELEVANCE_KINDS = ("undivided", "split", "attention", "decomposed")
RELEVANCE_LABELS = ("none", "random", "dist", "ttc", "dist_ttc")
# "two_branch": the Crisp-Drive world model (model.WorldModel); "single_branch": the DreamerV3-style single-branch
# RSSM of the same width ("Base WM", baselines.SingleBranchWorldModel; paper Table 3, first row)
ARCHITECTURES = ("two_branch", "single_branch")
# how E_img's feature map becomes g^(n): "gap" global average pooling (the paper), "flatten" every cell's features
# (keeps where a small object is in the view; docs/design.md, "Coordinates before GAP")
ENCODER_POOLS = ("gap", "flatten", "gap_max")
SALIENT_THRESHOLD = 0.08  # mean absolute colour difference from the row median ([0, 1] scale), vae.salient_mask


@dataclass(frozen=True)
class VAESection:
    """The image VAE (shared by all cameras) and its pretraining on random camera frames (vae_train.pretrain_vae)."""

    base_ch: int = 32
    latent_ch: int = 8
    n_down: int = 3  # stride-2 levels: the latent map is image_size / 2**n_down a side (3: 8x8 at 64 px)
    steps: int = 1500  # pretraining steps (frames of random cameras)
    batch: int = 96
    lr: float = 1e-3  # Adam's learning rate of the pretraining (constant)
    beta: float = 1e-4  # the KL weight of the VAE loss (vae.vae_loss: per-element means, so ~ a pixel sigma 0.035)
    # weight of the salient-pixel term (vae.salient_mse: pixels that stand out of their image row, i.e. road users,
    # signs, markings); 0 = the plain pixel MSE of the paper (docs/design.md "VAE salient-pixel term")
    salient_weight: float = 0.0
    salient_threshold: float = SALIENT_THRESHOLD  # colour difference from the row median making a pixel salient
    # weight of the road-user term: the pixel MSE over the vehicles and pedestrians of the frames' semantic masks
    # (privileged, training time; data collected with --semantic); 0 = the paper's plain pixel MSE (docs/design.md
    # "The road-user map")
    agent_weight: float = 0.0


@dataclass(frozen=True)
class EncoderSection:
    """E_img on the VAE latents, the extrinsics embedding, and the ego measurements beside the cameras."""

    feat_ch: int = 64  # E_img output channels before pooling
    pool: str = "gap"  # ENCODER_POOLS
    d_ext: int = 32  # extrinsics embedding e_ext
    d_f: int = 128  # per-camera feature f^(n)
    d_v: int = 256  # global observation feature v_t
    # ego measurements (speed, command, target point) beside the cameras (measurements.py; False = the paper's cameras
    # only)
    measurements: bool = True
    d_meas: int = 32


@dataclass(frozen=True)
class RSSMSection:
    """The two-branch RSSM (ego and environment)."""

    d_h_ego: int = 128
    d_h_env: int = 256
    d_ego: int = 32
    n_reg: int = 64  # regions of the interactive latent map (8 x 8, aligned with the BEV label grid)
    d_reg: int = 8  # features per region; d_env = n_reg * d_reg
    d_action: int = 2
    min_std: float = 0.1


@dataclass(frozen=True)
class TemporalSection:
    """Temporal consistency (Table 5): the refiner of the prior over the last m prior entries."""

    kind: str = "gated_xattn"  # TEMPORAL_KINDS
    history: int = 5  # m
    d: int = 64


@dataclass(frozen=True)
class RelevanceSection:
    """The relevance decomposition (Table 4)."""

    kind: str = "decomposed"  # RELEVANCE_KINDS
    labels: str = "dist_ttc"  # supervises rho only when kind == "decomposed" (Table 4 (d)-(g)); RELEVANCE_LABELS
    d: int = 64
    kappa: float = 0.5
    tau_s: float = 0.1


@dataclass(frozen=True)
class HeadsSection:
    """The decoders and the reward / continuation heads."""

    d_style: int = 16
    dec_ch: int = 64  # channels of the latent-map decoder
    hidden: int = 256


@dataclass(frozen=True)
class LossSection:
    """The weights of L_w, and the terms beyond the paper's (each 0 = the paper's L_w unless said)."""

    alpha_r: float = 1.0
    alpha_o: float = 1.0
    beta_1: float = 1.0
    beta_2: float = 1.0
    beta_rel: float = 0.5
    free_nats: float = 1.0  # per-branch KL floor (DreamerV3 style); 0 = the paper's plain KL
    alpha_m: float = 1.0  # weight of the measurement reconstruction term (encoder.measurements)
    # privileged auxiliary readout of the lead and nearest road-user distances (road_users.py); 0 = the paper's L_w
    alpha_lead: float = 0.0
    # extra weight of the lead readout's steps whose lead is a static road user (road_users.lead_step_weights):
    # 1 + lead_static_weight there, 1 elsewhere. 0 = every step alike (the readout itself is not in the paper)
    lead_static_weight: float = 0.0
    # weight of the terminal steps (collisions, route ends) in the reward and continuation terms; 1 = the paper's
    # L_w. The expert's data holds a few (docs/design.md "Terminal steps")
    terminal_weight: float = 1.0
    # the road-user map (agent_map.py; docs/design.md "The road-user map"), privileged training-time targets from the
    # cameras' semantic masks (data collected with --semantic): alpha_agent_map weighs the map decoded from e_t (where
    # each road user is in each view), agent_recon_weight the extra weight of the latent reconstruction on the cells
    # that hold a road user. 0, 0 = the paper's L_w
    alpha_agent_map: float = 0.0
    agent_recon_weight: float = 0.0
    # imagined ego motion (losses.imagined_motion_loss; docs/design.md "Imagined ego motion"): the measurement head's
    # speed and target point decoded from a motion_horizon-step prior rollout under the recorded actions, against the
    # recorded ones (m/s, m); needs use_measurements. 0 = the paper's L_w
    alpha_motion: float = 0.0
    motion_horizon: int = 6
    # Heads (decoder, reward, continuation) are trained on the posterior path and/or the refined-prior path; the
    # paper's loss reads refined priors (z~); posterior-path heads give sharper reconstructions. Both by default.
    posterior_head_weight: float = 1.0
    prior_head_weight: float = 1.0


@install_flat_aliases
@dataclass(frozen=True)
class WorldModelConfig(SectionedConfig):
    """The world-model stage: what it is (architecture, time scale, observation), its parts (sections) and its
    training. `--set section.field=value` (or a flat name of `FLAT_KEYS`) overrides one field."""

    # which world model (ARCHITECTURES); checkpoints written before this field existed are two-branch
    architecture: str = "two_branch"
    # time scale: the world model steps at model_hz (the paper's effective 2 Hz: tau = 6 imagined steps are 3 s, the
    # m = 5 history 2.5 s), reading the control-rate episodes every control_hz / model_hz steps
    # (crispdrive.data.timescale). model_hz = the control rate (10) is the world model at the control rate.
    model_hz: float = 2.0
    # observation
    num_cameras: int = 6
    image_size: int = 64
    recon_target: str = "latent"  # "latent" (cached VAE latents; CPU) or "pixels" (end-to-end; GPU presets)
    vae: VAESection = field(default_factory=VAESection)
    encoder: EncoderSection = field(default_factory=EncoderSection)
    rssm: RSSMSection = field(default_factory=RSSMSection)
    temporal: TemporalSection = field(default_factory=TemporalSection)
    relevance: RelevanceSection = field(default_factory=RelevanceSection)
    heads: HeadsSection = field(default_factory=HeadsSection)
    loss: LossSection = field(default_factory=LossSection)
    # training
    seq_len: int = 32
    batch_size: int = 16
    lr: float = 3e-4
    steps: int = 2000
    grad_clip: float = 100.0
    seed: int = 0
    # share of each batch's windows drawn from the windows that hold an episode's terminal step (a collision or the
    # destination reached); the rest uniform. 0 = the paper's uniform windows (docs/design.md "Terminal steps": the
    # heads never see a collision else)
    terminal_fraction: float = 0.0
    # mixed precision of the dynamics' forward pass (crispdrive.utils.device.autocast): "off" (fp32) or "bf16"
    amp: str = "off"

    # the flat names of before the sections (stored runs, --set lines, scripts), in the old flat order
    FLAT_KEYS: ClassVar[dict[str, tuple[str | None, str]]] = {
        "architecture": (None, "architecture"), "model_hz": (None, "model_hz"), "num_cameras": (None, "num_cameras"),
        "image_size": (None, "image_size"), "use_measurements": ("encoder", "measurements"),
        "d_meas": ("encoder", "d_meas"), "alpha_m": ("loss", "alpha_m"), "alpha_lead": ("loss", "alpha_lead"),
        "terminal_weight": ("loss", "terminal_weight"), "terminal_fraction": (None, "terminal_fraction"),
        "alpha_agent_map": ("loss", "alpha_agent_map"), "agent_recon_weight": ("loss", "agent_recon_weight"),
        "alpha_motion": ("loss", "alpha_motion"), "motion_horizon": ("loss", "motion_horizon"),
        "vae_base_ch": ("vae", "base_ch"), "vae_latent_ch": ("vae", "latent_ch"), "vae_n_down": ("vae", "n_down"),
        "vae_steps": ("vae", "steps"), "vae_batch": ("vae", "batch"), "vae_lr": ("vae", "lr"),
        "vae_beta": ("vae", "beta"), "vae_salient_weight": ("vae", "salient_weight"),
        "vae_salient_threshold": ("vae", "salient_threshold"), "vae_agent_weight": ("vae", "agent_weight"),
        "feat_ch": ("encoder", "feat_ch"), "encoder_pool": ("encoder", "pool"), "d_ext": ("encoder", "d_ext"),
        "d_f": ("encoder", "d_f"), "d_v": ("encoder", "d_v"), "d_h_ego": ("rssm", "d_h_ego"),
        "d_h_env": ("rssm", "d_h_env"), "d_ego": ("rssm", "d_ego"), "n_reg": ("rssm", "n_reg"),
        "d_reg": ("rssm", "d_reg"), "d_action": ("rssm", "d_action"), "min_std": ("rssm", "min_std"),
        "temporal": ("temporal", "kind"), "history": ("temporal", "history"), "d_temporal": ("temporal", "d"),
        "relevance": ("relevance", "kind"), "relevance_labels": ("relevance", "labels"), "d_rel": ("relevance", "d"),
        "kappa": ("relevance", "kappa"), "tau_s": ("relevance", "tau_s"), "d_style": ("heads", "d_style"),
        "dec_ch": ("heads", "dec_ch"), "head_hidden": ("heads", "hidden"), "alpha_r": ("loss", "alpha_r"),
        "alpha_o": ("loss", "alpha_o"), "beta_1": ("loss", "beta_1"), "beta_2": ("loss", "beta_2"),
        "beta_rel": ("loss", "beta_rel"), "free_nats": ("loss", "free_nats"), "recon_target": (None, "recon_target"),
        "posterior_head_weight": ("loss", "posterior_head_weight"), "prior_head_weight": ("loss", "prior_head_weight"),
        "seq_len": (None, "seq_len"), "batch_size": (None, "batch_size"), "lr": (None, "lr"), "steps": (None, "steps"),
        "grad_clip": (None, "grad_clip"), "seed": (None, "seed"), "amp": (None, "amp"),
    }

    def __post_init__(self) -> None:
        self._coerce_sections()
        for name, value, allowed in (("architecture", self.architecture, ARCHITECTURES),
                                     ("temporal.kind", self.temporal.kind, TEMPORAL_KINDS),
                                     ("relevance.kind", self.relevance.kind, RELEVANCE_KINDS),
                                     ("relevance.labels", self.relevance.labels, RELEVANCE_LABELS),
                                     ("recon_target", self.recon_target, ("latent", "pixels")),
                                     ("encoder.pool", self.encoder.pool, ENCODER_POOLS), ("amp", self.amp, AMP_MODES)):
            if value not in allowed:
                raise ValueError(f"WorldModelConfig.{name}={value!r}; allowed: {', '.join(allowed)}")
        for name, value in (("num_cameras", self.num_cameras), ("image_size", self.image_size),
                            ("encoder.d_v", self.encoder.d_v), ("rssm.d_h_ego", self.rssm.d_h_ego),
                            ("rssm.d_h_env", self.rssm.d_h_env), ("rssm.d_ego", self.rssm.d_ego),
                            ("rssm.n_reg", self.rssm.n_reg), ("rssm.d_reg", self.rssm.d_reg),
                            ("temporal.history", self.temporal.history), ("seq_len", self.seq_len),
                            ("batch_size", self.batch_size), ("steps", self.steps)):
            if int(value) < 1:
                raise ValueError(f"WorldModelConfig.{name}={value!r} must be >= 1")
        w = self.loss
        if not (math.isfinite(w.terminal_weight) and w.terminal_weight > 0):
            raise ValueError(f"WorldModelConfig.loss.terminal_weight={w.terminal_weight!r} must be a finite weight > 0")
        if not (math.isfinite(self.terminal_fraction) and 0 <= self.terminal_fraction < 1):
            raise ValueError(f"WorldModelConfig.terminal_fraction={self.terminal_fraction!r} must be in [0, 1)")
        v = self.vae
        if not 1 <= v.n_down <= 6 or self.image_size % (2 ** v.n_down):
            raise ValueError(f"WorldModelConfig.vae.n_down={v.n_down!r} must be in 1..6 with image_size="
                             f"{self.image_size} divisible by 2**vae.n_down")
        for name, value in (("vae.lr", v.lr), ("vae.beta", v.beta)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"WorldModelConfig.{name}={value!r} must be a finite number > 0")
        for name, value in (("loss.alpha_lead", w.alpha_lead), ("loss.lead_static_weight", w.lead_static_weight),
                            ("vae.salient_weight", v.salient_weight),
                            ("loss.alpha_agent_map", w.alpha_agent_map),
                            ("loss.agent_recon_weight", w.agent_recon_weight), ("vae.agent_weight", v.agent_weight),
                            ("loss.alpha_motion", w.alpha_motion)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"WorldModelConfig.{name}={value!r} must be a finite weight >= 0")
        if w.alpha_motion > 0:
            if int(w.motion_horizon) < 1:
                raise ValueError(f"WorldModelConfig.loss.motion_horizon={w.motion_horizon!r} must be >= 1")
            if not self.use_measurements:
                raise ValueError(f"WorldModelConfig.loss.alpha_motion={w.alpha_motion}: the imagined-motion term "
                                 "decodes the measurements; it needs encoder.measurements=true (or alpha_motion=0)")
            if self.seq_len < w.motion_horizon + 1:
                raise ValueError(f"WorldModelConfig.loss.motion_horizon={w.motion_horizon} needs seq_len >= "
                                 f"motion_horizon + 1 (seq_len={self.seq_len})")
        if not 0 < v.salient_threshold < 1:
            raise ValueError(f"WorldModelConfig.vae.salient_threshold={v.salient_threshold!r} must be in (0, 1)")
        if not (isinstance(self.model_hz, (int, float)) and math.isfinite(self.model_hz) and self.model_hz > 0):
            raise ValueError(f"WorldModelConfig.model_hz={self.model_hz!r} must be a finite rate > 0 (Hz)")
        if not 1 <= self.num_cameras <= 8:
            raise ValueError(f"WorldModelConfig.num_cameras={self.num_cameras}: 1 to 8 cameras")

    @property
    def model_dt(self) -> float:
        """Seconds of simulated time per world-model step."""
        return 1.0 / self.model_hz

    @property
    def uses_agent_map(self) -> bool:
        """Whether the dynamics' training reads the semantic masks (the road-user map's terms are on)."""
        return self.loss.alpha_agent_map > 0 or self.loss.agent_recon_weight > 0

    @property
    def needs_semantic(self) -> bool:
        """Whether this world model's training reads the cameras' semantic masks (the road-user map, or the VAE's
        road-user term): the data must be collected with them (`demo` and `experiment` then collect them)."""
        return self.uses_agent_map or self.vae.agent_weight > 0

    @property
    def d_env(self) -> int:
        return self.rssm.n_reg * self.rssm.d_reg

    def override(self, **kw: Any) -> "WorldModelConfig":
        """A copy with `kw` set: top-level names, `section.field` keys (`**{"vae.steps": 10}`), flat names
        (`vae_steps=10`) or a section name with a dict of its fields. Unknown keys are refused by name."""
        if not kw:
            return self
        return replace(self, **nested_kwargs(type(self), kw, base=self, what="world-model"))


PRESETS: dict[str, WorldModelConfig] = {
    # Seconds on a laptop CPU: the smoke tests and CI.
    "debug": WorldModelConfig().override(image_size=32, vae=VAESection(base_ch=8, latent_ch=4, steps=10, batch=12, salient_weight=1.0),
                              encoder=EncoderSection(feat_ch=16, pool="gap_max", d_ext=8, d_f=32, d_v=64),
                              rssm=RSSMSection(d_h_ego=32, d_h_env=64, d_ego=8, n_reg=16, d_reg=4),
                              temporal=TemporalSection(d=16), relevance=RelevanceSection(d=16),
                              heads=HeadsSection(d_style=8, hidden=64), loss=LossSection(alpha_lead=1000.0),
                              seq_len=8, batch_size=4, steps=20),
    # Minutes on 2 CPU cores: visibly useful reconstructions and short-horizon predictions.
    # Sized for <= 15 minutes on 2 CPU cores (BENCHMARKS.md): a narrow VAE, short pretraining, batch 8.
    # loss.alpha_lead: the privileged lead / nearest readout (road_users.py; docs/design.md "Auxiliary lead readout",
    # BENCHMARKS.md "The lead readout").
    # vae.salient_weight / encoder.pool="gap_max": the VAE keeps small road users and the encoder's pool does not
    # average them away (docs/design.md; BENCHMARKS.md "Why the agent drives into parked cars").
    "demo": WorldModelConfig().override(image_size=64, vae=VAESection(base_ch=16, steps=600, batch=48, salient_weight=1.0),
                             encoder=EncoderSection(pool="gap_max"), heads=HeadsSection(dec_ch=32),
                             loss=LossSection(alpha_lead=1000.0), seq_len=32, batch_size=8, steps=800),
    # The paper's settings for GPU users: batch 16, end-to-end pixel reconstruction, longer training, 2-Hz model steps,
    # and L_w as the paper writes it — plain KL (loss.free_nats=0), heads on the refined priors z~ only
    # (loss.posterior_head_weight=0) — with one extra term: the ego-measurement reconstruction loss.alpha_m
    # (encoder.measurements; the speed / command / target point every Bench2Drive agent gets enter through the
    # encoder, docs/design.md).
    "paper": WorldModelConfig().override(image_size=128, vae=VAESection(base_ch=64, steps=50_000),
                              encoder=EncoderSection(feat_ch=128, d_f=256, d_v=512),
                              rssm=RSSMSection(d_h_ego=256, d_h_env=512, d_ego=64, d_reg=16),
                              temporal=TemporalSection(d=128), relevance=RelevanceSection(d=128),
                              heads=HeadsSection(hidden=512), loss=LossSection(free_nats=0.0, posterior_head_weight=0.0),
                              recon_target="pixels", seq_len=64, batch_size=16, steps=200_000),
}

# bench: the demo with the measured best recipe for the headline (issue 19; BENCHMARKS.md "The VAE was undertrained",
# "The bench preset"): the VAE pretrained 4 x longer (it keeps the road users) and the road-user map from the cameras'
# semantic masks (agent_map.py; its data is collected with --semantic). About an hour of the 2-hour bench budget on 2
# cores, where the demo holds 30 minutes. Defined as the demo plus these three, so the two cannot drift apart.
PRESETS["bench"] = PRESETS["demo"].override(vae_steps=2400, alpha_agent_map=10.0, agent_recon_weight=10.0)


# Checkpoints written before `model_hz` existed stepped at the control rate of their data.
LEGACY_MODEL_HZ = 10.0


def config_from_record(record: dict[str, Any]) -> WorldModelConfig:
    """The config a checkpoint or config.json stored (its `config` record: nested, or flat as runs made before the
    sections stored it, `WorldModelConfig.FLAT_KEYS`); one without `model_hz` ran at the control rate."""
    return WorldModelConfig.from_record({"model_hz": LEGACY_MODEL_HZ, **record}, what="stored world-model")


def get_preset(name: str) -> WorldModelConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; known presets: {', '.join(PRESETS)}") from None
