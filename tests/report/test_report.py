"""`crispdrive report`: tables beside the paper's numbers, every picture, a self-contained HTML file that headless
Chromium renders with all its images, the Markdown copy, and clear errors for bad inputs."""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from crispdrive.cli.report import main as report_main
from crispdrive.cli.report import register
from crispdrive.eval.criteria import INFRACTION_KEYS
from crispdrive.eval.metrics import aggregate
from crispdrive.report import build_report
from crispdrive.report.sources import load_experiments, per_seed_stats
from crispdrive.report.tables import Cell, Row, Table, table_html, table_markdown

STYLES = ("conservative", "moderate", "aggressive")
SCENARIOS = {"HighwayMerge": ["merging"], "PedestrianCrossing": ["emergency_brake", "traffic_sign"]}
SEEDS = (1000000, 1000001)
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
NO_CHROMIUM = "Debian's chromium is not installed: `make test` installs it (apt-get install -y chromium)"


# ------------------------------------------------------------------------------------------------- fixtures


def _route_points(scenario: str, seed: int) -> np.ndarray:
    from crispdrive.sim import make_env

    env = make_env(scenario, render_cameras=False, render_semantic=False)
    try:
        env.reset(seed=seed)
        return np.asarray(env.unwrapped.world.route.points, float)[:, :2]
    finally:
        env.close()


def _record(scenario, seed, style, k, trajectory):
    infr = {key: [] for key in INFRACTION_KEYS}
    ok = (k + seed) % 3 != 0
    if not ok:
        infr["collisions_vehicle"] = ["Agent collided against object with type=vehicle"]
    rc = 100.0 if ok else 40.0 + 10 * k
    pen = 0.9 if ok else 0.6
    meta = {"style": style, "scenario": scenario, "seed": seed, "abilities": SCENARIOS[scenario],
            "efficiency": 100.0 + 5 * k, "comfort_bench2drive": 0.5 + 0.1 * k, "comfort_corrected": 0.8,
            "min_clearance_m": 6.0 - k, "mean_abs_jerk": 0.5 + 0.2 * k, "mean_speed": 8.0 + k,
            "junction_completion": None}
    if trajectory is not None:
        meta["trajectory"] = trajectory
        meta["trajectory_dt"] = 0.5
    return {"index": 0, "route_id": f"crisp-bench-v1/{scenario}/{seed}", "status": "Completed" if ok else
            "Failed - Agent collided", "infractions": infr,
            "scores": {"score_route": rc, "score_penalty": pen, "score_composed": rc * pen}, "meta": meta,
            "num_infractions": 0 if ok else 1}


def make_eval(root: Path, agent: str, styles=STYLES, trajectories: bool = True) -> Path:
    """An evaluation directory in the layout of `crispdrive evaluate` (summary.json aggregates of results.json)."""
    root.mkdir(parents=True, exist_ok=True)
    records = []
    for scen in SCENARIOS:
        for seed in SEEDS:
            pts = _route_points(scen, seed) if trajectories else None
            for k, st in enumerate(styles or [None]):
                traj = None
                if pts is not None:  # each style drives the route with its own lateral offset and pace
                    n = max(5, int(len(pts) * (0.6 + 0.2 * k)))
                    idx = np.linspace(0, len(pts) - 1, n).round().astype(int)
                    traj = (pts[idx] + np.array([0.0, 1.2 * (k - 1)])).round(2).tolist()
                records.append(_record(scen, seed, st, k, traj))
    for i, r in enumerate(records):
        r["index"] = i
    n_routes = len(SCENARIOS) * len(SEEDS)
    summary = {"format": "crispdrive-leaderboard-checkpoint", "version": 1, "agent": agent, "bench": "crisp-bench",
               "bench_version": 1, "styles": list(styles or [None]), "mode": "bench2drive",
               "num_routes": n_routes * len(styles or [None]), "uses_eval_seeds_only": True}
    if styles:
        summary["styles_results"] = {
            st: aggregate([r for r in records if r["meta"]["style"] == st], n_routes=n_routes) for st in styles}
        summary.update({k: summary["styles_results"][styles[0]][k] for k in
                        ("driving_score", "success_rate", "efficiency", "comfort", "abilities")})
    else:
        summary.update(aggregate(records, n_routes=n_routes))
    (root / "summary.json").write_text(json.dumps(summary))
    (root / "results.json").write_text(json.dumps({"_checkpoint": {"records": records, "progress": [len(records)] * 2},
                                                   "crispdrive": {"format": "crispdrive-leaderboard-checkpoint"}}))
    return root


def make_experiments(root: Path) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    t3 = {"table": "table3", "title": "Ablation of the components", "paper_label": "Table 3",
          "columns": ["DS", "SR", "FID_10s"],
          "rows": [{"name": "Base WM + PPO",
                    "values": {"DS": {"mean": 30.5, "std": 2.25, "n": 3}, "SR": {"mean": 10.0, "std": 1.0, "n": 3},
                               "FID_10s": {"mean": 140.0, "std": None, "n": 1, "extractor": "tiny-inception-free"}},
                    "paper": {"DS": 65.23, "SR": 45.34, "FID_10s": 90.5}},
                   {"name": "Full Crisp-Drive",
                    "values": {"DS": {"mean": 42.75, "std": 3.5, "n": 3}, "SR": {"mean": None, "std": None, "n": 0}},
                    "paper": {"DS": 84.12, "SR": 63.21, "FID_10s": 69.4}, "extractor": "r3d-18 (random init)"}],
          "notes": ["demo scale: not the paper's budget"], "command": "crispdrive experiment table3 --scale demo",
          "scale": "demo (500 world-model steps)", "seeds": [0, 1, 2]}
    (root / "table3.json").write_text(json.dumps(t3))
    (root / "table3.md").write_text("| row | DS |\n|---|---|\n")
    (root / "manifest.json").write_text(json.dumps({"tables": ["table3"]}))  # not a table: ignored
    return root


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A 4-step debug world model on two short interactive episodes (about 4 s)."""
    from crispdrive.cli.main import main

    root = tmp_path_factory.mktemp("report_run")
    data, run = root / "ds", root / "run"
    assert main(["collect", "--scenarios", "CutIn,PedestrianCrossing", "--episodes", "2", "--out", str(data),
                 "--image-size", "32", "--max-steps", "60", "--quiet"]) == 0
    assert main(["train-world-model", "--data", str(data), "--preset", "debug", "--run", str(run), "--device", "cpu",
                 "--quiet", "--set", "steps=4"]) == 0
    return run, data


def _chromium(args: list[str], tmp: Path) -> subprocess.CompletedProcess:
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={tmp / 'chromium-profile'}", "--virtual-time-budget=5000"]
    return subprocess.run([CHROMIUM, *flags, *args], capture_output=True, text=True, timeout=60)


# ------------------------------------------------------------------------------------------------- tables


def test_table_renders_ours_beside_paper():
    t = Table("t", "T", ["DS", "SR"], [Row("a", {"DS": Cell(42.1234, 3.21, 5), "SR": None},
                                           {"DS": Cell(84.12, 1.15), "SR": Cell(63.21)}),
                                       Row("b", {"DS": Cell(0.5241, None, 2)}, None)],
              provenance=["from here"], paper_label="Table 1")
    md = table_markdown(t)
    assert "DS (ours)" in md and "DS (paper Table 1)" in md
    assert "42.12 ± 3.21 (n=5)" in md and "84.12 ± 1.15" in md and "0.524 (n=2)" in md
    assert "provenance: from here" in md
    h = table_html(t)
    assert 'class="paper"' in h and "n=5" in h and "84.12 ± 1.15" in h and "&lt;" not in md


def test_per_seed_stats_match_benchmarks_convention(tmp_path):
    ev = make_eval(tmp_path / "e", "runs/x#grpo", trajectories=False)
    recs = json.loads((ev / "results.json").read_text())["_checkpoint"]["records"]
    cons = [r for r in recs if r["meta"]["style"] == "conservative"]
    st = per_seed_stats(cons, "bench2drive")
    per_seed = [np.mean([r["scores"]["score_composed"] for r in cons if r["meta"]["seed"] == s]) for s in SEEDS]
    assert st["driving_score"]["n"] == 2
    assert st["driving_score"]["mean"] == pytest.approx(np.mean(per_seed))
    assert st["driving_score"]["std"] == pytest.approx(np.std(per_seed))  # ddof 0, as BENCHMARKS.md
    summary = json.loads((ev / "summary.json").read_text())["styles_results"]["conservative"]
    assert st["driving_score"]["mean"] == pytest.approx(summary["driving_score"])


# ------------------------------------------------------------------------------------------------- errors


def _run_cli(argv, capsys):
    rc = report_main(argv)
    return rc, capsys.readouterr().err


def test_register_adds_the_subcommand(tmp_path):
    parser = argparse.ArgumentParser(prog="crispdrive")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["report", "r1", "r2", "--eval", "a", "b", "--experiments", "x", "--out", "o"])
    assert args.runs == ["r1", "r2"] and args.eval == ["a", "b"] and args.experiments == "x" and args.out == "o"
    assert callable(args.fn) and args.horizon == 10.0


def test_bad_inputs_name_the_argument(tmp_path, capsys):
    rc, err = _run_cli(["--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and "RUN" in err and "--eval" in err and "--experiments" in err
    rc, err = _run_cli([str(tmp_path / "nope"), "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and f"RUN {tmp_path / 'nope'}" in err
    (tmp_path / "notrun").mkdir()
    rc, err = _run_cli([str(tmp_path / "notrun"), "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and "not a run directory" in err
    rc, err = _run_cli(["--eval", str(tmp_path / "notrun"), "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and f"--eval {tmp_path / 'notrun'}" in err and "summary.json" in err
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "summary.json").write_text("{not json")
    rc, err = _run_cli(["--eval", str(tmp_path / "bad"), "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and "not valid JSON" in err
    ex = make_experiments(tmp_path / "ex")
    d = json.loads((ex / "table3.json").read_text())
    d["rows"][0]["values"]["DS"]["mean"] = "high"
    (ex / "table3.json").write_text(json.dumps(d))
    rc, err = _run_cli(["--experiments", str(ex), "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and f"--experiments {ex}" in err and "rows[0].values['DS'].mean" in err
    d["rows"][0]["values"] = {"XYZ": {"mean": 1.0}}
    (ex / "table3.json").write_text(json.dumps(d))
    rc, err = _run_cli(["--experiments", str(ex), "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and "'XYZ'" in err
    (tmp_path / "empty").mkdir()
    rc, err = _run_cli(["--experiments", str(tmp_path / "empty"), "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and "no experiment tables" in err
    ev = make_eval(tmp_path / "ev", "lane-keep", styles=None, trajectories=False)
    rc, err = _run_cli(["--eval", str(ev), "--data", str(tmp_path / "nodata"), "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and "--data" in err
    (tmp_path / "afile").write_text("x")
    rc, err = _run_cli(["--eval", str(ev), "--out", str(tmp_path / "afile")], capsys)
    assert rc == 2 and "--out" in err
    rc, err = _run_cli(["--eval", str(ev), "--horizon", "-1", "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and "--horizon" in err


def test_experiment_tables_other_json_is_ignored(tmp_path):
    tables = load_experiments(make_experiments(tmp_path / "ex"))
    assert [p.name for p, _ in tables] == ["table3.json"]


# ------------------------------------------------------------------------------------------------- reports


def _images_of(html: str) -> list[str]:
    return re.findall(r'<img[^>]*\ssrc="([^"]*)"', html)


def _check_self_contained(html: str) -> None:
    assert "http://" not in html and "https://" not in html
    for attr in re.findall(r'(?:src|href)="([^"]*)"', html):
        assert attr.startswith("data:image/png;base64,") or attr.startswith("#"), attr[:60]


def test_report_from_evaluations_and_experiments(tmp_path):
    grpo = make_eval(tmp_path / "grpo", str(tmp_path / "runs" / "r1") + "#grpo")
    lane = make_eval(tmp_path / "lane", "lane-keep", styles=None, trajectories=False)
    ex = make_experiments(tmp_path / "ex")
    m = build_report(evals=[grpo, lane], experiments=ex, out=tmp_path / "out", progress=False)
    html = Path(m["html"]).read_text()
    _check_self_contained(html)
    imgs = _images_of(html)
    assert len(imgs) == m["figures"] == 2  # ability bars, style trajectories
    assert all(src.startswith("data:image/png;base64,") for src in imgs)
    # our tables beside the paper's numbers, with provenance
    for needle in ("paper Table 1 analog", "84.12 ± 1.15", "Tables 2 and 8 analog", "65.04 ± 2.23", "Table 10",
                   "r1#grpo (conservative)", "lane-keep", "std (ddof 0) of the per-seed means",
                   "Ablation of the components (paper Table 3 analog)", "30.50 ± 2.25", "65.23",
                   "extractor: r3d-18 (random init)", "FID_10s extractor: tiny-inception-free",
                   "scale: demo (500 world-model steps)", "crispdrive experiment table3 --scale demo",
                   "seeds: [0, 1, 2]", "demo scale: not the paper"):
        assert needle in html, needle
    assert "data-images-loaded" not in html.split("<script>")[0]  # set by the script at load time only
    md = Path(m["markdown"]).read_text()
    assert "84.12 ± 1.15" in md and "30.50 ± 2.25 (n=3)" in md
    pngs = re.findall(r"!\[[^\]]*\]\((images/[^)]+\.png)\)", md)
    assert len(pngs) == 2
    for rel in pngs:
        assert (tmp_path / "out" / rel).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "http" not in md
    assert not m["skipped"]
    # sources are named by run name, never by this machine's absolute paths (issue 24)
    assert str(tmp_path) not in html and str(tmp_path) not in md
    assert str(tmp_path) not in json.dumps(m["inputs"]) and m["inputs"]["evals"] == ["grpo", "lane"]
    assert "runs/r1#grpo" in html


def test_path_namer_relative_to_the_repository_or_the_inputs():
    from crispdrive.report.sources import PathNamer

    n = PathNamer(["/tmp/demo3/run", "/tmp/full_grpo", "/repo/docs/results"], root="/repo")
    assert n.text("ran `crispdrive experiment all --out /tmp/exp_demo --results /repo/docs/results`") == \
        "ran `crispdrive experiment all --out exp_demo --results docs/results`"
    assert n.text("agent /tmp/full_grpo#grpo; checkpoint of /tmp/demo3/run/world_model.") == \
        "agent full_grpo#grpo; checkpoint of demo3/run/world_model."
    # units, fractions, relative paths, URLs and closing tags are not paths
    for same in ("9 m/s and km/h, 3/4", "demo_out/run", "./x/y", "see https://a.org/b/c", "a</td>"):
        assert n.text(same) == same
    assert n.text("/elsewhere/deep/run/x") == "run/x"  # outside every root: its last two parts


def test_missing_trajectories_are_reported_not_fatal(tmp_path):
    ev = make_eval(tmp_path / "grpo", "x#grpo", trajectories=False)
    m = build_report(evals=[ev], out=tmp_path / "out", progress=False)
    assert any("meta.trajectory" in s for s in m["skipped"])
    html = Path(m["html"]).read_text()
    assert "re-run crispdrive evaluate" in html and "style diversity not available" in html


def test_style_trajectories_use_the_route_map(tmp_path, monkeypatch):
    import crispdrive.report.figures as figs

    seen = {}
    real = figs.trajectories_figure

    def spy(panels):
        seen["panels"] = panels
        return real(panels)

    monkeypatch.setattr(figs, "trajectories_figure", spy)
    ev = make_eval(tmp_path / "grpo", "x#grpo")
    build_report(evals=[ev], out=tmp_path / "out", progress=False)
    panels = seen["panels"]
    assert 1 <= len(panels) <= 2 and len({p["title"].split(" seed")[0] for p in panels}) == len(panels)
    for p in panels:
        assert [t["style"] for t in p["tracks"]] == list(STYLES)
        bev = p["bev"]
        assert bev.shape[0] == bev.shape[1] > 100
        assert len(np.unique(bev.reshape(-1, 3), axis=0)) > 2  # the road was drawn, not a blank square
        assert p["route"] is not None and len(p["route"]) > 2


def test_relevance_scene_is_replayed_exactly(tiny_run):
    from crispdrive.report.wm import relevance_scenes

    run, data = tiny_run
    scenes = relevance_scenes(run, data, max_scenes=2)
    assert scenes
    for sc in scenes:
        g = int(round(np.sqrt(sc.maps["attention"].size)))
        assert sc.maps["attention"].shape == (g, g) and sc.maps["rho"].shape == (g, g)
        assert sc.maps["attention"].sum() == pytest.approx(1.0, abs=1e-4)
        assert sc.labels_dist.shape == (g, g) and (sc.labels_dist | sc.labels_ttc).any()
        assert sc.replay_error_m < 1e-3  # the simulator re-ran the recorded episode to the same place
        assert sc.bev.shape == (256, 256, 3)
        assert sc.stats["steps"] >= 1 and 0 <= sc.stats["rho_labelled"] <= 1


@pytest.mark.skipif(CHROMIUM is None, reason=NO_CHROMIUM)
def test_full_report_renders_in_headless_chromium(tiny_run, tmp_path):
    run, data = tiny_run
    grpo = make_eval(tmp_path / "grpo", str(run) + "#grpo")
    ex = make_experiments(tmp_path / "ex")
    out = tmp_path / "out"
    m = build_report(runs=[run], evals=[grpo], experiments=ex, data=data, out=out, title="Test report",
                     progress=False)
    html_path = Path(m["html"])
    html = html_path.read_text()
    _check_self_contained(html)
    n_img = len(_images_of(html))
    # ability bars, trajectories, world-model curves, camera strip, >= 1 relevance overlay
    assert n_img == m["figures"] >= 5, m["skipped"]
    assert "imagined" in html and "Fig. S1 analog" in html and "Fig. 5 analog" in html
    assert "allows only" in html  # the 61-step episodes cannot reach 10 s: the caption says so
    dom = _chromium(["--dump-dom", html_path.as_uri()], tmp_path)
    assert dom.returncode == 0, dom.stderr[-2000:]
    body = re.search(r"<body[^>]*>", dom.stdout).group(0)
    loaded = int(re.search(r'data-images-loaded="(\d+)"', body).group(1))
    total = int(re.search(r'data-images-total="(\d+)"', body).group(1))
    assert loaded == total == n_img
    shot = tmp_path / "shot.png"
    r = _chromium([f"--screenshot={shot}", "--window-size=1200,1600", html_path.as_uri()], tmp_path)
    assert r.returncode == 0 and shot.is_file(), r.stderr[-2000:]
    import imageio.v3 as iio

    img = iio.imread(shot)
    assert img.shape[0] >= 1000 and img.shape[1] >= 1000
    assert img[..., :3].std() > 10 and len(np.unique(img[..., :3].reshape(-1, 3), axis=0)) > 50  # not blank
    md = Path(m["markdown"]).read_text()
    assert len(re.findall(r"!\[[^\]]*\]\(images/", md)) == n_img
