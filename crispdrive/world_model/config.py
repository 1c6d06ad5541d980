"""Typed configuration of the world model (stage 1), with named presets and command-line overrides."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from ..utils.device import AMP_MODES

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
class WorldModelConfig:
    # which world model (ARCHITECTURES); checkpoints written before this field existed are two-branch
    architecture: str = "two_branch"
    # time scale: the world model steps at model_hz (the paper's effective 2 Hz: tau = 6 imagined steps are 3 s, the
    # m = 5 history 2.5 s), reading the control-rate episodes every control_hz / model_hz steps
    # (crispdrive.data.timescale). model_hz = the control rate (10) is the world model at the control rate.
    model_hz: float = 2.0
    # observation
    num_cameras: int = 6
    image_size: int = 64
    # ego measurements (speed, command, target point) beside the cameras (measurements.py; False = paper's cameras only)
    use_measurements: bool = True
    d_meas: int = 32
    alpha_m: float = 1.0  # weight of the measurement reconstruction term
    # privileged auxiliary readout of the lead and nearest road-user distances (road_users.py); 0 = the paper's L_w
    alpha_lead: float = 0.0
    # weight of the terminal steps (collisions, route ends) in the reward and continuation terms; 1 = the paper's
    # L_w. The expert's data holds a few (docs/design.md "Terminal steps")
    terminal_weight: float = 1.0
    # share of each batch's windows drawn from the windows that hold an episode's terminal step (a collision or the
    # destination reached); the rest uniform. 0 = the paper's uniform windows (docs/design.md "Terminal steps": the heads never see a collision else)
    terminal_fraction: float = 0.0
    # the road-user map (agent_map.py; docs/design.md "The road-user map"), privileged training-time targets from the
    # cameras' semantic masks (data collected with --semantic): alpha_agent_map weighs the map decoded from e_t (where
    # each road user is in each view), agent_recon_weight the extra weight of the latent reconstruction on the cells
    # that hold a road user. 0, 0 = the paper's L_w
    alpha_agent_map: float = 0.0
    agent_recon_weight: float = 0.0
    # image VAE (shared by all cameras) and the trainable feature head on its latent map
    vae_base_ch: int = 32
    vae_latent_ch: int = 8
    vae_n_down: int = 3  # stride-2 levels: the latent map is image_size / 2**vae_n_down a side (3: 8x8 at 64 px)
    vae_steps: int = 1500  # VAE pretraining steps (frames of random cameras)
    vae_batch: int = 96
    vae_lr: float = 1e-3  # Adam's learning rate of the VAE pretraining (constant)
    vae_beta: float = 1e-4  # the KL weight of the VAE loss (vae.vae_loss: per-element means, so ~ a pixel sigma 0.035)
    # weight of the VAE's salient-pixel term (vae.salient_mse: pixels that stand out of their image row, i.e. road
    # users, signs, markings); 0 = the plain pixel MSE of the paper (docs/design.md "VAE salient-pixel term")
    vae_salient_weight: float = 0.0
    vae_salient_threshold: float = SALIENT_THRESHOLD  # colour difference from the row median making a pixel salient
    # weight of the VAE's road-user term: the pixel MSE over the vehicles and pedestrians of the frames' semantic masks
    # (privileged, training time; data collected with --semantic); 0 = the paper's plain pixel MSE (docs/design.md
    # "The road-user map")
    vae_agent_weight: float = 0.0
    feat_ch: int = 64  # E_img output channels before global average pooling
    encoder_pool: str = "gap"  # ENCODER_POOLS
    d_ext: int = 32  # extrinsics embedding e_ext
    d_f: int = 128  # per-camera feature f^(n)
    d_v: int = 256  # global observation feature v_t
    # two-branch RSSM
    d_h_ego: int = 128
    d_h_env: int = 256
    d_ego: int = 32
    n_reg: int = 64  # regions of the interactive latent map (8 x 8, aligned with the BEV label grid)
    d_reg: int = 8  # features per region; d_env = n_reg * d_reg
    d_action: int = 2
    min_std: float = 0.1
    # temporal consistency (Table 5)
    temporal: str = "gated_xattn"
    history: int = 5  # m
    d_temporal: int = 64
    # relevance decomposition (Table 4)
    relevance: str = "decomposed"
    relevance_labels: str = "dist_ttc"  # supervises rho only when relevance == "decomposed" (Table 4 (d)-(g))
    d_rel: int = 64
    kappa: float = 0.5
    tau_s: float = 0.1
    # heads
    d_style: int = 16
    dec_ch: int = 64  # channels of the latent-map decoder
    head_hidden: int = 256
    # loss weights (L_w)
    alpha_r: float = 1.0
    alpha_o: float = 1.0
    beta_1: float = 1.0
    beta_2: float = 1.0
    beta_rel: float = 0.5
    free_nats: float = 1.0  # per-branch KL floor (DreamerV3 style); 0 = the paper's plain KL
    recon_target: str = "latent"  # "latent" (cached VAE latents; CPU) or "pixels" (end-to-end; GPU presets)
    # Heads (decoder, reward, continuation) are trained on the posterior path and/or the refined-prior path; the
    # paper's loss reads refined priors (z~); posterior-path heads give sharper reconstructions. Both by default.
    posterior_head_weight: float = 1.0
    prior_head_weight: float = 1.0
    # training
    seq_len: int = 32
    batch_size: int = 16
    lr: float = 3e-4
    steps: int = 2000
    grad_clip: float = 100.0
    seed: int = 0
    # mixed precision of the dynamics' forward pass (crispdrive.utils.device.autocast): "off" (fp32) or "bf16"
    amp: str = "off"

    def __post_init__(self) -> None:
        for name, allowed in (("architecture", ARCHITECTURES), ("temporal", TEMPORAL_KINDS),
                              ("relevance", RELEVANCE_KINDS), ("relevance_labels", RELEVANCE_LABELS),
                              ("recon_target", ("latent", "pixels")), ("encoder_pool", ENCODER_POOLS),
                              ("amp", AMP_MODES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"WorldModelConfig.{name}={getattr(self, name)!r}; allowed: {', '.join(allowed)}")
        for name in ("num_cameras", "image_size", "d_v", "d_h_ego", "d_h_env", "d_ego", "n_reg", "d_reg", "history",
                     "seq_len", "batch_size", "steps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"WorldModelConfig.{name}={getattr(self, name)!r} must be >= 1")
        if not (math.isfinite(self.terminal_weight) and self.terminal_weight > 0):
            raise ValueError(f"WorldModelConfig.terminal_weight={self.terminal_weight!r} must be a finite weight > 0")
        if not (math.isfinite(self.terminal_fraction) and 0 <= self.terminal_fraction < 1):
            raise ValueError(f"WorldModelConfig.terminal_fraction={self.terminal_fraction!r} must be in [0, 1)")
        if not 1 <= self.vae_n_down <= 6 or self.image_size % (2 ** self.vae_n_down):
            raise ValueError(f"WorldModelConfig.vae_n_down={self.vae_n_down!r} must be in 1..6 with image_size="
                             f"{self.image_size} divisible by 2**vae_n_down")
        for name in ("vae_lr", "vae_beta"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"WorldModelConfig.{name}={v!r} must be a finite number > 0")
        for name in ("alpha_lead", "vae_salient_weight", "alpha_agent_map", "agent_recon_weight", "vae_agent_weight"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"WorldModelConfig.{name}={getattr(self, name)!r} must be a finite weight >= 0")
        if not 0 < self.vae_salient_threshold < 1:
            raise ValueError(f"WorldModelConfig.vae_salient_threshold={self.vae_salient_threshold!r} must be in (0, 1)")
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
        return self.alpha_agent_map > 0 or self.agent_recon_weight > 0

    @property
    def needs_semantic(self) -> bool:
        """Whether this world model's training reads the cameras' semantic masks (the road-user map, or the VAE's
        road-user term): the data must be collected with them (`demo` and `experiment` then collect them)."""
        return self.uses_agent_map or self.vae_agent_weight > 0

    @property
    def d_env(self) -> int:
        return self.n_reg * self.d_reg

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def override(self, **kw: Any) -> "WorldModelConfig":
        known = {f.name for f in fields(self)}
        bad = set(kw) - known
        if bad:
            raise ValueError(f"unknown world-model options {sorted(bad)}; known: {sorted(known)}")
        return replace(self, **kw)


PRESETS: dict[str, WorldModelConfig] = {
    # Seconds on a laptop CPU: the smoke tests and CI.
    "debug": WorldModelConfig(image_size=32, vae_base_ch=8, vae_latent_ch=4, vae_steps=10, vae_batch=12, feat_ch=16, d_ext=8, d_f=32, d_v=64,
                              d_h_ego=32, d_h_env=64, d_ego=8, n_reg=16, d_reg=4, d_temporal=16, d_rel=16,
                              d_style=8, head_hidden=64, seq_len=8, batch_size=4, steps=20, alpha_lead=1000.0,
                              vae_salient_weight=1.0, encoder_pool="gap_max"),
    # Minutes on 2 CPU cores: visibly useful reconstructions and short-horizon predictions.
    # Sized for <= 15 minutes on 2 CPU cores (BENCHMARKS.md): a narrow VAE, short pretraining, batch 8.
    # alpha_lead: the privileged lead / nearest readout (road_users.py; docs/design.md "Auxiliary lead readout",
    # BENCHMARKS.md "The lead readout").
    # vae_salient_weight / encoder_pool="gap_max": the VAE keeps small road users and the encoder's pool does not
    # average them away (docs/design.md; BENCHMARKS.md "Why the agent drives into parked cars").
    "demo": WorldModelConfig(image_size=64, vae_base_ch=16, vae_steps=600, vae_batch=48, dec_ch=32, seq_len=32,
                             batch_size=8, steps=800, alpha_lead=1000.0, vae_salient_weight=1.0,
                             encoder_pool="gap_max"),
    # The paper's settings for GPU users: batch 16, end-to-end pixel reconstruction, longer training, 2-Hz model steps,
    # and L_w as the paper writes it — plain KL (free_nats=0), heads on the refined priors z~ only
    # (posterior_head_weight=0) — with one extra term: the ego-measurement reconstruction alpha_m (use_measurements;
    # the speed / command / target point every Bench2Drive agent gets enter through the encoder, docs/design.md).
    "paper": WorldModelConfig(image_size=128, vae_base_ch=64, vae_steps=50_000, feat_ch=128, d_f=256, d_v=512, d_h_ego=256,
                              d_h_env=512, d_ego=64, d_reg=16, d_temporal=128, d_rel=128, head_hidden=512,
                              recon_target="pixels", seq_len=64, batch_size=16, steps=200_000, free_nats=0.0,
                              posterior_head_weight=0.0),
}


# Checkpoints written before `model_hz` existed stepped at the control rate of their data.
LEGACY_MODEL_HZ = 10.0


def config_from_record(record: dict[str, Any]) -> WorldModelConfig:
    """The config a checkpoint stored (its `config` record); one without `model_hz` ran at the control rate."""
    return WorldModelConfig(**{"model_hz": LEGACY_MODEL_HZ, **record})


def get_preset(name: str) -> WorldModelConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; known presets: {', '.join(PRESETS)}") from None
