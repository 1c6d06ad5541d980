"""A tiny trained world model (debug preset) shared by the policy tests of one test process."""

from __future__ import annotations

import pytest

from crispdrive.cli.main import main


@pytest.fixture(scope="session")
def wm_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("policy_run")
    data, run = root / "ds", root / "run"
    assert main(["collect", "--scenarios", "HardBrake,CutIn", "--episodes", "2", "--out", str(data),
                 "--image-size", "32", "--max-steps", "40", "--expert-styles", "uniform", "--quiet"]) == 0
    assert main(["train-world-model", "--data", str(data), "--preset", "debug", "--run", str(run), "--device", "cpu",
                 "--quiet", "--set", "steps=4"]) == 0
    return run
