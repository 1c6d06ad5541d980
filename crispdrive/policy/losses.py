"""Pure loss and advantage functions for the actor-critic (PPO) and the group-relative fine-tuning stage (GRPO).

All tensors are time-major (T, B) unless said otherwise. Every function validates its inputs at the boundary and raises
ValueError naming the offending argument. Nothing here holds state.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .config import BC_DIMS


def _shape(x: Tensor) -> tuple[int, ...]:
    return tuple(x.shape)


def _check_tensor(fn: str, name: str, x: object) -> Tensor:
    if not isinstance(x, Tensor):
        raise ValueError(f"{fn}: {name} must be a torch.Tensor, got {type(x).__name__}")
    return x


def _check_same(fn: str, ref_name: str, ref: Tensor, **others: Tensor) -> None:
    for name, x in others.items():
        _check_tensor(fn, name, x)
        if x.shape != ref.shape:
            raise ValueError(f"{fn}: {ref_name} has shape {_shape(ref)} but {name} has shape {_shape(x)}")


def _check_scalar(fn: str, name: str, v: float, lo: float, hi: float, lo_open: bool = False) -> None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        f = math.nan
    ok = math.isfinite(f) and (f > lo if lo_open else f >= lo) and f <= hi
    if not ok:
        bracket = "(" if lo_open else "["
        raise ValueError(f"{fn}: {name}={v!r} must be a finite number in {bracket}{lo}, {hi}]")


def gae(
    rewards: Tensor, values: Tensor, bootstrap: Tensor, continues: Tensor, gamma: float, lam: float
) -> tuple[Tensor, Tensor]:
    """Generalised advantage estimation, computed backwards in time.

    With V_T = bootstrap and c_t = continues[t] (probability the episode continues after step t):

        delta_t = r_t + gamma c_t V_{t+1} - V_t
        A_t     = delta_t + gamma lam c_t A_{t+1},   A_T = 0
        R_t     = A_t + V_t

    Args: rewards, values, continues (T, B); bootstrap (B,). Returns (advantages, returns), both (T, B), detached
    (they are targets, not differentiable quantities).
    """
    fn = "gae"
    _check_tensor(fn, "rewards", rewards)
    if rewards.ndim != 2:
        raise ValueError(f"{fn}: rewards must have shape (T,B), got {_shape(rewards)}")
    T, B = rewards.shape
    _check_tensor(fn, "values", values)
    _check_tensor(fn, "continues", continues)
    _check_tensor(fn, "bootstrap", bootstrap)
    for name, x in (("values", values), ("continues", continues)):
        if x.shape != rewards.shape:
            raise ValueError(f"{fn}: rewards (T,B)=({T},{B}) but {name} has shape {_shape(x)}")
    if bootstrap.shape != (B,):
        raise ValueError(f"{fn}: rewards (T,B)=({T},{B}) but bootstrap has shape {_shape(bootstrap)}, expected ({B},)")
    if torch.any((continues < 0) | (continues > 1)) or not torch.all(torch.isfinite(continues)):
        raise ValueError(f"{fn}: continues must lie in [0, 1]")
    _check_scalar(fn, "gamma", gamma, 0.0, 1.0)
    _check_scalar(fn, "lam", lam, 0.0, 1.0)

    with torch.no_grad():
        r, v, c = rewards.detach(), values.detach(), continues.detach().to(rewards.dtype)
        next_v = torch.cat([v[1:], bootstrap.detach().to(v.dtype)[None]], dim=0)
        deltas = r + gamma * c * next_v - v
        adv = torch.zeros_like(r)
        running = torch.zeros_like(r[0])
        for t in range(T - 1, -1, -1):
            running = deltas[t] + gamma * lam * c[t] * running
            adv[t] = running
        return adv, adv + v


def _ratio_surrogate(
    fn: str, logp_new: Tensor, logp_old: Tensor, adv: Tensor, clip_eps: float
) -> tuple[Tensor, Tensor]:
    """Per-element clipped surrogate min(r A, clip(r, 1-eps, 1+eps) A) and the ratio r = exp(logp_new - logp_old)."""
    _check_tensor(fn, "logp_new", logp_new)
    _check_same(fn, "logp_new", logp_new, logp_old=logp_old, adv=adv)
    if logp_new.numel() == 0:
        raise ValueError(f"{fn}: logp_new is empty")
    _check_scalar(fn, "clip_eps", clip_eps, 0.0, 1.0, lo_open=True)
    ratio = torch.exp(logp_new - logp_old.detach())
    adv = adv.detach()
    surr = torch.minimum(ratio * adv, ratio.clamp(1.0 - clip_eps, 1.0 + clip_eps) * adv)
    return surr, ratio


def _ratio_stats(ratio: Tensor, clip_eps: float, as_tensors: bool = False) -> dict[str, float] | dict[str, Tensor]:
    """Clip fraction and approximate KL of the ratios: floats, or 0-d tensors on the ratio's device with
    `as_tensors` (no host sync: a trainer reads them back once per update)."""
    with torch.no_grad():
        log_r = torch.log(ratio)
        out = {
            "clip_frac": ((ratio - 1.0).abs() > clip_eps).float().mean(),
            # k3 estimate of KL(old || new) from samples of old: (r - 1) - log r >= 0.
            "approx_kl": ((ratio - 1.0) - log_r).mean(),
        }
        return out if as_tensors else {k: float(v) for k, v in out.items()}


def continuation_weights(continues: Tensor) -> Tensor:
    """Weights (T, B) of the imagined steps 0..T-1: the predicted probability that step t is reached,
    w_0 = 1, w_t = prod_{i<t} c_i, with c_i = continues[i] the probability the episode continues after step i —
    so a step after a predicted collision counts for (almost) nothing (DreamerV3 weights its losses the same way)."""
    fn = "continuation_weights"
    _check_tensor(fn, "continues", continues)
    if continues.dim() != 2:
        raise ValueError(f"{fn}: continues must be (T, B), got {_shape(continues)}")
    c = continues.detach()
    return torch.cumprod(torch.cat([torch.ones_like(c[:1]), c[:-1]]), 0)


def _weighted_mean(x: Tensor, weights: Tensor | None) -> Tensor:
    return x.mean() if weights is None else (x * weights.detach()).mean()


def ppo_policy_loss(
    logp_new: Tensor, logp_old: Tensor, adv: Tensor, clip_eps: float, weights: Tensor | None = None,
    as_tensors: bool = False,
) -> tuple[Tensor, dict[str, float]]:
    """PPO clipped surrogate loss.

        r = exp(logp_new - logp_old)
        L = -mean( w min(r A, clip(r, 1 - eps, 1 + eps) A) )

    logp_old, adv and the per-element weights w (default 1; `continuation_weights`) are treated as constants.
    Inputs share any shape. stats: 'clip_frac' (fraction with |r - 1| > eps) and 'approx_kl' (mean of
    (r - 1) - log r, an estimate of KL(old || new)).
    """
    surr, ratio = _ratio_surrogate("ppo_policy_loss", logp_new, logp_old, adv, clip_eps)
    if weights is not None:
        _check_same("ppo_policy_loss", "logp_new", logp_new, weights=weights)
    return -_weighted_mean(surr, weights), _ratio_stats(ratio, clip_eps, as_tensors)


def value_loss(
    v_pred: Tensor, v_target: Tensor, v_old: Tensor | None = None, clip_eps: float | None = None,
    weights: Tensor | None = None
) -> Tensor:
    """Critic regression loss, L = 0.5 mean w (v_pred - v_target)^2 (w: per-element weights, default 1).

    With v_old and clip_eps (PPO value clipping): v_clip = v_old + clip(v_pred - v_old, -eps, eps) and
    L = 0.5 mean w max((v_pred - v_target)^2, (v_clip - v_target)^2). v_target and v_old are treated as constants.
    """
    fn = "value_loss"
    _check_tensor(fn, "v_pred", v_pred)
    _check_same(fn, "v_pred", v_pred, v_target=v_target)
    if v_pred.numel() == 0:
        raise ValueError(f"{fn}: v_pred is empty")
    target = v_target.detach()
    err = (v_pred - target).pow(2)
    if weights is not None:
        _check_same(fn, "v_pred", v_pred, weights=weights)
    if v_old is None and clip_eps is None:
        return 0.5 * _weighted_mean(err, weights)
    if v_old is None or clip_eps is None:
        raise ValueError(f"{fn}: v_old and clip_eps must be given together (got v_old={v_old is not None}, "
                         f"clip_eps={clip_eps!r})")
    _check_same(fn, "v_pred", v_pred, v_old=v_old)
    _check_scalar(fn, "clip_eps", clip_eps, 0.0, math.inf, lo_open=True)
    old = v_old.detach()
    v_clip = old + (v_pred - old).clamp(-clip_eps, clip_eps)
    return 0.5 * _weighted_mean(torch.maximum(err, (v_clip - target).pow(2)), weights)


def normalise_advantages(adv: Tensor, eps: float = 1e-8) -> Tensor:
    """(adv - mean) / (std + eps) over all elements (population std, so a single element gives 0, not NaN)."""
    fn = "normalise_advantages"
    _check_tensor(fn, "adv", adv)
    if adv.numel() == 0:
        raise ValueError(f"{fn}: adv is empty")
    _check_scalar(fn, "eps", eps, 0.0, math.inf)
    return (adv - adv.mean()) / (adv.std(correction=0) + eps)


def discounted_return(rewards: Tensor, gamma: float) -> Tensor:
    """Discounted return of one trajectory, G = sum_{t=1}^{T} gamma^(t-1) r_t; rewards (T,), returns a 0-d tensor."""
    fn = "discounted_return"
    _check_tensor(fn, "rewards", rewards)
    if rewards.ndim != 1 or rewards.shape[0] == 0:
        raise ValueError(f"{fn}: rewards must have shape (T,) with T >= 1, got {_shape(rewards)}")
    _check_scalar(fn, "gamma", gamma, 0.0, 1.0)
    t = torch.arange(rewards.shape[0], dtype=rewards.dtype, device=rewards.device)
    return (rewards * torch.as_tensor(gamma, dtype=rewards.dtype, device=rewards.device).pow(t)).sum()


def group_normalise(returns: Tensor, eps_g: float = 1e-6) -> tuple[Tensor, bool]:
    """Group-relative advantage of K trajectories rolled out from the same start (GRPO).

        mu = (1/K) sum_k G_k,   sigma = sqrt((1/K) sum_k (G_k - mu)^2)   (population std)
        G~_k = (G_k - mu) / (sigma + eps_G)

    If sigma < 1e-8 (1 + |mu|) (all returns equal) the group carries no preference signal: returns zeros and
    zero_variance=True, which the caller should count. returns must be (K,), K >= 2, finite.
    """
    fn = "group_normalise"
    _check_tensor(fn, "returns", returns)
    if returns.ndim != 1 or returns.shape[0] < 2:
        raise ValueError(f"{fn}: returns must have shape (K,) with K >= 2, got {_shape(returns)}")
    if not torch.all(torch.isfinite(returns)):
        raise ValueError(f"{fn}: returns must be finite, got {returns.tolist()!r}")
    _check_scalar(fn, "eps_g", eps_g, 0.0, math.inf)
    mu = returns.mean()
    sigma = returns.std(correction=0)
    if float(sigma) < 1e-8 * (1.0 + abs(float(mu))):
        return torch.zeros_like(returns), True
    return (returns - mu) / (sigma + eps_g), False


def grpo_loss(
    logp_new: Tensor, logp_old: Tensor, adv: Tensor, kl_to_ref: Tensor, clip_eps: float, beta_kl: float
) -> tuple[Tensor, dict[str, float]]:
    """GRPO loss over N flattened steps of all trajectories in the groups; all inputs (N,).

        r = exp(logp_new - logp_old)
        J = mean( min(r A, clip(r, 1 - eps, 1 + eps) A) - beta_KL KL_ref ),   loss = -J

    adv is each step's trajectory advantage (group_normalise of its return). kl_to_ref is the per-step
    KL(pi_theta || pi_ref): either kl_estimator_k3(logp_new, logp_ref) or BetaAction.kl(ref) (analytic); it keeps its
    gradient. stats: 'clip_frac', 'kl' (mean kl_to_ref), 'approx_kl_old' (estimate of KL(old || new)).
    """
    fn = "grpo_loss"
    _check_tensor(fn, "logp_new", logp_new)
    if logp_new.ndim != 1:
        raise ValueError(f"{fn}: logp_new must have shape (N,), got {_shape(logp_new)}")
    _check_same(fn, "logp_new", logp_new, kl_to_ref=kl_to_ref)
    _check_scalar(fn, "beta_kl", beta_kl, 0.0, math.inf)
    surr, ratio = _ratio_surrogate(fn, logp_new, logp_old, adv, clip_eps)
    objective = (surr - beta_kl * kl_to_ref).mean()
    s = _ratio_stats(ratio, clip_eps)
    return -objective, {"clip_frac": s["clip_frac"], "kl": float(kl_to_ref.detach().mean()),
                        "approx_kl_old": s["approx_kl"]}


def kl_estimator_k3(logp_new: Tensor, logp_ref: Tensor) -> Tensor:
    """Per-sample k3 estimator of KL(pi_new || pi_ref) (Schulman, "Approximating KL divergence"; GRPO/DeepSeekMath).

    For actions a ~ pi_new and log rho = logp_ref(a) - logp_new(a):

        k3 = exp(log rho) - log rho - 1  >= 0,   E_{a ~ pi_new}[k3] = KL(pi_new || pi_ref)

    It is unbiased (E[rho] = 1) and never negative, with lower variance than -log rho. Unbiased only for actions drawn
    from pi_new: GRPO draws them from the rollout policy pi_old, so from the second epoch of an update (pi_new !=
    pi_old) the estimate is biased — as in DeepSeekMath's GRPO, which uses it the same way. Computed as
    expm1(log rho) - log rho for accuracy near 0. For a BetaAction policy the exact alternative is
    BetaAction.kl(ref), which has no sampling noise; either can be passed as kl_to_ref to grpo_loss.
    Returns a tensor of the inputs' (common) shape.
    """
    fn = "kl_estimator_k3"
    _check_tensor(fn, "logp_new", logp_new)
    _check_same(fn, "logp_new", logp_new, logp_ref=logp_ref)
    log_rho = logp_ref - logp_new
    return (torch.expm1(log_rho) - log_rho).clamp_min(0.0)


def clip_expert_labels(actions: Tensor, clip: float) -> Tensor:
    """The expert-action term's labels: actions (..., 2) clipped to [-clip, clip]. The Beta log-density of a label
    at the bound grows without limit ((alpha - 1) log x, x clamped at 1e-4), so the 0.7 % of full-brake labels of the
    demo data pull the maximum-likelihood fit towards braking (docs/design.md); clip = 1 leaves them as they are."""
    actions = _check_tensor("clip_expert_labels", "actions", actions)
    _check_scalar("clip_expert_labels", "clip", clip, 0.0, 1.0, lo_open=True)
    return actions.clamp(-clip, clip)


def lead_proximity_penalty(d_lead: Tensor, weight: float, margin: float) -> Tensor:
    """The imagined-proximity penalty (not in the paper; docs/design.md) of steps whose predicted distance to the road
    user ahead is `d_lead` (metres, any shape): weight * max(0, 1 - d_lead / margin) >= 0 — 0 at or beyond `margin`,
    rising linearly to `weight` at contact. Subtracted from the imagined rewards."""
    fn = "lead_proximity_penalty"
    _check_tensor(fn, "d_lead", d_lead)
    _check_scalar(fn, "weight", weight, 0.0, math.inf)
    _check_scalar(fn, "margin", margin, 0.0, math.inf, lo_open=True)
    return weight * torch.clamp(1.0 - d_lead / margin, min=0.0)


def _lead_speed(gap_obs: Tensor, speed_obs: Tensor, dt: float) -> Tensor:
    """(B,) the lead's speed over the observed steps: the mean of the gap's rate plus the ego's speed (trapezoid),
    clamped at 0."""
    mid_obs = 0.5 * (speed_obs[1:] + speed_obs[:-1])
    return ((gap_obs[1:] - gap_obs[:-1]) / dt + mid_obs).mean(0).clamp(min=0.0)


def kinematic_lead_gap(gap_obs: Tensor, speed_obs: Tensor, speed_imagined: Tensor, dt: float) -> Tensor:
    """The imagined gap to the road user ahead if it keeps its speed (not in the paper; docs/design.md "Imagined
    proximity penalty"): the gap's physics instead of the world model's readout of the imagined frames, which answers
    the pedal backwards (BENCHMARKS.md, the action response).

    `gap_obs` (K, B): the lead distance (m) at the last K >= 2 observed steps (the world model's readout of its
    posterior states); `speed_obs` (K, B): the ego's observed speeds there (m/s); `speed_imagined` (H, B): the ego's
    imagined speeds at steps 1..H; `dt`: seconds per model step. The lead's speed is the mean over the observed steps
    of the gap's rate plus the ego's speed (trapezoid), clamped at 0; then, with v_0 the last observed speed,

        gap_h = gap_obs[-1] + sum_{j=1..h} (v_lead - (v_{j-1} + v_j) / 2) dt,     clamped at 0    -> (H, B)
    """
    fn = "kinematic_lead_gap"
    for name, x in (("gap_obs", gap_obs), ("speed_obs", speed_obs), ("speed_imagined", speed_imagined)):
        _check_tensor(fn, name, x)
    if gap_obs.dim() != 2 or gap_obs.shape != speed_obs.shape or gap_obs.shape[0] < 2:
        raise ValueError(f"{fn}: gap_obs {tuple(gap_obs.shape)} and speed_obs {tuple(speed_obs.shape)} must both be "
                         "(K, B) with K >= 2 observed steps")
    if speed_imagined.dim() != 2 or speed_imagined.shape[1] != gap_obs.shape[1]:
        raise ValueError(f"{fn}: speed_imagined {tuple(speed_imagined.shape)} must be (H, B) with B = "
                         f"{gap_obs.shape[1]}")
    _check_scalar(fn, "dt", dt, 0.0, math.inf, lo_open=True)
    v_lead = _lead_speed(gap_obs, speed_obs, dt)
    v = torch.cat([speed_obs[-1:], speed_imagined], 0)
    closing = (v_lead - 0.5 * (v[1:] + v[:-1])) * dt  # (H, B) metres gained per step
    return (gap_obs[-1] + closing.cumsum(0)).clamp(min=0.0)


def ego_lead_gap(gap_obs: Tensor, speed_obs: Tensor, travelled: Tensor, lateral: Tensor, dt: float,
                 half_width: float, clear: float) -> Tensor:
    """The imagined gap to the road user ahead for the kinematic ego (not in the paper; docs/design.md "Kinematic ego
    in imagination"): the lead keeps its observed speed (as in `kinematic_lead_gap`) along the route, the ego has
    `travelled` (H, B) metres along the route by steps 1..H (its bicycle model's), and once the ego is `half_width`
    or more sideways of where it started (`lateral` (H, B), m, its route offset's change) it has left the lead's
    lane — the lead's corridor of `road_users.lead_and_nearest` — and the gap reads `clear` (no road user ahead):

        gap_h = clamp(gap_obs[-1] + v_lead * h * dt - travelled_h, 0)   where |lateral_h| < half_width, else clear
    """
    fn = "ego_lead_gap"
    for name, x in (("gap_obs", gap_obs), ("speed_obs", speed_obs), ("travelled", travelled), ("lateral", lateral)):
        _check_tensor(fn, name, x)
    if gap_obs.dim() != 2 or gap_obs.shape != speed_obs.shape or gap_obs.shape[0] < 2:
        raise ValueError(f"{fn}: gap_obs {tuple(gap_obs.shape)} and speed_obs {tuple(speed_obs.shape)} must both be "
                         "(K, B) with K >= 2 observed steps")
    if travelled.dim() != 2 or travelled.shape != lateral.shape or travelled.shape[1] != gap_obs.shape[1]:
        raise ValueError(f"{fn}: travelled {tuple(travelled.shape)} and lateral {tuple(lateral.shape)} must both be "
                         f"(H, B) with B = {gap_obs.shape[1]}")
    _check_scalar(fn, "dt", dt, 0.0, math.inf, lo_open=True)
    _check_scalar(fn, "half_width", half_width, 0.0, math.inf, lo_open=True)
    _check_scalar(fn, "clear", clear, 0.0, math.inf, lo_open=True)
    h = torch.arange(1, travelled.shape[0] + 1, device=travelled.device, dtype=travelled.dtype)[:, None]
    gap = (gap_obs[-1] + _lead_speed(gap_obs, speed_obs, dt) * h * dt - travelled).clamp(min=0.0)
    return torch.where(lateral.abs() < half_width, gap, torch.full_like(gap, clear))


def expert_action_nll(logp_dims: Tensor, dims: str = "both") -> Tensor:
    """The expert-action term's negative log-likelihood from per-dimension log-densities (..., 2) of the expert's
    actions: both dimensions (steer and throttle/brake), or the steering alone ("steer": the policy imitates where
    the expert goes and learns its speed from the rewards only; docs/design.md)."""
    logp_dims = _check_tensor("expert_action_nll", "logp_dims", logp_dims)
    if logp_dims.ndim < 1 or logp_dims.shape[-1] != 2:
        raise ValueError(f"expert_action_nll: logp_dims must have shape (..., 2), got {_shape(logp_dims)}")
    if dims not in BC_DIMS:
        raise ValueError(f"expert_action_nll: dims={dims!r}; allowed: {', '.join(BC_DIMS)}")
    lp = logp_dims[..., 0] if dims == "steer" else logp_dims.sum(-1)
    return -lp.mean()
