"""`crispdrive train-world-model` under torchrun: 2 CPU ranks end to end, and the errors before joining a group."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from crispdrive.cli.main import main
from crispdrive.data.format import Episode, write_episode
from crispdrive.core.reward import RAW_NAMES

from ..world_model.synthetic import road_records

N_CAM = 6


def write_dataset(root: Path, episodes: int = 3, T: int = 30) -> Path:
    """Raw 32x32 camera episodes with everything the debug preset's stage reads."""
    rng = np.random.default_rng(0)
    rig = rng.normal(size=(N_CAM, 3, 4)).astype(np.float32)
    for e in range(episodes):
        steps = {"images": rng.integers(0, 255, (T, N_CAM, 32, 32, 3), dtype=np.uint8),
                 "action": rng.uniform(-1, 1, (T, 2)).astype(np.float32), "reward": np.zeros(T, np.float32),
                 "is_first": np.arange(T) == 0, "is_last": np.arange(T) == T - 1, "is_terminal": np.zeros(T, bool),
                 "rel_grid_dist": (rng.random((T, 8, 8)) < 0.2).astype(np.uint8),
                 "rel_grid_ttc": (rng.random((T, 8, 8)) < 0.1).astype(np.uint8),
                 "speed": rng.uniform(0, 12, T).astype(np.float32), "command": rng.integers(0, 6, T),
                 "target_point": rng.normal(0, 10, (T, 2)).astype(np.float32), **road_records(rng, T)}
        steps["prev_action"] = np.concatenate([np.zeros((1, 2), np.float32), steps["action"][:-1]])
        for k in RAW_NAMES:
            steps[f"rt_{k}"] = rng.random(T).astype(np.float32)
        write_episode(root, Episode(steps=steps, static={"extrinsics": rig},
                                    meta={"scenario": "Synthetic", "seed": e}))
    return root


def test_train_world_model_under_torchrun_two_cpu_ranks(tmp_path):
    data, run = write_dataset(tmp_path / "ds"), tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m",
           "crispdrive.cli.main", "train-world-model", "--data", str(data), "--run-dir", str(run), "--preset", "debug",
           "--device", "cpu", "--quiet", "--set", "steps=4", "--set", "vae_steps=2"]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.count("trained to step 4") == 1 and "x 2 ranks" in r.stdout  # rank 0 alone reports
    wm = run / "world_model"
    assert json.loads((wm / "metrics.json").read_text())["world_size"] == 2
    assert json.loads((wm / "ckpt" / "latest.json").read_text())["step"] == 4
    assert (wm / "images" / "rollout.png").exists() and len(list((wm / "tb").iterdir())) == 1
    # the next stage under torchrun too: PPO with each rank imagining half of the batch
    cmd = cmd[:cmd.index("train-world-model")] + ["train-policy", "--run-dir", str(run), "--preset", "debug",
                                                  "--device", "cpu", "--quiet", "--set", "updates=2"]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.count("to update 2") == 1 and "x 2 ranks" in r.stdout
    policy = run / "policy"
    assert json.loads((policy / "metrics.json").read_text())["world_size"] == 2
    assert json.loads((policy / "ckpt" / "latest.json").read_text())["step"] == 2


def test_torchrun_errors_name_the_setting(tmp_path, monkeypatch, capsys):
    data = write_dataset(tmp_path / "ds", episodes=1, T=10)
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("LOCAL_RANK", "0")
    monkeypatch.setenv("WORLD_SIZE", "3")
    args = ["train-world-model", "--data", str(data), "--run", str(tmp_path / "r"), "--preset", "debug", "--quiet"]
    assert main(args) == 2  # the debug preset's global batch of 4 does not split over 3 ranks
    assert "batch_size=4" in (err := capsys.readouterr().err) and "3 torchrun processes" in err
    assert main(["train-policy", "--run", str(tmp_path / "r"), "--preset", "debug", "--quiet"]) == 2
    assert "batch=32" in (err := capsys.readouterr().err) and "3 torchrun processes" in err
    monkeypatch.setenv("RANK", "one")
    assert main(args) == 2
    assert "RANK='one'" in capsys.readouterr().err
