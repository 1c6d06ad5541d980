"""The CLI's one error boundary: an anticipated failure is one line on stderr and exit code 2; --debug shows the
traceback."""

from __future__ import annotations

import pytest

from crispdrive.cli.main import main


def test_the_error_boundary_gives_one_line_and_debug_the_traceback(tmp_path, capsys, monkeypatch):
    import errno

    import crispdrive.cli.main as cli

    def full_disk(args):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "ckpt"))

    def read_only(args):
        raise PermissionError(errno.EACCES, "Permission denied", "/data/out")

    for fn, words in ((full_disk, "disk is full"), (read_only, "Permission denied: '/data/out' (choose a directory")):
        monkeypatch.setattr(cli, "cmd_scenarios", fn)
        assert main(["scenarios"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and words in err and "Traceback" not in err
        with pytest.raises(OSError):
            main(["--debug", "scenarios"])
    assert "out of memory" in cli.describe_error(MemoryError())


@pytest.mark.parametrize("size", ["4096", "100000"])
def test_a_huge_image_size_is_refused_before_any_work(tmp_path, capsys, size):
    for cmd in (["collect", "--episodes", "1", "--out", str(tmp_path / "d")],
                ["snapshot", "--scenario", "CutIn", "--out", str(tmp_path / "s.png")]):
        assert main([*cmd, "--image-size", size]) == 2
        err = capsys.readouterr().err
        assert f"image_width={size} must be a positive even integer <= 2048" in err and "Traceback" not in err
    assert not (tmp_path / "d").exists() and not (tmp_path / "s.png").exists()


@pytest.mark.parametrize("noise", ["nan", "inf", "-0.1"])
def test_a_noise_that_is_not_a_finite_number_is_refused(tmp_path, capsys, noise):
    assert main(["collect", "--episodes", "1", "--out", str(tmp_path / "d"), "--noise", noise]) == 2
    assert "noise_std" in capsys.readouterr().err and not (tmp_path / "d").exists()


@pytest.mark.parametrize("rig,words", [
    ('{"cameras": [{"name": "front"}]}', "camera 0 ('front') lacks the fields ['x', 'y', 'z'"),
    ('{"cameras": ["front"]}', "camera 0 must be an object"),
    ('{"cameras": {"name": "front"}}', "'cameras' must be a list"),
])
def test_a_rig_file_with_missing_fields_is_one_line(tmp_path, capsys, rig, words):
    path = tmp_path / "rig.json"
    path.write_text(rig)
    assert main(["collect", "--episodes", "1", "--out", str(tmp_path / "d"), "--rig", str(path)]) == 2
    err = capsys.readouterr().err
    assert words in err and f"--rig {path}" in err and "Traceback" not in err
    assert not (tmp_path / "d").exists()  # refused before the collection directory was made


def test_an_output_directory_that_is_a_file_is_named(tmp_path, capsys):
    f = tmp_path / "results"
    f.write_text("not a directory")
    for cmd in (["evaluate", "--agent", "expert", "--out", str(f)], ["collect", "--episodes", "1", "--out", str(f)],
                ["collect", "--episodes", "1", "--out", str(f / "sub")]):
        assert main(cmd) == 2
        err = capsys.readouterr().err
        assert f"{f} is a file, not a directory" in err and "Traceback" not in err
    assert f.read_text() == "not a directory"


def test_the_debug_preset_trains_on_default_64_px_data(tmp_path):
    """A collection at the default 64 px and the 32-px debug world model: the rollout picture draws the real frames
    at the VAE's size (it stacked 64-px and 32-px frames and failed after the checkpoint)."""
    import imageio.v3 as iio

    data = tmp_path / "d64"
    assert main(["collect", "--episodes", "1", "--scenarios", "CutIn", "--out", str(data), "--max-steps", "60",
                 "--quiet"]) == 0
    run = tmp_path / "run"
    assert main(["train-world-model", "--data", str(data), "--preset", "debug", "--run", str(run), "--quiet",
                 "--set", "steps=2", "--set", "vae_steps=2"]) == 0
    img = iio.imread(run / "world_model" / "images" / "rollout.png")
    assert img.ndim == 3 and img.shape[0] >= 4 * 32


def test_evaluate_refuses_an_unknown_scenario_by_name(tmp_path, capsys):
    assert main(["evaluate", "--agent", "expert", "--out", str(tmp_path / "e"), "--scenarios", "CutIn,Nowhere",
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--scenarios 'CutIn,Nowhere': unknown scenario type(s) Nowhere; known: " in err and "Traceback" not in err
    assert not (tmp_path / "e" / "results.json").exists()


def test_evaluate_renders_at_the_agent_runs_resolution(tmp_path):
    import argparse
    import json

    from crispdrive.cli.main import _sim_config

    run = tmp_path / "run"
    (run / "world_model").mkdir(parents=True)
    (run / "world_model" / "config.json").write_text(json.dumps({"image_size": 128}))
    args = argparse.Namespace(rig=None, cameras=6, image_size=None, agent=f"{run}#ppo")
    assert _sim_config(args).image_width == 128
    assert _sim_config(argparse.Namespace(**{**vars(args), "agent": "expert"})).image_width == 64
    assert _sim_config(argparse.Namespace(**{**vars(args), "image_size": 96})).image_width == 96  # the flag wins
    assert _sim_config(args).rig is None  # no rig recorded: the default rig


def test_evaluate_renders_the_rig_the_agent_run_was_trained_on(tmp_path):
    import argparse
    import json

    from crispdrive.cli.main import _sim_config
    from crispdrive.sim.cameras import CameraRig

    rig = CameraRig.bench2drive(64, 64).to_dict()
    rig["cameras"].append({**rig["cameras"][0], "name": "CAM_FRONT_TELE", "x": 0.0, "z": 2.0, "fov_deg": 30.0})
    run = tmp_path / "run"
    (run / "world_model").mkdir(parents=True)
    (run / "world_model" / "config.json").write_text(json.dumps({"image_size": 64}))
    (run / "world_model" / "rig.json").write_text(json.dumps(rig))  # as train-world-model records it
    args = argparse.Namespace(rig=None, cameras=6, image_size=None, agent=f"{run}#ppo")
    assert _sim_config(args).rig == rig
    flag = tmp_path / "six.json"
    flag.write_text(json.dumps(CameraRig.bench2drive(64, 64).to_dict()))
    assert len(_sim_config(argparse.Namespace(**{**vars(args), "rig": str(flag)})).rig["cameras"]) == 6  # --rig wins


@pytest.mark.parametrize("agent,words", [("no/such/run", "unknown agent 'no/such/run'"),
                                         ("sb3:/no/such.zip", "sb3:/no/such.zip")])
def test_collect_with_an_agent_that_does_not_exist_is_one_line(tmp_path, capsys, agent, words):
    assert main(["collect", "--episodes", "1", "--out", str(tmp_path / "d"), "--agent", agent]) == 2
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "d").exists()  # refused before the collection directory was made


def test_a_stage_that_gives_up_is_one_line(capsys, monkeypatch):
    """A training that diverged or workers that keep crashing (crispdrive.utils.errors.StageFailed, raised by the VAE
    pretraining, the worker backends and the dataset) are one line and exit 2, not a traceback; --debug re-raises."""
    import crispdrive.cli.main as cli
    from crispdrive.utils.backends import LocalPool
    from crispdrive.utils.errors import StageFailed

    backend = LocalPool.__new__(LocalPool)  # the backends' own give-up, without starting workers
    backend.restarts, backend.max_restarts, backend.what, backend.name = 0, 0, "collection", "local"
    with pytest.raises(StageFailed, match="collection workers \\(local backend\\) crashed 1 times"):
        backend._crashed(1, 1)

    def gives_up(args):
        raise StageFailed("VAE pretraining diverged: 21 consecutive non-finite steps up to step 40 (lr=1.0); the last "
                          "checkpoint is intact")

    monkeypatch.setattr(cli, "cmd_scenarios", gives_up)
    assert main(["scenarios"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "VAE pretraining diverged" in err and "Traceback" not in err
    with pytest.raises(StageFailed):
        main(["--debug", "scenarios"])


def test_threads_sets_this_process_and_a_bad_count_is_one_line(capsys, monkeypatch):
    import torch

    import crispdrive.cli.main as cli

    seen = []
    monkeypatch.setattr(cli, "cmd_scenarios", lambda args: seen.append(torch.get_num_threads()) or 0)
    before = torch.get_num_threads()
    try:
        assert main(["--threads", "1", "scenarios"]) == 0 and seen == [1]
    finally:
        torch.set_num_threads(before)
    for bad in ("0", "-2"):
        assert main(["--threads", bad, "scenarios"]) == 2
        err = capsys.readouterr().err
        assert err == f"crispdrive scenarios: error: --threads {bad}: must be at least 1\n"
    assert len(seen) == 1  # refused before the command ran


def test_warnings_are_one_line_naming_the_command():
    import warnings

    from crispdrive.cli.boundary import one_line_warnings

    fmt = one_line_warnings("collect")
    assert fmt("one collection worker died", RuntimeWarning, "/x/backends.py", 12, "self._crashed(1, 2)") == \
        "crispdrive collect: warning: one collection worker died (RuntimeWarning)\n"
    before = warnings.formatwarning
    assert main(["scenarios"]) == 0 and warnings.formatwarning is before  # restored after the command
