"""What the data says the steering does: per model step (the world model's stride), the target point's lateral move
against the mean steer applied over the step times the speed — the relation an imagination that answers the
steering must carry (benchmarks/action_response.py --dim steer measures whether it does).

    python benchmarks/steer_in_data.py --data DATASET [--stride 5] [--json F]

For each episode and each of the `stride` phases (crispdrive.data.timescale, as the world model reads them): Δy_t =
target_y_t − target_y_{t−1} (m, ego frame, y right) and x_t = prev_action_t[steer] · speed_{t−1} (the mean steer of
the interval, times the speed at its start). Reported: the least-squares slope b of Δy ≈ b · x (through 0), its R²,
the spread of Δy and of the target point's y, and how often the executed steer is large (10 Hz and per model step).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from crispdrive.data.format import scan_episodes  # noqa: E402
from crispdrive.data.timescale import read_model_steps  # noqa: E402


def fit_through_origin(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(b, R²) of y ≈ b · x by least squares through the origin (R² against y's own mean)."""
    sxx = float((x * x).sum())
    if sxx <= 0:
        raise ValueError("the steer · speed values are all 0: nothing to fit")
    b = float((x * y).sum()) / sxx
    sst = float(((y - y.mean()) ** 2).sum())
    return b, (1.0 - float(((y - b * x) ** 2).sum()) / sst) if sst > 0 else float("nan")


def measure(data: Path, stride: int = 5) -> dict:
    recs = scan_episodes(data)
    if not recs:
        raise SystemExit(f"--data {data}: no episodes")
    xs, ys, steer_model, steer_ctrl, tp_y = [], [], [], [], []
    for rec in recs:
        for phase in range(min(stride, rec.length)):
            w = read_model_steps(rec.path, rec.length, ["target_point", "prev_action", "speed"], stride, phase)
            y = np.asarray(w["target_point"], np.float64)[:, 1]
            a = np.asarray(w["prev_action"], np.float64)[:, 0]
            v = np.asarray(w["speed"], np.float64).reshape(-1)
            xs.append(a[1:] * v[:-1]), ys.append(y[1:] - y[:-1]), steer_model.append(a[1:]), tp_y.append(y)
        steer_ctrl.append(np.asarray(read_model_steps(rec.path, rec.length, ["action"], 1, 0)["action"])[:, 0])
    x, y, sm, sc, ty = (np.concatenate(v) for v in (xs, ys, steer_model, steer_ctrl, tp_y))
    b, r2 = fit_through_origin(x, y)
    big = np.abs(sm) > 0.05
    b_big, r2_big = fit_through_origin(x[big], y[big]) if big.sum() > 1 else (float("nan"), float("nan"))
    return {"data": str(data), "episodes": len(recs), "model_steps": int(len(x)), "stride": stride,
            "slope_m_per_steer_ms": b, "r2": r2, "slope_large_steer": b_big, "r2_large_steer": r2_big,
            "delta_y_std_m": float(y.std()), "target_y_std_m": float(ty.std()),
            "steer_10hz_std": float(sc.std()), "steer_10hz_above_0.1": float((np.abs(sc) > 0.1).mean()),
            "steer_model_step_std": float(sm.std()), "steer_model_step_above_0.05": float(big.mean())}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="a dataset written by crispdrive collect")
    ap.add_argument("--stride", type=int, default=5, help="control steps per model step (5: 2 Hz at 10 Hz control)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    a = ap.parse_args(argv)
    if a.stride < 1:
        ap.error(f"--stride {a.stride} must be >= 1")
    if not a.data.is_dir():
        ap.error(f"--data {a.data}: no such directory")
    res = measure(a.data, a.stride)
    print(f"{res['model_steps']} model steps of {res['episodes']} episodes: Δtarget_y ≈ {res['slope_m_per_steer_ms']:.3f}"
          f" · steer · speed (R² {res['r2']:.3f}; on |steer| > 0.05: {res['slope_large_steer']:.3f}, R² "
          f"{res['r2_large_steer']:.3f}); Δy spread {res['delta_y_std_m']:.2f} m, target y spread "
          f"{res['target_y_std_m']:.2f} m; steer spread {res['steer_model_step_std']:.3f} per model step")
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
