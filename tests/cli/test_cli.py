"""Smoke tests: every CLI stage end to end at debug scale, and clear errors on bad input."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import imageio.v3 as iio
import pytest

from crispdrive.cli.main import main
from crispdrive.data.format import scan_episodes

REPO_ROOT = Path(__file__).resolve().parents[2]


def test_scenarios_lists_all(capsys):
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    assert "HighwayMerge" in out and "StopSign" in out and "give_way" in out


def test_collect_two_workers(tmp_path, capsys):
    out = tmp_path / "ds"
    rc = main(["collect", "--scenarios", "HardBrake,CutIn", "--episodes", "2", "--workers", "2", "--out", str(out),
               "--image-size", "32", "--max-steps", "30", "--quiet"])
    assert rc == 0
    recs = scan_episodes(out)
    assert sorted(r.scenario for r in recs) == ["CutIn", "HardBrake"]
    assert all(r.length == 31 for r in recs)


# what a Ctrl-C in a terminal does to a process whose SIGINT may have been ignored by whoever started it
CTRL_C_ABLE = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
               "from crispdrive.cli.main import main; sys.exit(main(sys.argv[1:]))")


def _ctrl_c(args: list[str], ready) -> tuple[int, str, float]:
    """Run the CLI with `args` in its own process group, send SIGINT to the group (as a terminal's Ctrl-C reaches the
    workers too) once `ready()` holds; (exit code, stderr, seconds from the signal to the exit)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-c", CTRL_C_ABLE, *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while not ready() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        return proc.returncode, err, time.monotonic() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)


@pytest.mark.skipif(not hasattr(os, "killpg"), reason="sends SIGINT to a process group")
def test_ctrl_c_on_a_two_worker_collect_stops_promptly_and_keeps_the_finished(tmp_path):
    out = tmp_path / "ds"
    args = ["collect", "--scenarios", "HardBrake,CutIn", "--episodes", "8", "--workers", "2", "--out", str(out),
            "--image-size", "32", "--max-steps", "20", "--quiet"]
    returncode, err, took = _ctrl_c(args, lambda: any(out.glob("ep-*.zip")))
    assert returncode == 130, err
    n = len(scan_episodes(out))
    assert 1 <= n < 8 and took < 10, (n, took)  # the queue was cancelled, not run to its end
    assert f"crispdrive collect: interrupted; {n} new episode{'s' if n > 1 else ''} written into {out}, " \
           f"{8 - n} not collected" in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert not list(out.glob(".tmp-*"))
    assert main(args) == 0  # the rerun collects the rest
    assert len(scan_episodes(out)) == 8


def _newest_step(ckpt: Path) -> int:
    try:
        return int(json.loads((ckpt / "latest.json").read_text())["step"])
    except (OSError, ValueError, KeyError):
        return 0


def _ctrl_c_on_training(run: Path, capsys) -> None:
    """Ctrl-C on train-policy (a copy of `run`) and on a 2-worker finetune of `run` (trained to PPO update 3 and GRPO
    update 1): exit
    130 within 10 s with one line naming the update reached and the newest checkpoint kept; no worker left; the rerun
    resumes from that checkpoint and ends where it should."""
    if not hasattr(os, "killpg"):
        return
    for cmd, stage, what, extra, done in (
            ("train-policy", "policy", "PPO", ["--device", "cpu", "--set", "updates=60"], "PPO in imagination to update 60"),
            ("finetune", "grpo", "GRPO", ["--workers", "2", "--set", "grpo_max_steps=8", "--set", "grpo_updates=10"],
             "GRPO to update 10")):
        if cmd == "train-policy":  # on a copy: a longer PPO would no longer be the policy run's GRPO started from
            shutil.copytree(run, run.parent / "ctrl_c_ppo", symlinks=True)
        target = run.parent / "ctrl_c_ppo" if cmd == "train-policy" else run
        ckpt = target / stage / "ckpt"
        before = _newest_step(ckpt)
        args = [cmd, "--run", str(target), "--preset", "debug", "--quiet", *extra]
        returncode, err, took = _ctrl_c(args, lambda: _newest_step(ckpt) >= before + 2)
        assert returncode == 130 and took < 10, (cmd, returncode, took, err)
        kept = _newest_step(ckpt)
        assert kept >= before + 2, (cmd, kept)
        assert len(err.strip().splitlines()) == 1, err
        assert f"crispdrive {cmd}: interrupted; {what} stopped after update " in err, err
        assert f"its newest checkpoint (update {kept}) is kept in {ckpt}; a rerun with the same settings resumes" in err
        assert not list((target / stage).rglob(".tmp-*"))
        assert main(args) == 0  # the rerun resumes at `kept` and trains to the end
        assert f"trained by {done}" in capsys.readouterr().out if cmd == "train-policy" else \
            f"fine-tuned by {done}" in capsys.readouterr().out


def test_snapshot_writes_png(tmp_path):
    path = tmp_path / "snap.png"
    assert main(["snapshot", "--scenario", "PedestrianCrossing", "--step", "5", "--out", str(path),
                 "--image-size", "32"]) == 0
    img = iio.imread(path)
    assert img.ndim == 3 and img.shape[2] == 3 and img.shape[1] > img.shape[0]


def test_bad_input_names_the_value(tmp_path, capsys):
    assert main(["collect", "--scenarios", "Bogus", "--episodes", "1", "--out", str(tmp_path / "x")]) == 2
    assert "unknown scenario 'Bogus'" in capsys.readouterr().err
    assert main(["collect", "--episodes", "1", "--out", str(tmp_path / "y"), "--image-size", "33"]) == 2
    assert "image_width=33" in capsys.readouterr().err
    assert main(["snapshot", "--scenario", "HardBrake", "--out", str(tmp_path / "z.png"), "--cameras", "9"]) == 2
    assert "9" in capsys.readouterr().err


def test_a_duplicate_episode_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    out = tmp_path / "ds"
    args = ["collect", "--scenarios", "CutIn", "--episodes", "1", "--out", str(out), "--image-size", "32",
            "--max-steps", "5", "--quiet"]
    assert main(args) == 0
    monkeypatch.setattr("crispdrive.data.collect._on_disk", lambda out: set())  # as if another writer raced this one
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"crispdrive collect: error: {out} already holds episode CutIn seed 0 (ep-CutIn-00000000-")
    assert len(err.strip().splitlines()) == 1 and len(scan_episodes(out)) == 1


def test_non_positive_counts_are_refused_naming_the_flag(tmp_path, capsys):
    for cmd, flag in (("demo", "--episodes"), ("demo", "--max-steps"), ("demo", "--workers"),
                      ("collect", "--episodes"), ("collect", "--max-steps"), ("collect", "--workers"),
                      ("evaluate", "--max-steps"), ("evaluate", "--workers"), ("finetune", "--workers")):
        args = {"demo": ["demo", "--out", str(tmp_path / "demo")],
                "collect": ["collect", "--episodes", "1", "--out", str(tmp_path / "c")],
                "evaluate": ["evaluate", "--agent", "expert", "--out", str(tmp_path / "e")],
                "finetune": ["finetune", "--run", str(tmp_path / "r")]}[cmd]
        assert main(args + [flag, "0"]) == 2, (cmd, flag)
        err = capsys.readouterr().err
        assert err == f"crispdrive {cmd}: error: {flag} 0: must be at least 1\n", err
    assert main(["snapshot", "--scenario", "HardBrake", "--out", str(tmp_path / "s.png"), "--step", "-1"]) == 2
    assert "--step -1: must be at least 0" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # refused before anything was made


def test_demo_runs_the_whole_pipeline_at_debug_scale(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--preset", "debug", "--episodes", "2", "--max-steps", "30",
                 "--eval-scenarios", "HardBrake", "--workers", "1", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "crisp-drive/grpo (aggressive)" in text and "lane-keep" in text and "demo done in" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["eval"]["routes"] == 1 and len(summary["eval"]["results"]) == 6
    assert "post/lead" in summary["world_model"]["last"]  # the debug preset trains the lead readout on real data
    pair = summary["eval"]["clearance_collision_free"]  # None only when the route ended in a collision
    assert pair is None or (pair["routes"] == 1 and "collided on" in (out / "summary.md").read_text())
    for stage in ("world_model", "policy", "grpo"):
        assert (out / "run" / stage / "ckpt" / "latest.json").exists()
    # the learned agent drives a collection (the expert labels); the cameras default to its world model's resolution
    from crispdrive.data.format import read_episode, scan_episodes
    from crispdrive.world_model.checkpoint import run_image_size

    agent = f"{out / 'run'}#ppo"
    assert main(["collect", "--episodes", "1", "--scenarios", "CutIn", "--out", str(tmp_path / "onpolicy"),
                 "--agent", agent, "--max-steps", "12", "--quiet"]) == 0
    (rec,) = scan_episodes(tmp_path / "onpolicy")
    ep = read_episode(rec.path)
    assert rec.meta["driver"] == agent and ep.steps["images"].shape[2] == run_image_size(out / "run")


def test_console_script_runs():
    r = subprocess.run([sys.executable, "-m", "crispdrive.cli.main", "scenarios"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0 and "CutIn" in r.stdout


def test_train_world_model_debug_end_to_end(tmp_path, capsys):
    data = tmp_path / "ds"
    assert main(["collect", "--scenarios", "HardBrake,CutIn", "--episodes", "2", "--out", str(data),
                 "--image-size", "32", "--max-steps", "40", "--quiet"]) == 0
    run = tmp_path / "run"
    args = ["train-world-model", "--data", str(data), "--preset", "debug", "--run", str(run), "--device", "cpu",
            "--quiet", "--set", "steps=6"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "trained to step 6" in out
    wm = run / "world_model"
    assert (wm / "ckpt" / "latest.json").exists() and (wm / "vae" / "vae.safetensors").exists()
    assert any((wm / "latents").glob("ep-*.zip"))
    strip = iio.imread(wm / "images" / "rollout.png")
    assert strip.ndim == 3 and strip.shape[0] > 4 * 32
    # A rerun resumes: nothing new to do for the dynamics.
    assert main(args) == 0
    assert "trained to step 6" in capsys.readouterr().out
    # Stage 2 on the same run: PPO in imagination, GRPO in closed loop, then the learned agent on the bench.
    assert main(["train-policy", "--run", str(run), "--preset", "debug", "--device", "cpu", "--quiet"]) == 0
    assert "trained by PPO in imagination to update 3" in capsys.readouterr().out
    assert main(["finetune", "--run", str(run), "--preset", "debug", "--quiet", "--set", "grpo_max_steps=8"]) == 0
    assert "fine-tuned by GRPO to update 1" in capsys.readouterr().out
    _ctrl_c_on_training(run, capsys)
    ev = tmp_path / "ev"
    assert main(["evaluate", "--agent", str(run), "--out", str(ev), "--seeds", "1000000", "--style", "conservative,0.8",
                 "--max-steps", "5", "--image-size", "32", "--quiet"]) == 0
    summary = json.loads((ev / "summary.json").read_text())
    assert set(summary["styles_results"]) == {"conservative", "s=0.8"} and summary["num_routes"] == 30
    assert main(["evaluate", "--agent", str(run), "--out", str(tmp_path / "ev2"), "--style", "1.5", "--quiet"]) == 2
    assert "1.5" in capsys.readouterr().err
    assert main(["train-policy", "--run", str(tmp_path / "empty"), "--quiet"]) == 2
    assert "no trained world model" in capsys.readouterr().err
    assert main(["train-world-model", "--data", str(tmp_path / "nope"), "--run", str(run)]) == 2
    assert "no such dataset directory" in capsys.readouterr().err
    assert main(["train-world-model", "--data", str(data), "--run", str(run), "--preset", "huge"]) == 2
    assert "unknown preset 'huge'" in capsys.readouterr().err


@pytest.mark.skipif(not hasattr(os, "killpg"), reason="sends SIGINT to a process group")
def test_ctrl_c_on_a_two_worker_evaluate_stops_promptly_keeps_the_scored_routes_and_a_rerun_scores_the_rest(tmp_path):
    out = tmp_path / "ev"
    args = ["evaluate", "--agent", "lane-keep", "--seeds", "1000000", "--max-steps", "30", "--out", str(out),
            "--workers", "2", "--quiet"]

    def scored() -> int:
        try:
            return len(json.loads((out / "results.json").read_text())["_checkpoint"]["records"])
        except (OSError, ValueError, KeyError):
            return 0

    returncode, err, took = _ctrl_c(args, lambda: scored() >= 1)
    assert returncode == 130, err
    n = scored()
    assert 1 <= n < 15 and took < 10, (n, took)  # the queue was cancelled, the scored routes kept on disk
    assert "crispdrive evaluate: interrupted; " in err and "of 15 kept" in err and len(err.strip().splitlines()) == 1
    assert main(args) == 0  # the rerun scores the rest, each route once
    records = json.loads((out / "results.json").read_text())["_checkpoint"]["records"]
    assert len(records) == 15 and len({r["route_id"] for r in records}) == 15
