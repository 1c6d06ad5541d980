"""The world model's time scale: episodes are recorded at the control rate and read at the model rate.

The paper's world model steps at an effective 2 Hz (tau = 6 imagined steps are 3 s, the m = 5 history 2.5 s), while
the car is controlled at 10 Hz. Episodes stay recorded at the control rate (``crispdrive collect``); the world model
reads them every ``stride = control_hz / model_hz`` control steps (``model_stride``).

Grid. For an episode of T control steps and a phase p in [0, stride), model step i is control step
g_i = p + i * stride; when the grid does not land on the episode's last step T - 1, that step is appended, so the
terminal step and the last reward are never lost (that last interval is shorter). Every phase is a valid
2-Hz reading of the same episode: training reads all of them (``stride`` times the sequences of one phase), and the
driving agent keeps one filter per phase (``crispdrive.policy.agent``), so every control step has a model state that
has seen exactly 0.5 s between its observations.

Intervals. Model step i stands for the control steps I_i = (g_{i-1}, g_i] (I_0 = [0, g_0], which holds the episode's
first step, so model step 0 of every phase is ``is_first``). Each key is read by one rule (``aggregation``):

- ``sample``   the value at g_i: observations, latents, labels, measurements, the expert's decision;
- ``any``      any over I_i: ``is_first``, ``is_terminal``, ``is_last``;
- ``mean``     the mean over I_i: ``prev_action``, the mean action applied between the two observations;
- ``sum``      the sum over I_i: the recorded ``reward``;
- ``substeps`` the values of I_i's control steps, (stride, ...) padded by repeating I_i's last one, with
               ``SUBSTEP_VALID`` (stride,) marking the real ones: the raw reward quantities ``rt_*``, because the
               reward is a nonlinear function of them, applied per control step under a style and then summed over the
               interval (``crispdrive.world_model.losses.reward_targets``).

stride = 1 reads every control step with every rule reducing to ``sample`` — except ``substeps``, which gives a
trailing dimension of 1 — the world model at the control rate (``model_hz = control_hz``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import numpy as np

from .format import read_window

__all__ = ["DEFAULT_CONTROL_HZ", "SUBSTEP_VALID", "STEP_VALID", "RULES", "aggregation", "model_stride", "model_grid",
           "interval_starts", "to_model_steps", "episode_control_hz", "read_model_steps"]

DEFAULT_CONTROL_HZ = 10.0  # episodes that record no rate (sim.config.SimConfig.control_hz's default)
SUBSTEP_VALID = "_substep_valid"  # (..., stride) bool: which entries of a "substeps" key are real control steps
STEP_VALID = "_valid"  # (L,) bool: which model steps of a padded window are real (WindowDataset(pad_short=True))
RULES = ("sample", "any", "mean", "sum", "substeps")
_BY_KEY = {"is_first": "any", "is_terminal": "any", "is_last": "any", "prev_action": "mean", "reward": "sum"}
_BY_PREFIX = (("rt_", "substeps"),)


def aggregation(key: str) -> str:
    """The rule (RULES) by which `key` is read at the model rate."""
    rule = _BY_KEY.get(key)
    if rule is not None:
        return rule
    for prefix, r in _BY_PREFIX:
        if key.startswith(prefix):
            return r
    return "sample"


def model_stride(control_hz: float, model_hz: float) -> int:
    """Control steps per model step; the model rate must divide the control rate."""
    for name, v in (("control_hz", control_hz), ("model_hz", model_hz)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name}={v!r} must be a finite rate > 0 (Hz)")
    if model_hz > control_hz:
        raise ValueError(f"model_hz={model_hz:g} is faster than the episodes' control rate {control_hz:g} Hz")
    k = control_hz / model_hz
    if abs(k - round(k)) > 1e-6:
        raise ValueError(f"model_hz={model_hz:g} must divide the control rate {control_hz:g} Hz a whole number of "
                         f"times (e.g. {control_hz / max(1, math.floor(k)):g} or {control_hz / math.ceil(k):g})")
    return int(round(k))


def model_grid(length: int, stride: int, phase: int = 0) -> np.ndarray:
    """Control-step indices of the model steps of one phase of an episode of `length` steps (int64, increasing,
    ending at length - 1)."""
    if length < 1:
        raise ValueError(f"length={length} must be >= 1")
    if stride < 1 or not 0 <= phase < stride:
        raise ValueError(f"phase={phase} must be in [0, stride={stride})")
    g = np.arange(min(phase, length - 1), length, stride, dtype=np.int64)
    if g[-1] != length - 1:
        g = np.append(g, length - 1)
    return g


def interval_starts(grid: np.ndarray) -> np.ndarray:
    """First control step of each model step's interval I_i = (g_{i-1}, g_i] (I_0 starts at 0)."""
    return np.concatenate([[0], np.asarray(grid[:-1], np.int64) + 1]).astype(np.int64)


def to_model_steps(window: Mapping[str, np.ndarray], offset: int, grid: np.ndarray, starts: np.ndarray,
                   stride: int) -> dict[str, np.ndarray]:
    """Control-rate arrays `window` (each (n, ...), its row 0 being control step `offset`) -> model-rate arrays for
    the model steps at control steps `grid` whose intervals begin at `starts` (both absolute indices inside the
    window). Adds SUBSTEP_VALID (L, stride) when a key is read by "substeps"."""
    g = np.asarray(grid, np.int64) - offset
    a = np.asarray(starts, np.int64) - offset
    n = next(iter(window.values())).shape[0] if window else 0
    if len(g) == 0 or a[0] < 0 or g[-1] >= n or np.any(g < a):
        raise ValueError(f"model steps at {grid.tolist()} (intervals from {starts.tolist()}) are not inside the "
                         f"window of control steps [{offset}, {offset + n})")
    if np.any(a[1:] != g[:-1] + 1):
        raise ValueError("model-step intervals must be contiguous: starts[i + 1] == grid[i] + 1")
    lengths = g - a + 1
    if lengths.max() > stride:
        raise ValueError(f"an interval of {int(lengths.max())} control steps is longer than stride={stride}")
    out: dict[str, np.ndarray] = {}
    sub_idx = sub_valid = None
    for key, arr in window.items():
        rule = aggregation(key)
        arr = np.asarray(arr)
        if rule == "sample" or stride == 1 and rule != "substeps":
            out[key] = arr[g]
        elif rule == "any":
            out[key] = np.logical_or.reduceat(arr[:g[-1] + 1].astype(bool), a, axis=0).astype(arr.dtype)
        elif rule == "sum":
            out[key] = np.add.reduceat(arr[:g[-1] + 1].astype(np.float64), a, axis=0).astype(arr.dtype)
        elif rule == "mean":
            tot = np.add.reduceat(arr[:g[-1] + 1].astype(np.float64), a, axis=0)
            out[key] = (tot / lengths.reshape(-1, *([1] * (arr.ndim - 1)))).astype(arr.dtype)
        else:  # substeps
            if sub_idx is None:
                j = np.arange(stride, dtype=np.int64)[None]
                sub_valid = j < lengths[:, None]
                sub_idx = np.minimum(a[:, None] + j, g[:, None])
            out[key] = arr[sub_idx]
    if sub_valid is not None:
        out[SUBSTEP_VALID] = sub_valid
    return out


def episode_control_hz(meta: Mapping) -> float:
    """The control rate an episode was recorded at (its meta's sim config; DEFAULT_CONTROL_HZ when it records
    none)."""
    sim = meta.get("sim_config")
    if isinstance(sim, dict) and sim.get("control_hz"):
        return float(sim["control_hz"])
    cfg = meta.get("config")
    if isinstance(cfg, dict) and cfg.get("hz"):
        return float(cfg["hz"])
    return DEFAULT_CONTROL_HZ


def read_model_steps(path, length: int, keys: Iterable[str], stride: int, phase: int = 0,
                     start: int = 0, count: int | None = None) -> dict[str, np.ndarray]:
    """Model steps start .. start+count-1 (default: to the end) of one phase of the episode file at `path` of
    `length` control steps, every key by its rule."""
    grid = model_grid(length, stride, phase)
    count = len(grid) - start if count is None else int(count)
    if not (0 <= start and count >= 1 and start + count <= len(grid)):
        raise ValueError(f"model steps [{start}, {start + count}) of a phase with {len(grid)} model steps")
    g = grid[start:start + count]
    a = interval_starts(grid)[start:start + count]
    w = read_window(path, int(a[0]), int(g[-1] - a[0] + 1), list(keys))
    return to_model_steps(w, int(a[0]), g, a, stride)
