"""Fault injection: `kill -9` at a seeded random point of collect, train-world-model, train-policy, finetune and evaluate,
then a rerun. Nothing finished is lost, nothing is duplicated, no file is left corrupt, and the final result is the one an
uninterrupted run gives — bit for bit for training (exact resume) and for the collected episodes, route for route for
evaluation. The kill lands at a fraction, drawn from a seeded generator, of the time the uninterrupted run took on this
machine. A second kind of trial kills one worker process of collect, evaluate and finetune (`--workers 2`) mid-run and
lets the command go on: a new worker runs the lost jobs again, the command says so and ends as the uninterrupted run.
(The workers dying with a killed collect: tests/data/test_recorder_collect.py; Ctrl-C: tests/cli/test_cli.py.)"""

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
# kill points per command: 1 in `make test`; a campaign sets more (docs/reliability.md "Fault trials")
TRIALS = int(os.environ.get("CRISPDRIVE_KILL_TRIALS", "1"))
# where a kill lands, as a fraction of the uninterrupted run's time: from the start-up to the last checkpoint
KILL_WINDOW = (0.1, 0.9)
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


def _killed_then_rerun(args: list[str], t_full: float, k: int, reset) -> bool:
    """Start `args`, SIGKILL it after a seeded fraction of `t_full`, then rerun it to the end. A run that finished
    before its kill (a faster start than the uninterrupted run's) is no trial: `reset()` restores its output as it was
    before the command and the kill is tried again at half the delay, up to 4 times. Returns True (the kill landed);
    AssertionError when it never did."""
    delay = float(np.random.default_rng([SEED, k]).uniform(*KILL_WINDOW)) * t_full
    killed = False
    for _ in range(4):
        proc = subprocess.Popen(args, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)
        try:
            proc.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # the command and any worker it started
            proc.wait(timeout=30)
            killed = True
            break
        reset()
        delay /= 2
    assert killed, f"{args[3]}: the run finished before every kill (last delay {delay:.2f} s): no trial"
    _run(args)
    if os.environ.get("CRISPDRIVE_KILL_LOG"):  # the campaign's record (docs/reliability.md "Fault trials")
        with open(os.environ["CRISPDRIVE_KILL_LOG"], "a") as f:
            f.write(json.dumps({"command": args[3], "trial": k, "delay_s": round(delay, 2),
                                "of_s": round(t_full, 2), "window": list(KILL_WINDOW), "killed": killed}) + "\n")
    return killed


def _workers_of(pid: int) -> list[int]:
    """The spawned worker processes (multiprocessing's spawn_main; not its resource tracker) whose parent is `pid`."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmdline = (stat.parent / "cmdline").read_bytes()
        except OSError:
            continue  # gone meanwhile
        if int(fields[1]) == pid and b"spawn_main" in cmdline:
            out.append(int(stat.parent.name))
    return sorted(out)


def _worker_killed(args: list[str], t_full: float, k: int, reset, tmp: Path) -> str:
    """Start `args`, SIGKILL one of its worker processes (a seeded choice) after a seeded fraction of `t_full`, and let
    the command go on: it must end with exit 0 and say that a worker was replaced. A kill that lost no job (the work
    was done, or no worker was up yet) is no trial: `reset()`, and again at another point, up to 4 times. Returns the
    command's stderr."""
    rng = np.random.default_rng([SEED, k])
    delay = float(rng.uniform(0.3, 0.6)) * t_full
    for attempt in range(4):
        err = tmp / f"stderr-{k}-{attempt}.txt"
        with open(err, "w") as f:
            proc = subprocess.Popen(args, env=_env(), stdout=subprocess.DEVNULL, stderr=f, start_new_session=True)
        workers = None  # None: the command ended before the kill; []: no worker up yet
        try:
            try:
                proc.wait(timeout=delay)
            except subprocess.TimeoutExpired:
                workers = _workers_of(proc.pid)
                if workers:
                    os.kill(workers[int(rng.integers(len(workers)))], signal.SIGKILL)
            rc = proc.wait(timeout=600)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
        text = err.read_text()
        assert rc == 0, text[-2000:]
        if "worker died" in text:
            if os.environ.get("CRISPDRIVE_KILL_LOG"):
                with open(os.environ["CRISPDRIVE_KILL_LOG"], "a") as f:
                    f.write(json.dumps({"command": args[3], "worker_trial": k, "delay_s": round(delay, 2),
                                        "of_s": round(t_full, 2), "replaced": True}) + "\n")
            return text
        reset()
        delay *= 1.5 if workers == [] else 0.6  # too early / too late
    raise AssertionError(f"{args[3]}: no worker kill lost a job in 4 tries (last delay {delay:.2f} s): no trial")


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


def _episodes(root: Path) -> dict[tuple, dict[str, np.ndarray]]:
    """Every episode of a collection by identity (scenario, seed, style): its step arrays."""
    from crispdrive.data.format import episode_identity, read_episode, scan_episodes

    out = {}
    for rec in scan_episodes(root):
        ep = read_episode(rec.path)
        out[episode_identity(rec.meta)] = {k: np.asarray(v) for k, v in ep.steps.items()}
    return out


def test_collect_killed_and_rerun_holds_the_episodes_an_uninterrupted_collect_does(tmp_path):
    args = lambda out: _cli("collect", "--scenarios", "HardBrake,CutIn,StopSign", "--episodes", "6",  # noqa: E731
                            "--workers", "2", "--out", str(out), "--image-size", "32", "--max-steps", "30",
                            "--expert-styles", "uniform", "--quiet")
    t_full = _run(args(tmp_path / "a"))
    a = _episodes(tmp_path / "a")
    assert len(a) == 6
    for k in range(TRIALS):
        b_dir = tmp_path / f"b{k}"
        _killed_then_rerun(args(b_dir), t_full, 500 + k, lambda: shutil.rmtree(b_dir, ignore_errors=True))
        b = _episodes(b_dir)
        assert b.keys() == a.keys() and len(list(b_dir.glob("ep-*.zip"))) == 6, f"trial {k}"  # each once
        for ident in a:
            assert a[ident].keys() == b[ident].keys()
            assert all(np.array_equal(a[ident][key], b[ident][key]) for key in a[ident]), f"trial {k}: {ident}"
        assert not list(b_dir.glob(".tmp-*"))


def _wm_args(data: Path, run: Path) -> list[str]:
    return _cli("train-world-model", "--data", str(data), "--preset", "debug", "--run", str(run), "--device", "cpu",
                "--quiet", "--set", "steps=12")


@pytest.fixture(scope="module")
def wm_run(data, tmp_path_factory):
    """An uninterrupted train-world-model run at debug scale, and how long it took."""
    run = tmp_path_factory.mktemp("kill_wm") / "a"
    return run, _run(_wm_args(data, run))


def test_train_world_model_killed_and_rerun_ends_where_an_uninterrupted_run_does(data, wm_run, tmp_path):
    from crispdrive.world_model.checkpoint import load_world_model

    a = wm_run[0] / "world_model"
    for k in range(TRIALS):
        run = tmp_path / f"b{k}"
        _killed_then_rerun(_wm_args(data, run), wm_run[1], 100 + k, lambda: shutil.rmtree(run, ignore_errors=True))
        b = run / "world_model"
        assert _equal(_state(a / "vae" / "vae.safetensors"), _state(b / "vae" / "vae.safetensors"))
        wa, wb = _newest_weights(a / "ckpt"), _newest_weights(b / "ckpt")
        assert wa.name == wb.name and _equal(_state(wa), _state(wb)), f"trial {k}"
        assert not list(b.rglob(".tmp-*")) and not list(b.rglob("*.tmp*"))  # no temporary left behind
        load_world_model(b)  # every file's digest checks


def test_train_policy_and_finetune_killed_and_rerun_end_where_uninterrupted_runs_do(wm_run, tmp_path):
    def run_dir(name: str, stages=("world_model",), src: Path | None = None) -> Path:
        run = tmp_path / name
        shutil.rmtree(run, ignore_errors=True)  # a reset: the copied stages only
        run.mkdir()
        for stage in stages:
            shutil.copytree((src or wm_run[0]) / stage, run / stage)
        return run

    args = lambda run: _cli("train-policy", "--run", str(run), "--preset", "debug", "--device", "cpu",  # noqa: E731
                            "--quiet", "--set", "updates=6")
    a = run_dir("a")
    t_full = _run(args(a))
    for k in range(TRIALS):
        b = run_dir(f"b{k}")
        _killed_then_rerun(args(b), t_full, 200 + k, lambda: run_dir(f"b{k}"))
        wa, wb = (_newest_weights(r / "policy" / "ckpt") for r in (a, b))
        assert wa.name == wb.name and _equal(_state(wa), _state(wb)), f"trial {k}"
        assert not list(b.rglob(".tmp-*"))
    # GRPO from that policy: closed-loop rollouts in a worker, two updates
    grpo = lambda run: _cli("finetune", "--run", str(run), "--preset", "debug", "--quiet",  # noqa: E731
                            "--set", "grpo_updates=2")
    g = run_dir("ga", ("world_model", "policy"), a)
    t_full = _run(grpo(g))
    for k in range(TRIALS):
        h = run_dir(f"gb{k}", ("world_model", "policy"), a)
        _killed_then_rerun(grpo(h), t_full, 400 + k, lambda: run_dir(f"gb{k}", ("world_model", "policy"), a))
        wa, wb = (_newest_weights(r / "grpo" / "ckpt") for r in (g, h))
        assert wa.name == wb.name and _equal(_state(wa), _state(wb)), f"GRPO trial {k}"
        assert not list(h.rglob(".tmp-*"))


def _routes(out: Path) -> list[dict]:
    with open(out / "routes.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return sorted(({k: v for k, v in r.items() if "time" not in k and "wall" not in k} for r in rows),
                  key=lambda r: r.get("route_id", ""))


def test_evaluate_killed_and_rerun_scores_every_route_once_as_an_uninterrupted_run(tmp_path):
    args = lambda out: _cli("evaluate", "--agent", "lane-keep", "--seeds", "1000000", "--max-steps", "30",  # noqa: E731
                            "--out", str(out), "--workers", "2", "--quiet")
    t_full = _run(args(tmp_path / "a"))
    a = _routes(tmp_path / "a")
    sa = json.loads((tmp_path / "a" / "summary.json").read_text())
    for k in range(TRIALS):
        _killed_then_rerun(args(tmp_path / f"b{k}"), t_full, 300 + k,
                           lambda: shutil.rmtree(tmp_path / f"b{k}", ignore_errors=True))
        b = _routes(tmp_path / f"b{k}")
        assert len(b) == len(a) == 15 and len({r["route_id"] for r in b}) == 15  # every route once
        assert a == b, f"trial {k}"
        sb = json.loads((tmp_path / f"b{k}" / "summary.json").read_text())
        assert sa["driving_score"] == sb["driving_score"] and sa["num_routes"] == sb["num_routes"]


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="finds the worker processes in /proc")
def test_a_worker_killed_mid_run_is_replaced_and_each_command_ends_as_an_uninterrupted_run(wm_run, tmp_path):
    """One worker process of collect, evaluate and finetune (2 workers each) killed mid-run: the command goes on, says
    a worker was replaced, and its result is the uninterrupted run's — the same episodes (none twice, no temporary
    left: a job whose episode was written before its worker died is not written again), the same route scores, the
    same GRPO weights."""
    collect = lambda out: _cli("collect", "--scenarios", "HardBrake,CutIn,StopSign", "--episodes", "6",  # noqa: E731
                               "--workers", "2", "--out", str(out), "--image-size", "32", "--max-steps", "30",
                               "--expert-styles", "uniform", "--quiet")
    t_full = _run(collect(tmp_path / "ca"))
    err = _worker_killed(collect(tmp_path / "cb"), t_full, 600, lambda: shutil.rmtree(tmp_path / "cb"), tmp_path)
    assert "crispdrive collect: warning: one collection worker died (local backend, crash 1 of this run)" in err
    assert err.count("Traceback") == 0 and "backends.py" not in err  # one line, not Python's file and source line
    a, b = _episodes(tmp_path / "ca"), _episodes(tmp_path / "cb")
    assert a.keys() == b.keys() and len(list((tmp_path / "cb").glob("ep-*.zip"))) == 6
    assert all(np.array_equal(a[i][key], b[i][key]) for i in a for key in a[i])
    assert not list((tmp_path / "cb").glob(".tmp-*"))

    evaluate = lambda out: _cli("evaluate", "--agent", "lane-keep", "--seeds", "1000000",  # noqa: E731
                                "--max-steps", "30", "--out", str(out), "--workers", "2", "--quiet")
    t_full = _run(evaluate(tmp_path / "ea"))
    err = _worker_killed(evaluate(tmp_path / "eb"), t_full, 601, lambda: shutil.rmtree(tmp_path / "eb"), tmp_path)
    assert "crispdrive evaluate: warning: one evaluation worker died" in err
    assert _routes(tmp_path / "ea") == _routes(tmp_path / "eb")  # every route once, the same scores

    def grpo_run(name: str) -> Path:
        """A run of the world model and a 2-update PPO policy, as before finetune (a reset of the trial's run)."""
        run = tmp_path / name
        shutil.rmtree(run, ignore_errors=True)
        shutil.copytree(wm_run[0] / "world_model", run / "world_model")
        if name == "ga":
            _run(_cli("train-policy", "--run", str(run), "--preset", "debug", "--device", "cpu", "--quiet",
                      "--set", "updates=2"))
        else:
            shutil.copytree(tmp_path / "ga" / "policy", run / "policy")
        return run

    finetune = lambda run: _cli("finetune", "--run", str(run), "--preset", "debug", "--quiet",  # noqa: E731
                                "--set", "grpo_updates=2", "--set", "workers=2")
    g = grpo_run("ga")
    t_full = _run(finetune(g))
    h = grpo_run("gb")
    err = _worker_killed(finetune(h), t_full, 602, lambda: grpo_run("gb"), tmp_path)
    assert "crispdrive finetune: warning: one rollout worker died" in err
    wa, wb = (_newest_weights(r / "grpo" / "ckpt") for r in (g, h))
    assert wa.name == wb.name and _equal(_state(wa), _state(wb))
