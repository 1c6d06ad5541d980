"""Fault injection: `kill -9` at a seeded random point of train-world-model, train-policy and evaluate, then a rerun.
Nothing finished is lost, nothing is duplicated, no file is left corrupt, and the final result is the one an
uninterrupted run gives — bit for bit for training (exact resume), route for route for evaluation. The kill lands
at a fraction, drawn from a seeded generator, of the time the uninterrupted run took on this machine.
(`collect` under kill -9: tests/data/test_recorder_collect.py; Ctrl-C: tests/cli/test_cli.py.)"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[2]
SEED = 20261217
pytestmark = pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="sends SIGKILL")


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]))


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "crispdrive.cli.main", *args]


def _run(args: list[str], timeout: float = 600) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(args, env=_env(), capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr[-2000:]
    return time.perf_counter() - t0


def _killed_then_rerun(args: list[str], t_full: float, k: int) -> float:
    """Start `args`, SIGKILL it after a seeded fraction of `t_full`, then rerun it to the end; the kill's delay."""
    delay = float(np.random.default_rng([SEED, k]).uniform(0.15, 0.85)) * t_full
    proc = subprocess.Popen(args, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        proc.wait(timeout=delay)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # the command and any worker it started
        proc.wait(timeout=30)
    _run(args)
    return delay


def _state(path: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(path))


def _newest_weights(ckpt: Path) -> Path:
    stem = json.loads((ckpt / "latest.json").read_text())["stem"]
    return ckpt / f"{stem}.safetensors"


def _equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("kill") / "data"
    _run(_cli("collect", "--scenarios", "HardBrake,CutIn", "--episodes", "2", "--out", str(out), "--image-size", "32",
              "--max-steps", "40", "--expert-styles", "uniform", "--quiet"))
    return out


@pytest.fixture(scope="module")
def wm_runs(data, tmp_path_factory):
    """(uninterrupted run, killed-and-rerun run) of train-world-model at debug scale."""
    root = tmp_path_factory.mktemp("kill_wm")
    args = lambda run: _cli("train-world-model", "--data", str(data), "--preset", "debug", "--run", str(run),  # noqa: E731
                            "--device", "cpu", "--quiet", "--set", "steps=12")
    t_full = _run(args(root / "a"))
    _killed_then_rerun(args(root / "b"), t_full, 0)
    return root / "a", root / "b"


def test_train_world_model_killed_and_rerun_ends_where_an_uninterrupted_run_does(wm_runs):
    a, b = (r / "world_model" for r in wm_runs)
    assert _equal(_state(a / "vae" / "vae.safetensors"), _state(b / "vae" / "vae.safetensors"))
    wa, wb = _newest_weights(a / "ckpt"), _newest_weights(b / "ckpt")
    assert wa.name == wb.name and _equal(_state(wa), _state(wb))
    assert not list(b.rglob(".tmp-*")) and not list(b.rglob("*.tmp*"))  # no temporary left behind
    from crispdrive.world_model.checkpoint import load_world_model

    load_world_model(b)  # every file's digest checks


def test_train_policy_killed_and_rerun_ends_where_an_uninterrupted_run_does(wm_runs, tmp_path):
    runs = []
    for name in ("a", "b"):
        run = tmp_path / name
        run.mkdir()
        shutil.copytree(wm_runs[0] / "world_model", run / "world_model")
        runs.append(run)
    args = lambda run: _cli("train-policy", "--run", str(run), "--preset", "debug", "--device", "cpu",  # noqa: E731
                            "--quiet", "--set", "updates=6")
    t_full = _run(args(runs[0]))
    _killed_then_rerun(args(runs[1]), t_full, 1)
    wa, wb = (_newest_weights(r / "policy" / "ckpt") for r in runs)
    assert wa.name == wb.name and _equal(_state(wa), _state(wb))
    assert not list(runs[1].rglob(".tmp-*"))


def _routes(out: Path) -> list[dict]:
    with open(out / "routes.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return sorted(({k: v for k, v in r.items() if "time" not in k and "wall" not in k} for r in rows),
                  key=lambda r: r.get("route_id", ""))


def test_evaluate_killed_and_rerun_scores_every_route_once_as_an_uninterrupted_run(tmp_path):
    args = lambda out: _cli("evaluate", "--agent", "lane-keep", "--seeds", "1000000", "--max-steps", "30",  # noqa: E731
                            "--out", str(out), "--workers", "2", "--quiet")
    t_full = _run(args(tmp_path / "a"))
    _killed_then_rerun(args(tmp_path / "b"), t_full, 2)
    a, b = _routes(tmp_path / "a"), _routes(tmp_path / "b")
    assert len(b) == len(a) == 15 and len({r["route_id"] for r in b}) == 15  # every route once
    assert a == b
    sa, sb = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("a", "b"))
    assert sa["driving_score"] == sb["driving_score"] and sa["num_routes"] == sb["num_routes"]
