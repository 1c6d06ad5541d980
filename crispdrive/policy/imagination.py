"""Imagined rollouts of the frozen world model for PPO (paper Sec. III-B-2, eq. conditioned_rollout).

Start states: the world model is frozen, so the posterior state of every model step of every phase of every training
episode (crispdrive.data.timescale: the episodes read every control_hz / model_hz control steps) is computed
once (`StartStates.build`) and rollouts start from states drawn from that table — with the `context` observed steps
before each start, which open the causal prefix of e~ just as a driving agent's recent posterior states do.

A rollout: alpha = g_style(s) with s ~ U[0, 1] drawn per imagined episode and held fixed; for k = 0..tau-1 the actor
samples a_k ~ pi(. | [e~_k; c_alpha]) from the causal prefix, the world model's prior (temporally refined) generates
step k+1, and the reward head predicts r_{k+1} = r^(s_{k+1}; alpha) with continuation gamma^_{k+1}.

Any world model with the policy interface of `crispdrive.world_model.model` runs here: the Crisp-Drive two-branch
`WorldModel` and the single-branch baseline `SingleBranchWorldModel` ("Base WM + PPO"); the code below calls only
that interface (`observe_batch`, `observed_states`, `decision_features`, `imagine`, `policy_input`, the heads).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..data.format import read_static, scan_episodes
from ..data.timescale import model_grid, read_model_steps
from ..world_model.baselines import SingleObservedStates, SingleTrajectory
from ..world_model.model import ObservedStates, Trajectory
from ..world_model.checkpoint import frame_stride
from ..world_model.interface import PolicyWorldModel
from ..utils.distributed import Dist, batch_sample
from .actor_critic import ActorCritic, style_tensor
from .distributions import BetaAction
from .losses import ego_lead_gap, kinematic_lead_gap, lead_proximity_penalty
from ..world_model.measurements import SPEED_SCALE
from ..world_model.road_users import HALF_WIDTH, LEAD_MAX
from .config import BC_STYLES, LEAD_GAPS, MEASUREMENT_CARRIES, START_STATES, uses_kinematic_ego
from .inputs import observed_measurements, with_observed
from .kinematics import EgoKinematics, EgoPose, PolylineRoute, route_polylines, route_target_point, step_ego
from ..sim.config import SimConfig
from ..core.style import StyleSpace


def _agent_filter(model: PolicyWorldModel, batch: dict):
    """The states of one episode (batch of 1, from its first step) as the driving agent computes them: one
    `filter_step` per step, the recurrence driven by posterior means and the logged previous actions."""
    from ..world_model.losses import batch_measurements

    meas = batch_measurements(batch) if model.cfg.use_measurements else None
    prev_action, is_first = batch["prev_action"].float(), batch["is_first"].bool()
    v = model.encoder.encode_window(batch["lat_mean"].float(), batch["extrinsics"].float(), prev_action, is_first,
                                    meas)
    st, out = None, []
    for k in range(v.shape[1]):
        st = model.filter_step(None if k == 0 or bool(is_first[0, k]) else st, v[:, k], prev_action[:, k])
        out.append(st)
    return type(st).stack(out).map(lambda x: x[:, 0])


def model_rate_sequences(latent_dir: str | Path, stride: int, context: int, keys: list[str],
                         extra: tuple[str, ...] = (), progress: bool = False, max_steps: int | None = None):
    """(record, phase, model-rate steps) of every phase of every episode of `latent_dir` with at least `context`
    model steps (crispdrive.data.timescale), in one fixed order — the order of `StartStates.build`'s states, so a
    script can line its own per-step quantities up with them. `extra` keys are read where the episode has them."""
    recs = [r for r in scan_episodes(latent_dir) if len(model_grid(r.length, stride)) >= context]
    it = recs
    if progress:
        from tqdm import tqdm

        it = tqdm(recs, desc="start states", unit="episode")
    total = 0
    for rec in it:
        if max_steps is not None and total >= max_steps:
            break
        want = list(keys) + [k for k in extra if k in rec.steps and k not in keys]
        for phase in range(min(stride, rec.length)):
            w = read_model_steps(rec.path, rec.length, want, stride, phase)
            if len(w[want[0]]) < context:
                continue
            total += len(w[want[0]])
            yield rec, phase, w


@dataclass
class StartStates:
    """The observed states of dataset steps — the world model's own compact states (`ObservedStates` of the
    two-branch model, `SingleObservedStates` of the single-branch one), (S, d) per field — and the indices that
    have `context` earlier steps. Their fields read as attributes of this object too (`starts.z_ego`, `starts.h`)."""

    states: ObservedStates | SingleObservedStates
    valid: Tensor  # (V,) step indices usable as starts
    context: int
    actions: Tensor | None = None  # (S, 2) the expert's decision at each step (`expert_action`; older data: `action`)
    speed: Tensor | None = None  # (S,) the ego speed at each step (m/s)
    meas: Tensor | None = None  # (S, 9) the observed measurements m_t of each step (crispdrive.policy.inputs)
    # (S,) the style s the expert drove each step's episode in (meta "expert_style"); NaN where none is recorded
    expert_style: Tensor | None = None
    # (S, P, 2) the route around each step in its ego frame (kinematics.route_polylines; built with routes=True)
    route: Tensor | None = None

    def __getattr__(self, name: str):
        if name == "states":  # not set yet (copy / unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.states, name)

    def to(self, device: torch.device | str) -> "StartStates":
        def move(t: Tensor | None) -> Tensor | None:
            return None if t is None else t.to(device)

        return StartStates(self.states.to(device), self.valid.to(device), context=self.context,
                           actions=move(self.actions), speed=move(self.speed), meas=move(self.meas),
                           expert_style=move(self.expert_style), route=move(self.route))

    @classmethod
    @torch.no_grad()
    def build(cls, model: PolicyWorldModel, latent_dir: str | Path | Sequence[str | Path], context: int,
              max_steps: int = 100_000, progress: bool = False, recurrence: str = "samples",
              routes: bool = False) -> "StartStates":
        """The observed states of every cached step of `latent_dir` — one latent cache, or several whose steps are
        joined in order (the world model's own, then `PolicyConfig.extra_data`'s), at most `max_steps` in all.
        `recurrence="samples"`: the training-time filter (`observe_batch`, the recurrence driven by posterior
        samples), keeping the posterior means; "means": the driving agent's filter (`filter_step`, the recurrence
        driven by posterior means), so the policy is trained on exactly the states it meets in closed loop
        (docs/design.md). `routes`: also each step's route polyline (`kinematics.route_polylines`, from the recorded
        target points and ego poses) for the kinematic ego of imagination (PPOSection.measurements / route_penalty)."""
        if recurrence not in START_STATES:
            raise ValueError(f"start_states={recurrence!r}; allowed: {', '.join(START_STATES)}")
        dirs = [latent_dir] if isinstance(latent_dir, (str, Path)) else list(latent_dir)
        stride = frame_stride(model)
        # a latent cache on either path (the pixel path's: world_model.checkpoint.policy_latents)
        keys = ["lat_mean", "prev_action", "is_first", "speed", "command", "target_point"] + (["ego"] if routes else [])
        for d in dirs:
            recs = [r for r in scan_episodes(d) if len(model_grid(r.length, stride)) >= context]
            if not recs:
                raise ValueError(f"{d}: no cached episode of at least context={context} model steps "
                                 f"({stride} control steps each)")
            for rec in recs:
                missing = [k for k in keys if k not in rec.steps]
                if missing:
                    raise ValueError(f"{rec.path}: the latent cache has no {missing} (recorded by crispdrive "
                                     "collect); the policy's start states need them")
        states, actions, speed, meas, styles, polylines = [], [], [], [], [], []
        valid, offset = [], 0

        def sequences():
            for d in dirs:
                if offset >= max_steps:
                    return
                yield from model_rate_sequences(d, stride, context, keys, extra=("expert_action", "action"),
                                                progress=progress, max_steps=max_steps - offset)

        for rec, phase, w in sequences():
            n = len(w["is_first"])
            label = "expert_action" if "expert_action" in w else "action"
            w.pop("action" if label == "expert_action" else "expert_action", None)
            static = read_static(rec.path, ["extrinsics"])["extrinsics"]
            actions.append(torch.as_tensor(np.asarray(w.pop(label)), dtype=torch.float32))
            speed.append(torch.as_tensor(np.asarray(w["speed"]), dtype=torch.float32).reshape(-1))
            s = rec.meta.get("expert_style")
            styles.append(torch.full((n,), float("nan") if s is None else float(s)))
            meas.append(observed_measurements(speed[-1], torch.as_tensor(np.asarray(w["command"])).reshape(-1),
                                              torch.as_tensor(np.asarray(w["target_point"]),
                                                              dtype=torch.float32).reshape(-1, 2)))
            if routes:
                ego = np.asarray(w.pop("ego"), np.float64).reshape(n, -1)
                polylines.append(torch.as_tensor(route_polylines(np.asarray(w["target_point"]).reshape(n, 2), ego)))
            if not model.cfg.use_measurements:
                w = {k: v for k, v in w.items() if k not in ("speed", "command", "target_point")}
            batch = {k: torch.as_tensor(np.asarray(v))[None] for k, v in w.items()}
            batch["extrinsics"] = torch.as_tensor(static).float()[None]
            # The agent acts on posterior means (crispdrive.policy.agent); imagination starts from the same.
            if recurrence == "means":
                states.append(_agent_filter(model, batch))
            else:
                states.append(model.observed_states(model.observe_batch(batch)).map(lambda x: x[:, 0]))
            valid.append(torch.arange(offset + context - 1, offset + n))
            offset += n
        return cls(type(states[0]).cat(states), torch.cat(valid), context=context, actions=torch.cat(actions),
                   speed=torch.cat(speed), meas=torch.cat(meas), expert_style=torch.cat(styles),
                   route=torch.cat(polylines) if routes else None)

    @torch.no_grad()
    def decision_features(self, model: PolicyWorldModel, idx: Tensor, policy_input: str,
                          obs_measurements: bool = False) -> Tensor:
        """The policy's input at the observed steps `idx` (B,): the world-model input from their causal context —
        what the driving agent computes there — and, with `obs_measurements`, the steps' observed m_t."""
        x = model.policy_input(model.decision_features(self.gather(idx))[-1], policy_input)
        return with_observed(x, self.observed(idx) if obs_measurements else None)

    def observed(self, idx: Tensor) -> Tensor:
        """(B, 9) the observed measurements m_t of the steps `idx`."""
        if self.meas is None:
            raise ValueError("these start states hold no observed measurements (build them with StartStates.build)")
        return self.meas[idx]

    def expert_steps(self, min_speed: float, keep_starts: bool = False) -> Tensor:
        """Valid start indices where the logged ego speed is at least `min_speed` (all when min_speed <= 0), and with
        `keep_starts` also the slower steps where the expert accelerates (pulls away from a stop)."""
        if min_speed <= 0 or self.speed is None:
            return self.valid
        keep = self.speed[self.valid] >= min_speed
        if keep_starts and self.actions is not None:
            keep = keep | (self.actions[self.valid, 1] > 0)
        return self.valid[keep]

    def imitation_weights(self, pool: Tensor, turn_weight: float = 0.0, keyframe_weight: float = 0.0) -> Tensor | None:
        """(len(pool),) unnormalised probabilities with which the expert-action term draws the steps `pool`:
        1 + turn_weight * |steer_t| + keyframe_weight * |a_t - a_{t-1}|_1, with a_{t-1} the expert's label of the
        previous model step of the same sequence (every valid start has `context` >= 1 earlier steps there; a step
        without one counts no change). None when both weights are 0 (uniform draws)."""
        if turn_weight <= 0 and keyframe_weight <= 0:
            return None
        if self.actions is None:
            raise ValueError("these start states hold no expert actions; the weighted expert-action draws need them")
        a = self.actions.cpu()
        pool = pool.cpu()
        w = torch.ones(len(pool))
        if turn_weight > 0:
            w = w + turn_weight * a[pool, 0].abs().clamp(0, 1)
        if keyframe_weight > 0:
            has_prev = self.context >= 2
            change = (a[pool] - a[(pool - 1).clamp(min=0)]).abs().sum(-1) if has_prev else torch.zeros(len(pool))
            w = w + keyframe_weight * change
        return w

    def imitation_styles(self, idx: Tensor, drawn: Tensor, mode: str = "auto") -> Tensor:
        """The style s in which the expert-action term imitates the steps `idx`: with mode "auto" the style their
        episode's expert drove in, where the data records one; elsewhere (and with mode "random") `drawn`."""
        if mode not in BC_STYLES:
            raise ValueError(f"imitation style mode={mode!r}; allowed: {', '.join(BC_STYLES)}")
        if mode == "random" or self.expert_style is None:
            return drawn
        rec = self.expert_style[idx.to(self.expert_style.device)].to(drawn)
        return torch.where(torch.isfinite(rec), rec, drawn)

    def __len__(self) -> int:
        return int(self.valid.numel())

    def gather(self, idx: Tensor) -> Trajectory | SingleTrajectory:
        """A trajectory of the model's type, T = context steps (time-major), ending at the start steps `idx` (B,)."""
        steps = idx[None] - torch.arange(self.context - 1, -1, -1, device=idx.device)[:, None]  # (context, B)
        return self.states.map(lambda x: x[steps]).trajectory()


KINEMATIC_STEPS = 3  # observed steps (1.5 s at 2 Hz) whose readout gives the lead's speed (lead_gap="kinematic")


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

    def gather(self, dist: Dist) -> "Rollout":
        """Every torchrun rank's rows joined in rank order (the global batch; `self` in one process)."""
        if not dist.enabled:
            return self

        dev = self.rewards.device  # NCCL gathers device tensors: the CPU ones (style) travel through it

        def join(t: Tensor, dim: int) -> Tensor:  # all_gather_cat joins along dim 0
            return dist.all_gather_cat(t.to(dev).movedim(dim, 0)).movedim(0, dim).to(t.device)

        return Rollout(*(join(getattr(self, f.name), 0 if f.name in ("style", "alpha_norm") else 1)
                         for f in fields(self)))


def select_input(model: PolicyWorldModel, features: Tensor, kind: str) -> Tensor:
    """The policy's world-model input (`model.policy_input`): all head features, or e~ alone (two-branch only)."""
    return model.policy_input(features, kind)


def _beta_sample(alpha: Tensor, beta: Tensor) -> Tensor:
    return BetaAction(alpha, beta).sample()


@torch.no_grad()
def imagine_batch(model: PolicyWorldModel, ac: ActorCritic, starts: StartStates, space: StyleSpace, batch: int,
                  horizon: int, policy_input: str, generator: torch.Generator,
                  obs_measurements: bool = False, rows: slice | None = None, lead_penalty: float = 0.0,
                  lead_margin: float = 10.0, lead_gap: str = "readout", measurements: str = "held",
                  route_penalty: float = 0.0) -> Rollout:
    """`batch` imagined rollouts (start steps and styles drawn from `generator`, the actions' and the priors' noise
    from torch's global generator). `obs_measurements`: the policy also reads the start step's observed m_t, held
    over the horizon (crispdrive.policy.inputs).

    `rows`: imagine only these rows of the batch (a torchrun rank's share, inside
    `crispdrive.utils.distributed.batch_shard(batch, rows)`): every draw is made for the whole batch and this
    rank's rows kept, so the ranks together imagine exactly the rollouts one process would.

    `lead_penalty` > 0 (not in the paper): each imagined step's reward is lowered by
    `losses.lead_proximity_penalty` of the imagined gap to the road user ahead — `lead_gap="readout"`: the world
    model's lead readout of that step (a model with `alpha_lead > 0`); "kinematic": `losses.kinematic_lead_gap`, the
    readout of the observed steps carried forward with the lead at its observed speed and the ego at its imagined
    speed (the measurement head's; a model with `use_measurements`).

    The kinematic ego (not in the paper; `crispdrive.policy.kinematics`, docs/design.md "Kinematic ego in
    imagination"; the start states built with `routes=True`): `measurements="kinematic"` gives the policy, at each
    imagined step, the m_t of the ego carried by its bicycle model under the imagined actions (speed, the route's
    target point from there; the command held) instead of the start step's m_t held; `route_penalty` > 0 lowers
    each imagined step's reward by route_penalty * sum over its control steps of (|d| - 0.5)+, d the carried ego's
    offset from the nearest lane centre along the route (the paper's r_dev at alpha_dev = route_penalty);
    `lead_gap="ego"`: the proximity penalty reads `losses.ego_lead_gap` — the lead at its observed speed, the carried
    ego's progress along the route, and no lead once the ego has moved a corridor half-width sideways."""
    if measurements not in MEASUREMENT_CARRIES:
        raise ValueError(f"measurements={measurements!r}; allowed: {', '.join(MEASUREMENT_CARRIES)}")
    if measurements == "kinematic" and not obs_measurements:
        raise ValueError("measurements='kinematic' carries the observed measurements the policy reads; it needs "
                         "obs_measurements=True")
    if not (math.isfinite(route_penalty) and route_penalty >= 0):
        raise ValueError(f"route_penalty={route_penalty!r} must be a finite weight >= 0 (0 = off)")
    carry = uses_kinematic_ego(measurements, route_penalty, lead_penalty, lead_gap)
    if carry and (starts.route is None or starts.speed is None):
        raise ValueError("the kinematic ego (measurements='kinematic', route_penalty > 0 or lead_gap='ego') needs "
                         "start states with routes and speeds: StartStates.build(..., routes=True)")
    if lead_gap not in LEAD_GAPS:
        raise ValueError(f"lead_gap={lead_gap!r}; allowed: {', '.join(LEAD_GAPS)}")
    if lead_penalty > 0 and model.road_head is None:
        raise ValueError(f"lead_penalty={lead_penalty}: the world model has no lead readout to read the gap from "
                         "(train it with alpha_lead > 0), or set lead_penalty=0")
    if lead_penalty > 0 and lead_gap == "kinematic" and (model.meas_head is None or starts.speed is None):
        raise ValueError(f"lead_penalty={lead_penalty} with lead_gap='kinematic': the world model has no measurement "
                         "head (use_measurements) or the start states no observed speed to move the ego with; use "
                         "lead_gap='readout'")
    dev = starts.valid.device
    rows = slice(0, batch) if rows is None else rows
    idx = starts.valid[torch.randint(len(starts), (batch,), generator=generator)][rows]
    traj = starts.gather(idx.to(dev))
    held = starts.observed(idx.to(dev)) if obs_measurements else None
    s = torch.rand(batch, generator=generator)[rows]
    _, alpha_norm = style_tensor(space, s)
    alpha_norm = alpha_norm.to(dev)
    inputs, actions, logps, deviation = [], [], [], []
    if carry:
        kin, lookahead = EgoKinematics.from_sim(model.cfg.model_dt), SimConfig().target_point_distance
        route = PolylineRoute(starts.route[idx.to(starts.route.device)].to(dev))
        ego = [EgoPose.start(starts.speed[idx.to(starts.speed.device)].to(dev))]
        command = held[..., 3:].argmax(-1) if held is not None else None

    def observed_now() -> Tensor | None:
        """The m_t the policy reads at the current imagined step: held, or the carried ego's."""
        if measurements == "held" or not actions:
            return held  # step 0 is the observed start step in both
        pose, tp = ego[-1], route_target_point(ego[-1], route, lookahead)
        return observed_measurements(pose.v, command, tp).to(held.dtype)

    def advance() -> None:  # the carried ego through the model step of the last imagined action
        pose, dev_m = step_ego(ego[-1], actions[-1], kin, route)
        ego.append(pose), deviation.append(dev_m)

    def policy(features: Tensor) -> Tensor:
        if carry and actions:
            advance()
        x = with_observed(select_input(model, features, policy_input), observed_now())
        d = ac.dist(ac.policy_feature(x, alpha_norm))
        a = batch_sample(_beta_sample, d.alpha, d.beta)  # d.sample(), the global batch's draw under torchrun
        inputs.append(x), actions.append(a), logps.append(d.log_prob(a))
        return a

    dec = model.imagine(traj, starts.context - 1, horizon, policy=policy, context=starts.context)
    if carry:
        advance()
    inputs.append(with_observed(select_input(model, dec.features[-1], policy_input), observed_now()))
    c_wm = model.style_embedding(alpha_norm)[None].expand(horizon, -1, -1)
    rewards = model.reward(dec.features, c_wm)
    if lead_penalty > 0 and lead_gap == "readout":  # the readout's [d_lead / LEAD_MAX, d_near / NEAR_MAX]
        d_lead = model.road_head(dec.features)[..., 0].clamp(min=0.0) * LEAD_MAX
        rewards = rewards - lead_proximity_penalty(d_lead, lead_penalty, lead_margin)
    elif lead_penalty > 0:  # kinematic / ego: the observed steps' readout and speeds, the imagined ego's motion
        k = min(KINEMATIC_STEPS, starts.context)
        gap_obs = model.road_head(model.decision_features(traj)[-k:])[..., 0].clamp(min=0.0) * LEAD_MAX
        steps = idx.to(dev)[None] - torch.arange(k - 1, -1, -1, device=dev)[:, None]  # (k, B) dataset steps
        speed_obs = starts.speed[steps.to(starts.speed.device)].to(gap_obs)
        if lead_gap == "ego":  # the bicycle's progress along the route and its sideways move there
            s_d = [torch.stack(route.coordinates(p.x, p.y)) for p in ego]  # (2, B) per step 0..tau
            moved = torch.stack(s_d[1:]) - s_d[0]  # (tau, 2, B)
            d_lead = ego_lead_gap(gap_obs, speed_obs, moved[:, 0].to(gap_obs), moved[:, 1].to(gap_obs),
                                  model.cfg.model_dt, HALF_WIDTH, LEAD_MAX)
        else:
            speed_img = (model.meas_head(dec.features)[..., 0] * SPEED_SCALE).clamp(min=0.0)
            d_lead = kinematic_lead_gap(gap_obs, speed_obs, speed_img, model.cfg.model_dt)
        rewards = rewards - lead_proximity_penalty(d_lead, lead_penalty, lead_margin)
    if route_penalty > 0:
        rewards = rewards - route_penalty * torch.stack(deviation).to(rewards)
    continues = torch.sigmoid(model.cont(dec.features))
    x = torch.stack(inputs)
    values = ac.value(ac.policy_feature(x, alpha_norm[None]))
    return Rollout(x, torch.stack(actions), torch.stack(logps), values, rewards, continues, s, alpha_norm)
