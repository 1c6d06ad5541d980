import dataclasses
import json

import pytest

from crispdrive.experiments import runner as runner_mod
from crispdrive.experiments.config import ExperimentConfig, get_preset
from crispdrive.experiments.markdown import table_markdown
from crispdrive.experiments.runner import Workspace, run_table
from crispdrive.experiments.tables import COLUMNS, TABLES, get_table
from crispdrive.policy.config import get_preset as policy_preset
from crispdrive.world_model.config import get_preset as wm_preset


def test_tables_are_consistent_with_the_configs():
    assert set(TABLES) == {f"table{k}" for k in range(3, 11)}
    for t in TABLES.values():
        assert set(t.columns) <= set(COLUMNS)
        names = [r.name for r in t.rows]
        assert len(set(names)) == len(names)
        for r in t.rows:
            assert set(r.paper) <= set(t.columns), (t.key, r.name)
            wm_preset("debug").override(**r.wm)  # every switch names a real config field and value
            policy_preset("debug").override(**r.policy)


def test_get_table_and_config_errors():
    assert get_table("7").key == "table7" and get_table("Table 5").key == "table5"
    with pytest.raises(ValueError, match="unknown table 'table42'"):
        get_table("table42")
    with pytest.raises(ValueError, match="unknown experiment preset"):
        get_preset("huge")
    with pytest.raises(ValueError, match="unknown experiment options"):
        ExperimentConfig().override(episods=3)
    with pytest.raises(ValueError, match="styles"):
        ExperimentConfig(styles=("moderate",))
    with pytest.raises(ValueError, match="seeds"):
        ExperimentConfig(seeds=())
    assert ExperimentConfig().override(seeds=[1, 2]).seeds == (1, 2)
    with pytest.raises(ValueError, match="no row"):
        TABLES["table6"].row("PPO-shorter")


def test_markdown_marks_the_best_and_shows_the_paper():
    doc = {"paper_label": "Table 6", "title": "t", "columns": ["DS", "Lat_step_ms"],
           "column_headers": {"DS": "DS", "Lat_step_ms": "Lat"}, "higher_is_better": {"DS": True, "Lat_step_ms": False},
           "complete": True, "notes": ["a note"], "command": "crispdrive experiment table6",
           "rows": [{"name": "A", "values": {"DS": {"mean": 50.0, "std": 2.0, "n": 2},
                                             "Lat_step_ms": {"mean": 9.0, "std": None, "n": 1}},
                     "paper": {"DS": 65.07, "Lat_step_ms": None}},
                    {"name": "B", "values": {"DS": {"mean": 40.0, "std": None, "n": 1},
                                             "Lat_step_ms": {"mean": 5.0, "std": None, "n": 1}},
                     "paper": {"DS": 84.12, "Lat_step_ms": 14.61}}]}
    md = table_markdown(doc)
    assert "| A | **50.0 ± 2.0** / 65.1 | 9.0 / – |" in md
    assert "| B | 40.0 / 84.1 | **5.0** / 14.6 |" in md
    assert "a note" in md and "crispdrive experiment table6" in md


def test_row_verdicts_pair_seeds_and_routes_and_print_under_the_table():
    t = TABLES["table5"]
    routes = [f"r{i}" for i in range(40)]

    def row(name, shift, seeds=("0", "1", "2")):
        return {"name": name, "route_ds": {s: {k: 50.0 + (i % 7) + shift + int(s) for i, k in enumerate(routes)}
                                           for s in seeds}}
    rows = [row("No history", -10.0), row("Mean pooling", 0.0), row(t.reference, 0.0),
            row("GRU history", -5.0, seeds=("0", "1")), {"name": "Cross-attention w/o gate"}]
    v = runner_mod.row_verdicts(t, rows)
    assert set(v) == {"No history", "Mean pooling", "GRU history"}  # the row without per-route scores is left out
    assert v["No history"]["verdict"] == "better" and v["No history"]["mean"] == pytest.approx(10.0)
    assert v["Mean pooling"]["verdict"] == "not resolved"  # equal on every route
    assert v["GRU history"]["seeds_used"] == [0, 1] and v["GRU history"]["verdict"] == "not resolved"  # 2 seeds
    assert runner_mod.row_verdicts(t, rows[:2]) == {}  # no reference measured
    doc = {"paper_label": "Table 5", "title": "t", "columns": ["DS"], "column_headers": {"DS": "DS"},
           "higher_is_better": {"DS": True}, "complete": False, "verdicts": v,
           "rows": [{"name": r["name"], "values": {"DS": {"mean": 1.0, "std": None, "n": 1}}, "paper": {}}
                    for r in rows]}
    md = table_markdown(doc)
    assert f"Paired against **{t.reference}**" in md
    assert f"| No history | +10.0 ± 0.0 (3 seeds, 40 routes) | +10.0, +10.0, +10.0 |" in md
    assert f"**{t.reference} better** |" in md and "**not resolved** |" in md


@pytest.fixture(scope="module")
def debug_experiment(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp")
    cfg = get_preset("debug").override(eval_scenarios=("HighwayMerge",))
    ws = Workspace(out, cfg, device="cpu", progress=False)
    doc = run_table(ws, TABLES["table6"], rows=["PPO", "Full GRPO"], command="test", scale="debug")
    return out, cfg, doc


def test_debug_table_runs_and_writes_json_and_markdown(debug_experiment):
    out, _, doc = debug_experiment
    assert doc["table"] == "table6" and not doc["complete"]
    assert [r["name"] for r in doc["rows"]] == ["PPO", "Full GRPO"]
    for r in doc["rows"]:
        for c in ("DS", "SR", "Comf", "Diversity"):
            v = r["values"][c]
            assert v["n"] == 1 and v["mean"] is not None and v["std"] is None
        assert 0.0 <= r["values"]["Diversity"]["mean"] <= 1.0
        assert r["paper"]["DS"] in (65.07, 84.12)
    # each row's per-route scores, and the PPO row's verdict against the table's reference (one seed: unresolved)
    assert all(set(r["route_ds"]) == {"0"} and r["route_ds"]["0"] for r in doc["rows"])
    v = doc["verdicts"]
    assert list(v) == ["PPO"] and v["PPO"]["against"] == "Full GRPO" and v["PPO"]["verdict"] == "not resolved"
    assert v["PPO"]["units"] == len(doc["rows"][0]["route_ds"]["0"])
    on_disk = json.loads((out / "table6.json").read_text())
    assert on_disk["rows"] == json.loads(json.dumps(doc["rows"]))
    assert "| PPO |" in (out / "table6.md").read_text()
    # the GRPO row builds on the PPO row's run: one world model, one PPO run, one GRPO run
    assert len(list((out / "wm").iterdir())) == 1
    assert sorted(p.name.split("-")[0] for p in (out / "runs").iterdir()) == ["grpo", "ppo"]
    grpo = next(p for p in (out / "runs").iterdir() if p.name.startswith("grpo"))
    assert (grpo / "policy").is_symlink() and (grpo / "world_model").is_symlink()


def test_rerun_and_shared_rows_train_nothing(debug_experiment, monkeypatch):
    out, cfg, _ = debug_experiment

    def boom(*a, **k):
        raise AssertionError("a cached stage was run again")

    import crispdrive.eval.runner
    import crispdrive.policy.grpo
    import crispdrive.policy.ppo
    import crispdrive.world_model.train

    monkeypatch.setattr(crispdrive.policy.ppo, "train_policy", boom)
    monkeypatch.setattr(crispdrive.policy.grpo, "finetune", boom)
    monkeypatch.setattr(crispdrive.world_model.train, "train_dynamics", boom)
    monkeypatch.setattr(crispdrive.eval.runner, "evaluate", boom)
    ws = Workspace(out, cfg, device="cpu", progress=False)
    doc = run_table(ws, TABLES["table6"], rows=["PPO"], command="test", scale="debug")
    assert [r["name"] for r in doc["rows"]] == ["PPO", "Full GRPO"]  # the earlier row is kept
    # Table 9's tau = 6 and Table 8 are the Full GRPO run of Table 6: nothing new is trained or driven
    t8 = run_table(ws, TABLES["table8"], command="test", scale="debug")
    assert t8["complete"] and t8["rows"][0]["values"]["merging"]["n"] == 1
    t10 = run_table(ws, TABLES["table10"], command="test", scale="debug")
    assert t10["complete"] and 0.0 <= t10["rows"][2]["values"]["Coll"]["mean"] <= 100.0


def test_another_budget_in_the_same_directory_is_refused(debug_experiment):
    out, cfg, _ = debug_experiment
    with pytest.raises(ValueError, match="another experiment budget.*episodes"):
        Workspace(out, cfg.override(episodes=99), device="cpu", progress=False)


def test_bad_paths_are_named(tmp_path):
    with pytest.raises(ValueError, match="--data"):
        Workspace(tmp_path / "a", get_preset("debug"), device="cpu", progress=False, data=tmp_path / "nope")
    with pytest.raises(ValueError, match="--vae-from"):
        Workspace(tmp_path / "b", get_preset("debug"), device="cpu", progress=False, vae_from=tmp_path)


def test_openloop_values_are_read_by_horizon():
    ol = {"horizons": {"1s": {"fid": {"value": 3.0}, "fvd": {"value": 30.0}},
                       "10s": {"fid": {"value": 9.0}, "fvd": {"value": 90.0}, "nta_iou": 0.2, "ntl_iou": 40.0}}}
    assert runner_mod._openloop_value(ol, "FID_10s") == 9.0
    assert runner_mod._openloop_value(ol, "FVD_1s") == 30.0
    assert runner_mod._openloop_value(ol, "FID_5s") is None
    assert runner_mod._openloop_value(ol, "NTL_IoU") == 40.0


def test_openloop_and_latency_columns_at_debug_scale(debug_experiment):
    """Table 5's row of the full model: FID / FVD from the open-loop sets the experiment collects itself (semantic
    masks, a segmenter trained on them) and the latency of an imagined step."""
    out, cfg, _ = debug_experiment
    ws = Workspace(out, cfg, device="cpu", progress=False)
    doc = run_table(ws, TABLES["table5"], rows=["Gated cross-attention (ours)"], command="test", scale="debug")
    v = doc["rows"][0]["values"]
    assert v["Lat_imag_step_ms"]["mean"] > 0
    # debug horizons are 1 and 1.5 s (2 and 3 model steps at 2 Hz within 40-step episodes): the 10 s columns stay
    # empty, and say so by being None
    assert v["FID_10s"]["mean"] is None
    ol = json.loads(next((out / "units").glob("openloop-*.json")).read_text())
    assert ol["horizons"]["1s"]["fid"]["value"] >= 0 and "not Inception" in ol["extractor"]
    assert any("FID/FVD features" in n for n in doc["notes"])
    assert (out / "shared" / "segmenter.safetensors").exists()


def test_processes_side_by_side_measure_a_unit_once(tmp_path):
    """Two experiment processes (here: threads with their own Workspace) asking for the same measurement: one
    computes it, the other waits for the lock and reads it."""
    import threading
    import time

    calls = []

    def slow():
        calls.append(1)
        time.sleep(0.3)
        return {"value": 7}

    cfg = get_preset("debug")
    a, b = (Workspace(tmp_path, cfg, device="cpu", progress=False) for _ in range(2))
    got = []
    threads = [threading.Thread(target=lambda ws=ws: got.append(ws._unit("closed-x", slow))) for ws in (a, b)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert calls == [1] and got == [{"value": 7}, {"value": 7}]


def test_run_keys_ignore_later_switches_at_their_default():
    from crispdrive.experiments.runner import ADDED_FIELDS, _key_dict

    cfg = policy_preset("debug")
    assert set(ADDED_FIELDS) <= set(cfg.flat())
    assert "start_states" not in _key_dict(cfg)
    assert _key_dict(cfg.override(start_states="means"))["start_states"] == "means"


def test_world_model_keys_change_with_the_style_anchors(monkeypatch):
    """A world model trained on other style anchors is refused by the policy stages, so the runner must not reuse
    it: the key holds the style space (except for the first anchors, whose runs had no record)."""
    from crispdrive.experiments import runner
    from crispdrive.core import style
    from crispdrive.world_model.config import get_preset as wm_preset

    cfg = wm_preset("debug")
    now = runner._wm_key_dict(cfg)
    assert now["style_space"] == style.StyleSpace().record()
    @dataclasses.dataclass(frozen=True)
    class Legacy(style.StyleSpace):  # this code's space with the first anchors as its defaults
        conservative: tuple = tuple(style.LEGACY_ANCHORS["conservative"])
        aggressive: tuple = tuple(style.LEGACY_ANCHORS["aggressive"])

    monkeypatch.setattr(style, "StyleSpace", Legacy)
    assert runner._wm_key_dict(cfg) == cfg.flat()  # the runs made before the record (and the sections) keep their keys


def test_the_imagined_step_latency_runs_the_temporal_module_and_the_agent_step_does_not(debug_experiment,
                                                                                      monkeypatch):
    """Table 5's latency must time where its rows differ: the temporal module runs in every imagined step, never in
    the camera-only agent's control step (issue 24)."""
    from crispdrive.world_model.temporal import GatedCrossAttentionRefiner

    out, cfg, _ = debug_experiment
    calls = []
    real = GatedCrossAttentionRefiner._refine_checked
    monkeypatch.setattr(GatedCrossAttentionRefiner, "_refine_checked",
                        lambda self, *a: calls.append(1) or real(self, *a))
    run = next(p for p in (out / "runs").iterdir() if p.name.startswith("ppo"))
    pcfg = Workspace(out, cfg, device="cpu", progress=False).policy_config(TABLES["table6"].row("PPO"), 0)
    r = runner_mod.imagined_step_latency(run, pcfg, repeats=2)
    assert r["batch"] == 1 and r["ms"] > 0 and len(calls) >= 2 * r["horizon"]
    calls.clear()
    runner_mod.agent_step_latency(run, "ppo", Workspace(out, cfg, device="cpu", progress=False).sim(), repeats=2)
    assert calls == []


def test_plan_counts_shared_units_once_and_knows_what_is_done(debug_experiment, tmp_path):
    out, cfg, _ = debug_experiment
    done = runner_mod.plan(out, cfg, [TABLES["table6"]], rows=["PPO", "Full GRPO"])
    # the two rows share one world model and one PPO run; everything they need is in the directory already
    assert done["done"] == {"world_models": 1, "ppo": 1, "grpo": 1, "evaluations": 2, "openloop": 0}
    assert sum(done["to_do"].values()) == 0 and done["routes_to_drive"] == 0
    rest = runner_mod.plan(out, cfg, [TABLES["table6"]])
    assert rest["to_do"]["world_models"] == 0 and rest["to_do"]["ppo"] == 2  # PPO-longer, trajectory return
    assert rest["to_do"]["evaluations"] == 3 and rest["routes_to_drive"] == 3 * len(cfg.styles)  # 1 route each
    # the bench budget: 3 seeds of every distinct world model of Table 5, nothing written where it would run
    bench = get_preset("bench")
    p = runner_mod.plan(tmp_path / "never", bench, [TABLES["table5"]])
    assert p["to_do"]["world_models"] == 5 * 3 and p["routes_to_drive"] == 5 * 3 * 75 * 3
    assert not (tmp_path / "never").exists()
    assert "| world models (dynamics training) | 15 | 0 |" in runner_mod.plan_markdown(p)
