"""Does the imagined world answer the ego's action the way the real one does? The gap to the road user ahead and the
ego's speed, imagined under full brake, coasting and full throttle from the same observed states — or, with
`--dim steer`, the route's target point and the gap under steering held left, straight and right.

    python benchmarks/action_response.py --wm RUN/world_model [--wm OTHER/world_model ...] [--starts 1024]
                                         [--near 15] [--min-speed 2] [--dim pedal|steer] [--steer 0.3] [--sim-reference] [--json F]

Each world model must have the lead readout (`alpha_lead > 0`, `world_model/road_users.py`) and the measurement
head. Start states are drawn (seeded) from the policy's start-state table of its own training episodes
(`StartStates`, 8 observed steps of context, as PPO starts); from each the world model imagines 6 model steps (3 s at
2 Hz) with the action held at steer 0 and throttle/brake -1 (full brake), 0 (coast) or +1 (full throttle), and reads
its lead readout (the distance to the road user ahead in the ego's corridor) and its decoded speed at 1 s and 3 s.
Reported for all starts and for the starts that matter for a collision: a road user within `--near` m ahead (by the
readout at the start) and the ego moving faster than `--min-speed` m/s (recorded). In the real world, from such a
start, throttle closes the gap faster than braking; a world model that answers throttle with a *wider* gap has
learnt what the expert's data correlates (it accelerates when the road ahead is clear), not what the action does —
and PPO in its imagination learns to accelerate towards the car ahead.

`--dim steer` (overtaking: a blocker is passed only by leaving the lane): the pedal held at 0 (coast) and the steer at
-s, 0 and +s (`--steer`, 0.3; positive steers right, the ego frame is x forward, y right). Read after 1 s and 3 s: the
measurement head's decoding of the route's next target point (its lateral y, m) and the lead readout; for either
dimension also what PPO is shown, the imagined reward summed over the 3 s (moderate style) and the predicted
probability of surviving them. In the real
world, steering right turns the ego right, so the target point, fixed on the route ahead, moves to the ego's left
(y falls) and steering left moves it right; and a road user ahead in the lane leaves the ego's corridor, so the gap
to the lead opens under either steer against straight. An imagination in which the target point does not move with
the steer cannot show a policy what steering does; one in which the gap does not open cannot teach it to swerve.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from crispdrive.core.style import StyleSpace  # noqa: E402
from crispdrive.eval.probes import r2  # noqa: E402
from crispdrive.policy.actor_critic import style_tensor  # noqa: E402
from crispdrive.policy.imagination import StartStates  # noqa: E402
from crispdrive.policy.inputs import TARGET_POINT_GAIN  # noqa: E402
from crispdrive.world_model.checkpoint import load_world_model, policy_latents  # noqa: E402
from crispdrive.world_model.measurements import SPEED_SCALE  # noqa: E402
from crispdrive.world_model.road_users import LEAD_MAX  # noqa: E402

ACTIONS = {"full brake": -1.0, "coast": 0.0, "full throttle": 1.0}
CONTEXT, HORIZON = 8, 6
TP_SCALE = 20.0  # m per unit of the measurement vector's target-point entries (world_model.measurements)


def r_squared(pred: torch.Tensor, true: torch.Tensor) -> float | None:
    """`crispdrive.eval.probes.r2` of `pred` against `true`; None where `true` does not vary (or has one value)."""
    return None if true.numel() < 2 or float(true.var()) <= 0 else r2(pred, true)


def steer_actions(s: float) -> dict[str, tuple[float, float]]:
    """The held (steer, throttle/brake) of `--dim steer`: left, straight, right at coast."""
    return {"steer left": (-s, 0.0), "straight": (0.0, 0.0), "steer right": (s, 0.0)}


def response(wm: Path, starts: int, near: float, min_speed: float, seed: int = 1, max_steps: int = 20_000,
             dim: str = "pedal", steer: float = 0.3) -> dict:
    model = load_world_model(wm).eval()
    if getattr(model, "road_head", None) is None or getattr(model, "meas_head", None) is None:
        raise SystemExit(f"--wm {wm}: the world model needs its lead readout (alpha_lead > 0) and measurement head")
    st = StartStates.build(model, policy_latents(wm), CONTEXT, max_steps=max_steps)
    actions = ({n: (0.0, thr) for n, thr in ACTIONS.items()} if dim == "pedal" else steer_actions(steer))
    out: dict = {"wm": str(wm), "dim": dim, "start_states": len(st), "groups": {}}
    with torch.no_grad():
        idx = st.valid[torch.randint(len(st), (starts,), generator=torch.Generator().manual_seed(seed))]
        traj = st.gather(idx)
        d0 = model.road_head(model.decision_features(traj)[-1])[..., 0].clamp(min=0.0) * LEAD_MAX
        groups = {"all": torch.ones_like(d0, dtype=torch.bool),
                  f"lead within {near:g} m, moving > {min_speed:g} m/s": (d0 < near) & (st.speed[idx] > min_speed)}
        for label, sel in groups.items():
            out["groups"][label] = {"n": int(sel.sum()), "start_gap_median_m": float(d0[sel].median())
                                    if sel.any() else None}
        c_mod = model.style_embedding(style_tensor(StyleSpace(), torch.tensor([0.5]))[1])  # (1, d): moderate
        m0 = model.meas_head(model.decision_features(traj)[-1])
        # how well the head reads the target point's y where it is observed: decoded against recorded, start steps
        rec_y = st.meas[idx, 2] / TARGET_POINT_GAIN * TP_SCALE
        for label, sel in groups.items():
            if sel.any():
                dec_y = m0[..., 2][sel] * TP_SCALE
                g = out["groups"][label]
                g["start_target_y_mean_m"] = float(dec_y.mean())
                g["start_target_y_recorded_std_m"] = float(rec_y[sel].std()) if int(sel.sum()) > 1 else 0.0
                g["start_target_y_r2"] = r_squared(dec_y, rec_y[sel])
        for name, (steer_v, thr) in actions.items():
            torch.manual_seed(seed)  # the same prior noise under every action
            acts = torch.zeros(HORIZON, len(idx), 2)
            acts[..., 0], acts[..., 1] = steer_v, thr
            dec = model.imagine(traj, CONTEXT - 1, HORIZON, actions=acts, context=CONTEXT)
            gap = model.road_head(dec.features)[..., 0].clamp(min=0.0) * LEAD_MAX  # a distance: >= 0
            meas = model.meas_head(dec.features)
            speed, tp_y = meas[..., 0] * SPEED_SCALE, meas[..., 2] * TP_SCALE
            # what PPO is shown: the imagined reward summed over the horizon (moderate style, s = 0.5) and the
            # predicted probability that the 3 s are survived (the product of the continuations)
            reward = model.reward(dec.features, c_mod.expand(HORIZON, len(idx), -1)).sum(0)
            survive = torch.sigmoid(model.cont(dec.features)).prod(0)
            for label, sel in groups.items():
                if not sel.any():
                    continue
                out["groups"][label][name] = {
                    "gap_1s_median_m": float(gap[1][sel].median()), "gap_3s_median_m": float(gap[-1][sel].median()),
                    "speed_1s_mean_ms": float(speed[1][sel].mean()), "speed_3s_mean_ms": float(speed[-1][sel].mean()),
                    "target_y_1s_mean_m": float(tp_y[1][sel].mean()), "target_y_3s_mean_m": float(tp_y[-1][sel].mean()),
                    "reward_3s_mean": float(reward[sel].mean()), "survive_3s_mean": float(survive[sel].mean())}
    for g in out["groups"].values():
        if "full throttle" in g:  # the sign that matters: throttle minus brake, in gap after 3 s
            g["throttle_minus_brake_gap_3s_m"] = g["full throttle"]["gap_3s_median_m"] - g["full brake"]["gap_3s_median_m"]
        if "steer right" in g:  # right minus left in the target point's y (the real world: < 0), and the swerve's gap
            g["right_minus_left_target_y_3s_m"] = (g["steer right"]["target_y_3s_mean_m"]
                                                   - g["steer left"]["target_y_3s_mean_m"])
            g["swerve_minus_straight_gap_3s_m"] = (0.5 * (g["steer right"]["gap_3s_median_m"]
                                                          + g["steer left"]["gap_3s_median_m"])
                                                   - g["straight"]["gap_3s_median_m"])
            g["swerve_minus_straight_reward_3s"] = (0.5 * (g["steer right"]["reward_3s_mean"]
                                                           + g["steer left"]["reward_3s_mean"])
                                                    - g["straight"]["reward_3s_mean"])
    return out


def sim_reference(steer: float, scenarios: tuple[str, ...] = ("ParkedObstacle", "Accident"), seed: int = 1_000_000,
                  warmup: int = 30, hold: int = 30) -> dict:
    """The simulator's own answer to the held steer (the reference for `--dim steer`): from each scenario's start, the
    ego drives straight at throttle 0.3 for `warmup` control steps (3 s), then holds (-steer, 0), (0, 0) or (+steer, 0)
    for `hold` steps (3 s, or until the episode ends); the target point's y after 1 s and at the end, and the speed."""
    import numpy as np

    from crispdrive.sim.env import CrispDriveEnv

    out = {}
    for scen in scenarios:
        env = CrispDriveEnv(scen)
        row = {}
        for name, (st, thr) in steer_actions(steer).items():
            obs, _ = env.reset(seed=seed)
            for _ in range(warmup):
                obs, *_ = env.step(np.array([0.0, 0.3], np.float32))
            v0, ys = float(obs["speed"][0]), []
            for _ in range(hold):
                obs, _, term, trunc, _ = env.step(np.array([st, thr], np.float32))
                ys.append(float(obs["target_point"][1]))
                if term or trunc:
                    break
            row[name] = {"speed_at_start_ms": v0, "target_y_1s_m": ys[min(9, len(ys) - 1)], "target_y_end_m": ys[-1],
                         "steps_held": len(ys)}
        out[scen] = row
        env.close()
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--wm", type=Path, action="append", required=True, help="a world_model directory (repeatable)")
    ap.add_argument("--starts", type=int, default=1024, help="start states drawn (1024)")
    ap.add_argument("--near", type=float, default=15.0, help="m: the close-lead group's gap at the start (15)")
    ap.add_argument("--min-speed", type=float, default=2.0, help="m/s: the close-lead group's recorded speed (2)")
    ap.add_argument("--max-steps", type=int, default=20_000, help="dataset steps the start-state table reads")
    ap.add_argument("--dim", choices=("pedal", "steer"), default="pedal",
                    help="the action dimension held: pedal (brake / coast / throttle) or steer (left / straight / right)")
    ap.add_argument("--steer", type=float, default=0.3, help="with --dim steer: the held |steer|, in (0, 1] (0.3)")
    ap.add_argument("--sim-reference", action="store_true",
                    help="with --dim steer: also measure the simulator's own answer to the held steer (sim_reference)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    a = ap.parse_args(argv)
    if a.starts < 1 or a.near <= 0 or a.min_speed < 0 or a.max_steps < CONTEXT:
        ap.error("--starts >= 1, --near > 0, --min-speed >= 0 and --max-steps >= 8")
    if not 0.0 < a.steer <= 1.0:
        ap.error(f"--steer {a.steer}: the held steer must be in (0, 1]")
    for wm in a.wm:
        if not (wm / "ckpt").is_dir():
            ap.error(f"--wm {wm}: no trained world model there (expected {wm / 'ckpt'})")
    torch.set_num_threads(1)
    res = {"runs": [response(wm, a.starts, a.near, a.min_speed, max_steps=a.max_steps, dim=a.dim, steer=a.steer)
                    for wm in a.wm]}
    if a.sim_reference and a.dim == "steer":
        res["simulator"] = sim_reference(a.steer)
        for scen, row in res["simulator"].items():
            print(f"simulator {scen}: " + "  ".join(
                f"{n}: target y {r['target_y_1s_m']:+.1f} m after 1 s, {r['target_y_end_m']:+.1f} m after "
                f"{r['steps_held'] / 10:.1f} s (from {r['speed_at_start_ms']:.1f} m/s)" for n, r in row.items()))
    names = list(ACTIONS) if a.dim == "pedal" else list(steer_actions(a.steer))
    for r in res["runs"]:
        print(r["wm"])
        for label, g in r["groups"].items():
            line = "  ".join(f"{n}: gap {g[n]['gap_3s_median_m']:.1f} m, speed {g[n]['speed_3s_mean_ms']:.1f} m/s, "
                             f"target y {g[n]['target_y_3s_mean_m']:+.1f} m, reward {g[n]['reward_3s_mean']:+.2f}"
                             for n in names if n in g)
            print(f"  {label} (n={g['n']}, start gap {g['start_gap_median_m']}): after 3 s  {line}")
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
