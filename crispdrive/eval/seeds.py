"""Comparing evaluations across training seeds: the figures of BENCHMARKS.md's per-seed policy tables
(`benchmarks/policy_seeds.py` prints them from `crispdrive evaluate` output directories).

Per seed: the driving score of the PPO policy and of each GRPO style, per-route paired differences against a
baseline (lane-keep) and GRPO against its PPO start, and the issue's style checks on the same routes:

- jerk ordered: mean |jerk| conservative < moderate < aggressive (conservative < aggressive when moderate is absent);
- efficiency ordered: Bench2Drive efficiency conservative < aggressive;
- clearance (mean): mean minimum clearance conservative > aggressive over all routes (collisions included: a
  collision ends a route at the contact distance);
- clearance (collision-free): on the routes neither style collided on, conservative keeps more clearance on more
  routes than aggressive does (`diversity.paired_style_difference`).

Across seeds: mean ± sample standard deviation of each score, the number of seeds passing each check (with the
two-sided sign test of passes against failures: the seeds are independent training runs), and the
per-route difference against the baseline after averaging each route's score over the seeds (mean ± standard error
over routes: the seed noise averages out before the route noise is counted).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.style import NAMED_STYLES
from .diversity import COLLISION_KEYS, paired_style_difference, sign_test
from .metrics import aggregate
from .runner import load_results, style_summary

STYLES = tuple(NAMED_STYLES)  # the named styles, conservative to aggressive (crispdrive.core.style)
CHECKS = ("jerk_ordered", "efficiency_ordered", "clearance_mean", "clearance_collision_free")


def load_records(eval_dir: str | Path) -> list[dict]:
    """The route records of one `crispdrive evaluate --out DIR` directory (its results.json, validated)."""
    path = Path(eval_dir) / "results.json"
    if not path.exists():
        raise FileNotFoundError(f"{eval_dir}: no results.json (not a `crispdrive evaluate --out` directory)")
    return list(load_results(path)["_checkpoint"]["records"])


def _style_of(r: dict):
    return r.get("meta", {}).get("style")


def styles_in(records: list[dict]) -> list:
    return sorted({_style_of(r) for r in records}, key=lambda s: (s is None, str(s)))


def _route_scores(records: list[dict], style, what: str) -> dict[str, float]:
    present = styles_in(records)
    if style is None and len(present) > 1:
        raise ValueError(f"{what} holds the styles {present}: name the one to compare")
    if style is not None and style not in present:
        raise ValueError(f"{what} holds no route driven in style {style!r} (styles: {present})")
    return {r["route_id"]: float(r["scores"]["score_composed"]) for r in records
            if style is None or _style_of(r) == style}


def paired_score(a: list[dict], b: list[dict], style_a=None, style_b=None) -> dict:
    """Per route, driving score of `a` (style `style_a`) minus that of `b`, over the routes in both: n, mean and its
    standard error. A style of None = the records' only style (ValueError when they hold several)."""
    sa, sb = _route_scores(a, style_a, "the first records"), _route_scores(b, style_b, "the second records")
    common = sorted(set(sa) & set(sb))
    if not common:
        raise ValueError("paired_score: the two evaluations share no route")
    d = np.array([sa[k] - sb[k] for k in common])
    se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")
    return {"routes": len(d), "mean": float(d.mean()), "se": se}


def style_quantities(records: list[dict], style) -> dict:
    """Driving score, efficiency, mean |jerk|, mean minimum clearance, mean speed and collided routes of one style."""
    recs = [r for r in records if _style_of(r) == style]
    if not recs:
        raise ValueError(f"no route driven in style {style!r}")
    agg = aggregate(recs)
    return {"routes": len(recs), "driving_score": agg["driving_score"], "efficiency": agg["efficiency"],
            **style_summary(recs),  # the means of min_clearance_m, mean_abs_jerk, mean_speed, as summary.json has them
            "collisions": int(sum(any(r["infractions"].get(k) for k in COLLISION_KEYS) for r in recs))}


def _lt(x, y) -> bool | None:
    return None if x is None or y is None else bool(x < y)


def style_checks(records: list[dict]) -> dict:
    """The style checks of the module docstring for one multi-style evaluation; a check is None when a quantity it
    needs is missing (a style not evaluated, no road user met, every route collided)."""
    present = set(styles_in(records))
    if not {"conservative", "aggressive"} <= present:
        raise ValueError("style checks need conservative and aggressive routes; the records hold "
                         f"{sorted(map(str, present))}")
    q = {s: style_quantities(records, s) for s in STYLES if s in present}
    c, a = q["conservative"], q["aggressive"]
    jerk = [q[s]["mean_abs_jerk"] for s in STYLES if s in q]
    jerk_ok = None if None in jerk else all(x < y for x, y in zip(jerk, jerk[1:]))
    pair = paired_style_difference(records)
    return {"quantities": q, "clearance_pairs": pair,
            "jerk_ordered": jerk_ok,
            "efficiency_ordered": _lt(c["efficiency"], a["efficiency"]),
            "clearance_mean": _lt(a["min_clearance_m"], c["min_clearance_m"]),
            "clearance_collision_free": None if pair is None else bool(pair["conservative_larger"]
                                                                       > pair["aggressive_larger"])}


@dataclass
class SeedEvals:
    """One training seed's evaluations: `grpo` (multi-style records) and, optionally, `ppo` (single-style)."""

    seed: int
    grpo: list[dict]
    ppo: list[dict] | None = None


def _mean_sd(vals: list[float]) -> dict:
    v = np.asarray(vals, float)
    return {"n": len(v), "mean": float(v.mean()), "sd": float(v.std(ddof=1)) if len(v) > 1 else float("nan"),
            "values": [float(x) for x in v]}


def _passed(vals: list) -> dict:
    """How many seeds pass a check, of those where it is known, and the two-sided sign test of passes against
    failures over those independently trained seeds (`diversity.sign_test`)."""
    yes, known = sum(v is True for v in vals), sum(v is not None for v in vals)
    return {"passed": yes, "of": known, "sign_p": sign_test(yes, known - yes)}


def seed_averaged_paired(evals: list[list[dict]], baseline: list[dict], style=None) -> dict:
    """Each route's driving score averaged over the seeds' evaluations (routes evaluated in every seed), then paired
    against the baseline: n routes, mean difference and its standard error over routes."""
    per_seed = [_route_scores(e, style, f"evaluation {i}") for i, e in enumerate(evals)]
    common = set.intersection(*(set(s) for s in per_seed))
    avg = [{"route_id": k, "scores": {"score_composed": float(np.mean([s[k] for s in per_seed]))}, "meta": {}}
           for k in sorted(common)]
    return paired_score(avg, baseline, None, None)


def seed_summary(seeds: list[SeedEvals], baseline: list[dict] | None = None, compare_style: str = "moderate") -> dict:
    """Per-seed rows and the across-seed aggregate (module docstring). `compare_style`: the GRPO style compared
    with the PPO policy and with the baseline (the PPO policy is evaluated in it)."""
    if not seeds:
        raise ValueError("seed_summary: no seed given")
    rows, checks = [], defaultdict(list)
    for s in seeds:
        ch = style_checks(s.grpo)
        row = {"seed": s.seed, "grpo": ch["quantities"], "checks": {k: ch[k] for k in CHECKS},
               "clearance_pairs": ch["clearance_pairs"]}
        if s.ppo is not None:
            row["ppo_driving_score"] = aggregate(s.ppo)["driving_score"]
            row["grpo_minus_ppo"] = paired_score(s.grpo, s.ppo, compare_style, None)
            if baseline is not None:
                row["ppo_vs_baseline"] = paired_score(s.ppo, baseline)
        if baseline is not None:
            row["grpo_vs_baseline"] = paired_score(s.grpo, baseline, compare_style, None)
        for k in CHECKS:
            checks[k].append(ch[k])
        rows.append(row)
    styles = [st for st in STYLES if all(st in r["grpo"] for r in rows)]
    out = {"seeds": [r["seed"] for r in rows], "rows": rows,
           "grpo_driving_score": {st: _mean_sd([r["grpo"][st]["driving_score"] for r in rows]) for st in styles},
           "checks_passed": {k: _passed(vals) for k, vals in checks.items()}}
    with_ppo = [r for r in rows if "ppo_driving_score" in r]
    if with_ppo:
        out["ppo_driving_score"] = _mean_sd([r["ppo_driving_score"] for r in with_ppo])
        out["grpo_minus_ppo"] = _mean_sd([r["grpo_minus_ppo"]["mean"] for r in with_ppo])
    if baseline is not None:
        if with_ppo:
            out["ppo_vs_baseline_seed_averaged"] = seed_averaged_paired([s.ppo for s in seeds if s.ppo is not None],
                                                                        baseline)
        out["grpo_vs_baseline_seed_averaged"] = {
            st: seed_averaged_paired([s.grpo for s in seeds], baseline, st) for st in styles}
    return out


# --- A claim's verdict: row A against row B, paired on the same training seeds and the same routes -----------------

VERDICTS = ("better", "worse", "not resolved")


def _sign_flip_p(d: np.ndarray, n_perm: int, rng_seed: int) -> float:
    """Two-sided sign-flip permutation test of mean(d) = 0 for paired differences d (one per unit): exact over all
    2^n sign patterns up to n = 16, otherwise `n_perm` random patterns (a fixed generator, so the p-value is
    reproducible), counted with the observed one ((1 + k) / (1 + n_perm)). 1.0 when every difference is 0."""
    d = np.asarray(d, float)
    observed = abs(d.mean())
    if observed == 0.0:
        return 1.0
    n = len(d)
    if n <= 16:
        signs = 1 - 2 * ((np.arange(2 ** n)[:, None] >> np.arange(n)) & 1)
        means = np.abs(signs @ d) / n
        return float(np.mean(means >= observed - 1e-12 * max(1.0, observed)))
    rng = np.random.default_rng(rng_seed)
    signs = rng.choice((-1.0, 1.0), size=(n_perm, n))
    k = int(np.sum(np.abs(signs @ d) / n >= observed - 1e-12 * max(1.0, observed)))
    return (1 + k) / (1 + n_perm)


def claim_verdict(differences, higher_is_better: bool = True, alpha: float = 0.05, min_seeds: int = 3,
                  n_perm: int = 20_000, rng_seed: int = 0) -> dict:
    """The verdict on "row A beats row B" from paired differences A − B, an array of (training seeds × units): the
    same seed's runs of both rows, measured on the same units (evaluation routes, or open-loop windows).

    - Over seeds: each seed's mean difference over the units, their mean ± standard error over seeds, and the exact
      sign-flip test over seeds (`seed_p`; with n seeds it cannot go below 2 / 2^n: 0.25 at 3 seeds, 0.0625 at 5).
    - Over units: each unit's difference averaged over the seeds, and the sign-flip permutation test of their mean
      (`unit_p`), which reaches small p-values on 75 routes but holds the trained models fixed.

    Verdict "better" / "worse" (in the direction `higher_is_better` says is good) when the seed-level test resolves
    it (seed_p < alpha, possible from 6 seeds on), or, with fewer seeds, when the unit-level test does (unit_p <
    alpha) *and* every seed's difference has the same sign — otherwise "not resolved". Rows that differ on one seed
    and agree on the others are therefore never called resolved, whatever the routes say; nor is anything measured
    on fewer than `min_seeds` training seeds (3: the issue's bar), since one seed's routes say nothing about
    another training run."""
    d = np.asarray(differences, float)
    if d.ndim == 1:
        d = d[:, None]
    if d.ndim != 2 or d.shape[0] < 1 or d.shape[1] < 1:
        raise ValueError(f"claim_verdict: differences must be (seeds, units) with at least one of each; got shape "
                         f"{np.shape(differences)}")
    if not np.all(np.isfinite(d)):
        raise ValueError("claim_verdict: a difference is NaN or infinite (a unit missing from one row?)")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"claim_verdict: alpha={alpha!r} must lie in (0, 1)")
    per_seed = d.mean(axis=1)
    n = len(per_seed)
    se = float(per_seed.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan")
    seed_p = _sign_flip_p(per_seed, n_perm, rng_seed)
    unit_p = _sign_flip_p(d.mean(axis=0), n_perm, rng_seed) if d.shape[1] > 1 else None
    mean = float(per_seed.mean())
    good = mean > 0 if higher_is_better else mean < 0
    unanimous = bool(np.all(per_seed > 0) or np.all(per_seed < 0))
    if n < min_seeds:
        resolved, rule = False, f"fewer than {min_seeds} training seeds: never resolved"
    elif 2.0 / 2 ** n < alpha:
        resolved, rule = seed_p < alpha, "seed-level sign-flip test"
    else:
        resolved = unit_p is not None and unit_p < alpha and unanimous
        rule = "unit-level sign-flip test, every seed the same sign"
    verdict = ("better" if good else "worse") if resolved and mean != 0 else "not resolved"
    return {"seeds": n, "units": int(d.shape[1]), "mean": mean, "se": se,
            "per_seed": [float(x) for x in per_seed], "seed_p": seed_p, "unit_p": unit_p,
            "unanimous": unanimous, "alpha": alpha, "rule": rule, "higher_is_better": higher_is_better,
            "verdict": verdict}


def paired_claim(a: list[list[dict]], b: list[list[dict]], style_a=None, style_b=None, **kw) -> dict:
    """`claim_verdict` on the driving score of two rows' evaluations: a[i] and b[i] are `crispdrive evaluate` records of
    the two rows trained with the same seed i; routes are paired by id (those every evaluation holds)."""
    if len(a) != len(b) or not a:
        raise ValueError(f"paired_claim: give the same number (>= 1) of seed evaluations per row; got {len(a)} and "
                         f"{len(b)}")
    sa = [_route_scores(e, style_a, f"row A, seed {i}") for i, e in enumerate(a)]
    sb = [_route_scores(e, style_b, f"row B, seed {i}") for i, e in enumerate(b)]
    common = sorted(set.intersection(*(set(s) for s in sa + sb)))
    if not common:
        raise ValueError("paired_claim: no route is in every evaluation of both rows")
    d = np.array([[x[k] - y[k] for k in common] for x, y in zip(sa, sb)])
    return {"routes": len(common), **claim_verdict(d, **kw)}
