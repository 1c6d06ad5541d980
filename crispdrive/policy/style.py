"""The style configuration space (paper Sec. III-B-2, eqs. style_configuration and style_normalization).

A scalar style s in [0, 1] maps to a reward configuration alpha = [alpha_col, alpha_dev, alpha_dest, alpha_wpt] =
g_style(s); v_tgt, alpha_smooth and alpha_time are shared by all styles. Conservative, Moderate and Aggressive are the
points s = 0, 0.5, 1 of one continuous space, not separate policies.

Choices the paper leaves open (docs/design.md):
- g_style interpolates each coefficient log-linearly between a calibrated conservative and aggressive anchor, so the
  moderate point is their geometric mean and the space is smooth in s. Calibrated (`driving_margin`): at every s
  driving the expert's routes earns more per step than standing still, and only the aggressive end gains from speed
  above v_tgt (docs/design.md, BENCHMARKS.md "Style calibration").
- Normalisation: v_tgt is min-max normalised linearly over its training bounds; the coefficients spanning orders of
  magnitude (J_rw = {col, dev}) are log-transformed and min-max normalised, as the equation writes; alpha_dest and
  alpha_wpt, which the equation does not place in J_rw, are min-max normalised linearly.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from torch import Tensor, nn

from ..sim.config import RewardWeights

STYLE_KEYS = ("alpha_col", "alpha_dev", "alpha_dest", "alpha_wpt")
NAMED_STYLES = {"conservative": 0.0, "moderate": 0.5, "aggressive": 1.0}
# The anchors of world models trained before their checkpoints recorded the style space (crispdrive-wm-2 and older):
# under their conservative end, standing still out-earned driving the expert's routes (BENCHMARKS.md).
LEGACY_ANCHORS = {"conservative": [5.0, 2.0, 5.0, 0.3], "aggressive": [0.2, 0.2, 20.0, 1.0]}


@dataclass(frozen=True)
class StyleSpace:
    conservative: tuple[float, float, float, float] = (5.0, 0.5, 5.0, 0.3)
    aggressive: tuple[float, float, float, float] = (0.2, 0.1, 20.0, 2.0)
    shared: RewardWeights = RewardWeights()
    v_tgt_bounds: tuple[float, float] = (4.0, 14.0)
    eps_alpha: float = 1e-6

    @classmethod
    def legacy(cls) -> "StyleSpace":
        """The space of the first anchors (`LEGACY_ANCHORS`): what a checkpoint without a record was trained on."""
        return cls(conservative=tuple(LEGACY_ANCHORS["conservative"]), aggressive=tuple(LEGACY_ANCHORS["aggressive"]))

    def record(self) -> dict:
        """What a world-model checkpoint stores of the space its reward head was trained on (`check_style_space`)."""
        return {"conservative": [float(x) for x in self.conservative], "aggressive": [float(x) for x in self.aggressive],
                "v_tgt_bounds": [float(x) for x in self.v_tgt_bounds], "shared": asdict(self.shared)}

    def alpha(self, s: float | np.ndarray) -> np.ndarray:
        """g_style(s): (..., 4) = [alpha_col, alpha_dev, alpha_dest, alpha_wpt]."""
        s = np.asarray(s, np.float64)
        if not np.all(np.isfinite(s)) or np.any((s < 0) | (s > 1)):
            raise ValueError(f"style s={s.tolist()!r} must be finite and in [0, 1]")
        lo, hi = np.log(self.conservative), np.log(self.aggressive)
        return np.exp((1.0 - s)[..., None] * lo + s[..., None] * hi)

    def weights(self, s: float) -> RewardWeights:
        a = self.alpha(float(s))
        return RewardWeights(**{**self.shared.__dict__, **dict(zip(STYLE_KEYS, map(float, a)))})

    def normalise(self, alpha: np.ndarray, v_tgt: float | None = None) -> np.ndarray:
        """eq. style_normalization: (..., 5) = [v_tgt, col, dev, dest, wpt] each in [0, 1]."""
        alpha = np.asarray(alpha, np.float64)
        v = self.shared.v_tgt if v_tgt is None else v_tgt
        lo = np.minimum(self.conservative, self.aggressive)
        hi = np.maximum(self.conservative, self.aggressive)
        out = np.empty(alpha.shape[:-1] + (5,))
        out[..., 0] = (v - self.v_tgt_bounds[0]) / (self.v_tgt_bounds[1] - self.v_tgt_bounds[0])
        e = self.eps_alpha
        for j in (0, 1):  # J_rw = {col, dev}: log min-max
            out[..., 1 + j] = (np.log(alpha[..., j] + e) - math.log(lo[j] + e)) / (math.log(hi[j] + e) - math.log(lo[j] + e))
        for j in (2, 3):  # dest, wpt: linear min-max
            out[..., 1 + j] = (alpha[..., j] - lo[j]) / (hi[j] - lo[j])
        return out


def check_style_space(recorded: dict | None, what: str) -> None:
    """Refuse a world model (`what`) whose reward head learned another style space than this code's `StyleSpace()`:
    its predicted rewards would belong to other reward weights. `recorded` None = a checkpoint older than the record
    (`LEGACY_ANCHORS`)."""
    current = StyleSpace().record()
    rec = StyleSpace.legacy().record() if recorded is None else recorded
    if rec != current:  # JSON keeps the floats exactly
        raise ValueError(f"{what} was trained with the style space conservative={rec.get('conservative')}, "
                         f"aggressive={rec.get('aggressive')}; this code's is conservative={current['conservative']}, "
                         f"aggressive={current['aggressive']} (its reward head scores other reward weights): train "
                         "the world model again (crispdrive train-world-model) in a new run directory")


def driving_margin(raw: dict, speed: np.ndarray, styles: np.ndarray, space: StyleSpace | None = None,
                   min_speed: float = 3.0) -> np.ndarray:
    """Calibration diagnostic, per style s: the mean reward R_t of the logged steps driven at >= `min_speed` minus the
    reward of standing still in the lane (-alpha_time; r_smooth is 0 at v = 0 and nothing is passed). Positive at
    every s = no style is better off not driving. `raw`: the logged raw quantities (crispdrive.sim.reward.RAW_NAMES),
    each (N,); `speed` (N,) m/s."""
    from ..sim.reward import total_reward

    space = space or StyleSpace()
    moving = np.asarray(speed, float) >= min_speed
    if not moving.any():
        raise ValueError(f"driving_margin: no step at speed >= min_speed={min_speed} m/s")
    raw = {k: np.asarray(v, float)[moving] for k, v in raw.items()}
    out = []
    for s in np.atleast_1d(styles):
        w = space.weights(float(s))
        out.append(float(np.mean(total_reward(raw, w))) + w.alpha_time)
    return np.array(out)


class StyleEncoder(nn.Module):
    """f_psi: a two-layer SiLU MLP from the normalised configuration to the style embedding c."""

    def __init__(self, d_out: int, d_in: int = 5, hidden: int = 64):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d_in, hidden), nn.SiLU(), nn.Linear(hidden, d_out))

    def forward(self, alpha_norm: Tensor) -> Tensor:
        return self.net(alpha_norm)


def reward_from_raw(raw: dict[str, Tensor], alpha: Tensor, shared: RewardWeights) -> Tensor:
    """R_t for style configurations alpha (B, 4) from logged raw quantities (each (B, T)); the same formula as
    `crispdrive.sim.reward.reward_terms`, in torch, so one episode can be rescored for many alpha."""
    col, dev, dest, wpt = (alpha[:, k:k + 1] for k in range(4))
    n_pass, dest_r = raw["n_pass"], raw["dest_reached"]
    v_par, v_perp, d_perp = raw["v_parallel"], raw["v_perp"], raw["d_perp"].abs()
    hit, hit_v = raw["collision"], raw["collision_speed"].abs()
    r = wpt * n_pass.clamp(min=0) + dest * (dest_r > 0).float() - shared.alpha_time
    r = r + shared.alpha_smooth * (shared.v_tgt - (v_par - shared.v_tgt).abs() - 2.0 * (v_perp.abs() - 0.5).clamp(min=0))
    r = r - col * hit_v * (hit > 0).float() - dev * (d_perp - 0.5).clamp(min=0)
    return r
