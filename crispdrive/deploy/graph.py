"""One control step of the camera-only agent (`crispdrive.policy.agent.PolicyAgent.act`) as a pure function of
tensors, for export: the cameras and measurements of the step, the filter state of the phase that steps now and
the style in, the action and that phase's new state out.

    images (N, H, H, 3) uint8       extrinsics (N, 3, 4)   speed (1,)   command (1,) int64   target_point (1, 2)
    prev_action (1, 2)              style (1,) s in [0, 1]
    state (context, D)              valid (context,)  1 = the slot holds a model step, 0 = padding
        -> action (1, 2) in [-1, 1], new_state (context, D), new_valid (context,)

The agent keeps, per phase, the window of its last `context` posterior states (a Python list that grows to
`context`); here the window is a fixed-size tensor whose oldest slots are padding until it is full. A row of
`state` is one model step's recurrent state, its fields (`state_fields`) concatenated: [h_ego; h_env; z_ego; z_env]
for the two-branch model (posterior means), [h; z] for the single-branch one — the prior means the agent also keeps
are for imagination only. The step: the frames go through the VAE encoder (the latent mean, rounded to float16 as
the latent cache stores it), the world model's encoder and one posterior update from the window's newest row and
`prev_action` (the mean of the actions applied since that phase's last model step; zeros with an empty window,
where the newest row is zeros too: the episode's first step, exactly `filter_step(None, ...)`); the new state
enters the window, e~ is computed over its valid slots (`decision_representation`'s mask), and the policy's mode
— the deterministic action evaluation drives with — is clamped to [-1, 1]. Which phase steps and the mean of the
applied actions are the caller's bookkeeping (`crispdrive.deploy.runtime.OnnxAgent`).

The style s enters as a number: g_style(s) and its normalisation (`crispdrive.core.style.StyleSpace`) are computed
here in float64 from the space's constants, so the style can change at run time without re-export.
"""

from __future__ import annotations

from dataclasses import fields

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..policy.inputs import observed_measurements, with_observed
from ..core.style import StyleSpace
from ..world_model.measurements import measurement_vector
from ..world_model.model import WorldModel
from .runtime import INPUT_NAMES, OUTPUT_NAMES  # noqa: F401  (the graph's names, re-exported)


class StyleFeatures(nn.Module):
    """s (1,) -> the normalised style configuration (1, 5) of `StyleSpace.normalise(StyleSpace.alpha(s))`, in
    float64 as the space computes it."""

    def __init__(self, space: StyleSpace):
        super().__init__()
        lo = torch.tensor(space.conservative, dtype=torch.float64)
        hi = torch.tensor(space.aggressive, dtype=torch.float64)
        self.register_buffer("log_cons", lo.log(), persistent=False)
        self.register_buffer("log_aggr", hi.log(), persistent=False)
        mn, mx, e = torch.minimum(lo, hi), torch.maximum(lo, hi), space.eps_alpha
        self.register_buffer("mn", mn, persistent=False)
        self.register_buffer("span", mx - mn, persistent=False)
        self.register_buffer("log_mn", (mn + e).log(), persistent=False)
        self.register_buffer("log_span", (mx + e).log() - (mn + e).log(), persistent=False)
        self.eps = e
        b0, b1 = space.v_tgt_bounds
        self.v_norm = (space.shared.v_tgt - b0) / (b1 - b0)

    def forward(self, style: Tensor) -> Tensor:
        s = style.to(torch.float64).reshape(-1, 1)
        alpha = torch.exp((1.0 - s) * self.log_cons + s * self.log_aggr)  # g_style(s), (1, 4)
        log_part = ((alpha[:, :2] + self.eps).log() - self.log_mn[:2]) / self.log_span[:2]  # J_rw = {col, dev}
        lin_part = (alpha[:, 2:] - self.mn[2:]) / self.span[2:]  # dest, wpt
        v = torch.full_like(s, self.v_norm)
        return torch.cat([v, log_part, lin_part], -1).to(torch.float32)


class AgentStep(nn.Module):
    """The exported function (module docstring). Build it with `AgentStep.from_agent(policy_agent, camera_size)`."""

    def __init__(self, model: nn.Module, vae: nn.Module, ac: nn.Module, policy_input: str, obs_measurements: bool,
                 context: int, camera_size: int, space: StyleSpace):
        super().__init__()
        self.model, self.vae, self.ac = model.eval(), vae.eval(), ac.eval()
        self.policy_input, self.obs_measurements = policy_input, bool(obs_measurements)
        self.context, self.camera_size = int(context), int(camera_size)
        self.image_size = int(vae.config.image_size)
        if self.camera_size < self.image_size or self.camera_size % self.image_size:
            raise ValueError(f"camera size {self.camera_size}: must be the VAE's image size {self.image_size} or an "
                             "integer multiple of it (larger frames are area-downsampled, as in training)")
        self.style_features = StyleFeatures(space)
        cfg = model.cfg
        self.num_cameras, self.use_measurements = int(cfg.num_cameras), bool(cfg.use_measurements)
        template = model.filter_step(None, torch.zeros(1, cfg.d_v), None)
        self.state_cls = type(template)
        # the fields the recurrence and the features read; the prior means are imagination's only
        self.state_fields = [(f.name, int(getattr(template, f.name).shape[-1])) for f in fields(template)
                             if not f.name.startswith("prior")]
        self.state_dim = sum(w for _, w in self.state_fields)
        self.two_branch = isinstance(model, WorldModel)

    @classmethod
    def from_agent(cls, agent, camera_size: int | None = None) -> "AgentStep":
        """The step of a `PolicyAgent` (its world model, VAE, policy and style space)."""
        size = agent.vae.config.image_size if camera_size is None else camera_size
        return cls(agent.model, agent.vae, agent.ac, agent.cfg.policy_input, agent.cfg.obs_measurements,
                   agent.cfg.context, size, agent.space)

    # ------------------------------------------------------------------------------------------ state rows
    def unpack(self, rows: Tensor):
        """(..., D) rows -> the model's observed-states container (..., d) per field (priors zero: unused)."""
        parts, off = {}, 0
        for name, w in self.state_fields:
            parts[name] = rows[..., off:off + w]
            off += w
        return self.state_cls(*(parts[f.name] if f.name in parts else rows.new_zeros(*rows.shape[:-1], 1)
                                for f in fields(self.state_cls)))

    def pack(self, states) -> Tensor:
        return torch.cat([getattr(states, name) for name, _ in self.state_fields], -1)

    def example_inputs(self) -> tuple[Tensor, ...]:
        """Inputs of the right shapes and dtypes: an episode's first step (empty window)."""
        g = torch.Generator().manual_seed(0)
        s = self.camera_size
        return (torch.randint(0, 256, (self.num_cameras, s, s, 3), dtype=torch.uint8, generator=g),
                torch.randn(self.num_cameras, 3, 4, generator=g), torch.tensor([5.0]), torch.tensor([3]),
                torch.tensor([[12.0, 0.5]]), torch.zeros(1, 2), torch.tensor([0.5]),
                torch.zeros(self.context, self.state_dim), torch.zeros(self.context))

    # ------------------------------------------------------------------------------------------ the step
    def forward(self, images: Tensor, extrinsics: Tensor, speed: Tensor, command: Tensor, target_point: Tensor,
                prev_action: Tensor, style: Tensor, state: Tensor, valid: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        m = self.model
        # prepare_images' conversion and area-downsampling, with a positive permutation (the TorchScript exporter
        # writes movedim's negative one, which onnxruntime refuses)
        x = images.permute(0, 3, 1, 2).to(torch.float32).contiguous() / 255.0
        if self.camera_size != self.image_size:
            x = F.avg_pool2d(x, self.camera_size // self.image_size)
        lat = self.vae.encode(x).mean.half().float()[None]  # as the latent cache stores it (float16)
        meas = measurement_vector(speed, command, target_point) if self.use_measurements else None
        v = m.encoder(lat, extrinsics[None], meas)
        new = m.filter_step(self.unpack(state[-1:]), v, prev_action)
        new_state = torch.cat([state[1:], self.pack(new)], 0)
        new_valid = torch.cat([valid[1:], torch.ones_like(valid[:1])], 0)
        window = self.unpack(new_state[:, None, :])  # time-major (context, 1, d)
        if self.two_branch:
            feat = m.decide(window.z_ego, window.z_env, window.h_ego, window.h_env, valid=new_valid > 0.5).features[-1]
        else:  # the single-branch model's features are a step's own state
            feat = m.decision_features(window)[-1]
        feat = m.policy_input(feat, self.policy_input)
        if self.obs_measurements:
            feat = with_observed(feat, observed_measurements(speed, command, target_point))
        dist = self.ac.dist(self.ac.policy_feature(feat, self.style_features(style)))
        return dist.mode().clamp(-1, 1), new_state, new_valid
