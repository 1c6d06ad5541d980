"""The bad-input matrix (issue 22): every command and the Python API, given what a careless or hostile user would
give them. Each case must end in one clear line — exit code 2 (argparse's or the CLI's error boundary), no
traceback, the message naming the bad argument, nothing written — or, for the Python API, a ValueError / TypeError
naming it; never a silent acceptance. Cases that would be refused only after work (training, driving) are kept cheap by
making the refusal come first: an input is checked before anything is written."""

from __future__ import annotations

import json

import numpy as np
import pytest

from crispdrive.cli.main import main


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Paths the cases refer to: a tiny dataset, a file, an empty directory, a run with a world model only."""
    root = tmp_path_factory.mktemp("bad_input")
    data = root / "data"
    assert main(["collect", "--scenarios", "HardBrake", "--episodes", "1", "--out", str(data), "--image-size", "32",
                 "--max-steps", "12", "--quiet"]) == 0
    (root / "file.txt").write_text("not a directory\n")
    (root / "empty").mkdir()
    (root / "run_empty").mkdir()
    (root / "bad.json").write_text("{not json")
    (root / "rig_missing.json").write_text(json.dumps({"cameras": [{"name": "CAM_FRONT"}]}))
    return {"root": root, "data": data, "file": root / "file.txt", "empty": root / "empty",
            "run_empty": root / "run_empty", "bad_json": root / "bad.json", "rig_missing": root / "rig_missing.json"}


def _fill(argv, w, tmp):
    subs = {**{k: str(v) for k, v in w.items()}, "tmp": str(tmp)}
    return [a.format(**subs) for a in argv]


# (argv, a fragment the one-line error must hold)
CLI_CASES = [
    # collect
    (["collect", "--episodes", "0", "--out", "{tmp}/c"], "--episodes"),
    (["collect", "--episodes", "-3", "--out", "{tmp}/c"], "--episodes"),
    (["collect", "--episodes", "abc", "--out", "{tmp}/c"], "--episodes"),
    (["collect", "--episodes", "1", "--workers", "0", "--out", "{tmp}/c"], "--workers"),
    (["collect", "--episodes", "1", "--image-size", "0", "--out", "{tmp}/c"], "image"),
    (["collect", "--episodes", "1", "--image-size", "4096", "--out", "{tmp}/c"], "image"),
    (["collect", "--episodes", "1", "--image-size", "100000", "--out", "{tmp}/c"], "image"),
    (["collect", "--episodes", "1", "--noise", "nan", "--out", "{tmp}/c"], "noise"),
    (["collect", "--episodes", "1", "--noise", "-1", "--out", "{tmp}/c"], "noise"),
    (["collect", "--episodes", "1", "--scenarios", "NoSuchScenario", "--out", "{tmp}/c"], "NoSuchScenario"),
    (["collect", "--episodes", "1", "--max-steps", "0", "--out", "{tmp}/c"], "max-steps"),
    (["collect", "--episodes", "1", "--seed-start", "-1", "--out", "{tmp}/c"], "seed"),
    (["collect", "--episodes", "1", "--out", "{file}"], "file.txt"),
    (["collect", "--episodes", "1", "--inattention", "1.5", "--out", "{tmp}/c"], "--inattention"),
    (["collect", "--episodes", "1", "--expert-styles", "wild", "--out", "{tmp}/c"], "--expert-styles"),
    (["collect", "--episodes", "1", "--cameras", "0", "--out", "{tmp}/c"], "camera"),
    (["collect", "--episodes", "1", "--rig", "{rig_missing}", "--out", "{tmp}/c"], "rig_missing.json"),
    (["collect", "--episodes", "1", "--rig", "{bad_json}", "--out", "{tmp}/c"], "bad.json"),
    (["collect", "--episodes", "1", "--image-size", "48", "--out", "{data}", "--max-steps", "12"], "image"),
    (["collect", "--episodes", "1", "--semantic", "--out", "{data}", "--max-steps", "12", "--image-size", "32"],
     "semantic"),
    (["collect", "--episodes", "1", "--cameras", "4", "--out", "{data}", "--max-steps", "12", "--image-size", "32"],
     "camera"),
    # snapshot
    (["snapshot", "--scenario", "NoSuchScenario", "--out", "{tmp}/s.png"], "NoSuchScenario"),
    (["snapshot", "--scenario", "HardBrake", "--step", "-1", "--out", "{tmp}/s.png"], "--step"),
    (["snapshot", "--scenario", "HardBrake", "--out", "{empty}"], "empty"),
    # evaluate
    (["evaluate", "--agent", "nosuchagent", "--out", "{tmp}/e"], "nosuchagent"),
    (["evaluate", "--agent", "expert", "--style", "fast", "--out", "{tmp}/e"], "fast"),
    (["evaluate", "--agent", "expert", "--style", "1.5", "--out", "{tmp}/e"], "1.5"),
    (["evaluate", "--agent", "expert", "--seeds", "0,1", "--out", "{tmp}/e"], "seed"),
    (["evaluate", "--agent", "expert", "--seeds", "abc", "--out", "{tmp}/e"], "--seeds"),
    (["evaluate", "--agent", "expert", "--workers", "0", "--out", "{tmp}/e"], "--workers"),
    (["evaluate", "--agent", "expert", "--max-steps", "0", "--out", "{tmp}/e"], "max-steps"),
    (["evaluate", "--agent", "expert", "--out", "{file}"], "file.txt"),
    (["evaluate", "--agent", "expert", "--bench", "nosuchbench", "--out", "{tmp}/e"], "nosuchbench"),
    (["evaluate", "--agent", "{tmp}/norun", "--out", "{tmp}/e"], "norun"),
    (["evaluate", "--agent", "onnx:{tmp}/missing.onnx", "--out", "{tmp}/e"], "missing.onnx"),
    (["evaluate", "--agent", "sb3:{tmp}/missing", "--out", "{tmp}/e"], "missing"),
    (["evaluate", "--agent", "{run_empty}", "--out", "{tmp}/e"], "run_empty"),
    # train-world-model
    (["train-world-model", "--data", "{tmp}/nodata", "--run", "{tmp}/r"], "nodata"),
    (["train-world-model", "--data", "{data}", "--preset", "huge", "--run", "{tmp}/r"], "huge"),
    (["train-world-model", "--data", "{data}", "--preset", "debug", "--set", "lr=abc", "--run", "{tmp}/r"], "lr"),
    (["train-world-model", "--data", "{data}", "--preset", "debug", "--set", "nosuch=1", "--run", "{tmp}/r"], "nosuch"),
    (["train-world-model", "--data", "{data}", "--preset", "debug", "--set", "use_measurements=maybe", "--run",
      "{tmp}/r"], "use_measurements"),
    (["train-world-model", "--data", "{data}", "--preset", "debug", "--set", "steps=-1", "--run", "{tmp}/r"], "steps"),
    (["train-world-model", "--data", "{data}", "--preset", "debug", "--set", "batch_size=0", "--run", "{tmp}/r"],
     "batch_size"),
    (["train-world-model", "--data", "{data}", "--preset", "debug", "--set", "temporal=transformer", "--run",
      "{tmp}/r"], "transformer"),
    (["train-world-model", "--data", "{data}", "--preset", "debug", "--set", "vae.n_down=9", "--run", "{tmp}/r"],
     "vae.n_down=9"),
    (["train-world-model", "--data", "{data}", "--preset", "debug", "--set", "lr", "--run", "{tmp}/r"], "lr"),
    (["train-world-model", "--data", "{empty}", "--preset", "debug", "--run", "{tmp}/r"], "empty"),
    (["train-world-model", "--data", "{data}", "--preset", "debug", "--run", "{file}"], "file.txt"),
    (["train-world-model", "--data", "{data}", "--preset", "debug", "--device", "tpu", "--run", "{tmp}/r"], "tpu"),
    # train-policy / finetune
    (["train-policy", "--run", "{tmp}/norun"], "norun"),
    (["train-policy", "--run", "{run_empty}"], "run_empty"),
    (["train-policy", "--run", "{run_empty}", "--preset", "huge"], "huge"),
    (["train-policy", "--run", "{run_empty}", "--set", "horizon=0"], "horizon"),
    (["train-policy", "--run", "{run_empty}", "--set", "nosuch=1"], "nosuch"),
    (["finetune", "--run", "{run_empty}"], "run_empty"),
    (["finetune", "--run", "{run_empty}", "--workers", "0"], "--workers"),
    (["finetune", "--run", "{run_empty}", "--set", "group_size=1"], "group_size"),
    # demo
    (["demo", "--out", "{tmp}/d", "--episodes", "0"], "--episodes"),
    (["demo", "--out", "{tmp}/d", "--preset", "huge"], "huge"),
    (["demo", "--out", "{tmp}/d", "--workers", "0"], "--workers"),
    (["demo", "--out", "{tmp}/d", "--max-steps", "0"], "max-steps"),
    (["demo", "--out", "{tmp}/d", "--eval-seeds", "0"], "seed"),
    (["demo", "--out", "{tmp}/d", "--set-wm", "nosuch=1"], "nosuch"),
    (["demo", "--out", "{tmp}/d", "--eval-scenarios", "NoSuchScenario"], "NoSuchScenario"),
    # open loop, segmenter, export, experiment, report, import, model-free, config
    (["openloop", "--run", "{tmp}/norun", "--data", "{data}", "--segmenter", "{file}"], "norun"),
    (["openloop", "--run", "{run_empty}", "--data", "{data}", "--segmenter", "{file}"], "run_empty"),
    (["train-segmenter", "--data", "{tmp}/nodata", "--out", "{tmp}/seg.safetensors"], "nodata"),
    (["train-segmenter", "--data", "{data}", "--out", "{tmp}/seg.safetensors", "--steps", "0"], "steps"),
    (["export", "{tmp}/norun", "--out", "{tmp}/a.onnx"], "norun"),
    (["export", "{run_empty}", "--format", "tflite", "--out", "{tmp}/a.onnx"], "tflite"),
    (["experiment", "table99", "--out", "{tmp}/x"], "table99"),
    (["experiment", "table3", "--out", "{tmp}/x", "--preset", "huge"], "huge"),
    # the rows' --seeds are training seeds (accepted); --eval-seeds must be evaluation seeds
    (["experiment", "table3", "--out", "{tmp}/x", "--preset", "debug", "--seeds", "0,1", "--eval-seeds", "5"],
     "--eval-seeds '5'"),
    (["report", "{tmp}/norun", "--out", "{tmp}/rep"], "norun"),
    (["import-bench2drive", "{tmp}/noclips", "--out", "{tmp}/b"], "noclips"),
    (["import-bench2drive", "{empty}", "--out", "{tmp}/b", "--image-size", "0"], "image"),
    (["train-model-free", "--out", "{tmp}/m", "--preset", "huge"], "huge"),
    (["train-model-free", "--out", "{tmp}/m", "--set", "nosuch=1"], "nosuch"),
    (["train-model-free", "--out", "{tmp}/m", "--envs", "0"], "--envs"),
    (["train-model-free", "--out", "{tmp}/m", "--style", "2"], "2"),
    (["config", "{tmp}/norun"], "norun"),
    (["nosuchcommand"], "nosuchcommand"),
]


@pytest.mark.parametrize("argv,named", CLI_CASES, ids=[" ".join(c[0][:3]) + f" [{i}]" for i, c in enumerate(CLI_CASES)])
def test_bad_cli_input_gives_one_clear_line(argv, named, world, tmp_path, capsys):
    argv = _fill(argv, world, tmp_path)
    by_argparse = False
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own refusals (a type or a choice), before any work
        rc, by_argparse = e.code, True
    err = capsys.readouterr().err
    assert rc == 2, f"{argv}: exit {rc}, stderr {err[-400:]!r}"
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if by_argparse:  # its usage lines, then one error line
        assert lines and ": error: " in lines[-1], err[-400:]
    else:
        assert len(lines) == 1 and lines[0].startswith(f"crispdrive {argv[0]}: error: "), err[-400:]
    assert named.lower() in err.lower(), f"{argv}: the error does not name {named!r}: {err[-400:]!r}"
    assert not any(tmp_path.iterdir()), f"{argv}: wrote {sorted(p.name for p in tmp_path.iterdir())} before refusing"


def _env():
    from crispdrive.sim.env import CrispDriveEnv

    env = CrispDriveEnv(scenario="HardBrake")
    env.reset(seed=0)
    return env


def _unequal_episode():
    from crispdrive.data.format import synthetic_episode

    ep = synthetic_episode(length=10)
    ep.steps["reward"] = ep.steps["reward"][:5]
    return ep


def _api_cases(w):
    """(callable, exception types, a fragment the message must hold) of the Python API's boundaries."""
    from crispdrive.core.style import check_style
    from crispdrive.data.dataset import WindowDataset
    from crispdrive.data.format import read_episode
    from crispdrive.eval.agents import make_agent
    from crispdrive.eval.bench import get_bench, parse_seeds
    from crispdrive.policy.config import PolicyConfig
    from crispdrive.sim.config import SimConfig
    from crispdrive.sim.expert import ExpertConfig
    from crispdrive.utils.overrides import parse_overrides
    from crispdrive.world_model.checkpoint import load_world_model
    from crispdrive.world_model.config import WorldModelConfig, get_preset
    from crispdrive.world_model.vae import prepare_images
    from crispdrive.world_model.vae_checkpoint import load_vae

    wm = get_preset("debug")
    return [
        (lambda: _env().reset(seed=True), (ValueError, TypeError), "seed"),
        (lambda: _env().step(np.array([0.1 + 1j, 0.2])), (ValueError, TypeError), "complex"),
        (lambda: _env().step(np.zeros(3)), (ValueError,), "action"),
        (lambda: _env().step(np.array([np.nan, 0.0])), (ValueError,), "action"),
        (lambda: check_style("fast"), (ValueError,), "fast"),
        (lambda: check_style(2.0), (ValueError,), "2.0"),
        (lambda: check_style(True), (ValueError,), "True"),
        (lambda: check_style(float("nan")), (ValueError,), "nan"),
        (lambda: wm.override(seq_len=0), (ValueError,), "seq_len"),
        (lambda: wm.override(temporal="transformer"), (ValueError,), "transformer"),
        (lambda: wm.override(nosuch=1), (ValueError,), "nosuch"),
        (lambda: wm.override(terminal_weight=0.0), (ValueError,), "terminal_weight"),
        (lambda: WorldModelConfig().override(image_size=30, vae_n_down=3), (ValueError,), "vae.n_down"),
        (lambda: PolicyConfig().override(gamma=2.0), (ValueError,), "gamma"),
        (lambda: PolicyConfig().override(group_size=1), (ValueError,), "group_size"),
        (lambda: ExpertConfig(noise_std=float("nan")), (ValueError,), "noise_std"),
        (lambda: SimConfig(image_width=4096), (ValueError,), "image_width"),
        (lambda: parse_overrides(["lr"], wm), (ValueError,), "lr"),
        (lambda: parse_overrides(["lr=fast"], wm), (ValueError,), "lr"),
        (lambda: make_agent("nosuchagent"), (ValueError,), "nosuchagent"),
        (lambda: get_bench("nosuchbench"), (ValueError,), "nosuchbench"),
        (lambda: parse_seeds("5"), (ValueError,), "training seed"),
        (lambda: load_vae(w["file"]), (ValueError,), "file.txt"),
        (lambda: load_vae(w["empty"]), (OSError, ValueError), "empty"),
        (lambda: load_world_model(w["empty"]), (ValueError,), "empty"),
        (lambda: read_episode(w["file"]), (ValueError,), "file.txt"),
        (lambda: WindowDataset(w["data"], seq_len=0), (ValueError,), "seq_len"),
        (lambda: WindowDataset(w["empty"], seq_len=4), (ValueError,), "empty"),
        (lambda: prepare_images(np.zeros((2, 30, 30, 3), np.uint8), 64), (ValueError,), "64"),
        (lambda: _unequal_episode().validate(), (ValueError,), "reward"),
    ]


API_IDS = ["reset seed=True", "complex action", "action shape", "NaN action", "style 'fast'", "style 2.0",
           "style True", "style NaN", "seq_len 0", "unknown temporal", "unknown field", "terminal_weight 0",
           "vae_n_down vs size", "gamma 2", "group_size 1", "noise NaN", "image 4096", "override no '='",
           "override bad float", "unknown agent", "unknown bench", "training seed", "vae from a text file",
           "vae from a directory", "world model from an empty dir", "episode from a text file", "window 0",
           "dataset without episodes", "images of another size", "episode of unequal lengths"]


@pytest.mark.parametrize("k", range(len(API_IDS)), ids=API_IDS)
def test_bad_python_api_input_is_refused_by_name(k, world):
    fn, types, named = _api_cases(world)[k]
    with pytest.raises(types) as err:
        fn()
    assert named.lower() in str(err.value).lower(), f"{API_IDS[k]}: {err.value!r} does not name {named!r}"


def test_the_matrix_has_at_least_sixty_cases():
    assert len(CLI_CASES) + len(API_IDS) >= 60


def test_training_seeds_are_evaluated_only_when_asked_for(tmp_path, capsys):
    out = tmp_path / "e"
    assert main(["evaluate", "--agent", "lane-keep", "--seeds", "3", "--training-seeds", "--max-steps", "2",
                 "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["uses_eval_seeds_only"] is False and summary["num_routes"] > 0  # marked as no evaluation
    assert main(["evaluate", "--agent", "lane-keep", "--seeds", "3", "--max-steps", "2", "--out", str(tmp_path / "f"),
                 "--quiet"]) == 2
    assert "--training-seeds" in capsys.readouterr().err and not (tmp_path / "f").exists()
