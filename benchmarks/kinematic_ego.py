"""How well the kinematic ego of imagination (crispdrive.policy.kinematics) follows the world it stands for: the
carried speed and target point against the recorded ones, over the τ model steps of an imagined rollout.

    python benchmarks/kinematic_ego.py --data DATASET [--horizon 6] [--max-starts 3000] [--sim-routes 8] [--json F]

`--data`: every model-rate sequence of the dataset (crispdrive.data.timescale, each phase) as PPO's start states see
it — the route polyline from the recorded target points and poses (`route_polylines`) — with the ego carried from a
start under the actions the recorded driver executed (each model step's mean action, held: imagination's hold) and
compared with the recorded speed and target point k steps later. `--sim-routes N`: N scenario routes of crisp-bench
in the simulator, from 3 s of cruising, random actions held one model step each (steer in ±0.3, pedal in ±0.5),
the carried ego against the simulator's own (the route from the simulator's route points). Reported per horizon
step k: the median and 90th percentile of the target-point error (m) and of the speed error (m/s).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

import torch  # noqa: E402

from crispdrive.data.format import scan_episodes  # noqa: E402
from crispdrive.data.timescale import read_model_steps  # noqa: E402
from crispdrive.policy.kinematics import (EgoKinematics, EgoPose, PolylineRoute, route_polylines,  # noqa: E402
                                          route_target_point, step_ego)
from crispdrive.sim.config import SimConfig  # noqa: E402


def _summary(tp_err: list[list[float]], v_err: list[list[float]]) -> list[dict]:
    out = []
    for k, (t, v) in enumerate(zip(tp_err, v_err), 1):
        t, v = np.asarray(t), np.asarray(v)
        out.append({"step": k, "n": int(len(t)), "target_point_err_median_m": float(np.median(t)),
                    "target_point_err_p90_m": float(np.percentile(t, 90)), "speed_err_median_ms": float(np.median(v)),
                    "speed_err_p90_ms": float(np.percentile(v, 90))})
    return out


def carry(route: PolylineRoute, speed0: torch.Tensor, actions: torch.Tensor, kin: EgoKinematics,
          lookahead: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The carried ego under `actions` (H, B, 2) from `speed0` (B,): its target points (H, B, 2) and speeds (H, B)."""
    pose, tps, vs = EgoPose.start(speed0), [], []
    for a in actions:
        pose, _ = step_ego(pose, a, kin, route)
        tps.append(route_target_point(pose, route, lookahead)), vs.append(pose.v)
    return torch.stack(tps), torch.stack(vs)


def measure_data(data: Path, horizon: int, stride: int, max_starts: int, model_dt: float) -> dict:
    recs = scan_episodes(data)
    if not recs:
        raise SystemExit(f"--data {data}: no episodes")
    kin, lookahead = EgoKinematics.from_sim(model_dt), SimConfig().target_point_distance
    polys, v0, acts, tp_true, v_true, tp_start = [], [], [], [], [], []
    for rec in recs:
        if "ego" not in rec.steps:
            raise SystemExit(f"{rec.path}: no recorded ego poses (recorded by crispdrive collect)")
        for phase in range(min(stride, rec.length)):
            w = read_model_steps(rec.path, rec.length, ["target_point", "ego", "speed", "prev_action"], stride, phase)
            tp = np.asarray(w["target_point"], np.float64).reshape(-1, 2)
            n = len(tp)
            if n <= horizon:
                continue
            poly = route_polylines(tp, np.asarray(w["ego"], np.float64).reshape(n, -1))
            v = np.asarray(w["speed"], np.float64).reshape(-1)
            a = np.asarray(w["prev_action"], np.float64).reshape(n, 2)
            for i in range(n - horizon):
                polys.append(poly[i]), v0.append(v[i]), acts.append(a[i + 1:i + 1 + horizon]), tp_start.append(tp[i])
                tp_true.append(tp[i + 1:i + 1 + horizon]), v_true.append(v[i + 1:i + 1 + horizon])
    if not polys:
        raise SystemExit(f"--data {data}: no sequence longer than --horizon {horizon} model steps")
    pick = np.random.default_rng(0).permutation(len(polys))[:max_starts]
    route = PolylineRoute(torch.tensor(np.stack(polys)[pick]))
    tp_c, v_c = carry(route, torch.tensor(np.asarray(v0)[pick], dtype=torch.float32),
                      torch.tensor(np.stack(acts)[pick], dtype=torch.float32).transpose(0, 1), kin, lookahead)
    tp_t = torch.tensor(np.stack(tp_true)[pick], dtype=torch.float32).transpose(0, 1)
    v_t = torch.tensor(np.stack(v_true)[pick], dtype=torch.float32).transpose(0, 1)
    tp_err = torch.linalg.norm(tp_c - tp_t, dim=-1)
    tp0 = torch.tensor(np.stack(tp_start)[pick], dtype=torch.float32)
    v_0 = torch.tensor(np.asarray(v0)[pick], dtype=torch.float32)
    return {"data": str(data), "starts": int(len(pick)), "horizon": horizon,
            "per_step": _summary(tp_err.tolist(), (v_c - v_t).abs().tolist()),
            # the demo's zero-order hold of the start step's measurements, for comparison
            "held": _summary(torch.linalg.norm(tp_t - tp0, dim=-1).tolist(), (v_t - v_0).abs().tolist())}


def measure_sim(routes: int, horizon: int, model_dt: float, seed: int = 0) -> dict:
    from crispdrive.eval.bench import crisp_bench_v1
    from crispdrive.sim.env import CrispDriveEnv
    from crispdrive.sim.labels import to_ego_frame

    kin, lookahead = EgoKinematics.from_sim(model_dt), SimConfig().target_point_distance
    per = int(round(model_dt * SimConfig().control_hz))
    rng = np.random.default_rng(seed)
    tp_err, v_err = [[] for _ in range(horizon)], [[] for _ in range(horizon)]
    held_tp, held_v = [[] for _ in range(horizon)], [[] for _ in range(horizon)]
    every = crisp_bench_v1().routes
    for spec in every[:: max(1, len(every) // routes)][:routes]:
        env = CrispDriveEnv(spec.scenario)
        obs, _ = env.reset(seed=spec.seed)
        for _ in range(30):
            obs, *_ = env.step(np.array([0.0, 0.3], np.float32))
        w = env.world
        p0, h0 = w.ego.position.copy(), float(w.ego.heading)
        k = w.tracker.lookahead(lookahead)
        pts = np.concatenate([[[0.0, 0.0]], to_ego_frame(w.route.points, p0, h0)[k:k + 150:5]])
        route = PolylineRoute(torch.tensor(pts[None], dtype=torch.float32))
        pose = EgoPose.start(torch.tensor([float(obs["speed"][0])]))
        tp0, v0 = obs["target_point"].copy(), float(obs["speed"][0])
        for h in range(horizon):
            a = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.5, 0.5)], np.float32)
            done = False
            for _ in range(per):
                obs, _, term, trunc, _ = env.step(a)
                if term or trunc:
                    done = True
                    break
            if done:
                break
            pose, _ = step_ego(pose, torch.tensor(a[None]), kin, route)
            tp = route_target_point(pose, route, lookahead)[0].numpy()
            tp_err[h].append(float(np.hypot(*(tp - obs["target_point"]))))
            v_err[h].append(abs(float(pose.v[0]) - float(obs["speed"][0])))
            held_tp[h].append(float(np.hypot(*(tp0 - obs["target_point"]))))
            held_v[h].append(abs(v0 - float(obs["speed"][0])))
        env.close()
    kept = [i for i, t in enumerate(tp_err) if t]
    return {"routes": routes, "horizon": horizon,
            "per_step": _summary([tp_err[i] for i in kept], [v_err[i] for i in kept]),
            "held": _summary([held_tp[i] for i in kept], [held_v[i] for i in kept])}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, help="a dataset written by crispdrive collect")
    ap.add_argument("--horizon", type=int, default=6, help="model steps carried (6 = tau, 3 s at 2 Hz)")
    ap.add_argument("--stride", type=int, default=5, help="control steps per model step (5: 2 Hz at 10 Hz control)")
    ap.add_argument("--max-starts", type=int, default=3000, help="start steps drawn from the dataset (3000)")
    ap.add_argument("--sim-routes", type=int, default=0, help="also this many bench routes in the simulator (0)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    a = ap.parse_args(argv)
    for name, v in (("--horizon", a.horizon), ("--stride", a.stride), ("--max-starts", a.max_starts)):
        if v < 1:
            ap.error(f"{name} {v} must be >= 1")
    if a.sim_routes < 0:
        ap.error(f"--sim-routes {a.sim_routes} must be >= 0")
    if a.data is None and a.sim_routes == 0:
        ap.error("give --data DATASET, --sim-routes N, or both")
    if a.data is not None and not a.data.is_dir():
        ap.error(f"--data {a.data}: no such directory")
    model_dt = a.stride / SimConfig().control_hz
    res: dict = {}
    if a.data is not None:
        res["data"] = measure_data(a.data, a.horizon, a.stride, a.max_starts, model_dt)
    if a.sim_routes:
        res["sim"] = measure_sim(a.sim_routes, a.horizon, model_dt)
    for part, r in res.items():
        for key, label in (("per_step", "carried"), ("held", "held")):
            for row in r[key]:
                print(f"{part} {label} step {row['step']} ({row['step'] * model_dt:.1f} s, n {row['n']}): target "
                      f"point error median {row['target_point_err_median_m']:.2f} m (p90 "
                      f"{row['target_point_err_p90_m']:.2f}), speed error median {row['speed_err_median_ms']:.2f} m/s "
                      f"(p90 {row['speed_err_p90_ms']:.2f})")
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
