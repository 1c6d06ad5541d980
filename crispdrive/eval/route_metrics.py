"""Per-route efficiency and comfort, as Bench2Drive's public tools compute them, and the route log's validation.

- `route_efficiency(log)`: `tools/efficiency_smoothness_benchmark.py` with the minimum-speed test's 20 segments.
- `route_comfort(log, mode)`: the "driving smoothness" check, in the public script's form (`mode="bench2drive"`) or
  corrected (`mode="corrected"`); see `comfort_signals`.
- `validate_log(log)`: the per-step arrays of a route log agree in length and hold finite values.

They read one route's log only; `crispdrive.eval.criteria.score_route` puts them in the route's record and
`crispdrive.eval.metrics.aggregate` averages them over a bench. The specification is
`/work/shared/notes/bench2drive-protocol.md`; choices it leaves open are documented on the functions below and in
docs/design.md.
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np
from scipy.signal import savgol_filter

from crispdrive.eval.log import RouteLog

MODES: tuple[str, ...] = ("bench2drive", "corrected")

# Efficiency
EFFICIENCY_SEGMENTS = 20
EFFICIENCY_NO_BACKGROUND = 100.0  # segment value when no background vehicle speed is known
EFFICIENCY_MAX = 1000.0  # segment values above this are dropped

# Comfort
COMFORT_CHUNK = 20  # steps per chunk (2 s at 10 Hz)
SG_WINDOW = 7
SG_ORDER = 2
COMFORT_BOUNDS = {  # (low, high), both exclusive; None = unbounded
    "lon_acc": (-4.05, 2.40),  # m/s^2
    "lat_acc": (-4.89, 4.89),  # m/s^2
    "jerk": (None, 8.37),  # m/s^3, magnitude of the jerk vector
    "lon_jerk": (-4.13, 4.13),  # m/s^3
    "yaw_acc": (-1.93, 1.93),  # rad/s^2 (bench2drive mode: the smoothed yaw rate in deg/s)
    "yaw_rate": (-0.95, 0.95),  # rad/s (bench2drive mode: deg/s)
}


def check_mode(mode: str) -> str:
    if mode not in MODES:
        raise ValueError(f"mode={mode!r} is not one of the allowed values {MODES}")
    return mode


def validate_log(log: RouteLog) -> None:
    """Raise ValueError when the per-step arrays of `log` disagree in length or shape, or hold non-finite values."""
    t = log.length
    rid = log.route_id
    if not (isinstance(log.control_dt, (int, float, np.floating)) and log.control_dt > 0):
        raise ValueError(f"route {rid}: control_dt must be positive, got {log.control_dt!r}")
    if not (math.isfinite(float(log.route_length)) and log.route_length >= 0):
        raise ValueError(f"route {rid}: route_length must be finite and non-negative, got {log.route_length!r}")
    for name in ("completion", "distance", "speed", "outside_lane", "step_length", "background_speed"):
        a = np.asarray(getattr(log, name))
        if a.shape != (t,):
            raise ValueError(f"route {rid}: field '{name}' has shape {a.shape}, expected ({t},)")
    for name in ("acceleration", "angular_velocity", "forward", "right"):
        a = np.asarray(getattr(log, name))
        if a.shape != (t, 3) and not (t == 0 and a.size == 0):
            raise ValueError(f"route {rid}: field '{name}' has shape {a.shape}, expected ({t}, 3)")
    for name in ("completion", "distance", "speed", "step_length", "acceleration", "angular_velocity", "forward",
                 "right"):
        if not np.all(np.isfinite(np.asarray(getattr(log, name), dtype=float))):
            raise ValueError(f"route {rid}: field '{name}' holds non-finite values")


# ----------------------------------------------------------------------------------------------------- efficiency

def segment_efficiency(speed: np.ndarray, background_speed: np.ndarray) -> float | None:
    """One segment's value: 100 * mean ego speed / mean background speed (NaN-aware).

    100 when no background speed is known in the segment; None (dropped) when the ratio exceeds 1000 or the mean
    background speed is 0 (the ratio is infinite or undefined).
    """
    bg = np.asarray(background_speed, dtype=float)
    if bg.size == 0 or np.all(np.isnan(bg)):
        return EFFICIENCY_NO_BACKGROUND
    bg_mean = float(np.nanmean(bg))
    if bg_mean <= 0.0:
        return None
    value = 100.0 * float(np.nanmean(np.asarray(speed, dtype=float))) / bg_mean
    if not math.isfinite(value) or value > EFFICIENCY_MAX:
        return None
    return value


def route_efficiency(log: RouteLog) -> float:
    """Mean over the route's 20 equal-distance segments (by `log.distance` / `route_length`) of `segment_efficiency`.

    A step belongs to the segment (k L, (k+1) L], L = route_length / 20, that holds the route distance reached at
    its end (the minimum-speed test closes a segment on the tick that reaches its end); distances beyond the route
    length fall in the last segment, distance 0 in the first. Segments without samples are skipped. With no segment
    value at all (no samples, or every value dropped) the route scores 100.
    """
    t = log.length
    if t == 0:
        return EFFICIENCY_NO_BACKGROUND
    dist = np.asarray(log.distance, dtype=float)
    length = float(log.route_length) if log.route_length > 0 else float(dist.max())
    if length > 0:
        # segment k covers (k L, (k+1) L]: the tick that reaches a segment's end still belongs to it
        seg = np.clip(np.ceil(dist / (length / EFFICIENCY_SEGMENTS)) - 1, 0, EFFICIENCY_SEGMENTS - 1).astype(int)
    else:
        seg = np.zeros(t, dtype=int)
    speed = np.asarray(log.speed, dtype=float)
    bg = np.asarray(log.background_speed, dtype=float)
    values = []
    for k in range(EFFICIENCY_SEGMENTS):
        m = seg == k
        if not m.any():
            continue
        v = segment_efficiency(speed[m], bg[m])
        if v is not None:
            values.append(v)
    return float(np.mean(values)) if values else EFFICIENCY_NO_BACKGROUND


# ----------------------------------------------------------------------------------------------------- comfort

def _savgol(x: np.ndarray, deriv: int, dt: float) -> np.ndarray:
    """Savitzky-Golay along axis 0; window 7, order 2, shrunk to what a short chunk allows."""
    n = x.shape[0]
    window = min(SG_WINDOW, n if n % 2 else n - 1)
    order = min(SG_ORDER, window - 1)
    if deriv > order:  # too few samples to estimate this derivative: a constant fit
        return np.zeros_like(x, dtype=float)
    return savgol_filter(x, window, order, deriv=deriv, delta=dt, axis=0)


def comfort_signals(acceleration: np.ndarray, angular_velocity: np.ndarray, forward: np.ndarray, right: np.ndarray,
                    dt: float, mode: str) -> dict[str, np.ndarray]:
    """Per-step kinematics of one chunk, the quantities checked against `COMFORT_BOUNDS`.

    lon_acc / lat_acc: the acceleration projected on the forward / right vectors, then smoothed; jerk: |d a / dt|
    of the acceleration vector; lon_jerk: d lon_acc / dt; yaw_rate: smoothed omega_z; yaw_acc: d omega_z / dt.
    mode="bench2drive" reproduces the public script: omega is taken in deg/s (CARLA's unit; ours is rad/s, so it is
    multiplied by 180/pi) and "yaw_acc" is the smoothed yaw rate itself (no derivative).
    """
    check_mode(mode)
    acc = np.asarray(acceleration, dtype=float)
    fwd = np.asarray(forward, dtype=float)
    rgt = np.asarray(right, dtype=float)
    omega_z = np.asarray(angular_velocity, dtype=float)[:, 2]
    if mode == "bench2drive":
        omega_z = np.degrees(omega_z)
    lon_raw = np.sum(acc * fwd, axis=1)
    lat_raw = np.sum(acc * rgt, axis=1)
    yaw_rate = _savgol(omega_z, 0, dt)
    return {
        "lon_acc": _savgol(lon_raw, 0, dt),
        "lat_acc": _savgol(lat_raw, 0, dt),
        "jerk": np.linalg.norm(_savgol(acc, 1, dt), axis=1),
        "lon_jerk": _savgol(lon_raw, 1, dt),
        "yaw_rate": yaw_rate,
        "yaw_acc": yaw_rate if mode == "bench2drive" else _savgol(omega_z, 1, dt),
    }


def is_comfortable(signals: Mapping[str, np.ndarray]) -> bool:
    """True when every step of every signal lies strictly inside its `COMFORT_BOUNDS`."""
    for name, (lo, hi) in COMFORT_BOUNDS.items():
        x = np.asarray(signals[name], dtype=float)
        if lo is not None and not np.all(x > lo):
            return False
        if hi is not None and not np.all(x < hi):
            return False
    return True


def comfort_chunks(n_steps: int) -> list[tuple[int, int]]:
    """[start, end) of the 20-step chunks; the incomplete last chunk is dropped; ≤ 20 steps is one chunk."""
    if n_steps <= COMFORT_CHUNK:
        return [(0, n_steps)]
    return [(i * COMFORT_CHUNK, (i + 1) * COMFORT_CHUNK) for i in range(n_steps // COMFORT_CHUNK)]


def route_comfort(log: RouteLog, mode: str = "corrected") -> float:
    """Share of comfortable 20-step chunks (each chunk smoothed on its own). An empty log scores 1.0."""
    check_mode(mode)
    if log.length == 0:
        return 1.0
    acc = np.asarray(log.acceleration, dtype=float)
    omg = np.asarray(log.angular_velocity, dtype=float)
    fwd = np.asarray(log.forward, dtype=float)
    rgt = np.asarray(log.right, dtype=float)
    ok = [is_comfortable(comfort_signals(acc[a:b], omg[a:b], fwd[a:b], rgt[a:b], float(log.control_dt), mode))
          for a, b in comfort_chunks(log.length)]
    return float(np.mean(ok))
