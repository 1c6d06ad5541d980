"""Stage 2a: PPO on imagined rollouts of the frozen world model (paper Sec. III-B-2).

Each update: `batch` imagined episodes of `horizon` steps, each with its own style s ~ U[0, 1] held fixed; GAE over
the predicted rewards and continuations; `epochs` passes of clipped-surrogate minibatch updates of the actor, critic
and style encoder together. Table 6 variants: "ppo"; "ppo_longer" (longer_factor times the updates);
"trajectory_return" (every step's advantage is its imagined trajectory's discounted return, normalised over the
batch — trajectory-level returns without GRPO's per-group normalisation).

Any world model with the policy interface runs here (the two-branch `WorldModel`, or the single-branch
`SingleBranchWorldModel` of "Base WM + PPO", whose policy reads [h; z]); a policy checkpoint records the architecture
of the world model it was trained on (`wm_architecture`; absent in older checkpoints: two_branch) and is refused by a
world model of the other one. It also records the world-model checkpoint it was trained on, and is refused once the
run's world model has been trained since (crispdrive.policy.lineage).

Run directory: RUN/policy/{config.json, ckpt/, tb/, metrics.json}. Exact resume as in the world-model stage: the
randomness of update k is a function of (seed, k) only.
"""

from __future__ import annotations

import hashlib
import json
import time
import warnings
from pathlib import Path
from typing import NamedTuple

import torch

from ..utils.checkpoint import find_checkpoint, restore, save_checkpoint
from ..utils.errors import StageFailed
from ..utils.distributed import Dist, batch_shard, current
from ..utils.stage_log import StageLog
from ..utils.workers import interrupted_training
from ..world_model.config import WorldModelConfig
from ..world_model.interface import PolicyWorldModel
from ..world_model.checkpoint import (check_world_model_styles, encode_extra_episodes, load_world_model,
                                      load_world_model_config, policy_latents)
from .actor_critic import ActorCritic, style_tensor
from .config import PolicyConfig
from .imagination import Rollout, StartStates, imagine_batch, select_input
from .inputs import D_MEAS
from .lineage import (check_ppo_lineage, check_same_network, check_world_model_lineage, warn_other_settings,
                      world_model_identity)
from .losses import (clip_expert_labels, continuation_weights, expert_action_nll, gae, normalise_advantages,
                     ppo_policy_loss, value_loss)
from ..core.style import END_STYLE_BINS, StyleSpace

CODE_VERSION = "crispdrive-policy-1"


def build_actor_critic(model: PolicyWorldModel, cfg: PolicyConfig) -> ActorCritic:
    """An actor-critic whose input is the world model's `policy_input(features, cfg.policy_input)`, followed by the
    observed measurements m_t when `cfg.obs_measurements` (crispdrive.policy.inputs)."""
    d_in = model.policy_input_dim(cfg.policy_input) + (D_MEAS if cfg.obs_measurements else 0)
    return ActorCritic(d_in, cfg.hidden, cfg.layers, cfg.d_style)


def policy_wm_architecture(meta: dict) -> str:
    """The world-model architecture a policy checkpoint was trained on (two_branch before the field existed)."""
    return str(meta.get("wm_architecture", "two_branch"))


def check_world_model(meta: dict, wm_cfg: WorldModelConfig, what: str) -> None:
    """Refuse a policy checkpoint (`meta`, described by `what`) trained on a world model of another architecture."""
    trained = policy_wm_architecture(meta)
    if trained != wm_cfg.architecture:
        raise ValueError(f"{what} was trained on a world model with architecture={trained!r}; the run's world model "
                         f"has architecture={wm_cfg.architecture!r} (train the policy again in a new run directory)")


def advantages(ro: Rollout, cfg: PolicyConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(advantages (tau, B), value targets (tau, B)) for the chosen variant."""
    adv, ret = gae(ro.rewards, ro.values[:-1], ro.values[-1], ro.continues, cfg.ppo.gamma, cfg.ppo.lam)
    if cfg.ppo.variant == "trajectory_return":
        disc = torch.cumprod(torch.cat([torch.ones_like(ro.continues[:1]), cfg.ppo.gamma * ro.continues[:-1]]), 0)
        g = (disc * ro.rewards).sum(0)  # (B,) discounted imagined return of each trajectory
        adv = normalise_advantages(g)[None].expand_as(ro.rewards)
    return adv, ret


def return_scale(returns: torch.Tensor) -> torch.Tensor:
    """DreamerV3's return normaliser: max(1, P95 - P5) of the lambda-returns of the batch."""
    q = torch.quantile(returns.detach().float(), torch.tensor([0.05, 0.95], device=returns.device))
    return torch.clamp(q[1] - q[0], min=1.0)


class ExpertBatch(NamedTuple):
    """Observed dataset steps for the (optional, not in the paper) expert-action term: the policy inputs (N, d), the
    expert's actions (N, 2), the normalised style alpha of each (N, 5)."""

    features: torch.Tensor
    actions: torch.Tensor
    alpha: torch.Tensor


class FlatRollout(NamedTuple):
    """An imagined batch flattened over (tau, B) into the tau * B samples PPO's minibatches draw from."""

    x: torch.Tensor  # policy inputs (n, d)
    a: torch.Tensor  # actions (n, 2)
    logp: torch.Tensor  # log-probabilities under the rollout policy (n,)
    adv: torch.Tensor  # advantages (n,), normalised as cfg says
    ret: torch.Tensor  # value targets (n,)
    v_old: torch.Tensor  # the critic's values during the rollout (n,)
    alpha: torch.Tensor  # normalised style alpha (n, 5)
    w: torch.Tensor  # the predicted chance each step is reached (n,); 1 everywhere when weight_by_continuation is off


def flatten_rollout(ro: Rollout, cfg: PolicyConfig) -> FlatRollout:
    """The advantages and value targets of `ro` (`advantages`), normalised per cfg.ppo.adv_norm, and the batch
    flattened."""
    adv, ret = advantages(ro, cfg)
    tau, b = ro.actions.shape[:2]
    flat = FlatRollout(
        x=ro.inputs[:-1].reshape(tau * b, -1), a=ro.actions.reshape(tau * b, -1), logp=ro.logp.reshape(-1),
        adv=adv.reshape(-1), ret=ret.reshape(-1), v_old=ro.values[:-1].reshape(-1),
        alpha=ro.alpha_norm[None].expand(tau, -1, -1).reshape(tau * b, -1),
        w=(continuation_weights(ro.continues) if cfg.ppo.weight_by_continuation
           else torch.ones_like(ro.continues)).reshape(-1))
    if cfg.ppo.variant != "trajectory_return":
        flat = flat._replace(adv=normalise_advantages(flat.adv) if cfg.ppo.adv_norm == "batch"
                             else flat.adv / return_scale(flat.ret))
    return flat


class MinibatchObjective(torch.nn.Module):
    """PPO's loss on one minibatch of imagined steps — clipped surrogate, critic, entropy, and the (optional, not in
    the paper) expert-action term on a minibatch of expert steps — as a module, so DistributedDataParallel (which
    hooks a module's forward) can wrap the actor-critic under torchrun. Returns (loss, named 0-d statistics).

    Every term is a plain mean over the rows given, so with equal rows per rank DDP's average of the ranks' gradients
    is the gradient of the whole minibatch's loss."""

    def __init__(self, ac: ActorCritic, cfg: PolicyConfig):
        super().__init__()
        self.ac, self.cfg = ac, cfg

    def forward(self, flat: FlatRollout, bc: ExpertBatch | None = None, bc_weight: float = 0.0):
        ac, cfg = self.ac, self.cfg
        h = ac.policy_feature(flat.x, flat.alpha)
        d = ac.dist(h)
        w = flat.w if cfg.ppo.weight_by_continuation else None
        pl, st = ppo_policy_loss(d.log_prob(flat.a), flat.logp, flat.adv, cfg.ppo.clip_eps, w, as_tensors=True)
        vl = (value_loss(ac.value(h), flat.ret, flat.v_old, cfg.ppo.value_clip, w) if cfg.ppo.value_clip > 0
              else value_loss(ac.value(h), flat.ret, weights=w))
        ent = d.entropy().mean() if w is None else (d.entropy() * w).mean()
        loss = pl + cfg.ppo.value_coef * vl - cfg.ppo.entropy_coef * ent
        stats = {"policy_loss": pl, "value_loss": vl, "entropy": ent, **st}
        if bc is not None:
            nll = expert_action_nll(ac.dist(ac.policy_feature(bc.features, bc.alpha)).log_prob_dims(bc.actions),
                                    cfg.bc.dims)
            loss = loss + bc_weight * nll
            stats["bc_nll"] = nll
        return loss, stats


def ppo_update(ac: ActorCritic, opt: torch.optim.Optimizer, ro: Rollout, cfg: PolicyConfig,
               generator: torch.Generator, bc: ExpertBatch | None = None,
               bc_weight: float = 0.0, dist: Dist = Dist(), net: torch.nn.Module | None = None) -> dict[str, float]:
    """One PPO update on an imagined batch. `bc` (observed steps and the expert's actions) adds the (optional, not in
    the paper) expert-action term -bc_weight * log pi(a_expert | h).

    Under torchrun (`dist`, with `net` the DistributedDataParallel-wrapped `MinibatchObjective` of `ac`) every rank
    holds the whole batch `ro` and `bc` and draws the same minibatches; each computes its equal share of every
    minibatch's rows, DDP averages the gradients, and the ranks take the same step — one process's update."""
    net = MinibatchObjective(ac, cfg) if net is None else net
    flat = flatten_rollout(ro, cfg)
    tau, b = ro.actions.shape[:2]
    n = tau * b
    mb = n // cfg.ppo.minibatches
    part = dist.shard(mb, "the PPO minibatch horizon * batch / minibatches")  # this rank's rows of each minibatch
    use_bc = bc is not None and bc_weight > 0
    skipped = 0
    # the statistics stay on the device (0-d tensors) and reach the host once per update, not per minibatch
    stats: dict[str, list[torch.Tensor]] = {}
    for _ in range(cfg.ppo.epochs):
        perm = torch.randperm(n, generator=generator)
        for i in range(cfg.ppo.minibatches):
            j = perm[i * mb:(i + 1) * mb][part]
            expert = None
            if use_bc:
                k = torch.randint(bc.features.shape[0], (mb,), generator=generator)[part]
                expert = ExpertBatch(*(t[k] for t in bc))
            loss, st = net(FlatRollout(*(t[j] for t in flat)), expert, bc_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gn = torch.nn.utils.clip_grad_norm_(ac.parameters(), cfg.ppo.grad_clip)
            # NaN/Inf guard: a minibatch whose gradient is not finite (a NaN loss makes it so; DDP has averaged it, so
            # every rank decides alike) is skipped — never applied — and counted; its statistics are left out
            if not bool(torch.isfinite(gn)):
                skipped += 1
                continue
            opt.step()
            for k, v in (*st.items(), ("grad_norm", gn)):
                stats.setdefault(k, []).append(v.detach().float())
    if not stats:
        n_mb = cfg.ppo.epochs * cfg.ppo.minibatches
        raise StageFailed(f"PPO update: every one of its {n_mb} minibatches had a non-finite "
                          "gradient (lr, the world model's rewards?); no step taken, the last checkpoint is intact")
    if skipped:
        warnings.warn(f"PPO update: {skipped} minibatch(es) with a non-finite gradient skipped", RuntimeWarning,
                      stacklevel=2)
    means = {k: torch.stack(v).mean() for k, v in stats.items()}
    if dist.enabled:  # each rank's statistics are of its share of the rows: their mean over the ranks is the batch's
        names = list(means)
        joined = dist.all_reduce_sum(torch.stack([means[k] for k in names])) / dist.world_size
        means = dict(zip(names, joined))
    dev = ro.rewards.device
    means["imagined_reward"] = ro.rewards.mean()
    for name, (lo, hi) in END_STYLE_BINS.items():
        sel = ((ro.style >= lo) & (ro.style <= hi)).to(dev)
        count = sel.sum().clamp(min=1)  # an empty group is dropped below (its count read back with the rest)
        means[f"imagined_reward_{name}"] = (ro.rewards * sel).sum() / (count * ro.rewards.shape[0])
        means[f"throttle_{name}"] = (ro.actions[..., 1] * sel).sum() / (count * ro.actions.shape[0])
        means[f"_n_{name}"] = sel.sum().float()
    means["continue"] = ro.continues.mean()
    means["skipped_minibatches"] = torch.tensor(float(skipped), device=dev)
    means["steer_abs"] = ro.actions[..., 0].abs().mean()
    names = list(means)
    values = dict(zip(names, torch.stack([means[k].float() for k in names]).tolist()))  # one host transfer
    out = {}
    for k, v in values.items():
        group = next((g for g in END_STYLE_BINS if k.endswith(g) and not k.startswith("_")), None)
        if k.startswith("_n_") or (group is not None and values[f"_n_{group}"] == 0):
            continue
        out[k] = v
    return out


EXTRA_LATENTS = "extra-latents"  # RUN/policy/extra-latents/NAME-HASH: cfg.extra_data encoded with the world model's VAE


def extra_latents(run_dir: str | Path, data_dirs: tuple[str, ...], progress: bool = False) -> list[Path]:
    """The latent caches of the datasets `data_dirs` (PolicyConfig.extra_data) under RUN/policy/extra-latents, one per
    dataset (named by its directory and a hash of its resolved path), built on first use with the VAE the world model
    of RUN observes through (world_model.checkpoint.encode_extra_episodes; bad data refused there by name)."""
    run_dir = Path(run_dir)
    out = []
    for d in data_dirs:
        src = Path(d).expanduser().resolve()
        tag = hashlib.sha1(str(src).encode()).hexdigest()[:8]
        out.append(encode_extra_episodes(run_dir / "world_model", src,
                                         run_dir / "policy" / EXTRA_LATENTS / f"{src.name}-{tag}", progress=progress))
    return out


def train_policy(run_dir: str | Path, cfg: PolicyConfig, device: torch.device, resume: bool = True,
                 progress: bool = True, stop_after: int | None = None) -> dict:
    """PPO in imagination on the world model of RUN; writes RUN/policy.

    Under torchrun (crispdrive.utils.distributed, the process group joined by the caller) every rank runs this with
    the same arguments: each imagines its share of the global batch `cfg.ppo.batch` (every random draw made for the
    whole batch, this rank's rows kept), the ranks' rollouts are joined, and the update runs under
    DistributedDataParallel with each rank computing its share of every minibatch (`ppo_update`) — the same update
    as one process. Rank 0 alone writes config.json, checkpoints, TensorBoard and metrics.json."""
    run_dir = Path(run_dir)
    dist = current()
    rows = dist.shard(cfg.ppo.batch, "batch")  # this rank's imagined rollouts of every update
    dist.shard(cfg.ppo.horizon * cfg.ppo.batch // cfg.ppo.minibatches,
               "the PPO minibatch horizon * batch / minibatches")
    wm_dir = run_dir / "world_model"
    check_world_model_styles(wm_dir)
    model = load_world_model(wm_dir, device="cpu").eval()
    for p in model.parameters():
        p.requires_grad_(False)
    # the latent cache the world model trained on; a pixel-path one's dataset encoded with its fine-tuned VAE (by
    # rank 0, while the others wait)
    if dist.is_main:
        latents = policy_latents(wm_dir, progress=progress)
    dist.barrier()
    if not dist.is_main:
        latents = policy_latents(wm_dir)
    out_dir = run_dir / "policy"
    out_dir.mkdir(parents=True, exist_ok=True)
    # extra datasets (cfg.extra_data: e.g. DAgger's on-policy episodes) encoded with the world model's VAE by rank 0,
    # before anything else is written (a bad one is refused by name here)
    if dist.is_main:
        extra = extra_latents(run_dir, cfg.extra_data, progress)
    dist.barrier()
    if not dist.is_main:
        extra = extra_latents(run_dir, cfg.extra_data, False)
    torch.manual_seed(cfg.seed)
    ac = build_actor_critic(model, cfg).to(device)
    opt = torch.optim.Adam(ac.parameters(), lr=cfg.ppo.lr, eps=1e-5)
    ckpt = out_dir / "ckpt"
    start = 0
    # A corrupt newest checkpoint is skipped for the newest intact older one (crispdrive.utils.checkpoint); every
    # rank reads the same one
    found = find_checkpoint(ckpt, CODE_VERSION, resume=True) if resume else None
    if found is not None:
        what = f"the PPO checkpoint {found.stem}"
        check_world_model(found.meta, model.cfg, what)
        check_world_model_lineage(found.meta, run_dir, what)
        check_same_network(found.meta.get("config", {}), cfg, what)
        if found.meta.get("config"):
            warn_other_settings(found.meta["config"], cfg, what)
        start = restore(found, ac, {"opt": opt})
    dist.barrier()  # every rank has read the checkpoint before rank 0 may write the next one
    if dist.is_main:
        (out_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=1))
    starts = StartStates.build(model, [latents, *extra], cfg.context, progress=progress,
                               recurrence=cfg.ppo.start_states,
                               routes=cfg.kinematic_ego).to(device)
    model.to(device)
    ac.to(device)
    net = MinibatchObjective(ac, cfg)
    if dist.enabled:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None)
    space = StyleSpace()
    total = cfg.ppo_updates
    slog = StageLog(out_dir / "tb", "ppo", total, start, "PPO (imagination)", "update", progress) if dist.is_main \
        else None
    meta = {"config": cfg.to_dict(), "stage": "ppo", "world_model": world_model_identity(run_dir),
            "d_feature": ac.d_feature,
            "wm_architecture": model.cfg.architecture}
    history, t0, step = [], time.time(), start
    bc_pool = (starts.expert_steps(cfg.bc.min_speed, cfg.bc.keep_starts).cpu()
               if cfg.bc.coef > 0 or cfg.bc.final > 0 else None)
    # turning steps and the steps where the expert changes its action drawn more often (docs/design.md)
    bc_probs = None if bc_pool is None else starts.imitation_weights(bc_pool, cfg.bc.turn_weight,
                                                                     cfg.bc.keyframe_weight)
    if bc_pool is not None and len(bc_pool) == 0:
        raise ValueError(f"bc.min_speed={cfg.bc.min_speed}: no dataset step is that fast; lower it")
    try:
        while step < total:
            gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
            torch.manual_seed(cfg.seed * 7_919 + step)
            with batch_shard(cfg.ppo.batch, rows):
                ro = imagine_batch(model, ac, starts, space, cfg.ppo.batch, cfg.ppo.horizon, cfg.policy_input, gen,
                                   cfg.obs_measurements, rows=rows, lead_penalty=cfg.ppo.lead_penalty,
                                   lead_margin=cfg.ppo.lead_margin, lead_gap=cfg.ppo.lead_gap,
                                   measurements=cfg.ppo.measurements,
                                   route_penalty=cfg.ppo.route_penalty).gather(dist)
            bc, w = None, cfg.bc.coef + (cfg.bc.final - cfg.bc.coef) * step / total
            if w > 0:
                pool = bc_pool if bc_pool is not None else starts.valid
                if bc_probs is not None:
                    idx = pool[torch.multinomial(bc_probs, cfg.ppo.batch, replacement=True, generator=gen)]
                else:
                    idx = pool[torch.randint(len(pool), (cfg.ppo.batch,), generator=gen)]
                # each rank encodes its rows of the expert steps; every rank holds them all
                feats = dist.all_gather_cat(starts.decision_features(model, idx[rows].to(device), cfg.policy_input,
                                                                     cfg.obs_measurements))
                s_bc = starts.imitation_styles(idx, torch.rand(cfg.ppo.batch, generator=gen), cfg.bc.style)
                _, an = style_tensor(space, s_bc.cpu())
                bc = ExpertBatch(feats, clip_expert_labels(starts.actions[idx.to(device)], cfg.bc.label_clip),
                                 an.to(device))
            stats = ppo_update(ac, opt, ro, cfg, gen, bc, w, dist=dist, net=net)
            step += 1
            history.append(stats)
            if slog is not None:
                slog.log(stats, step, reward=f"{stats['imagined_reward']:.3f}", ent=f"{stats['entropy']:.2f}")
            if (step % cfg.checkpoint_every == 0 or step == total) and dist.is_main:
                save_checkpoint(ckpt, ac, {"opt": opt}, step, meta, CODE_VERSION)
            if stop_after is not None and step - start >= stop_after:
                break
    except KeyboardInterrupt as e:  # Ctrl-C: the update in flight is dropped, the checkpoints on disk kept
        raise interrupted_training("PPO", step, total, ckpt) from e
    finally:
        if slog is not None:
            slog.close()
    dist.barrier()  # the final checkpoint is on disk before any rank returns
    elapsed = time.time() - t0
    n = len(history)
    metrics = {"updates": step, "new_updates": n, "seconds": elapsed, "world_size": dist.world_size,
               "imagined_steps_per_s": n * cfg.ppo.batch * cfg.ppo.horizon / elapsed if n and elapsed > 0 else None,
               "start_states": len(starts), "first": history[0] if history else None,
               "last": history[-1] if history else None}
    if dist.is_main:
        (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return metrics


def load_policy(run_dir: str | Path, stage: str = "newest") -> tuple[ActorCritic, PolicyConfig, dict]:
    """The newest policy of RUN: the GRPO one when there is one (stage="newest"), else PPO; or stage="ppo"/"grpo".
    A policy whose world model (or, for GRPO, whose PPO initialisation) has been trained since is refused, and so is
    a corrupt newest checkpoint (by name, with the older intact step if any; never silently an older one)."""
    run_dir = Path(run_dir)
    order = {"newest": ["grpo", "policy"], "grpo": ["grpo"], "ppo": ["policy"]}
    if stage not in order:
        raise ValueError(f"stage={stage!r}; use newest, ppo or grpo")
    for sub in order[stage]:
        found = find_checkpoint(run_dir / sub / "ckpt", CODE_VERSION, resume=False)
        if found is None:
            continue
        meta = found.meta
        what = f"the {'GRPO' if sub == 'grpo' else 'PPO'} policy {found.stem}"
        cfg = PolicyConfig.from_dict(meta["config"], what)
        if (run_dir / "world_model" / "ckpt" / "latest.json").exists():
            check_world_model(meta, load_world_model_config(run_dir / "world_model"), what)
        check_world_model_lineage(meta, run_dir, what)
        if sub == "grpo":
            check_ppo_lineage(meta, run_dir, what)
        ac = ActorCritic(int(meta["d_feature"]), cfg.hidden, cfg.layers, cfg.d_style)
        restore(found, ac)
        return ac.eval(), cfg, meta
    raise ValueError(f"{run_dir}: no policy checkpoint (run crispdrive train-policy --run {run_dir} first)")


__all__ = ["CODE_VERSION", "build_actor_critic", "check_world_model", "policy_wm_architecture", "advantages",
           "ppo_update", "train_policy", "load_policy", "select_input"]
