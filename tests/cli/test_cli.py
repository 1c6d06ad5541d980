"""Smoke tests: every CLI stage end to end at debug scale, and clear errors on bad input."""

from __future__ import annotations

import subprocess
import sys

import imageio.v3 as iio

from crispdrive.cli.main import main
from crispdrive.data.format import scan_episodes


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
    assert main(["train-world-model", "--data", str(tmp_path / "nope"), "--run", str(run)]) == 2
    assert "no such dataset directory" in capsys.readouterr().err
    assert main(["train-world-model", "--data", str(data), "--run", str(run), "--preset", "huge"]) == 2
    assert "unknown preset 'huge'" in capsys.readouterr().err
