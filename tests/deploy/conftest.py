"""A tiny trained run (debug presets: world model, then PPO reading the lead readout and the observed measurements,
the policy inputs with the most parts in the graph) shared by the deploy tests of one test process."""

from __future__ import annotations

import pytest

from crispdrive.cli.main import main


@pytest.fixture(scope="session")
def policy_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("deploy_run")
    data, run = root / "ds", root / "run"
    assert main(["collect", "--scenarios", "HardBrake,CutIn", "--episodes", "2", "--out", str(data),
                 "--image-size", "32", "--max-steps", "40", "--expert-styles", "uniform", "--quiet"]) == 0
    assert main(["train-world-model", "--data", str(data), "--preset", "debug", "--run", str(run), "--device", "cpu",
                 "--quiet", "--set", "steps=4"]) == 0
    assert main(["train-policy", "--run", str(run), "--preset", "debug", "--device", "cpu", "--quiet",
                 "--set", "updates=2", "--set", "obs_measurements=true", "--set", "policy_input=features_road"]) == 0
    return run


@pytest.fixture(scope="session")
def exported(policy_run, tmp_path_factory):
    """The run exported through the CLI: (path, the command's output)."""
    out = tmp_path_factory.mktemp("deploy_export") / "agent.onnx"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["export", str(policy_run), "--format", "onnx", "--out", str(out)]) == 0
    return out, buf.getvalue()
