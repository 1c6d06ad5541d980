"""Per-route scoring with Bench2Drive leaderboard semantics: infractions, penalty, route completion, status.

`score_route(log)` turns one `RouteLog` into a `RouteRecord` whose `to_leaderboard_dict()` is laid out like a record
of the leaderboard's JSON checkpoint (`_checkpoint.records[i]`), so Bench2Drive's merge / ability tools can read it.
The formulas follow `/work/shared/notes/bench2drive-protocol.md` (leaderboard `statistics_manager.py`):

    RC             = the route completion (0-100) after the last step
    P              = prod_i c_i  *  (1 - pct_outside / 100)
    score_composed = max(RC * P, 0)

with one coefficient c_i per infraction instance (`PENALTY`). Route-ending events (deviation, blocked, timeout)
carry no coefficient: they end the route and so cap RC.

Collision de-duplication ("5 m radius, 5 s"): a collision with an actor that already has a *registered* (scored)
collision is skipped when it happens within 5 s of, or within 5 m of, any registered collision with that same actor;
otherwise it is registered and penalised. Collisions with different actors are never merged.

Our simulator ends the route at the first collision by default (the kinematic model cannot separate the cars);
Bench2Drive lets a route continue. Such a route gets the status "Failed - Agent collided", which the leaderboard
does not have.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from crispdrive.eval.log import RouteLog
from crispdrive.eval.route_metrics import route_comfort, route_efficiency, validate_log

# Leaderboard infraction keys, in the leaderboard's order.
INFRACTION_KEYS: tuple[str, ...] = (
    "collisions_layout",
    "collisions_pedestrian",
    "collisions_vehicle",
    "red_light",
    "stop_infraction",
    "outside_route_lanes",
    "min_speed_infractions",
    "yield_emergency_vehicle_infractions",
    "scenario_timeouts",
    "route_dev",
    "vehicle_blocked",
    "route_timeout",
)

# Penalty coefficient per infraction instance (keys without one carry no penalty).
PENALTY: dict[str, float] = {
    "collisions_pedestrian": 0.50,
    "collisions_vehicle": 0.60,
    "collisions_layout": 0.65,
    "red_light": 0.70,
    "stop_infraction": 0.80,
    "scenario_timeouts": 0.70,
    "yield_emergency_vehicle_infractions": 0.70,
}

# Infraction lists that do not count against success (SR and abilities).
IGNORED_FOR_SUCCESS: frozenset[str] = frozenset({"min_speed_infractions"})

SCORE_KEYS: tuple[str, ...] = ("score_route", "score_penalty", "score_composed")

COLLISION_KEY: dict[str, str] = {
    "vehicle": "collisions_vehicle",
    "emergency": "collisions_vehicle",  # an emergency vehicle is a vehicle
    "pedestrian": "collisions_pedestrian",
    "static": "collisions_layout",
}

DEDUP_RADIUS_M = 5.0
DEDUP_TIME_S = 5.0

STATUS_PERFECT = "Perfect"
STATUS_COMPLETED = "Completed"
STATUS_FAILED = "Failed"
STATUS_DEVIATED = "Failed - Agent deviated from the route"
STATUS_BLOCKED = "Failed - Agent got blocked"
STATUS_TIMED_OUT = "Failed - Agent timed out"
STATUS_COLLIDED = "Failed - Agent collided"  # ours: the simulator ends routes at collisions
COMPLETED_STATUSES: frozenset[str] = frozenset({STATUS_PERFECT, STATUS_COMPLETED})

END_REASONS: frozenset[str] = frozenset({"route_completed", "collision", "route_deviation", "agent_blocked",
                                         "route_timeout", "tick_cap", "max_steps"})
_END_STATUS: dict[str, str] = {
    "route_deviation": STATUS_DEVIATED,
    "agent_blocked": STATUS_BLOCKED,
    "route_timeout": STATUS_TIMED_OUT,
    "tick_cap": STATUS_TIMED_OUT,
    "collision": STATUS_COLLIDED,
}
# Route-ending event type -> infraction key (route_completed ends the route but is no infraction).
_ENDING_KEY: dict[str, str] = {
    "route_deviation": "route_dev",
    "agent_blocked": "vehicle_blocked",
    "route_timeout": "route_timeout",
    "tick_cap": "route_timeout",
}


@dataclass
class RouteRecord:
    """One scored route, in the leaderboard's record layout (see `to_leaderboard_dict`)."""

    route_id: str
    status: str
    infractions: dict[str, list[str]]
    scores: dict[str, float]  # score_route (RC, 0-100), score_penalty (P, 0-1), score_composed (RC * P)
    meta: dict = field(default_factory=dict)
    num_infractions: int = 0
    index: int = 0  # position in the checkpoint's record list

    @property
    def score_route(self) -> float:
        return float(self.scores["score_route"])

    @property
    def score_penalty(self) -> float:
        return float(self.scores["score_penalty"])

    @property
    def score_composed(self) -> float:
        return float(self.scores["score_composed"])

    def to_leaderboard_dict(self) -> dict:
        """The leaderboard checkpoint record: index, route_id, status, infractions, scores, meta, num_infractions."""
        return {
            "index": int(self.index),
            "route_id": self.route_id,
            "status": self.status,
            "infractions": {k: list(v) for k, v in self.infractions.items()},
            "scores": {k: float(v) for k, v in self.scores.items()},
            "meta": copy.deepcopy(self.meta),
            "num_infractions": int(self.num_infractions),
        }

    @classmethod
    def from_leaderboard_dict(cls, d: Mapping) -> "RouteRecord":
        """Validate a leaderboard record and build a `RouteRecord`; `ValueError` names the missing or bad field."""
        if not isinstance(d, Mapping):
            raise ValueError(f"record: expected a mapping, got {type(d).__name__}")
        for name in ("route_id", "status", "infractions", "scores", "meta", "num_infractions"):
            if name not in d:
                raise ValueError(f"record: missing field '{name}'")
        route_id, status = d["route_id"], d["status"]
        if not isinstance(route_id, str) or not route_id:
            raise ValueError(f"record: field 'route_id' must be a non-empty string, got {route_id!r}")
        if not isinstance(status, str) or not status:
            raise ValueError(f"record {route_id}: field 'status' must be a non-empty string, got {status!r}")
        index = d.get("index", 0)
        if not _is_int(index) or index < 0:
            raise ValueError(f"record {route_id}: field 'index' must be a non-negative integer, got {index!r}")
        num = d["num_infractions"]
        if not _is_int(num) or num < 0:
            raise ValueError(f"record {route_id}: field 'num_infractions' must be a non-negative integer, "
                             f"got {num!r}")

        infr = d["infractions"]
        if not isinstance(infr, Mapping):
            raise ValueError(f"record {route_id}: field 'infractions' must be a mapping")
        for key in INFRACTION_KEYS:
            if key not in infr:
                raise ValueError(f"record {route_id}: missing field 'infractions.{key}'")
        infractions: dict[str, list[str]] = {}
        for key, msgs in infr.items():
            if not isinstance(key, str):
                raise ValueError(f"record {route_id}: infraction key {key!r} is not a string")
            if not isinstance(msgs, (list, tuple)) or not all(isinstance(m, str) for m in msgs):
                raise ValueError(f"record {route_id}: field 'infractions.{key}' must be a list of strings")
            infractions[key] = list(msgs)

        sc = d["scores"]
        if not isinstance(sc, Mapping):
            raise ValueError(f"record {route_id}: field 'scores' must be a mapping")
        scores: dict[str, float] = {}
        bounds = {"score_route": (0.0, 100.0), "score_penalty": (0.0, 1.0), "score_composed": (0.0, 100.0)}
        for key in SCORE_KEYS:
            if key not in sc:
                raise ValueError(f"record {route_id}: missing field 'scores.{key}'")
            v = sc[key]
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
                raise ValueError(f"record {route_id}: field 'scores.{key}' must be a finite number, got {v!r}")
            lo, hi = bounds[key]
            if not lo - 1e-9 <= float(v) <= hi + 1e-9:
                raise ValueError(f"record {route_id}: field 'scores.{key}' = {v!r} is outside [{lo}, {hi}]")
            scores[key] = float(v)

        meta = d["meta"]
        if not isinstance(meta, Mapping):
            raise ValueError(f"record {route_id}: field 'meta' must be a mapping")
        return cls(route_id=route_id, status=status, infractions=infractions, scores=scores,
                   meta=copy.deepcopy(dict(meta)), num_infractions=int(num), index=int(index))


def from_leaderboard_dict(d: Mapping) -> RouteRecord:
    """Module-level alias of `RouteRecord.from_leaderboard_dict`."""
    return RouteRecord.from_leaderboard_dict(d)


def is_success(record: RouteRecord) -> bool:
    """Bench2Drive success: Completed/Perfect and every infraction list empty except `min_speed_infractions`.

    A scenario timeout (or a route timeout) is an infraction and so makes the route unsuccessful.
    """
    if record.status not in COMPLETED_STATUSES:
        return False
    return all(not msgs for key, msgs in record.infractions.items() if key not in IGNORED_FOR_SUCCESS)


def penalty_of(infractions: Mapping[str, list], outside_pct: float = 0.0) -> float:
    """P = prod over instances of their coefficient, times (1 - outside_pct / 100)."""
    p = 1.0
    for key, coef in PENALTY.items():
        p *= coef ** len(infractions.get(key, ()))
    return p * (1.0 - outside_pct / 100.0)


def outside_lane_percentage(log: RouteLog) -> float:
    """100 * metres driven with `outside_lane` set / metres driven (0 when nothing was driven)."""
    step = np.asarray(log.step_length, dtype=float)
    outside = np.asarray(log.outside_lane, dtype=bool)
    if step.shape != outside.shape:
        raise ValueError(f"route {log.route_id}: step_length {step.shape} and outside_lane {outside.shape} differ")
    if np.any(~np.isfinite(step)) or np.any(step < 0):
        raise ValueError(f"route {log.route_id}: step_length must be finite and non-negative")
    total = float(step.sum())
    if total <= 0.0:
        return 0.0
    return 100.0 * float(step[outside].sum()) / total


def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _fmt(v: float) -> str:
    return f"{float(v):.3f}"


def _at(ev: Mapping, t: float) -> str:
    if "x" in ev and "y" in ev:
        return f"at (x={_fmt(ev['x'])}, y={_fmt(ev['y'])})"
    return f"at t={t:.1f} s"


def _jsonable(v: Any) -> Any:
    """numpy scalars / arrays and tuples -> plain Python, so meta survives json.dumps."""
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    return v


def _event_time(ev: Mapping, dt: float) -> float:
    if "time" in ev:
        return float(ev["time"])
    return float(ev.get("step", 0)) * dt


def score_route(log: RouteLog) -> RouteRecord:
    """Score one route: infractions from `log.events`, P, RC = final completion, status, efficiency and comfort."""
    validate_log(log)
    if log.end_reason not in END_REASONS:
        raise ValueError(f"route {log.route_id}: unknown end_reason {log.end_reason!r} "
                         f"(allowed: {sorted(END_REASONS)})")
    dt = float(log.control_dt)
    infractions: dict[str, list[str]] = {k: [] for k in INFRACTION_KEYS}
    registered: dict[Any, list[tuple[float, float | None, float | None]]] = {}

    order = sorted(range(len(log.events)), key=lambda i: (log.events[i].get("step", 0), i))
    for i in order:
        ev = log.events[i]
        kind = ev.get("type")
        t = _event_time(ev, dt)
        if kind == "collision":
            cls = ev.get("actor_class")
            if cls not in COLLISION_KEY:
                raise ValueError(f"route {log.route_id}: collision event with unknown actor_class {cls!r} "
                                 f"(allowed: {sorted(COLLISION_KEY)})")
            actor = ev.get("actor_id")
            x, y = (float(ev["x"]), float(ev["y"])) if "x" in ev and "y" in ev else (None, None)
            if _is_duplicate(registered.get(actor, ()), t, x, y):
                continue
            registered.setdefault(actor, []).append((t, x, y))
            msg = f"Agent collided against object with type={cls} and id={actor} {_at(ev, t)}"
            if "ego_speed" in ev:
                msg += f" with ego speed={float(ev['ego_speed']):.2f} m/s"
            infractions[COLLISION_KEY[cls]].append(msg)
        elif kind == "red_light":
            light = "" if ev.get("light_id") is None else f" {ev['light_id']}"
            infractions["red_light"].append(f"Agent ran a red light{light} {_at(ev, t)}")
        elif kind == "stop_sign":
            infractions["stop_infraction"].append(f"Agent ran a stop with id={ev.get('sign_id', '')} {_at(ev, t)}")
        elif kind == "yield_emergency_vehicle":
            infractions["yield_emergency_vehicle_infractions"].append(
                f"Agent failed to yield to an emergency vehicle (id={ev.get('actor_id', '')}) {_at(ev, t)}")
        elif kind == "scenario_timeout":
            infractions["scenario_timeouts"].append(f"Agent timed out a scenario {_at(ev, t)}")
        elif kind in _ENDING_KEY:
            infractions[_ENDING_KEY[kind]].append(_ending_message(kind, ev, t))
        # route_completed and unknown event types carry no infraction

    # The log's end_reason is authoritative: a route ended by deviation/blocking/timeout always has that infraction.
    end_key = _ENDING_KEY.get(log.end_reason)
    if end_key is not None and not infractions[end_key]:
        t_end = log.length * dt
        infractions[end_key].append(_ending_message(log.end_reason, {}, t_end))

    pct = outside_lane_percentage(log)
    if pct > 0.0:
        infractions["outside_route_lanes"].append(
            f"Agent went outside its route lanes for about {pct:.3f} percent of the route")

    rc = float(log.completion[-1]) if log.length else 0.0
    if not -1e-6 <= rc <= 100.0 + 1e-6:
        raise ValueError(f"route {log.route_id}: final completion {rc} is outside [0, 100]")
    rc = min(max(rc, 0.0), 100.0)
    p = penalty_of(infractions, pct)
    composed = max(rc * p, 0.0)

    n_infr = sum(len(v) for v in infractions.values())
    completed = log.end_reason == "route_completed" or rc >= 100.0
    if completed:
        status = STATUS_PERFECT if n_infr == 0 else STATUS_COMPLETED
    else:
        status = _END_STATUS.get(log.end_reason, STATUS_FAILED)

    meta = _jsonable(dict(log.meta))
    duration = float(meta.get("duration_s", log.length * dt))  # the runner's simulated time, when it gives one
    meta.update({
        "scenario": log.scenario,
        "seed": int(log.seed),
        "abilities": [str(a) for a in log.abilities],
        "route_length": float(log.route_length),
        "duration_s": duration,
        "duration_game": duration,  # the leaderboard's name for the simulated duration
        "num_steps": log.length,
        "control_dt": dt,
        "end_reason": log.end_reason,
        "junction_completion": None if log.junction_completion is None else float(log.junction_completion),
        "distance_driven": float(np.sum(log.step_length)),
        "outside_lane_pct": pct,
        "efficiency": route_efficiency(log),
        "comfort_bench2drive": route_comfort(log, "bench2drive"),
        "comfort_corrected": route_comfort(log, "corrected"),
    })
    return RouteRecord(route_id=log.route_id, status=status, infractions=infractions,
                       scores={"score_route": rc, "score_penalty": p, "score_composed": composed},
                       meta=meta, num_infractions=n_infr)


def _is_duplicate(previous, t: float, x: float | None, y: float | None) -> bool:
    for t0, x0, y0 in previous:
        if abs(t - t0) <= DEDUP_TIME_S:
            return True
        if x is not None and x0 is not None and math.hypot(x - x0, y - y0) <= DEDUP_RADIUS_M:
            return True
    return False


def _ending_message(kind: str, ev: Mapping, t: float) -> str:
    if kind == "route_deviation":
        return f"Agent deviated from the route {_at(ev, t)}"
    if kind == "agent_blocked":
        return f"Agent got blocked {_at(ev, t)}"
    if kind == "tick_cap":
        return f"Route timeout: tick cap reached {_at(ev, t)}"
    return f"Route timeout {_at(ev, t)}"
