"""The driving style: its names, its one validator and the style configuration space (paper Sec. III-B-2, eqs.
style_configuration and style_normalization).

A scalar style s in [0, 1] maps to a reward configuration alpha = [alpha_col, alpha_dev, alpha_dest, alpha_wpt] =
g_style(s); v_tgt, alpha_smooth and alpha_time are shared by all styles. Conservative, Moderate and Aggressive are the
points s = 0, 0.5, 1 of one continuous space, not separate policies. Every place that takes a style value (the
expert, the evaluation's --style, the learned and the exported agents, StyleSpace.alpha) checks it with
`check_style`.

Choices the paper leaves open (docs/design.md):
- g_style interpolates each coefficient log-linearly between a calibrated conservative and aggressive anchor, so the
  moderate point is their geometric mean and the space is smooth in s. Calibrated (`driving_margin`): at every s
  driving the expert's routes earns more per step than standing still, and only the aggressive end gains from speed
  above v_tgt (docs/design.md, BENCHMARKS.md "Style calibration").
- Normalisation: v_tgt is min-max normalised linearly over its training bounds; the coefficients spanning orders of
  magnitude (J_rw = {col, dev}) are log-transformed and min-max normalised, as the equation writes; alpha_dest and
  alpha_wpt, which the equation does not place in J_rw, are min-max normalised linearly.

NumPy only (no torch): the ONNX runtime (crispdrive.deploy.runtime) validates styles with it.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass

import numpy as np

from .reward import RewardWeights, total_reward

STYLE_KEYS = ("alpha_col", "alpha_dev", "alpha_dest", "alpha_wpt")
NAMED_STYLES = {"conservative": 0.0, "moderate": 0.5, "aggressive": 1.0}
DEFAULT_STYLE = NAMED_STYLES["moderate"]
# the style ranges the training logs summarise as the two ends (the imagined reward and throttle per end, PPO)
END_STYLE_BINS = {"conservative": (0.0, 1 / 3), "aggressive": (2 / 3, 1.0)}
# The anchors of world models trained before their checkpoints recorded the style space (crispdrive-wm-2 and older):
# under their conservative end, standing still out-earned driving the expert's routes (BENCHMARKS.md).
LEGACY_ANCHORS = {"conservative": [5.0, 2.0, 5.0, 0.3], "aggressive": [0.2, 0.2, 20.0, 1.0]}


def check_style(style, what: str = "style") -> float:
    """The style s as a float in [0, 1]; None = moderate (0.5). A ValueError names `what` and the value otherwise:
    a bool, a string (parse a command-line style with crispdrive.eval.runner.parse_style) or anything not a real
    number, NaN, inf or a number outside [0, 1]."""
    s = DEFAULT_STYLE if style is None else style
    if isinstance(s, np.ndarray) and s.ndim == 0:
        s = s[()]
    if isinstance(s, (bool, np.bool_)) or not isinstance(s, numbers.Real):
        raise ValueError(f"{what} {style!r} must be a number in [0, 1] (0 conservative, 1 aggressive)")
    s = float(s)
    if not math.isfinite(s) or not 0.0 <= s <= 1.0:
        raise ValueError(f"{what} {style!r} must be finite and in [0, 1] (0 conservative, 1 aggressive)")
    return s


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
        bad = ~(np.isfinite(s) & (s >= 0.0) & (s <= 1.0))
        if bad.any():
            check_style(s[bad].reshape(-1)[0].item(), f"style s={s.tolist()!r}: s")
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
    every s = no style is better off not driving. `raw`: the logged raw quantities (crispdrive.core.reward.RAW_NAMES),
    each (N,); `speed` (N,) m/s."""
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


__all__ = ["STYLE_KEYS", "NAMED_STYLES", "DEFAULT_STYLE", "END_STYLE_BINS", "LEGACY_ANCHORS", "check_style",
           "StyleSpace", "check_style_space", "driving_margin"]
