"""The paper's reward (Sec. III-B-2, eq. for R_t) as pure functions of the logged raw quantities, written once.

An episode logs, per step, the raw quantities (N_pass, destination flag, v_parallel, v_perp, d_perp, collision flag
and speed); the reward terms follow from them for any weights, so a recorded episode can be rescored for any style
configuration alpha. `reward_formula` is the one definition: it uses only what NumPy arrays, torch tensors and
Python floats share (arithmetic, comparison, `abs`), with max(x, 0) written (x + |x|) / 2 and an indicator as the
comparison multiplied in — exact in floating point, so both callers give the numbers their own formulas gave:

- `reward_terms(raw, w)` (NumPy / floats, the simulator and the data): the six terms for `RewardWeights`;
- `reward_from_raw(raw, alpha, shared)` (torch, the world model's reward target): R_t for a batch of style
  configurations alpha, so one episode is rescored for many alpha.

This module imports neither torch nor another crispdrive package.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

TERM_NAMES = ("r_wpt", "r_dest", "r_time", "r_smooth", "r_col", "r_dev")
RAW_NAMES = ("n_pass", "dest_reached", "v_parallel", "v_perp", "d_perp", "collision", "collision_speed")
DEV_FREE = 0.5  # m: r_dev's free band around the lane centre (also the kinematic ego's, crispdrive.policy.kinematics)


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the paper's reward R_t = r_wpt + r_dest + r_time + r_smooth + r_col + r_dev (Sec. III-B-2).

    v_tgt, alpha_smooth and alpha_time are shared by all styles; [alpha_col, alpha_dev, alpha_dest, alpha_wpt] is the
    style configuration. These defaults are a moderate style; episodes log raw quantities so any weights can be
    applied later (`reward_terms`).
    """

    alpha_wpt: float = 0.5  # per checkpoint passed (checkpoints every 5 m)
    alpha_dest: float = 10.0
    alpha_time: float = 0.05
    alpha_smooth: float = 0.02
    v_tgt: float = 8.0  # m/s
    alpha_col: float = 1.0  # per m/s of ego speed at the collision
    alpha_dev: float = 0.5  # per metre beyond 0.5 m off the lane centre

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"RewardWeights.{f.name}={v!r} must be a finite number >= 0")


@dataclass(frozen=True)
class RawRewardQuantities:
    n_pass: float
    dest_reached: float
    v_parallel: float
    v_perp: float
    d_perp: float
    collision: float
    collision_speed: float

    def as_dict(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in RAW_NAMES}


def _relu(x):
    """max(x, 0) in operators NumPy and torch share; exact: (x + x) / 2 = x, and x + |x| = +0 for x <= 0."""
    return (x + abs(x)) / 2


def reward_formula(raw: dict, alpha_col, alpha_dev, alpha_dest, alpha_wpt, alpha_time, alpha_smooth, v_tgt) -> dict:
    """The six reward terms (TERM_NAMES) from the raw quantities (RAW_NAMES: floats, NumPy arrays or torch tensors
    of one shape) and the coefficients (floats, or arrays / tensors that broadcast against the raw quantities):

    r_wpt    = alpha_wpt * max(N_pass, 0)
    r_dest   = alpha_dest if the destination was reached
    r_time   = -alpha_time (returned as given: the callers broadcast it)
    r_smooth = alpha_smooth * (v_tgt - |v_par - v_tgt| - 2 max(|v_perp| - 0.5, 0))
    r_col    = -alpha_col * |v| on collision
    r_dev    = -alpha_dev * (d_perp - 0.5) when |d_perp| > 0.5

    The penalties are 0 - x (not -x) so that a term that does not apply is +0, as a select would give.
    """
    n_pass, dest = raw["n_pass"], raw["dest_reached"]
    v_par, v_perp, d_perp = raw["v_parallel"], raw["v_perp"], abs(raw["d_perp"])
    hit, hit_v = raw["collision"], abs(raw["collision_speed"])
    return {
        "r_wpt": alpha_wpt * _relu(n_pass),
        "r_dest": alpha_dest * (dest > 0),
        "r_time": -alpha_time,
        "r_smooth": alpha_smooth * (v_tgt - abs(v_par - v_tgt) - 2.0 * _relu(abs(v_perp) - 0.5)),
        "r_col": 0.0 - alpha_col * hit_v * (hit > 0),
        "r_dev": 0.0 - alpha_dev * _relu(d_perp - DEV_FREE),
    }


def _sum_terms(terms: dict):
    """R_t: the terms added in TERM_NAMES order (the order both callers always used, so the sums are unchanged)."""
    total = terms[TERM_NAMES[0]]
    for k in TERM_NAMES[1:]:
        total = total + terms[k]
    return total


def reward_terms(raw: dict, w: RewardWeights) -> dict:
    """Six reward terms from raw quantities (`reward_formula` with the weights `w`); works on floats or NumPy arrays
    of equal shape: float64 arrays of the raw quantities' shape, or Python floats for scalars."""
    arr = {k: np.asarray(raw[k], np.float64) for k in RAW_NAMES}
    terms = reward_formula(arr, w.alpha_col, w.alpha_dev, w.alpha_dest, w.alpha_wpt, w.alpha_time, w.alpha_smooth,
                           w.v_tgt)
    shape = np.shape(arr["n_pass"])
    terms = {k: np.broadcast_to(np.asarray(terms[k], np.float64), shape).copy() for k in TERM_NAMES}
    if len(shape) == 0:
        return {k: float(v) for k, v in terms.items()}
    return terms


def total_reward(raw: dict, w: RewardWeights):
    return _sum_terms(reward_terms(raw, w))


def reward_from_raw(raw: dict, alpha, shared: RewardWeights):
    """R_t for style configurations alpha (B, 4) = [alpha_col, alpha_dev, alpha_dest, alpha_wpt] from logged raw
    quantities (torch tensors, each (B, T)); `shared` gives alpha_time, alpha_smooth and v_tgt. The formula of
    `reward_terms` (`reward_formula`), so one episode can be rescored for many alpha."""
    col, dev, dest, wpt = (alpha[:, k:k + 1] for k in range(4))
    return _sum_terms(reward_formula(raw, col, dev, dest, wpt, shared.alpha_time, shared.alpha_smooth, shared.v_tgt))


__all__ = ["TERM_NAMES", "RAW_NAMES", "DEV_FREE", "RewardWeights", "RawRewardQuantities", "reward_formula",
           "reward_terms", "total_reward", "reward_from_raw"]
