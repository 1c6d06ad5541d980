import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from crispdrive.eval.criteria import INFRACTION_KEYS
from crispdrive.eval.runner import RESULTS_FORMAT
from crispdrive.eval.seeds import (SeedEvals, _sign_flip_p, claim_verdict, load_records, paired_claim, paired_score,
                                   seed_averaged_paired, seed_summary, style_checks)

ROOT = Path(__file__).resolve().parents[2]


def rec(route, style, ds=50.0, eff=100.0, jerk=1.0, clear=5.0, collided=False, speed=8.0):
    infr = {k: [] for k in INFRACTION_KEYS}
    if collided:
        infr["collisions_vehicle"] = ["hit"]
    return {"index": 0, "route_id": route, "status": "Failed" if collided else "Completed", "infractions": infr,
            "scores": {"score_route": 100.0, "score_penalty": ds / 100.0, "score_composed": ds},
            "num_infractions": int(collided),
            "meta": {"style": style, "efficiency": eff, "mean_abs_jerk": jerk, "min_clearance_m": clear,
                     "mean_speed": speed}}


def styled(routes=("r1", "r2", "r3"), ds=(60.0, 50.0, 40.0), eff=(90.0, 100.0, 110.0), jerk=(0.5, 1.0, 2.0),
           clear=(6.0, 5.0, 4.0), collided_aggressive=()):
    out = []
    for i, s in enumerate(("conservative", "moderate", "aggressive")):
        for r in routes:
            hit = s == "aggressive" and r in collided_aggressive
            out.append(rec(r, s, ds[i], eff[i], jerk[i], clear[i], collided=hit))
    return out


def test_paired_score_per_route_mean_and_se():
    a = [rec("r1", "moderate", 60.0), rec("r2", "moderate", 40.0), rec("r3", "moderate", 50.0)]
    b = [rec("r1", None, 50.0), rec("r2", None, 50.0), rec("r4", None, 0.0)]  # r3, r4 unpaired
    p = paired_score(a, b)
    assert p["routes"] == 2 and p["mean"] == pytest.approx(0.0) and p["se"] == pytest.approx(10.0)


def test_paired_score_names_an_ambiguous_or_missing_style():
    multi = styled()
    with pytest.raises(ValueError, match="name the one"):
        paired_score(multi, multi)
    with pytest.raises(ValueError, match="'sporty'"):
        paired_score(multi, multi, "sporty", "moderate")
    with pytest.raises(ValueError, match="share no route"):
        paired_score([rec("a", None)], [rec("b", None)])


def test_style_checks_pass_and_fail():
    ok = style_checks(styled())
    assert ok["jerk_ordered"] and ok["efficiency_ordered"] and ok["clearance_mean"] and ok["clearance_collision_free"]
    assert ok["quantities"]["conservative"]["driving_score"] == pytest.approx(60.0)
    bad = style_checks(styled(jerk=(0.5, 3.0, 2.0), eff=(120.0, 100.0, 110.0), clear=(4.0, 5.0, 6.0)))
    assert bad["jerk_ordered"] is False and bad["efficiency_ordered"] is False
    assert bad["clearance_mean"] is False and bad["clearance_collision_free"] is False


def test_style_checks_collision_free_leaves_collided_routes_out():
    # the aggressive car collided on every route: no route qualifies, the check is unknown, not passed
    recs = styled(collided_aggressive=("r1", "r2", "r3"))
    ch = style_checks(recs)
    assert ch["clearance_collision_free"] is None and ch["clearance_pairs"] is None
    assert ch["quantities"]["aggressive"]["collisions"] == 3
    with pytest.raises(ValueError, match="conservative and aggressive"):
        style_checks([rec("r1", "moderate")])


def test_seed_averaged_paired_averages_routes_before_pairing():
    s0 = [rec("r1", "moderate", 70.0), rec("r2", "moderate", 30.0)]
    s1 = [rec("r1", "moderate", 50.0), rec("r2", "moderate", 50.0)]
    base = [rec("r1", None, 40.0), rec("r2", None, 40.0)]
    p = seed_averaged_paired([s0, s1], base)
    assert p["routes"] == 2 and p["mean"] == pytest.approx(10.0)  # route means 60 and 40: +20 and 0
    assert p["se"] == pytest.approx(10.0)


def test_seed_summary_counts_checks_and_grpo_minus_ppo():
    base = [rec(r, None, 40.0) for r in ("r1", "r2", "r3")]
    ppo = [rec(r, "moderate", 45.0) for r in ("r1", "r2", "r3")]
    good, bad = styled(), styled(jerk=(2.0, 1.0, 0.5))
    out = seed_summary([SeedEvals(0, good, ppo), SeedEvals(1, bad, ppo)], base)
    assert out["checks_passed"]["jerk_ordered"] == {"passed": 1, "of": 2, "sign_p": 1.0}
    assert out["checks_passed"]["efficiency_ordered"] == {"passed": 2, "of": 2, "sign_p": pytest.approx(0.5)}
    assert out["grpo_minus_ppo"]["values"] == pytest.approx([5.0, 5.0])
    assert out["ppo_vs_baseline_seed_averaged"]["mean"] == pytest.approx(5.0)
    assert out["grpo_vs_baseline_seed_averaged"]["conservative"]["mean"] == pytest.approx(20.0)
    assert out["grpo_driving_score"]["aggressive"]["mean"] == pytest.approx(40.0)
    with pytest.raises(ValueError, match="no seed"):
        seed_summary([])


def _write_eval(d: Path, records: list[dict]) -> Path:
    d.mkdir(parents=True)
    (d / "results.json").write_text(json.dumps({"crispdrive": {"format": RESULTS_FORMAT},
                                                "_checkpoint": {"records": records}}))
    return d


def test_load_records_names_a_directory_without_results(tmp_path):
    with pytest.raises(FileNotFoundError, match="no results.json"):
        load_records(tmp_path)
    assert len(load_records(_write_eval(tmp_path / "e", styled()))) == 9


def test_policy_seeds_script_prints_the_table(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("policy_seeds", ROOT / "benchmarks" / "policy_seeds.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    g = [_write_eval(tmp_path / f"g{i}", styled()) for i in range(2)]
    p = [_write_eval(tmp_path / f"p{i}", [rec(r, "moderate", 45.0) for r in ("r1", "r2", "r3")]) for i in range(2)]
    base = _write_eval(tmp_path / "lk", [rec(r, None, 40.0) for r in ("r1", "r2", "r3")])
    out_json = tmp_path / "s.json"
    summary = mod.main(["--grpo", *map(str, g), "--ppo", *map(str, p), "--baseline", str(base), "--seeds", "3", "4",
                        "--json", str(out_json)])
    text = capsys.readouterr().out
    assert "| 3 | 45.0 (+5.0 ± 0.0)" in text and "jerk_ordered: 2 of 2 seeds (sign test over seeds p = 0.500)" in text
    assert json.loads(out_json.read_text())["seeds"] == [3, 4] == summary["seeds"]
    with pytest.raises(SystemExit) as exit_:
        mod.main(["--grpo", str(g[0]), "--baseline", str(tmp_path / "missing")])
    assert exit_.value.code == 2
    assert "no results.json" in capsys.readouterr().err


# --- claim verdicts ---------------------------------------------------------------------------------------------------

def test_sign_flip_p_exact_small_cases():
    # 3 positive differences: of 8 sign patterns only all-plus and all-minus reach the observed |mean|
    assert _sign_flip_p([1.0, 2.0, 3.0], 1000, 0) == pytest.approx(0.25)
    assert _sign_flip_p([0.0, 0.0], 1000, 0) == 1.0
    # |sums| over the 8 patterns of (2, 1, -1): 2, 0, 4, 2 and their mirrors; 6 reach the observed 2
    assert _sign_flip_p([2.0, 1.0, -1.0], 1000, 0) == pytest.approx(0.75)


def test_sign_flip_p_monte_carlo_is_reproducible_and_small_for_a_clear_shift():
    rng = np.random.default_rng(1)
    d = rng.normal(3.0, 10.0, size=75)
    p1, p2 = _sign_flip_p(d, 5000, 7), _sign_flip_p(d, 5000, 7)
    assert p1 == p2 and p1 < 0.05
    assert _sign_flip_p(np.tile([1.0, -1.0], 38), 500, 0) == 1.0  # mean exactly 0


def test_claim_verdict_three_seeds_needs_routes_and_unanimity():
    rng = np.random.default_rng(0)
    routes = rng.normal(0.0, 15.0, size=75)
    better = np.stack([routes + 8.0 + rng.normal(0, 2, 75) for _ in range(3)])
    v = claim_verdict(better)
    assert v["verdict"] == "better" and v["seeds"] == 3 and v["units"] == 75
    assert v["seed_p"] == pytest.approx(0.25) and v["unit_p"] < 0.05 and v["unanimous"]
    assert v["mean"] > 0 and v["se"] > 0 and len(v["per_seed"]) == 3
    # the same differences for a lower-is-better quantity are a worse row
    assert claim_verdict(better, higher_is_better=False)["verdict"] == "worse"
    # one seed the other way: not resolved, however clear the routes are on average
    split = better.copy()
    split[2] -= 30.0
    v2 = claim_verdict(split)
    assert not v2["unanimous"] and v2["verdict"] == "not resolved"


def test_claim_verdict_noise_is_not_resolved_and_many_seeds_use_the_seed_test():
    rng = np.random.default_rng(3)
    noise = rng.normal(0.0, 10.0, size=(3, 75))
    assert claim_verdict(noise)["verdict"] == "not resolved"
    six = np.stack([np.full(20, 2.0 + i) for i in range(6)])
    v = claim_verdict(six)
    assert v["rule"].startswith("seed-level") and v["seed_p"] == pytest.approx(2 / 64) and v["verdict"] == "better"
    # one or two seeds are never resolved, however clear their routes
    assert claim_verdict(six[:2] + np.arange(20))["verdict"] == "not resolved"
    assert claim_verdict(six[:2], min_seeds=2)["verdict"] == "better"
    # one unit per seed (e.g. FID of each seed's model): only the seed-level test exists
    one = claim_verdict([[1.0], [2.0], [3.0]])
    assert one["unit_p"] is None and one["verdict"] == "not resolved"


def test_claim_verdict_refuses_bad_input():
    with pytest.raises(ValueError, match="NaN"):
        claim_verdict([[1.0, float("nan")]])
    with pytest.raises(ValueError, match="shape"):
        claim_verdict(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="alpha"):
        claim_verdict([[1.0, 2.0]], alpha=1.5)


def test_paired_claim_pairs_routes_by_id_across_seeds():
    def ev(scores):
        return [rec(f"r{i}", None, s) for i, s in enumerate(scores)]
    a = [ev([60.0 + i, 70.0, 80.0, 90.0]) for i in range(3)]
    b = [ev([50.0, 60.0, 70.0]) for _ in range(3)]  # r3 missing from B: left out
    c = paired_claim(a, b)
    assert c["routes"] == 3 and c["per_seed"] == pytest.approx([10.0, 10.333333, 10.666667])
    with pytest.raises(ValueError, match="same number"):
        paired_claim(a, b[:2])
