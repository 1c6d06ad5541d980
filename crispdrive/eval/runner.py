"""Closed-loop evaluation: drive every route of a bench with an agent, score each route as Bench2Drive does, write
the leaderboard checkpoint (`results.json`), `summary.json` and a per-route CSV. Resumable: finished routes are read
back from `results.json` and skipped; the file is rewritten atomically after every route, so an interrupted run
loses no finished route.

`results.json` records the settings that define its routes' results (`run_settings`: agent, bench and version,
scenarios, seeds, styles, max_steps, simulator/cameras). A rerun into the same directory with other settings is
refused before any work, naming each setting with both values; a results file that records no settings (an older
crispdrive) is refused too, since what it holds cannot be checked. The routes run on a backend
(`crispdrive.utils.backends`: `local` worker processes, the default, or Ray actors with `backend="ray"`); either
gives the same route records, and a worker that dies mid-route is replaced and its route driven again. The local
workers die with this process, and Ctrl-C cancels the queued routes at once.
"""

from __future__ import annotations

import csv
import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.style import NAMED_STYLES, check_style
from ..sim.config import SimConfig
from .agents import Agent, CameraObservation, make_agent
from .bench import Bench, RouteSpec
from .diversity import paired_style_difference
from ..utils.atomic import atomic_write_text as _atomic_write
from ..utils.settings import check_same_settings
from ..utils.backends import BackendSpec, check_backend, make_backend
from ..utils.workers import Interrupted, one_torch_thread
from .log import RouteLog

RESULTS_FORMAT = "crispdrive-leaderboard-checkpoint"
RESULTS_VERSION = 1


def parse_style(spec: str) -> tuple[str, float]:
    """'conservative' | 'moderate' | 'aggressive' | a float in [0, 1] -> (label, s)."""
    key = spec.strip().lower()
    if key in NAMED_STYLES:
        return key, NAMED_STYLES[key]
    try:
        s = float(key)
    except ValueError:
        raise ValueError(f"--style {spec!r}: use conservative, moderate, aggressive or a number in [0, 1]") from None
    return f"s={s:g}", check_style(s, f"--style {spec!r}: a style value")


# ---------------------------------------------------------------------------------------------------- one route
def _junction_completion(world) -> float | None:
    route = world.route
    junctions = world.scenario.layout.junctions
    if not junctions:
        return None
    inside = np.array([any(j.contains(p) for j in junctions) for p in route.points])
    if not inside.any():
        return None
    first_in = int(np.argmax(inside))
    after = np.flatnonzero(~inside[first_in:])
    if not len(after):
        return 100.0
    return float(route.percentages[first_in + after[0]])


TRAJECTORY_EVERY = 5  # 2 Hz at the 10 Hz control rate


def run_route(agent: Agent, route: RouteSpec, sim: SimConfig, style: float | None = None,
              video: Path | None = None, max_steps: int | None = None, on_step=None) -> RouteLog:
    """Drive `agent` on `route`; `on_step(info)` (optional) sees every step's info dict (GRPO reads its rewards)."""
    from ..sim import make_env

    render = agent.needs_images or video is not None
    env = make_env(route.scenario, config=sim, render_cameras=render, render_semantic=False)
    frames = []
    try:
        obs, info = env.reset(seed=route.seed)
        world = env.unwrapped.world
        extr, intr = env.unwrapped.rig.extrinsics(), env.unwrapped.rig.intrinsics()
        agent.reset(route.route_id, route.seed)
        rows: dict[str, list] = {k: [] for k in ("completion", "distance", "speed", "acceleration",
                                                 "angular_velocity", "forward", "right", "outside_lane",
                                                 "step_length", "background_speed", "clearance", "xy")}
        events: list[dict] = []
        prev_xy = np.array([info["ego"]["x"], info["ego"]["y"]])
        end_reason = "max_steps"
        t = 0
        while True:
            cam = CameraObservation(obs["images"], extr, intr, float(obs["speed"][0]), int(obs["command"]),
                                    obs["target_point"], world.time)
            action = agent.act_privileged(cam, world) if agent.privileged else agent.act(cam)
            action = np.clip(np.nan_to_num(np.asarray(action, np.float64), nan=0.0), -1.0, 1.0)
            obs, _, terminated, truncated, info = env.step(action)
            if on_step is not None:
                on_step(info)
            e = info["ego"]
            xy = np.array([e["x"], e["y"]])
            rows["completion"].append(info["route"]["completion"])
            k = min(info["route"]["next_index"], len(world.route.cumdist) - 1)
            rows["distance"].append(float(world.route.cumdist[max(k - 1, 0)]) if k > 0 else 0.0)
            rows["speed"].append(e["speed"])
            rows["acceleration"].append(e["acceleration"])
            rows["angular_velocity"].append(e["angular_velocity"])
            rows["forward"].append(e["forward"])
            rows["right"].append(e["right"])
            rows["outside_lane"].append(info["flags"]["outside_route_lanes"])
            rows["step_length"].append(float(np.linalg.norm(xy - prev_xy)))
            rows["background_speed"].append(_background_speed(info))
            rows["clearance"].append(_clearance(info))
            rows["xy"].append(xy)
            prev_xy = xy
            for ev in info["events"]:
                events.append({"step": t, **{kk: (float(v) if isinstance(v, np.floating) else v)
                                             for kk, v in ev.items()}})
            if video is not None and t % 2 == 0:
                from ..sim.visualize import composite

                frames.append(composite(env, obs, info, scale=2, bev_pixels=None))
            t += 1
            if terminated or truncated:
                ends = [ev["type"] for ev in info["events"] if ev["type"] in
                        ("route_completed", "route_deviation", "agent_blocked", "route_timeout", "tick_cap")]
                end_reason = ends[0] if ends else ("collision" if any(ev["type"] == "collision" for ev in
                                                                       info["events"]) else "ended")
                break
            if max_steps is not None and t >= max_steps:
                break
        log = RouteLog(
            route_id=route.route_id, scenario=route.scenario, seed=route.seed,
            abilities=tuple(world.scenario.abilities), route_length=float(world.route.length),
            control_dt=1.0 / sim.control_hz,
            completion=np.asarray(rows["completion"], float), distance=np.asarray(rows["distance"], float),
            speed=np.asarray(rows["speed"], float), acceleration=np.asarray(rows["acceleration"], float),
            angular_velocity=np.asarray(rows["angular_velocity"], float), forward=np.asarray(rows["forward"], float),
            right=np.asarray(rows["right"], float), outside_lane=np.asarray(rows["outside_lane"], bool),
            step_length=np.asarray(rows["step_length"], float),
            background_speed=np.asarray(rows["background_speed"], float), events=events, end_reason=end_reason,
            junction_completion=_junction_completion(world),
            meta={"duration_s": world.time, "style": style, "agent": agent.name, **_style_quantities(rows, sim),
                  # world-frame ego positions every TRAJECTORY_EVERY control steps (cm precision), starting at the
                  # first step: style diversity (eval/diversity.py) and BEV trajectory plots
                  "trajectory": np.round(np.asarray(rows["xy"], float).reshape(-1, 2)[::TRAJECTORY_EVERY], 2).tolist(),
                  "trajectory_dt": TRAJECTORY_EVERY / sim.control_hz},
        )
    finally:
        env.close()
    if video is not None and frames:
        import imageio.v3 as iio

        video.parent.mkdir(parents=True, exist_ok=True)
        iio.imwrite(video, np.stack(frames), duration=200, loop=0)
    return log


def _clearance(info: dict) -> float:
    """Centre distance (m) from the ego to the nearest other road user this step (inf when there is none)."""
    a, m = info["agents"], info["agents_mask"]
    if not m.any():
        return float("inf")
    e = info["ego"]
    return float(np.min(np.hypot(a[m, 2] - e["x"], a[m, 3] - e["y"])))


def _style_quantities(rows: dict, sim: SimConfig) -> dict:
    """What tells driving styles apart (docs/design.md): minimum clearance, longitudinal jerk, mean speed."""
    dt = 1.0 / sim.control_hz
    acc_v = np.asarray(rows["acceleration"], float).reshape(len(rows["acceleration"]), -1)
    fwd = np.asarray(rows["forward"], float).reshape(len(rows["forward"]), -1)
    k = min(acc_v.shape[1], fwd.shape[1]) if len(acc_v) else 0
    acc = (acc_v[:, :k] * fwd[:, :k]).sum(1) if k else np.zeros(0)  # longitudinal acceleration
    jerk = np.abs(np.diff(acc)) / dt if len(acc) > 1 else np.zeros(1)
    clear = np.asarray(rows["clearance"], float)
    finite = clear[np.isfinite(clear)]
    return {"min_clearance_m": float(finite.min()) if len(finite) else None,
            "mean_abs_jerk": float(jerk.mean()), "mean_speed": float(np.mean(rows["speed"])) if rows["speed"] else 0.0}


def style_summary(records: list[dict]) -> dict:
    """Means over routes of the per-route style quantities (routes without another road user are left out of the
    clearance mean)."""
    def mean(key):
        vals = [r["meta"].get(key) for r in records if r.get("meta", {}).get(key) is not None]
        return float(np.mean(vals)) if vals else None

    return {k: mean(k) for k in ("min_clearance_m", "mean_abs_jerk", "mean_speed")}


def _background_speed(info: dict, radius: float = 50.0) -> float:
    a, m = info["agents"], info["agents_mask"]
    if not m.any():
        return float("nan")
    e = info["ego"]
    sel = m & np.isin(a[:, 1], (0, 3)) & (np.hypot(a[:, 2] - e["x"], a[:, 3] - e["y"]) < radius)
    return float(np.mean(a[sel, 5])) if sel.any() else float("nan")


# ---------------------------------------------------------------------------------------------------- a bench
@dataclass
class EvalJob:
    agent: str
    route: RouteSpec
    style_label: str | None
    style: float | None
    sim: SimConfig
    video_dir: str | None
    max_steps: int | None


def _run_job(job: EvalJob) -> dict:
    from .criteria import score_route

    agent = make_agent(job.agent)
    agent.setup(job.style)
    video = Path(job.video_dir) / f"{job.route.route_id.replace('/', '_')}-{job.style_label or 'default'}.gif" \
        if job.video_dir else None
    try:
        log = run_route(agent, job.route, job.sim, job.style, video, job.max_steps)
    finally:
        agent.close()
    rec = score_route(log).to_leaderboard_dict()
    rec["meta"]["style"] = job.style_label
    return rec


def record_key(rec: dict) -> tuple[str, str | None]:
    return rec["route_id"], rec.get("meta", {}).get("style")


def load_results(path: Path) -> dict:
    """Read an existing results file, refusing anything that is not ours (never overwritten)."""
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e}); move it away or choose another --out") from None
    if not isinstance(data, dict) or "_checkpoint" not in data or "records" not in data.get("_checkpoint", {}):
        raise ValueError(f"{path} is not a leaderboard checkpoint (no _checkpoint.records); "
                         "move it away or choose another --out")
    fmt = data.get("crispdrive", {}).get("format")
    if fmt != RESULTS_FORMAT:
        raise ValueError(f"{path} was not written by crispdrive evaluate (format={fmt!r}); "
                         "move it away or choose another --out")
    from .criteria import RouteRecord

    for r in data["_checkpoint"]["records"]:
        RouteRecord.from_leaderboard_dict(r)  # validates, naming the bad field
    return data


# ------------------------------------------------------------------------------------------- the run's settings
SETTING_FLAGS = {"agent": "--agent", "bench": "--bench", "seeds": "--seeds", "styles": "--style",
                 "max_steps": "--max-steps", "sim.image_width": "--image-size", "sim.image_height": "--image-size",
                 "sim.num_cameras": "--cameras", "sim.rig": "--rig"}
ROUTE_SET = ("bench", "bench_version", "scenarios", "seeds")  # what `routes` (a digest of the route ids) follows from


def run_settings(agent: str, bench: Bench, style_labels: list[str | None], max_steps: int | None,
                 sim: SimConfig) -> dict:
    """The settings that define an evaluation directory's results (recorded in results.json, checked on a rerun)."""
    ids = "\n".join(sorted(r.route_id for r in bench.routes))
    return {"agent": agent, "bench": bench.name, "bench_version": bench.version,
            "scenarios": list(dict.fromkeys(r.scenario for r in bench.routes)),
            "seeds": sorted({int(r.seed) for r in bench.routes}),
            "routes": hashlib.sha256(ids.encode()).hexdigest()[:16], "styles": list(style_labels),
            "max_steps": max_steps, "sim": sim.to_dict()}


def check_run_settings(prev: dict, settings: dict, results_path: Path) -> None:
    """Refuse (ValueError naming each setting and both values) a rerun whose settings differ from those recorded."""
    recorded = prev["crispdrive"].get("settings")
    if recorded is None:
        n = len(prev["_checkpoint"]["records"])
        raise ValueError(f"{results_path} records no run settings (written by an older crispdrive): whether its {n} "
                         "routes were driven with these seeds, --max-steps and camera settings cannot be checked; "
                         "delete it to start over, or choose another --out")
    same_set = all(recorded.get(k) == settings[k] for k in ROUTE_SET)
    check_same_settings(recorded, settings, f"the evaluation in {results_path.parent}", SETTING_FLAGS,
                        ignore=frozenset() if same_set else frozenset({"routes"}))


# ---------------------------------------------------------------------------------------------------- evaluating
def evaluate(agent: str, bench: Bench, out: str | Path, styles: list[str] | None = None, workers: int = 1,
             sim: SimConfig | None = None, mode: str = "bench2drive", video: bool = False,
             max_steps: int | None = None, progress: bool = True, backend: BackendSpec | str | None = None) -> dict:
    """Drive every route of `bench` (in each style) with `agent` on `backend` (default local; `workers` workers)
    and write results.json, summary.json and routes.csv under `out`; returns the summary."""
    from .metrics import aggregate

    if mode not in ("bench2drive", "corrected"):
        raise ValueError(f"mode={mode!r}; allowed: bench2drive, corrected")
    if workers < 1:
        raise ValueError(f"--workers {workers} must be >= 1")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"--max-steps {max_steps} must be >= 1 (or none: drive each route to its end)")
    backend = check_backend(backend)
    checkpoint = make_agent(agent).identity  # validates the agent spec before any work
    style_list = [parse_style(s) for s in styles] if styles else [(None, None)]
    sim = sim or SimConfig()
    settings = run_settings(agent, bench, [lbl for lbl, _ in style_list], max_steps, sim)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results_path = out / "results.json"
    records: list[dict] = []
    if results_path.exists():
        prev = load_results(results_path)
        if prev["crispdrive"].get("agent") != agent or prev["crispdrive"].get("bench") != bench.name:
            raise ValueError(f"{results_path} holds results of agent {prev['crispdrive'].get('agent')!r} on "
                             f"{prev['crispdrive'].get('bench')!r}; choose another --out for {agent!r}")
        before = prev["crispdrive"].get("agent_checkpoint")
        if before is not None and checkpoint is not None and before != checkpoint:
            raise ValueError(f"{results_path} holds results of {agent!r} at checkpoint {before}; {agent!r} now loads "
                             f"{checkpoint} (trained since): choose another --out, or delete {results_path}")
        check_run_settings(prev, settings, results_path)
        records = prev["_checkpoint"]["records"]
    done = {record_key(r) for r in records}
    jobs = [EvalJob(agent, r, lbl, s, sim, str(out / "videos") if video else None, max_steps)
            for lbl, s in style_list for r in bench.routes if (r.route_id, lbl) not in done]
    total = len(bench.routes) * len(style_list)
    header = {"format": RESULTS_FORMAT, "version": RESULTS_VERSION, "agent": agent, "bench": bench.name,
              "bench_version": bench.version, "styles": [l for l, _ in style_list], "mode": mode,
              "agent_checkpoint": checkpoint, "settings": settings}

    def flush() -> None:
        for i, r in enumerate(records):
            r["index"] = i
        _atomic_write(results_path, json.dumps(_checkpoint(records, total, header, mode), indent=1))

    def add(rec: dict) -> None:
        records.append(rec)
        flush()
        if bar:
            bar.update(1)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=total - len(jobs), desc=f"evaluate {agent}", unit="route")
    t0 = time.time()
    n_before = len(records)
    try:
        with make_backend(backend, workers, initializer=one_torch_thread, what="evaluation") as pool:
            for _, rec in pool.map_unordered(_run_job, jobs):
                add(rec)
    except KeyboardInterrupt:
        new = len(records) - n_before
        raise Interrupted(f"{new} route{'s' if new != 1 else ''} finished in this run, {len(records)} of {total} kept "
                          f"in {results_path} (a rerun with the same settings drives the rest)") from None
    finally:
        if bar:
            bar.close()
    flush()
    elapsed = time.time() - t0
    summary = {**header, "num_routes": total, "elapsed_s": elapsed, "new_routes": len(jobs),
               "routes_per_minute": 60.0 * len(jobs) / elapsed if jobs and elapsed > 0 else None,
               "uses_eval_seeds_only": bench.uses_eval_seeds_only}
    per_style = {}
    for lbl, _ in style_list:
        recs = [r for r in records if r.get("meta", {}).get("style") == lbl]
        per_style[lbl or "default"] = {**aggregate(_as_records(recs), mode=mode, n_routes=len(bench.routes)),
                                       "style_quantities": style_summary(recs)}
    if styles:
        summary["styles_results"] = per_style
        first = per_style[style_list[0][0]]
        # conservative vs aggressive minimum clearance, paired per route on the routes neither collided on
        pair = paired_style_difference(records)
        if pair is not None:
            summary["clearance_collision_free"] = pair
    else:
        first = per_style["default"]
    summary.update({k: first[k] for k in ("driving_score", "success_rate", "efficiency", "comfort", "abilities",
                                          "style_quantities")})
    _atomic_write(out / "summary.json", json.dumps(summary, indent=2))
    _write_csv(out / "routes.csv", records)
    return summary


def _as_records(recs: list[dict]):
    from .criteria import RouteRecord

    return [RouteRecord.from_leaderboard_dict(r) for r in recs]


def _checkpoint(records: list[dict], total: int, header: dict, mode: str) -> dict:
    from .metrics import aggregate

    agg = aggregate(_as_records(records), mode=mode, n_routes=max(len(records), 1)) if records else None
    return {
        "_checkpoint": {
            "global_record": {} if agg is None else {
                "scores_mean": {"score_composed": agg["driving_score"],
                                "score_route": float(np.mean([r["scores"]["score_route"] for r in records])),
                                "score_penalty": float(np.mean([r["scores"]["score_penalty"] for r in records]))}},
            "progress": [len(records), total],
            "records": records,
        },
        "entry_status": "Finished" if len(records) >= total else "Started",
        "eligible": True,
        "crispdrive": header,
    }


def _write_csv(path: Path, records: list[dict]) -> None:
    cols = ["route_id", "scenario", "seed", "style", "status", "score_route", "score_penalty", "score_composed",
            "num_infractions", "efficiency", "comfort_bench2drive", "comfort_corrected", "duration_s", "end_reason"]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in records:
            m, s = r.get("meta", {}), r["scores"]
            w.writerow([r["route_id"], m.get("scenario"), m.get("seed"), m.get("style"), r["status"],
                        s["score_route"], s["score_penalty"], s["score_composed"], r.get("num_infractions"),
                        m.get("efficiency"), m.get("comfort_bench2drive"), m.get("comfort_corrected"),
                        m.get("duration_s"), m.get("end_reason")])
