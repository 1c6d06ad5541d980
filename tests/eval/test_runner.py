"""The evaluation harness end to end: bench, agent interface, resumable runs, results files, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from crispdrive.cli.main import main
from crispdrive.eval.agents import (Agent, CameraObservation, ExpertAgent, LaneKeepAgent, PrivilegedAgent,
                                    make_agent)
from crispdrive.eval.bench import get_bench, parse_seeds
from crispdrive.eval.criteria import RouteRecord
from crispdrive.eval.runner import evaluate, load_results, parse_style, run_route
from crispdrive.sim.config import SimConfig
from crispdrive.sim.scenarios import SCENARIO_NAMES
from crispdrive.sim.seeds import EVAL_SEEDS, TRAIN_SEEDS

SMALL = SimConfig(image_width=32, image_height=32)


def test_crisp_bench_is_fixed_versioned_and_on_eval_seeds():
    b = get_bench("crisp-bench")
    assert (b.name, b.version) == ("crisp-bench", 1)
    assert len(b.routes) == 5 * len(SCENARIO_NAMES)
    assert len({r.route_id for r in b.routes}) == len(b.routes)
    assert b.uses_eval_seeds_only
    assert all(r.seed in EVAL_SEEDS and r.seed not in TRAIN_SEEDS for r in b.routes)
    assert b.routes[0].route_id == f"crisp-bench-v1/{SCENARIO_NAMES[0]}/{EVAL_SEEDS.start}"
    b2 = b.with_seeds([7, 8])
    assert len(b2.routes) == 2 * len(SCENARIO_NAMES) and not b2.uses_eval_seeds_only
    b3 = b.with_scenarios(["CutIn", SCENARIO_NAMES[0]])  # a subset, in the bench's order
    assert [r.route_id for r in b3.routes] == [r.route_id for r in b.routes if r.scenario in ("CutIn", SCENARIO_NAMES[0])]
    with pytest.raises(ValueError, match="unknown scenario type.*Nowhere; known: "):
        b.with_scenarios(["Nowhere"])


def test_camera_only_agents_never_see_the_world():
    seen = {}

    class Spy(Agent):
        name = "spy"

        def act(self, obs):
            seen["obs"] = obs
            return np.array([0.0, 0.2])

    route = get_bench("crisp-bench").routes[0]
    log = run_route(Spy(), route, SMALL, max_steps=3)
    obs = seen["obs"]
    assert isinstance(obs, CameraObservation)
    assert set(vars(obs)) == {"images", "extrinsics", "intrinsics", "speed", "command", "target_point", "timestamp"}
    assert obs.images.shape == (6, 32, 32, 3) and obs.images.max() > 0
    assert obs.extrinsics.shape == (6, 3, 4)
    assert log.length == 3


def test_only_privileged_agents_get_ground_truth():
    got = {}

    class Peek(PrivilegedAgent):
        name = "peek"
        needs_images = False

        def act_privileged(self, obs, world):
            got["world"] = world
            return np.zeros(2)

    run_route(Peek(), get_bench("crisp-bench").routes[0], SMALL, max_steps=2)
    assert got["world"].ego is not None
    assert ExpertAgent.privileged and not LaneKeepAgent.privileged


def test_evaluate_expert_is_resumable_and_writes_leaderboard_format(tmp_path, monkeypatch):
    import crispdrive.eval.runner as runner
    from crispdrive.utils.workers import Interrupted

    bench = get_bench("crisp-bench").with_seeds([EVAL_SEEDS.start])
    bench = type(bench)(bench.name, bench.version, bench.routes[:3])
    out = tmp_path / "ev"
    real, calls = runner._run_job, []

    def ctrl_c_on_the_third(job):
        calls.append(job)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(job)

    monkeypatch.setattr(runner, "_run_job", ctrl_c_on_the_third)
    with pytest.raises(Interrupted, match=r"2 routes finished in this run, 2 of 3 kept in .*results.json"):
        evaluate("expert", bench, out, sim=SMALL, progress=False)
    monkeypatch.undo()
    assert len(json.loads((out / "results.json").read_text())["_checkpoint"]["records"]) == 2
    s2 = evaluate("expert", bench, out, sim=SMALL, progress=False)
    assert s2["new_routes"] == 1  # the two finished routes were kept, not re-run
    data = json.loads((out / "results.json").read_text())
    recs = data["_checkpoint"]["records"]
    assert [r["route_id"] for r in recs] == [r.route_id for r in bench.routes]
    assert data["_checkpoint"]["progress"] == [3, 3] and data["entry_status"] == "Finished"
    for r in recs:
        RouteRecord.from_leaderboard_dict(r)
        assert r["status"] == "Perfect"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["driving_score"] == pytest.approx(100.0)
    assert set(summary["abilities"]) == {"merging", "overtaking", "emergency_brake", "give_way", "traffic_sign",
                                         "mean"}
    assert summary["mode"] == "bench2drive"
    assert (out / "routes.csv").read_text().count("\n") == 4


def test_styles_give_per_style_blocks(tmp_path):
    bench = get_bench("crisp-bench").with_seeds([EVAL_SEEDS.start])
    bench = type(bench)(bench.name, bench.version, bench.routes[:1])
    s = evaluate("constant", bench, tmp_path / "st", styles=["conservative", "0.7"], sim=SMALL, max_steps=20,
                 progress=False)
    assert set(s["styles_results"]) == {"conservative", "s=0.7"}
    assert "clearance_collision_free" not in s  # no aggressive run to pair with
    s = evaluate("constant", bench, tmp_path / "ca", styles=["conservative", "aggressive"], sim=SMALL, max_steps=20,
                 progress=False)
    pair = s["clearance_collision_free"]  # the constant agent drives the same way in both styles
    assert pair["routes"] == 1 and pair["median"] == pytest.approx(0.0, abs=1e-6)


def test_random_and_lane_keep_do_worse_than_expert(tmp_path):
    bench = get_bench("crisp-bench").with_seeds([EVAL_SEEDS.start])
    bench = type(bench)(bench.name, bench.version, tuple(r for r in bench.routes if r.scenario in
                                                         ("HardBrake", "ParkedObstacle")))
    ds = {a: evaluate(a, bench, tmp_path / a, sim=SMALL, progress=False)["driving_score"]
          for a in ("expert", "random", "lane-keep")}
    assert ds["expert"] > ds["lane-keep"] and ds["expert"] > ds["random"]


@pytest.mark.parametrize("spec,msg", [("oops", "unknown agent 'oops'"), ("/nonexistent/run", "unknown agent")])
def test_unknown_agents(spec, msg):
    with pytest.raises(ValueError, match=msg):
        make_agent(spec)


def test_bad_styles_benches_seeds():
    with pytest.raises(ValueError, match="'fast'"):
        parse_style("fast")
    with pytest.raises(ValueError, match="1.5"):
        parse_style("1.5")
    with pytest.raises(ValueError, match="nan"):
        parse_style("nan")
    assert parse_style("aggressive") == ("aggressive", 1.0)
    with pytest.raises(ValueError, match="unknown bench 'b2d'"):
        get_bench("b2d")
    with pytest.raises(ValueError, match="--seeds 'a,b'"):
        parse_seeds("a,b")


def test_foreign_or_malformed_results_are_refused(tmp_path):
    bench = get_bench("crisp-bench").with_seeds([EVAL_SEEDS.start])
    bench = type(bench)(bench.name, bench.version, bench.routes[:1])
    for content, msg in (("{not json", "not valid JSON"), ('{"a": 1}', "no _checkpoint.records"),
                         ('{"_checkpoint": {"records": []}}', "not written by crispdrive")):
        out = tmp_path / f"x{len(content)}"
        out.mkdir()
        (out / "results.json").write_text(content)
        with pytest.raises(ValueError, match=msg):
            evaluate("expert", bench, out, sim=SMALL, progress=False)
        assert (out / "results.json").read_text() == content  # never overwritten
    good = tmp_path / "good"
    evaluate("constant", bench, good, sim=SMALL, max_steps=5, progress=False)
    data = json.loads((good / "results.json").read_text())
    del data["_checkpoint"]["records"][0]["scores"]["score_penalty"]
    (good / "results.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="score_penalty"):
        load_results(good / "results.json")
    other = tmp_path / "other"
    evaluate("constant", bench, other, sim=SMALL, max_steps=5, progress=False)
    with pytest.raises(ValueError, match="agent 'constant'"):
        evaluate("expert", bench, other, sim=SMALL, progress=False)


def test_cli_evaluate_smoke(tmp_path, capsys):
    rc = main(["evaluate", "--agent", "lane-keep", "--out", str(tmp_path / "cli"), "--seeds", "1000000",
               "--max-steps", "10", "--image-size", "32", "--workers", "2", "--quiet"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "DS" in out and "abilities" in out
    assert main(["evaluate", "--agent", "nobody", "--out", str(tmp_path / "x")]) == 2
    assert "unknown agent 'nobody'" in capsys.readouterr().err


def test_rerun_with_other_settings_is_refused_naming_them(tmp_path, capsys):
    """Seeds and max-steps: a rerun into an evaluation directory with other settings is refused before any work, and
    the original command still resumes there."""
    out = tmp_path / "E"
    base = ["evaluate", "--agent", "expert", "--out", str(out), "--image-size", "32", "--quiet"]
    first = base + ["--seeds", "1000000", "--max-steps", "3"]
    assert main(first) == 0
    capsys.readouterr()
    before = (out / "results.json").read_text()
    assert main(base + ["--seeds", "1000001", "--max-steps", "3"]) == 2
    err = capsys.readouterr().err
    assert f"the evaluation in {out} was made with other settings: --seeds 1000000 there, 1000001 now; rerun with " \
           "the recorded settings to resume it, or choose another --out" in err, err
    assert len(err.strip().splitlines()) == 1 and "routes" not in err
    assert main(base + ["--seeds", "1000000"]) == 2  # the full run would have reused the cut routes
    assert "--max-steps 3 there, none now" in capsys.readouterr().err
    assert main(base + ["--seeds", "1000000", "--max-steps", "3", "--cameras", "4"]) == 2
    assert "--cameras (sim.num_cameras) 6 there, 4 now" in capsys.readouterr().err
    assert (out / "results.json").read_text() == before  # nothing was run or written
    assert main(first) == 0  # the recorded settings: resumes (nothing left to drive)
    assert json.loads((out / "summary.json").read_text())["new_routes"] == 0


def test_results_without_recorded_settings_are_refused(tmp_path):
    bench = get_bench("crisp-bench").with_seeds([EVAL_SEEDS.start])
    bench = type(bench)(bench.name, bench.version, bench.routes[:1])
    out = tmp_path / "old"
    evaluate("constant", bench, out, sim=SMALL, max_steps=3, progress=False)
    data = json.loads((out / "results.json").read_text())
    del data["crispdrive"]["settings"]  # as an older crispdrive wrote it
    (out / "results.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="records no run settings"):
        evaluate("constant", bench, out, sim=SMALL, max_steps=3, progress=False)
    with pytest.raises(ValueError, match="--max-steps 0 must be >= 1"):
        evaluate("constant", bench, tmp_path / "zero", sim=SMALL, max_steps=0, progress=False)
