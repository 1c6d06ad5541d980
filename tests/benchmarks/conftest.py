"""Tiny inputs for the smoke tests of benchmarks/*.py, built once per test run: the xdist workers of `pytest -n 2`
share them through a file lock (each is built by whichever worker asks first, then read by both)."""

from __future__ import annotations

import importlib.util
import os
import shutil
from pathlib import Path
from types import ModuleType

import pytest
import torch
from filelock import FileLock

from crispdrive.cli.main import main as cli

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"
# The training episodes: ParkedObstacle seed 1 ends in a collision (inattention bursts at every chance), so the world
# model's latent cache holds a collision ending (terminal_heads.py); HardBrake seed 1 runs its 120 steps.
SCENARIOS, SEED, STEPS = "ParkedObstacle,HardBrake", 1, 120


def load_script(name: str) -> ModuleType:
    """benchmarks/<name>.py as a module (the directory is no package)."""
    spec = importlib.util.spec_from_file_location(f"benchmarks_{name}", BENCHMARKS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(autouse=True)
def _keep_torch_threads():
    """Some scripts pin torch to one thread for their measurement; the next test gets the worker's setting back."""
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def shared_root(tmp_path_factory) -> Path:
    base = tmp_path_factory.getbasetemp()
    # under xdist every worker has its own basetemp (popen-gwN) below the run's one
    return (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "benchmarks_shared"


def _once(root: Path, name: str, build) -> Path:
    """root/name, made by build(path) by the first process that asks (a half-built one, of a crashed worker, is
    rebuilt)."""
    root.mkdir(parents=True, exist_ok=True)
    out, done = root / name, root / f"{name}.done"
    with FileLock(str(root / f"{name}.lock")):
        if not done.exists():
            shutil.rmtree(out, ignore_errors=True)
            build(out)
            done.touch()
    return out


def _train_run(root: Path) -> None:
    data, run = root / "ds", root / "run"
    assert cli(["collect", "--scenarios", SCENARIOS, "--episodes", "2", "--seed-start", str(SEED),
                "--out", str(data), "--image-size", "32", "--max-steps", str(STEPS), "--inattention", "1",
                "--expert-styles", "uniform", "--quiet"]) == 0
    assert cli(["train-world-model", "--data", str(data), "--preset", "debug", "--run", str(run), "--device", "cpu",
                "--quiet", "--set", "steps=4"]) == 0


@pytest.fixture(scope="session")
def wm_root(shared_root) -> Path:
    """ds/ (2 expert episodes, 32x32 cameras) and run/world_model (debug preset, 4 steps, with its latent cache)."""
    return _once(shared_root, "wm", _train_run)


@pytest.fixture(scope="session")
def wm_run(wm_root) -> Path:
    return wm_root / "run"


@pytest.fixture(scope="session")
def policy_run(shared_root, wm_root) -> Path:
    """A copy of wm_run with a debug-preset PPO policy (one update)."""
    def build(out: Path) -> None:
        shutil.copytree(wm_root / "run", out)
        assert cli(["train-policy", "--run", str(out), "--preset", "debug", "--device", "cpu", "--quiet",
                    "--set", "updates=1"]) == 0

    return _once(shared_root, "policy_run", build)


@pytest.fixture(scope="session")
def heldout(shared_root) -> Path:
    """2 expert episodes on other seeds than wm_run's, with semantic masks (32x32 cameras)."""
    def build(out: Path) -> None:
        assert cli(["collect", "--scenarios", SCENARIOS, "--episodes", "2", "--seed-start", "5000", "--out", str(out),
                    "--semantic", "--image-size", "32", "--max-steps", "60", "--quiet"]) == 0

    return _once(shared_root, "heldout", build)


@pytest.fixture(scope="session")
def eval_dirs(shared_root) -> dict[str, Path]:
    """`crispdrive evaluate` output directories on two short routes: the expert in the three styles (as a GRPO
    policy's), the expert in the moderate style (as a PPO policy's) and lane-keep (the baseline)."""
    from crispdrive.eval.bench import Bench, get_bench
    from crispdrive.eval.runner import evaluate

    full = get_bench("crisp-bench")
    seed = full.routes[0].seed  # each scenario type's first evaluation route
    bench = Bench(full.name, full.version,
                  tuple(r for r in full.routes if r.scenario in SCENARIOS.split(",") and r.seed == seed))
    runs = {"grpo": ("expert", ["conservative", "moderate", "aggressive"]), "ppo": ("expert", ["moderate"]),
            "baseline": ("lane-keep", None)}

    def build(out: Path) -> None:
        for name, (agent, styles) in runs.items():
            evaluate(agent, bench, out / name, styles=styles, max_steps=20, progress=False)

    root = _once(shared_root, "eval", build)
    return {name: root / name for name in runs}
