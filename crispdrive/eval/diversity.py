"""Style diversity and the per-style table (docs/diversity.md).

Diversity (our definition; the paper reports a "Diversity" column without defining it): for every route driven in
two or more styles, the mean over time of the distance between the ego positions of each pair of styles, each
distance capped at `scale_m` and divided by it, averaged over style pairs and then over routes:

    D = mean_routes mean_{pairs (i, j)} (1/T) sum_t min(||p_i(t) - p_j(t)||, L) / L         in [0, 1]

Trajectories are aligned by time from the route's start; the shorter one is held at its last position (a car that
stopped, crashed or arrived stays where it is). 0 = the styles drive the same path at the same pace; 1 = they are at
least L apart at every instant. L = 10 m by default (about two and a half lane widths, or one second at 36 km/h).
"""

from __future__ import annotations

from collections import defaultdict
from itertools import combinations

import numpy as np

from .criteria import from_leaderboard_dict, is_success

COLLISION_KEYS = ("collisions_pedestrian", "collisions_vehicle", "collisions_layout")


def pair_divergence(a: np.ndarray, b: np.ndarray, scale_m: float = 10.0) -> float:
    """Mean over time of min(||a_t - b_t||, L) / L for two (T, 2) position arrays (the shorter one padded with its
    last position)."""
    a, b = np.asarray(a, float).reshape(-1, 2), np.asarray(b, float).reshape(-1, 2)
    if scale_m <= 0:
        raise ValueError(f"scale_m={scale_m} must be > 0")
    if not len(a) or not len(b):
        raise ValueError("pair_divergence: both trajectories need at least one position")
    n = max(len(a), len(b))
    a = np.concatenate([a, np.repeat(a[-1:], n - len(a), 0)])
    b = np.concatenate([b, np.repeat(b[-1:], n - len(b), 0)])
    d = np.minimum(np.linalg.norm(a - b, axis=1), scale_m) / scale_m
    return float(d.mean())


def _by_route(records: list[dict]) -> dict[str, dict[str, np.ndarray]]:
    out: dict[str, dict[str, np.ndarray]] = defaultdict(dict)
    for r in records:
        meta = r.get("meta", {})
        traj, style = meta.get("trajectory"), meta.get("style")
        if traj is None or style is None:
            continue
        out[r["route_id"]][str(style)] = np.asarray(traj, float)
    return out


def style_diversity(records: list[dict], scale_m: float = 10.0) -> dict:
    """D over the routes that were driven in >= 2 styles (records of `crispdrive evaluate --style a,b,c`), with the
    per-pair means and the number of routes used. `diversity` is None when no route has two styles with
    trajectories (results written before trajectories were recorded)."""
    routes = _by_route(records)
    per_route, pairs = [], defaultdict(list)
    for rid, styles in routes.items():
        if len(styles) < 2:
            continue
        vals = []
        for s1, s2 in combinations(sorted(styles), 2):
            v = pair_divergence(styles[s1], styles[s2], scale_m)
            vals.append(v)
            pairs[f"{s1}|{s2}"].append(v)
        per_route.append(float(np.mean(vals)))
    return {"diversity": float(np.mean(per_route)) if per_route else None, "routes": len(per_route),
            "scale_m": scale_m, "pairs": {k: float(np.mean(v)) for k, v in sorted(pairs.items())}}


def per_style_table(records: list[dict]) -> dict[str, dict]:
    """The analog of the paper's real-world table per style: success rate, collision rate (routes with any collision
    infraction), mean minimum clearance and mean absolute jerk, over the routes of each style (success as
    Bench2Drive counts it: `criteria.is_success`)."""
    groups: dict[str, list[dict]] = defaultdict(list)
    for r in records:
        groups[str(r.get("meta", {}).get("style"))].append(r)
    table = {}
    for style, recs in groups.items():
        n = len(recs)
        success = sum(is_success(from_leaderboard_dict(r)) for r in recs)
        collided = sum(any(r["infractions"].get(k) for k in COLLISION_KEYS) for r in recs)
        clear = [r["meta"]["min_clearance_m"] for r in recs if r["meta"].get("min_clearance_m") is not None]
        jerk = [r["meta"]["mean_abs_jerk"] for r in recs if r["meta"].get("mean_abs_jerk") is not None]
        table[style] = {"routes": n, "success_rate": 100.0 * success / n, "collision_rate": 100.0 * collided / n,
                        "min_clearance_m": float(np.mean(clear)) if clear else None,
                        "mean_abs_jerk": float(np.mean(jerk)) if jerk else None}
    return table


def paired_style_difference(records: list[dict], quantity: str = "min_clearance_m", a: str = "conservative",
                            b: str = "aggressive", collision_free: bool = True) -> dict | None:
    """Per route, `quantity` of style `a` minus that of style `b` (a record's `meta`), over the routes driven in both
    styles and, with `collision_free`, collided in neither: a collision ends a route at the contact distance, so over
    all routes the mean minimum clearance counts collisions rather than how close a style drives. Returns the number
    of routes, the median and mean difference, on how many routes each style is larger and `sign_p`, the two-sided
    sign test of those counts (ties left out; scipy's exact binomial test, 1.0 when every route ties); None when no
    route qualifies (a style not evaluated, or every route collided)."""
    by: dict[str, dict[str, dict]] = defaultdict(dict)
    for r in records:
        by[r["route_id"]][str(r.get("meta", {}).get("style"))] = r
    diffs = []
    for styles in by.values():
        ra, rb = styles.get(a), styles.get(b)
        if ra is None or rb is None:
            continue
        if collision_free and any(r["infractions"].get(k) for r in (ra, rb) for k in COLLISION_KEYS):
            continue
        va, vb = ra["meta"].get(quantity), rb["meta"].get(quantity)
        if va is not None and vb is not None:
            diffs.append(float(va) - float(vb))
    if not diffs:
        return None
    d = np.asarray(diffs)
    n_a, n_b = int((d > 0).sum()), int((d < 0).sum())
    return {"quantity": quantity, "styles": [a, b], "collision_free": collision_free, "routes": len(d),
            "median": float(np.median(d)), "mean": float(d.mean()), f"{a}_larger": n_a, f"{b}_larger": n_b,
            "sign_p": sign_test(n_a, n_b)}


def sign_test(wins: int, losses: int) -> float:
    """Two-sided exact sign test: P(a split at least this uneven | each non-tied route equally likely either way)."""
    if wins + losses == 0:
        return 1.0
    from scipy.stats import binomtest

    return float(binomtest(wins, wins + losses, 0.5).pvalue)
