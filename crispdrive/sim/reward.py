"""The paper's reward terms as pure functions of logged raw quantities (Sec. III-B-2, eq. for R_t).

An episode logs, per step, the raw quantities (N_pass, destination flag, v_parallel, v_perp, d_perp, collision flag
and speed); `reward_terms` turns them into the six terms for any weights, so a recorded episode can be rescored for
any style configuration alpha.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import RewardWeights

TERM_NAMES = ("r_wpt", "r_dest", "r_time", "r_smooth", "r_col", "r_dev")
RAW_NAMES = ("n_pass", "dest_reached", "v_parallel", "v_perp", "d_perp", "collision", "collision_speed")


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


def reward_terms(raw: dict, w: RewardWeights) -> dict:
    """Six reward terms from raw quantities; works on floats or NumPy arrays of equal shape.

    r_wpt    = alpha_wpt * N_pass
    r_dest   = alpha_dest if the destination was reached
    r_time   = -alpha_time
    r_smooth = alpha_smooth * (v_tgt - |v_par - v_tgt| - 2 max(|v_perp| - 0.5, 0))
    r_col    = -alpha_col * |v| on collision
    r_dev    = -alpha_dev * (d_perp - 0.5) when d_perp > 0.5
    """
    n_pass = np.asarray(raw["n_pass"], np.float64)
    dest = np.asarray(raw["dest_reached"], np.float64)
    v_par = np.asarray(raw["v_parallel"], np.float64)
    v_perp = np.asarray(raw["v_perp"], np.float64)
    d_perp = np.abs(np.asarray(raw["d_perp"], np.float64))
    col = np.asarray(raw["collision"], np.float64)
    col_v = np.abs(np.asarray(raw["collision_speed"], np.float64))
    terms = {
        "r_wpt": np.where(n_pass > 0, w.alpha_wpt * n_pass, 0.0),
        "r_dest": np.where(dest > 0, w.alpha_dest, 0.0),
        "r_time": np.full(np.shape(n_pass), -w.alpha_time),
        "r_smooth": w.alpha_smooth * (w.v_tgt - np.abs(v_par - w.v_tgt) - 2.0 * np.maximum(np.abs(v_perp) - 0.5, 0.0)),
        "r_col": np.where(col > 0, -w.alpha_col * col_v, 0.0),
        "r_dev": np.where(d_perp > 0.5, -w.alpha_dev * (d_perp - 0.5), 0.0),
    }
    if np.ndim(n_pass) == 0:
        return {k: float(v) for k, v in terms.items()}
    return terms


def total_reward(raw: dict, w: RewardWeights):
    t = reward_terms(raw, w)
    return sum(t[k] for k in TERM_NAMES)
