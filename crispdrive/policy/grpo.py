"""Stage 2b: GRPO on parallel closed-loop rollouts (paper Sec. III-B-2, eqs. grpo_group, group_return_normalization,
conditional_grpo).

Each update draws `groups_per_update` groups (alpha = g_style(s), s ~ U[0, 1]; a training scenario and seed); every
group is K = `group_size` rollouts of the camera-only agent from identical initial states (same scenario seed),
differing only by action sampling. Returns G = sum_t gamma^(t-1) r_t with r_t recomputed from the simulator's raw
reward quantities under the group's alpha; normalised within the group (population std); the normalised return is
every step's advantage. The actor and the style encoder are updated with the clipped ratio against the rollout
policy (pi_old, refreshed every update) minus beta_KL * KL(pi_theta || pi_ref), pi_ref the frozen PPO policy; the
critic is not updated. Groups whose K returns are all equal carry no preference and are counted (`zero_var_groups`).

Rollouts run on a backend (`crispdrive.utils.backends`): `workers` spawned processes (`local`, the default; with
workers = 1 this process: no isolation, but the stage resumes from its last checkpoint, `--resume`) or `workers` Ray
actors (`ray`). Each rollout is fixed by its task (scenario seed, style, sampling seed, the pi_old snapshot), so both
backends give the same groups. A worker that dies (segfault, OOM kill) is replaced and every rollout it lost is run
again — never dropped (`restarts` counts the crashes over the run; an update gives up after `max_restarts` crashes,
a sign of a fault that recurs rather than a stray kill). The local workers die with this process and ignore Ctrl-C;
a Ctrl-C (or an error) cancels the queued rollouts and ends the workers at once instead of waiting for the update's
groups.

The agent runs on either world-model architecture (crispdrive.policy.agent); the PPO policy must have been trained
on the architecture of the run's world model (refused otherwise).
"""

from __future__ import annotations

import copy
import io
import json
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from ..sim.config import SimConfig
from ..core.reward import RAW_NAMES, total_reward
from ..sim.scenarios import SCENARIO_NAMES
from ..utils.checkpoint import find_checkpoint, restore, save_checkpoint
from ..utils.errors import StageFailed
from ..utils.workers import interrupted_training
from ..utils.stage_log import StageLog
from ..utils.backends import DEFAULT_MAX_RESTARTS, Backend, BackendSpec, check_backend, make_backend
from ..world_model.checkpoint import run_sim_config
from .actor_critic import ActorCritic, style_tensor
from .config import NETWORK_FIELDS, PolicyConfig
from .losses import discounted_return, grpo_loss, group_normalise, kl_estimator_k3
from .lineage import (check_ppo_lineage, check_same_network, ppo_identity, warn_other_settings,
                      world_model_identity)
from .ppo import CODE_VERSION, check_world_model, load_policy, policy_wm_architecture
from ..core.style import StyleSpace


@dataclass(frozen=True)
class RolloutTask:
    run_dir: str
    scenario: str
    seed: int  # scenario seed: identical initial state for the whole group
    style: float
    sample_seed: int  # action sampling
    max_steps: int
    policy_state: bytes  # the behaviour snapshot pi_old (torch.save of the actor-critic state dict)
    policy_cfg: dict
    d_feature: int
    sim: SimConfig


_PARTS: dict[str, tuple] = {}


def _init_worker() -> None:
    torch.set_num_threads(1)


@dataclass
class ClosedLoopRollout:
    """One closed-loop rollout of the sampling policy (GRPO's trajectory): per control step the policy input, the
    action and its log-probability under the sampling policy, and the style reward; the route's scores."""

    inputs: np.ndarray  # (T, d_feature) float32
    actions: np.ndarray  # (T, 2)
    logp: np.ndarray  # (T,) float32
    rewards: np.ndarray  # (T,) float32, the style reward of the rollout's style
    driving_score: float
    completion: float
    collided: bool
    steps: int


def run_rollout(task: RolloutTask) -> ClosedLoopRollout:
    """One closed-loop rollout of the sampling policy; per-step policy inputs, actions, log-probs and rewards."""
    from ..eval.bench import RouteSpec
    from ..eval.criteria import score_route
    from ..eval.runner import run_route
    from .agent import PolicyAgent, load_parts

    if task.run_dir not in _PARTS:
        _PARTS[task.run_dir] = load_parts(Path(task.run_dir))
    cfg = PolicyConfig.from_dict(task.policy_cfg)
    ac = ActorCritic(task.d_feature, cfg.hidden, cfg.layers, cfg.d_style)
    ac.load_state_dict(torch.load(io.BytesIO(task.policy_state), weights_only=True))
    agent = PolicyAgent(task.run_dir, ac=ac, cfg=cfg, sample=True, record=True, seed=task.sample_seed,
                        parts=_PARTS[task.run_dir], stage="grpo-rollout")
    agent.setup(task.style)
    weights = StyleSpace().weights(task.style)
    rewards: list[float] = []

    def on_step(info: dict) -> None:
        rt = info["reward_terms"]
        rewards.append(float(total_reward({k: rt[k] for k in RAW_NAMES}, weights)))

    route = RouteSpec(f"grpo/{task.scenario}/{task.seed}", task.scenario, task.seed)
    log = run_route(agent, route, task.sim, task.style, max_steps=task.max_steps, on_step=on_step)
    rec = score_route(log)
    tr = agent.trace
    return ClosedLoopRollout(inputs=np.stack(tr.inputs).astype(np.float32), actions=np.stack(tr.actions),
                             logp=np.asarray(tr.logp, np.float32), rewards=np.asarray(rewards, np.float32),
                             driving_score=float(rec.scores["score_composed"]), completion=float(rec.score_route),
                             collided=any(ev["type"] == "collision" for ev in log.events), steps=len(rewards))


class RolloutPool:
    """A group-shaped view of a backend: the K rollouts of every group as independent jobs, results regrouped."""

    def __init__(self, workers: int, max_restarts: int = DEFAULT_MAX_RESTARTS, backend: BackendSpec | str | None = None):
        self.backend: Backend = make_backend(backend, workers, initializer=_init_worker, max_restarts=max_restarts,
                                             what="rollout")

    @property
    def restarts(self) -> int:
        return self.backend.restarts

    def run_groups(self, groups: list[list[RolloutTask]]) -> list[list[ClosedLoopRollout]]:
        flat = self.backend.map(run_rollout, [t for g in groups for t in g])
        out, k = [], 0
        for g in groups:
            out.append(flat[k:k + len(g)])
            k += len(g)
        return out

    def close(self) -> None:
        self.backend.close()

    def stop(self) -> None:
        """Cancel the queued rollouts and end the workers now (Ctrl-C, an error)."""
        self.backend.stop()


def group_advantages(groups: list[list[ClosedLoopRollout]], gamma: float) -> tuple[list[np.ndarray], int]:
    """Per-trajectory normalised returns (one array (K,) per group) and the number of zero-variance groups. (The
    rollouts' arrays are copied into tensors: from Ray they arrive read-only.)"""
    out, zero = [], 0
    for g in groups:
        returns = torch.stack([discounted_return(torch.tensor(r.rewards), gamma) for r in g])
        adv, zv = group_normalise(returns)
        zero += int(zv)
        out.append(adv.numpy())
    return out, zero


def grpo_step(ac: ActorCritic, ref: ActorCritic, opt: torch.optim.Optimizer, groups: list[list[ClosedLoopRollout]],
              styles: list[float], cfg: PolicyConfig) -> dict:
    advs, zero = group_advantages(groups, cfg.ppo.gamma)
    space = StyleSpace()
    x, a, lp, ad, al = [], [], [], [], []
    for g, adv, s in zip(groups, advs, styles):
        _, an = style_tensor(space, s)
        for r, A in zip(g, adv):
            n = len(r.logp)
            x.append(torch.tensor(r.inputs)), a.append(torch.tensor(r.actions))
            lp.append(torch.tensor(r.logp)), ad.append(torch.full((n,), float(A)))
            al.append(an[None].expand(n, -1))
    x, a, lp, ad, al = (torch.cat(v) for v in (x, a, lp, ad, al))
    with torch.no_grad():
        ref_dist = ref.dist(ref.policy_feature(x, al))
    stats: dict[str, list[float]] = {}
    skipped = 0
    for _ in range(cfg.grpo.epochs):
        d = ac.dist(ac.policy_feature(x, al))
        logp = d.log_prob(a)
        kl = d.kl(ref_dist) if cfg.grpo.kl_estimator == "analytic" else kl_estimator_k3(logp, ref_dist.log_prob(a))
        loss, st = grpo_loss(logp, lp, ad, kl, cfg.grpo.clip_eps, cfg.grpo.beta_kl)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gn = torch.nn.utils.clip_grad_norm_([p for grp in opt.param_groups for p in grp["params"]], cfg.ppo.grad_clip)
        if not torch.isfinite(gn):  # a non-finite loss or gradient is never applied (as in PPO's update)
            opt.zero_grad(set_to_none=True)
            skipped += 1
            continue
        opt.step()
        for k, v in (("loss", loss.item()), *st.items()):
            stats.setdefault(k, []).append(float(v))
    if not stats:
        raise StageFailed(f"GRPO update: every one of its {cfg.grpo.epochs} epochs had a non-finite loss or gradient "
                          "(the rollouts' rewards, grpo.lr?); no step taken, the last checkpoint is intact")
    if skipped:
        warnings.warn(f"GRPO update: {skipped} epoch(s) with a non-finite gradient skipped", RuntimeWarning,
                      stacklevel=2)
    flat = [r for g in groups for r in g]
    out = {k: float(np.mean(v)) for k, v in stats.items()}
    out.update(skipped_epochs=skipped, zero_var_groups=zero, groups=len(groups), rollouts=len(flat), steps=int(x.shape[0]),
               mean_return=float(np.mean([r.rewards.sum() for r in flat])),
               driving_score=float(np.mean([r.driving_score for r in flat])),
               completion=float(np.mean([r.completion for r in flat])),
               collision_rate=float(np.mean([r.collided for r in flat])))
    return out


def sample_groups(cfg: PolicyConfig, update: int, run_dir: Path, snapshot: bytes, d_feature: int,
                  sim: SimConfig) -> tuple[list[list[RolloutTask]], list[float]]:
    rng = np.random.default_rng([cfg.seed, update, 11])
    groups, styles = [], []
    for g in range(cfg.grpo.groups_per_update):
        scenario = SCENARIO_NAMES[int(rng.integers(len(SCENARIO_NAMES)))]
        seed = int(rng.integers(0, 1_000_000))  # training seeds only (crispdrive.sim.seeds)
        s = float(rng.uniform(0.0, 1.0))
        groups.append([RolloutTask(str(run_dir), scenario, seed, s, int(rng.integers(2**31 - 1)), cfg.grpo.max_steps,
                                   snapshot, cfg.to_dict(), d_feature, sim)
                       for _ in range(cfg.grpo.group_size)])
        styles.append(s)
    return groups, styles


def finetune(run_dir: str | Path, cfg: PolicyConfig, resume: bool = True, progress: bool = True,
             sim: SimConfig | None = None, stop_after: int | None = None, crash_marker: str | None = None,
             backend: BackendSpec | str | None = None) -> dict:
    """GRPO from the PPO policy of RUN; writes RUN/grpo. The fields that define the policy's network and its input
    (`NETWORK_FIELDS`) are taken from the PPO policy, whatever `cfg` says: GRPO fine-tunes that network. The
    rollouts run on `backend` (default local); `crash_marker` (tests) kills the worker of the first rollout."""
    from ..world_model.checkpoint import check_world_model_styles, load_world_model_config

    backend = check_backend(backend)
    if crash_marker is not None:
        backend = replace(backend, crash_marker=crash_marker)
    run_dir = Path(run_dir)
    check_world_model_styles(run_dir / "world_model")
    ref, ppo_cfg, ppo_meta = load_policy(run_dir, "ppo")
    cfg = cfg.override(**{k: getattr(ppo_cfg, k) for k in NETWORK_FIELDS})
    wm_cfg = load_world_model_config(run_dir / "world_model")
    for p in ref.parameters():
        p.requires_grad_(False)
    ac = copy.deepcopy(ref)
    for p in ac.parameters():
        p.requires_grad_(True)
    for p in ac.critic.parameters():  # the PPO critic stays fixed
        p.requires_grad_(False)
    params = list(ac.actor.parameters()) + list(ac.style.parameters())
    opt = torch.optim.Adam(params, lr=cfg.grpo.lr, eps=1e-5)
    out_dir = run_dir / "grpo"
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt = out_dir / "ckpt"
    start = 0
    # A corrupt newest checkpoint is skipped for the newest intact older one (crispdrive.utils.checkpoint).
    found = find_checkpoint(ckpt, CODE_VERSION, resume=True) if resume else None
    if found is not None:
        what = f"the GRPO checkpoint {found.stem}"
        check_world_model(found.meta, wm_cfg, what)
        check_ppo_lineage(found.meta, run_dir, what)
        check_same_network(found.meta.get("config", {}), cfg, what)
        if found.meta.get("config"):
            warn_other_settings(found.meta["config"], cfg, what)
        start = restore(found, ac, {"opt": opt})
    (out_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=1))
    sim = sim or run_sim_config(run_dir)  # the cameras the world model reads (its recorded rig)
    d_feature = int(ppo_meta["d_feature"])
    meta = {"config": cfg.to_dict(), "stage": "grpo", "d_feature": d_feature, "ppo_step": ppo_meta["step"],
            "ppo": ppo_identity(run_dir), "world_model": world_model_identity(run_dir),
            "wm_architecture": policy_wm_architecture(ppo_meta)}
    pool = RolloutPool(cfg.workers, backend=backend)
    slog = StageLog(out_dir / "tb", "grpo", cfg.grpo.updates, start, "GRPO (closed loop)", "update", progress)
    history, t0, step, n_rollouts = [], time.time(), start, 0
    try:
        while step < cfg.grpo.updates:
            torch.manual_seed(cfg.seed * 7_919 + step)
            buf = io.BytesIO()
            torch.save(ac.state_dict(), buf)
            groups, styles = sample_groups(cfg, step, run_dir, buf.getvalue(), d_feature, sim)
            results = pool.run_groups(groups)
            stats = grpo_step(ac, ref, opt, results, styles, cfg)
            stats["restarts"] = pool.restarts
            n_rollouts += stats["rollouts"]
            step += 1
            history.append(stats)
            slog.log(stats, step, DS=f"{stats['driving_score']:.1f}", ret=f"{stats['mean_return']:.1f}")
            if step % max(1, cfg.checkpoint_every // 10) == 0 or step == cfg.grpo.updates:
                save_checkpoint(ckpt, ac, {"opt": opt}, step, meta, CODE_VERSION)
            if stop_after is not None and step - start >= stop_after:
                break
    except KeyboardInterrupt as e:  # Ctrl-C: the rollouts in flight are dropped, the checkpoints on disk kept
        pool.stop()
        raise interrupted_training("GRPO", step, cfg.grpo.updates, ckpt) from e
    except BaseException:
        pool.stop()
        raise
    finally:
        pool.close()
        slog.close()
    elapsed = time.time() - t0
    metrics = {"updates": step, "new_updates": len(history), "seconds": elapsed,
               "rollouts_per_s": n_rollouts / elapsed if elapsed > 0 and n_rollouts else None,
               "restarts": pool.restarts, "zero_var_groups": int(sum(h["zero_var_groups"] for h in history)),
               "first": history[0] if history else None, "last": history[-1] if history else None}
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return metrics
