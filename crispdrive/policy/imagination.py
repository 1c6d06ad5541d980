"""Imagined rollouts of the frozen world model for PPO (paper Sec. III-B-2, eq. conditioned_rollout).

Start states: the world model is frozen, so the posterior state of every step of every training episode is computed
once (`StartStates.build`) and rollouts start from states drawn from that table — with the `context` observed steps
before each start, which open the causal prefix of e~ just as a driving agent's recent posterior states do.

A rollout: alpha = g_style(s) with s ~ U[0, 1] drawn per imagined episode and held fixed; for k = 0..tau-1 the actor
samples a_k ~ pi(. | [e~_k; c_alpha]) from the causal prefix, the world model's prior (temporally refined) generates
step k+1, and the reward head predicts r_{k+1} = r^(s_{k+1}; alpha) with continuation gamma^_{k+1}.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..data.format import read_static, read_window, scan_episodes
from ..world_model.model import Trajectory, WorldModel
from ..world_model.state import Gaussian
from ..world_model.train import step_keys
from .actor_critic import ActorCritic, style_tensor
from .style import StyleSpace


@dataclass
class StartStates:
    """Posterior states of dataset steps, (S, d) each, and the indices that have `context` earlier steps."""

    h_ego: Tensor
    h_env: Tensor
    z_ego: Tensor
    z_env: Tensor
    prior_ego: Tensor  # prior means (the temporal history of observed steps)
    prior_env: Tensor
    valid: Tensor  # (V,) step indices usable as starts
    context: int
    actions: Tensor | None = None  # (S, 2) the logged (expert) action taken after observing each step
    speed: Tensor | None = None  # (S,) the ego speed at each step (m/s)

    def to(self, device: torch.device | str) -> "StartStates":
        return StartStates(*(getattr(self, k).to(device) for k in ("h_ego", "h_env", "z_ego", "z_env", "prior_ego",
                                                                      "prior_env", "valid")), context=self.context,
                           actions=None if self.actions is None else self.actions.to(device),
                           speed=None if self.speed is None else self.speed.to(device))

    @classmethod
    @torch.no_grad()
    def build(cls, model: WorldModel, latent_dir: str | Path, context: int, max_steps: int = 100_000,
              progress: bool = False) -> "StartStates":
        recs = [r for r in scan_episodes(latent_dir) if r.length >= context]
        if not recs:
            raise ValueError(f"{latent_dir}: no cached episode of at least context={context} steps")
        keys = [k for k in step_keys(model.cfg) if k.startswith(("lat_mean", "prev_action", "is_first", "speed",
                                                                  "command", "target_point"))] + ["action"] + \
            ([] if model.cfg.use_measurements else ["speed"])
        parts: dict[str, list[Tensor]] = {k: [] for k in ("h_ego", "h_env", "z_ego", "z_env", "prior_ego", "prior_env",
                                                           "actions", "speed")}
        valid, offset = [], 0
        it = recs
        if progress:
            from tqdm import tqdm

            it = tqdm(recs, desc="start states", unit="episode")
        for rec in it:
            if offset >= max_steps:
                break
            w = read_window(rec.path, 0, rec.length, keys)
            parts["actions"].append(torch.as_tensor(np.asarray(w.pop("action")), dtype=torch.float32))
            parts["speed"].append(torch.as_tensor(np.asarray(w["speed"]), dtype=torch.float32).reshape(-1))
            batch = {k: torch.as_tensor(np.asarray(v))[None] for k, v in w.items()}
            batch["extrinsics"] = torch.as_tensor(read_static(rec.path, ["extrinsics"])["extrinsics"]).float()[None]
            traj = model.observe_batch(batch)
            # The agent acts on posterior means (crispdrive.policy.agent); imagination starts from the same.
            for name, val in (("h_ego", traj.h_ego), ("h_env", traj.h_env), ("z_ego", traj.post_ego.mean),
                              ("z_env", traj.post_env.mean), ("prior_ego", traj.prior_ego.mean),
                              ("prior_env", traj.prior_env.mean)):
                parts[name].append(val[:, 0])
            valid.append(torch.arange(offset + context - 1, offset + rec.length))
            offset += rec.length
        return cls(**{k: torch.cat(v) for k, v in parts.items()}, valid=torch.cat(valid), context=context)

    @torch.no_grad()
    def decision_features(self, model: WorldModel, idx: Tensor, policy_input: str) -> Tensor:
        """The policy's world-model input at the observed steps `idx` (B,), from their causal context — what the
        driving agent computes there."""
        traj = self.gather(idx)
        dec = model.decide(traj.z_ego, traj.z_env, traj.h_ego, traj.h_env)
        return select_input(model, dec.features[-1], policy_input)

    def expert_steps(self, min_speed: float) -> Tensor:
        """Valid start indices where the logged ego speed is at least `min_speed` (all when min_speed <= 0)."""
        if min_speed <= 0 or self.speed is None:
            return self.valid
        return self.valid[self.speed[self.valid] >= min_speed]

    def __len__(self) -> int:
        return int(self.valid.numel())

    def gather(self, idx: Tensor) -> Trajectory:
        """A Trajectory of T = context steps (time-major) ending at the start steps `idx` (B,)."""
        steps = idx[None] - torch.arange(self.context - 1, -1, -1, device=idx.device)[:, None]  # (context, B)

        def g(x: Tensor) -> Tensor:
            return x[steps]

        prior_ego, prior_env = Gaussian(g(self.prior_ego), torch.ones_like(g(self.prior_ego))), \
            Gaussian(g(self.prior_env), torch.ones_like(g(self.prior_env)))
        post_ego, post_env = Gaussian(g(self.z_ego), torch.ones_like(g(self.z_ego))), \
            Gaussian(g(self.z_env), torch.ones_like(g(self.z_env)))
        return Trajectory(g(self.h_ego), g(self.h_env), post_ego, post_env, prior_ego, prior_env, g(self.z_ego),
                          g(self.z_env), g(self.z_ego), g(self.z_env), None)


@dataclass
class Rollout:
    """One batch of imagined rollouts, time-major: inputs (tau+1, B, d), actions/logp/rewards/continues (tau, B)."""

    inputs: Tensor  # policy inputs (world-model features) of steps 0..tau
    actions: Tensor
    logp: Tensor
    values: Tensor  # (tau+1, B) critic values at rollout time
    rewards: Tensor
    continues: Tensor
    style: Tensor  # (B,) scalar style s
    alpha_norm: Tensor  # (B, 5)


def select_input(model: WorldModel, features: Tensor, kind: str) -> Tensor:
    """The policy's world-model input: all head features, or e~ alone (their first d_rel numbers)."""
    return features if kind == "features" else features[..., :model.cfg.d_rel]


@torch.no_grad()
def imagine_batch(model: WorldModel, ac: ActorCritic, starts: StartStates, space: StyleSpace, batch: int,
                  horizon: int, policy_input: str, generator: torch.Generator) -> Rollout:
    dev = starts.h_ego.device
    idx = starts.valid[torch.randint(len(starts), (batch,), generator=generator)]
    traj = starts.gather(idx.to(dev))
    s = torch.rand(batch, generator=generator)
    _, alpha_norm = style_tensor(space, s)
    alpha_norm = alpha_norm.to(dev)
    inputs, actions, logps = [], [], []

    def policy(features: Tensor) -> Tensor:
        x = select_input(model, features, policy_input)
        d = ac.dist(ac.policy_feature(x, alpha_norm))
        a = d.sample()
        inputs.append(x), actions.append(a), logps.append(d.log_prob(a))
        return a

    dec = model.imagine(traj, starts.context - 1, horizon, policy=policy, context=starts.context)
    inputs.append(select_input(model, dec.features[-1], policy_input))
    c_wm = model.style_embedding(alpha_norm)[None].expand(horizon, -1, -1)
    rewards = model.reward(dec.features, c_wm)
    continues = torch.sigmoid(model.cont(dec.features))
    x = torch.stack(inputs)
    values = ac.value(ac.policy_feature(x, alpha_norm[None]))
    return Rollout(x, torch.stack(actions), torch.stack(logps), values, rewards, continues, s, alpha_norm)
