"""Does the world model see the road user ahead while the car drives? Its lead readout along expert-driven routes.

    python benchmarks/readout_along_routes.py --run RUN [--scenarios A,B,...] [--seeds 1000000,1000001]
                                              [--max-steps 150] [--json F]

RUN/world_model must have been trained with `alpha_lead > 0` (its lead readout, `world_model/road_users.py`). The
privileged expert drives each (scenario, seed) route in the moderate style; at every control step the world model
filters the camera images, measurements and the expert's previous action exactly as the camera-only agent does
(`PolicyAgent`: VAE posterior mean, one posterior step, the causal prefix of the last `context` states), and its
readout's lead distance is compared with the true one (the nearest road user ahead in the ego's corridor, 40 m when
none). Per route: the steps with a road user within `--near` m ahead (default 35), the share of those the readout
also puts within 35 m ("seen"), and the mean absolute error there. Unlike the probes (`probe_world_model.py`, fitted
on recorded episodes), this reads the readout the world model trained, in closed loop, on evaluation seeds.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from crispdrive.eval.agents import ExpertAgent, PrivilegedAgent  # noqa: E402
from crispdrive.eval.bench import RouteSpec  # noqa: E402
from crispdrive.eval.runner import run_route  # noqa: E402
from crispdrive.policy.agent import PolicyAgent, load_parts  # noqa: E402
from crispdrive.policy.config import get_preset  # noqa: E402
from crispdrive.policy.ppo import build_actor_critic  # noqa: E402
from crispdrive.sim.config import SimConfig  # noqa: E402
from crispdrive.sim.scenarios import SCENARIO_NAMES  # noqa: E402
from crispdrive.world_model.checkpoint import run_sim_config  # noqa: E402
from crispdrive.world_model.road_users import LEAD_MAX, lead_and_nearest  # noqa: E402

DEFAULT_SCENARIOS = "ParkedObstacle,Accident,ConstructionZoneTwoWays,HardBrake,LaneChangeSlowTraffic"


class ExpertWithReadout(PrivilegedAgent):
    """The expert drives; the world model follows the camera stream with the expert's actions and reads the lead."""

    name = "expert+readout"
    needs_images = True

    def __init__(self, run: Path):
        parts = load_parts(run)
        self.model = parts[0]
        if getattr(self.model, "road_head", None) is None:
            raise SystemExit(f"{run}/world_model has no lead readout (trained with alpha_lead=0)")
        cfg = get_preset("demo")  # only its context length and input kind matter; the actor is never used
        self.follower = PolicyAgent(run, ac=build_actor_critic(self.model, cfg), cfg=cfg, parts=parts)
        self.expert = ExpertAgent()
        self.pred: list[float] = []

    def setup(self, style: float | None = None) -> None:
        self.expert.setup(style)
        self.follower.setup(style)

    def reset(self, route_id: str, seed: int) -> None:
        self.expert.reset(route_id, seed)
        self.follower.reset(route_id, seed)
        self.pred = []

    @torch.no_grad()
    def act_privileged(self, obs, world) -> np.ndarray:
        f, m = self.follower, self.model
        window = f.observe(obs)  # the world model's update on this observation (no policy)
        action = self.expert.act_privileged(obs, world)
        f.commit(torch.as_tensor(np.asarray(action, np.float32))[None])
        feat = m.decision_features(type(window[-1]).stack(window))[-1]
        self.pred.append(float(m.road_head(m.policy_input(feat, "features"))[0, 0]) * LEAD_MAX)
        return action


def true_lead(info: dict) -> float:
    e = info["ego"]
    ego = torch.tensor([[e["x"], e["y"], e["yaw"]]], dtype=torch.float32)
    out = lead_and_nearest(ego, torch.as_tensor(info["agents"])[None], torch.as_tensor(info["agents_mask"])[None])
    return float(out[0, 0]) * LEAD_MAX


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True, help="run directory holding world_model/")
    ap.add_argument("--scenarios", default=DEFAULT_SCENARIOS, help="comma-separated scenario types")
    ap.add_argument("--seeds", default="1000000,1000001", help="comma-separated route seeds")
    ap.add_argument("--max-steps", type=int, default=150, help="control steps per route (default 150)")
    ap.add_argument("--near", type=float, default=35.0, help="a road user this close ahead counts (m)")
    ap.add_argument("--rig", type=Path, default=None,
                    help="JSON camera rig to render (default: the rig RUN's world model was trained on)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args(argv)
    scenarios = [s for s in args.scenarios.split(",") if s]
    bad = [s for s in scenarios if s not in SCENARIO_NAMES]
    if bad:
        ap.error(f"--scenarios: unknown {bad}; known: {', '.join(SCENARIO_NAMES)}")
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s]
    except ValueError:
        ap.error(f"--seeds {args.seeds!r} must be comma-separated integers")
    if args.max_steps < 1 or not 0 < args.near < LEAD_MAX:
        ap.error(f"--max-steps must be >= 1 and --near in (0, {LEAD_MAX})")
    if args.rig is not None and not args.rig.is_file():
        ap.error(f"--rig {args.rig}: no such file")
    sim = SimConfig(rig=json.loads(args.rig.read_text())) if args.rig else run_sim_config(args.run)
    torch.set_num_threads(1)
    agent = ExpertWithReadout(args.run)
    agent.setup(0.5)
    rows = []
    for sc in scenarios:
        for seed in seeds:
            truth: list[float] = []
            run_route(agent, RouteSpec(f"{sc}/{seed}", sc, seed), sim, style=0.5,
                      on_step=lambda info: truth.append(true_lead(info)), max_steps=args.max_steps)
            # pred[k] reads observation k; truth[k] is the state after step k, i.e. observation k + 1
            t, p = np.asarray(truth[:-1]), np.asarray(agent.pred[1:len(truth)])
            near = t < args.near
            rows.append({"scenario": sc, "seed": seed, "steps": int(len(t)), "near_steps": int(near.sum()),
                         "seen": float((p[near] < args.near).mean()) if near.any() else None,
                         "mae_m": float(np.abs(t - p)[near].mean()) if near.any() else None})
    print(f"lead readout of {args.run}/world_model along expert-driven routes (road user within {args.near:g} m)")
    print("| route | steps near | seen | mean abs error m |\n|---|---|---|---|")
    for r in rows:
        seen = "—" if r["seen"] is None else f"{r['seen']:.2f}"
        mae = "—" if r["mae_m"] is None else f"{r['mae_m']:.1f}"
        print(f"| {r['scenario']} {r['seed']} | {r['near_steps']} | {seen} | {mae} |")
    scored = [r for r in rows if r["seen"] is not None]
    summary = {"routes": len(scored),
               "seen_mean": float(np.mean([r["seen"] for r in scored])) if scored else None,
               "mae_mean_m": float(np.mean([r["mae_m"] for r in scored])) if scored else None}
    if scored:
        print(f"mean over {len(scored)} routes: seen {summary['seen_mean']:.2f}, "
              f"error {summary['mae_mean_m']:.1f} m")
    out = {"run": str(args.run), "rows": rows, "summary": summary}
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
