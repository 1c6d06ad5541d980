"""The learned agent: drives from the cameras (and the speed / command / target point every Bench2Drive agent gets),
never from ground truth.

At each control step it encodes the 6 camera images with the frozen image VAE, updates the world model's posterior
and acts on [feature; c_alpha], e~ computed over the causal prefix of the last `context` posterior states — the
prefix length imagination trained on.

Model rate and control rate (docs/design.md "Time scale"): the world model steps every `stride` = control_hz /
model_hz control steps (0.5 s at the paper's 2 Hz), while the car is controlled at 10 Hz. The agent keeps one
filter per phase, `stride` of them interleaved: at control step t the filter of phase t mod stride takes its next
model step, from its own state 0.5 s earlier, the new frames and the mean of the actions applied since — exactly
the steps the world model was trained on (every phase of every episode, crispdrive.data.timescale) — and the policy
acts on that filter's state. So every control step acts on a fresh observation (no 0.5 s hold: emergency braking
reacts at 10 Hz), each action is the first of a plan the policy scores for a 0.5 s model step, and the next control
step re-decides from the next filter (receding horizon). The style is set per episode
(`setup(style)`), any s in [0, 1]. With `obs_measurements` the policy also reads the step's speed, command and
target point directly (crispdrive.policy.inputs). Deterministic by default (the mode of the Beta policy); `sample=True` draws
actions (GRPO rollouts) and `record=True` keeps what GRPO needs to recompute log-probabilities.

The world model is either architecture: the agent calls only the policy interface (`filter_step`,
`decision_features`, `policy_input`; crispdrive.world_model.model). On the single-branch model the feature of a step
is its own state [h; z], so the window changes nothing there but is kept the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..world_model.measurements import measurement_vector
from ..world_model.checkpoint import check_world_model_styles, frame_stride, load_world_model, load_world_model_vae
from ..world_model.vae import prepare_images
from .actor_critic import ActorCritic, style_tensor
from .config import PolicyConfig
from .inputs import observed_measurements, with_observed
from ..core.agent import Agent, CameraObservation
from ..core.style import StyleSpace, check_style


def load_parts(run_dir: Path) -> tuple:
    """The frozen world model and image VAE of RUN (eval mode)."""
    wm_dir = Path(run_dir) / "world_model"
    check_world_model_styles(wm_dir)
    return load_world_model(wm_dir).eval(), load_world_model_vae(wm_dir)


@dataclass
class PolicyTrace:
    """What a recording agent (`record=True`) decided at each control step: the policy input, the action, its
    log-probability under the sampling policy (GRPO's rollouts)."""

    inputs: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    logp: list[float] = field(default_factory=list)

    def record(self, inputs: np.ndarray, action: np.ndarray, logp: float) -> None:
        self.inputs.append(inputs)
        self.actions.append(action)
        self.logp.append(logp)

    def __len__(self) -> int:
        return len(self.logp)

class PolicyAgent(Agent):
    needs_images = True

    def __init__(self, run_dir: str | Path, stage: str = "newest", sample: bool = False, record: bool = False,
                 seed: int = 0, ac: ActorCritic | None = None, cfg: PolicyConfig | None = None,
                 parts: tuple | None = None):
        """`ac`/`cfg` give a policy in memory (GRPO workers); `parts` = (world model, VAE) already loaded."""
        from .ppo import load_policy

        run_dir = Path(run_dir)
        self.model, self.vae = parts if parts is not None else load_parts(run_dir)
        if ac is None:
            ac, cfg, meta = load_policy(run_dir, stage)  # refuses another architecture or a stale checkpoint
            self.stage = meta.get("stage", stage)
            # which checkpoint drives: an evaluation resumes only on results of this one (crispdrive.eval.runner)
            self.identity = {"stage": self.stage, "step": int(meta["step"]), "ckpt_id": meta.get("ckpt_id")}
        else:
            self.stage = stage
        self.ac, self.cfg = ac.eval(), cfg
        self.stride = frame_stride(self.model)
        self.name = f"policy:{run_dir.name}:{self.stage}"
        self.sample, self.record = sample, record
        self.space = StyleSpace()
        self.sample_seed = int(seed)
        self.generator = torch.Generator().manual_seed(self.sample_seed)
        self.setup(None)
        self.reset("", 0)

    def setup(self, style: float | None = None) -> None:
        self.style = check_style(style)
        _, self.alpha_norm = style_tensor(self.space, self.style)

    def reset(self, route_id: str, seed: int) -> None:
        self.t = 0  # control steps since the episode began
        # per phase: the model's ObservedStates / SingleObservedStates of its last `context` model steps
        self.slots: list[list | None] = [None] * self.stride
        self.executed: list[torch.Tensor] = []  # the actions of the last `stride` control steps
        self.trace = PolicyTrace()
        if self.sample:
            self.generator.manual_seed(self.sample_seed * 1_000_003 + int(seed))

    @torch.no_grad()
    def observe(self, obs: CameraObservation) -> list:
        """The world-model update of this control step: the filter of phase t mod stride takes its model step on
        the observation. Returns that filter's window (its last `context` states, newest last). Call `commit` with
        the action executed at this step before the next `observe`."""
        m, cfg = self.model, self.model.cfg
        imgs = np.asarray(obs.images)
        if imgs.ndim != 4 or imgs.shape[0] != cfg.num_cameras:
            raise ValueError(f"observation images have shape {imgs.shape}; this world model needs "
                             f"({cfg.num_cameras}, H, W, 3)")
        x = prepare_images(imgs, self.vae.config.image_size, name="observation images")
        lat = self.vae.encode(x).mean.half().float()[None]  # as the latent cache stores it (float16)
        ext = torch.as_tensor(np.asarray(obs.extrinsics), dtype=torch.float32)[None]
        speed, command = torch.tensor([float(obs.speed)]), torch.tensor([int(obs.command)])
        target = torch.as_tensor(np.asarray(obs.target_point), dtype=torch.float32)[None]
        meas = measurement_vector(speed, command, target) if cfg.use_measurements else None
        v = m.encoder(lat, ext, meas)
        phase = self.t % self.stride
        window = self.slots[phase]
        if window is None:  # this phase's first model step: its interval holds the episode's first control step
            window, state = [], m.filter_step(None, v, None)
        else:  # the mean action applied since this phase's last model step (timescale rule "mean")
            state = m.filter_step(window[-1], v, torch.stack(self.executed[-self.stride:]).mean(0))
        window = (window + [state])[-self.cfg.context:]
        self.slots[phase] = window
        self._observed = observed_measurements(speed, command, target)
        return window

    def commit(self, action: torch.Tensor) -> None:
        """The action (1, 2) executed at this control step; the filters average it into their next model step."""
        self.executed = (self.executed + [torch.as_tensor(action, dtype=torch.float32).reshape(1, -1)])[-self.stride:]
        self.t += 1

    @torch.no_grad()
    def act(self, obs: CameraObservation) -> np.ndarray:
        m = self.model
        window = self.observe(obs)
        feat = m.policy_input(m.decision_features(type(window[-1]).stack(window))[-1], self.cfg.policy_input)
        if self.cfg.obs_measurements:
            feat = with_observed(feat, self._observed)
        dist = self.ac.dist(self.ac.policy_feature(feat, self.alpha_norm[None]))
        if self.sample:
            a = _seeded_sample(dist, self.generator)
        else:
            a = dist.mode()
        a = a.clamp(-1, 1)
        if self.record:
            self.trace.record(feat[0].numpy().copy(), a[0].numpy().copy(), float(dist.log_prob(a)[0]))
        self.commit(a)
        return a[0].numpy().astype(np.float32)


def _seeded_sample(dist, generator: torch.Generator) -> torch.Tensor:
    """dist.sample() drawn from a seed taken from `generator` (torch's Beta sampler takes no generator), so a
    rollout's actions are a function of its seed, whatever else ran in the process."""
    seed = int(torch.randint(0, 2**31 - 1, (1,), generator=generator))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return dist.sample()


def policy_agent_from_spec(spec: str) -> PolicyAgent | None:
    """The agent of a path spec (registered by crispdrive/agents.py): `RUN` (its newest policy: GRPO when fine-tuned,
    else PPO) or `RUN#ppo` / `RUN#grpo`; None when `RUN` does not exist (not a spec of this kind)."""
    path, _, stage = spec.partition("#")
    if not Path(path).exists():
        return None
    if stage not in ("", "ppo", "grpo"):
        raise ValueError(f"agent {spec!r}: the stage after '#' must be ppo or grpo")
    return PolicyAgent(path, stage or "newest")
