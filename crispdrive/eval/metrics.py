"""Benchmark aggregates, as Bench2Drive's public tools compute them: `aggregate(records, mode, n_routes)` — Driving
Score, Success Rate, efficiency, comfort and the five abilities (`tools/merge_route_json.py`,
`tools/ability_benchmark.py`). The per-route efficiency and comfort they average are `crispdrive.eval.route_metrics`.

The specification is `/work/shared/notes/bench2drive-protocol.md`; choices it leaves open are documented on the
functions below and in docs/design.md.
"""

from __future__ import annotations

import json
import math
from typing import Iterable, Mapping

import numpy as np

from crispdrive.eval.criteria import RouteRecord, from_leaderboard_dict, is_success
from crispdrive.eval.route_metrics import check_mode

ABILITIES: tuple[str, ...] = ("merging", "overtaking", "emergency_brake", "give_way", "traffic_sign")


# ----------------------------------------------------------------------------------------------------- aggregates

def ability_success(record: RouteRecord, ability: str) -> bool:
    """Success for an ability score: `is_success`, plus traffic-sign partial credit.

    A failed traffic_sign route still counts when its score_route exceeds meta["junction_completion"] (it got past
    the first junction) and it has no red_light or stop_infraction.
    """
    if is_success(record):
        return True
    if ability != "traffic_sign":
        return False
    jc = record.meta.get("junction_completion")
    if jc is None:
        return False
    return (record.score_route > float(jc) and not record.infractions.get("red_light")
            and not record.infractions.get("stop_infraction"))


def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def _mean_meta(records: list[RouteRecord], key: str) -> float | None:
    """Mean of a numeric meta field; None when no record has it, ValueError when only some do."""
    missing = [r.route_id for r in records if not _is_number(r.meta.get(key))]
    if len(missing) == len(records):
        return None
    if missing:
        raise ValueError(f"meta field '{key}' is missing on {len(missing)} record(s), e.g. route {missing[0]}")
    return math.fsum(float(r.meta[key]) for r in records) / len(records)


def _hashable(v):
    return json.dumps(v, sort_keys=True, default=str) if isinstance(v, (dict, list)) else v


def aggregate(records: Iterable[RouteRecord | Mapping], mode: str = "bench2drive",
              n_routes: int | None = None) -> dict:
    """Benchmark aggregates over scored routes (RouteRecords or leaderboard record dicts).

    driving_score = sum(score_composed) / N and success_rate = 100 * successes / N with N = n_routes (routes in the
    benchmark; missing routes count 0) or the number of records. efficiency and comfort (the `mode` variant) are means
    over the records (None if the records carry no such meta). abilities: 100 * ability successes / records with
    the ability (records only: a missing route's abilities are unknown), None for an ability without routes; "mean"
    averages the abilities that are not None. Values keep full precision, and sums are exactly rounded
    (math.fsum), so the figures do not depend on the records' order (a resumed run appends routes in another order). Records must be unique by
    (route_id, meta["style"]) (ValueError otherwise); n_routes may not be smaller than the number of records.
    """
    check_mode(mode)
    recs = [r if isinstance(r, RouteRecord) else from_leaderboard_dict(r) for r in records]
    seen: set[tuple] = set()
    for r in recs:  # a route is identified by its route_id and, for style-conditioned runs, meta["style"]
        key = (r.route_id, _hashable(r.meta.get("style")))
        if key in seen:
            style = "" if key[1] is None else f" (style {r.meta.get('style')!r})"
            raise ValueError(f"duplicate route_id {r.route_id!r}{style} in records")
        seen.add(key)
    if n_routes is None:
        n = len(recs)
    else:
        if isinstance(n_routes, bool) or not isinstance(n_routes, (int, np.integer)):
            raise ValueError(f"n_routes must be an integer, got {n_routes!r}")
        if n_routes < len(recs):
            raise ValueError(f"n_routes={n_routes} is smaller than the number of records ({len(recs)})")
        n = int(n_routes)
    if n == 0:
        raise ValueError("no routes to aggregate (empty records and no n_routes)")

    for r in recs:
        unknown = [a for a in r.meta.get("abilities", ()) if a not in ABILITIES]
        if unknown:
            raise ValueError(f"route {r.route_id}: unknown abilities {unknown} (allowed: {ABILITIES})")

    successes = [is_success(r) for r in recs]
    abilities: dict[str, float | None] = {}
    for ability in ABILITIES:
        members = [r for r in recs if ability in r.meta.get("abilities", ())]
        abilities[ability] = (100.0 * sum(ability_success(r, ability) for r in members) / len(members)
                              if members else None)
    scored = [v for v in abilities.values() if v is not None]
    abilities["mean"] = math.fsum(scored) / len(scored) if scored else None

    return {
        "driving_score": math.fsum(r.score_composed for r in recs) / n,
        "success_rate": 100.0 * sum(successes) / n,
        "efficiency": _mean_meta(recs, "efficiency"),
        "comfort": _mean_meta(recs, f"comfort_{mode}"),
        "abilities": abilities,
        "mode": mode,
        "num_routes": n,
        "num_records": len(recs),
    }
