"""The model-free PPO baseline (stable-baselines3): wrapper observation and reward, training with checkpoints and
resume, the evaluation agent through the runner, and clear errors for bad input."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import torch  # noqa: E402

from crispdrive.baselines.model_free import (  # noqa: E402
    ModelFreeConfig, ModelFreeDrivingEnv, SB3Agent, build_observation, camera_stack, get_preset, list_checkpoints,
    parse_overrides, resolve_style, style_reward, train_model_free)
from crispdrive.cli.baseline import register  # noqa: E402
from crispdrive.eval.agents import CameraObservation, make_agent  # noqa: E402
from crispdrive.eval.bench import RouteSpec  # noqa: E402
from crispdrive.eval.runner import run_route  # noqa: E402
from crispdrive.core.reward import reward_from_raw  # noqa: E402
from crispdrive.core.style import StyleSpace  # noqa: E402
from crispdrive.core.reward import RAW_NAMES, total_reward  # noqa: E402
from crispdrive.sim.seeds import EVAL_SEEDS, TRAIN_SEEDS  # noqa: E402
from crispdrive.world_model.measurements import measurement_vector  # noqa: E402

DEBUG = get_preset("debug")


def _parser():
    p = argparse.ArgumentParser(prog="crispdrive")
    register(p.add_subparsers(dest="command", required=True))
    return p


def _cli(*argv) -> int:
    args = _parser().parse_args(["train-model-free", *argv])
    return args.fn(args)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A debug run: 64 steps by the CLI, checkpoint at 64."""
    run = tmp_path_factory.mktemp("mf") / "run"
    assert _cli("--out", str(run), "--preset", "debug", "--set", "total_timesteps=64", "--device", "cpu",
                "--quiet") == 0
    return run


def test_observation_matches_space_and_layout():
    env = ModelFreeDrivingEnv(DEBUG)
    try:
        obs, info = env.reset(seed=5)
        assert env.observation_space.contains(obs)
        assert obs["cameras"].shape == (18, 64, 64) and obs["cameras"].dtype == np.uint8
        assert info["route_seed"] in TRAIN_SEEDS
        for _ in range(3):
            obs, r, term, trunc, info = env.step(np.array([0.1, 0.5], np.float32))
            assert env.observation_space.contains(obs) and np.isfinite(r)
        raw = env._env._observe()  # what the crisp env shows a camera-only agent at this step
        expect = measurement_vector(torch.tensor([float(raw["speed"][0])]), torch.tensor([int(raw["command"])]),
                                    torch.as_tensor(raw["target_point"])[None])[0].numpy()
        np.testing.assert_allclose(obs["measurements"], expect, rtol=1e-6)
        # channel 3k + c is colour c of camera k (no resize at the render size)
        np.testing.assert_array_equal(obs["cameras"][3 * 2 + 1], raw["images"][2, :, :, 1])
    finally:
        env.close()
    from stable_baselines3.common.env_checker import check_env

    env = ModelFreeDrivingEnv(DEBUG)
    try:
        check_env(env, warn=False, skip_render_check=True)
    finally:
        env.close()


def test_camera_stack_area_resize():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (6, 64, 64, 3), dtype=np.uint8)
    half = camera_stack(img, 32)  # integer factor: block means
    block = img.reshape(6, 32, 2, 32, 2, 3).astype(float).mean((2, 4))
    np.testing.assert_array_equal(half, np.rint(block).transpose(0, 3, 1, 2).reshape(18, 32, 32).astype(np.uint8))
    flat = np.full((6, 64, 64, 3), 77, np.uint8)
    assert (camera_stack(flat, 48) == 77).all()  # a non-integer factor keeps a constant image constant
    with pytest.raises(ValueError, match="expected \\(N_cam, H, W, 3\\)"):
        camera_stack(img[0], 32)


@pytest.mark.parametrize("style", ["moderate", "aggressive", "0.2"])
def test_reward_is_the_style_reward_of_the_logged_terms(style):
    cfg = DEBUG.override(style=style)
    env = ModelFreeDrivingEnv(cfg)
    w = StyleSpace().weights(resolve_style(style))
    alpha = torch.tensor([[w.alpha_col, w.alpha_dev, w.alpha_dest, w.alpha_wpt]], dtype=torch.float64)
    try:
        env.reset(seed=1, options={"scenario": "HardBrake", "route_seed": 3})
        for k in range(15):
            _, r, term, trunc, info = env.step(np.array([0.3 * np.sin(k), 0.8], np.float32))
            rt = info["reward_terms"]
            assert r == pytest.approx(float(total_reward({n: rt[n] for n in RAW_NAMES}, w)), abs=1e-9)
            raw = {n: torch.tensor([[rt[n]]], dtype=torch.float64) for n in RAW_NAMES}
            assert r == pytest.approx(float(reward_from_raw(raw, alpha, w)[0, 0]), abs=1e-6)  # the policy stage's
            assert r == style_reward(rt, w)
            if term or trunc:
                break
    finally:
        env.close()


def test_episodes_draw_training_seeds_deterministically():
    def draws(seed):
        env = ModelFreeDrivingEnv(DEBUG)
        env.reset(seed=seed)
        out = [env._draw() for _ in range(20)]
        env.close()
        return out

    a, b, c = draws(7), draws(7), draws(8)
    assert a == b and a != c
    assert all(s in TRAIN_SEEDS and s not in EVAL_SEEDS for _, s in a)
    assert len({sc for sc, _ in a}) > 3  # scenario types vary
    env = ModelFreeDrivingEnv(DEBUG)
    with pytest.raises(ValueError, match="not a training seed"):
        env.reset(options={"route_seed": EVAL_SEEDS.start})
    env.close()


def test_debug_training_checkpoints_and_resumes(run_dir):
    ckpts = list_checkpoints(run_dir)
    assert [s for s, _ in ckpts] == [64]
    assert (run_dir / "model.zip").is_file() and (run_dir / "tb").is_dir()
    assert ckpts[0][1].with_suffix(".vecnormalize.pkl").is_file()
    cfg = json.loads((run_dir / "config.json").read_text())
    assert cfg["config"]["total_timesteps"] == 64 and cfg["style_value"] == 0.5
    assert json.loads((run_dir / "metrics.json").read_text())["num_timesteps"] == 64
    assert not list(run_dir.rglob(".tmp-*"))  # atomic writes leave no temporary files
    # a second run into the same directory without --resume is refused
    with pytest.raises(ValueError, match="already holds checkpoints.*--resume"):
        _cli("--out", str(run_dir), "--preset", "debug", "--set", "total_timesteps=96", "--quiet")
    # resuming with different settings names them
    with pytest.raises(ValueError, match="learning_rate"):
        _cli("--out", str(run_dir), "--preset", "debug", "--set", "total_timesteps=96", "--set",
             "learning_rate=0.1", "--resume", "--quiet")
    # resume: the remaining 32 steps, on two subprocess workers (n_envs may change on resume)
    resumed = run_dir.parent / "resumed"
    import shutil

    shutil.copytree(run_dir, resumed)
    m = train_model_free(resumed, DEBUG.override(total_timesteps=128, n_envs=2), device="cpu", resume=True,
                         progress=False)
    assert m["start_timesteps"] == 64 and m["num_timesteps"] == 128 and m["steps_this_session"] == 64
    assert [s for s, _ in list_checkpoints(resumed)] == [64, 128]
    # already at total_timesteps: nothing to do
    again = train_model_free(resumed, DEBUG.override(total_timesteps=128, n_envs=2), device="cpu", resume=True,
                             progress=False)
    assert again["steps_this_session"] == 0


def test_sb3_agent_drives_a_route_through_the_runner(run_dir):
    agent = make_agent(f"sb3:{run_dir}")
    assert isinstance(agent, SB3Agent) and agent.needs_images and not agent.privileged
    agent.setup(None)
    log = run_route(agent, RouteSpec("t/HardBrake/1000000", "HardBrake", 1_000_000), DEBUG.sim, max_steps=10)
    assert len(log.speed) == 10
    # deterministic, and the observation is the training one
    rng = np.random.default_rng(1)
    cam = CameraObservation(rng.integers(0, 256, (6, 64, 64, 3), dtype=np.uint8), np.zeros((6, 3, 4)),
                            np.zeros((6, 3, 3)), 5.0, 3, np.array([10.0, -1.0]), 0.0)
    a1, a2 = agent.act(cam), agent.act(cam)
    np.testing.assert_array_equal(a1, a2)
    assert a1.shape == (2,) and np.all(np.abs(a1) <= 1)
    o = build_observation(cam.images, cam.speed, cam.command, cam.target_point, 64)
    np.testing.assert_array_equal(a1, np.clip(agent.model.predict(o, deterministic=True)[0], -1, 1))
    zip_agent = make_agent(f"sb3:{list_checkpoints(run_dir)[-1][1]}")  # a .zip works too
    np.testing.assert_array_equal(zip_agent.act(cam), a1)
    with pytest.raises(ValueError, match="trained on 6 cameras"):
        agent.act(CameraObservation(cam.images[:4], cam.extrinsics[:4], cam.intrinsics[:4], 5.0, 3,
                                    cam.target_point, 0.0))
    with pytest.warns(UserWarning, match="trained for style s=0.5"):
        agent.setup(1.0)


def test_bad_input_gives_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="sb3:/nonexistent/run: no such file or directory"):
        make_agent("sb3:/nonexistent/run")
    with pytest.raises(ValueError, match="give a path after 'sb3:'"):
        make_agent("sb3:")
    with pytest.raises(ValueError, match="no model in this directory"):
        make_agent(f"sb3:{tmp_path}")
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="not a stable-baselines3 .zip"):
        make_agent(f"sb3:{tmp_path / 'notes.txt'}")
    (tmp_path / "bad.zip").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="could not load a stable-baselines3 PPO model"):
        make_agent(f"sb3:{tmp_path / 'bad.zip'}")
    for style, msg in (("wild", "--style 'wild': use conservative"), ("1.5", "in \\[0, 1\\]"),
                       ("nan", "in \\[0, 1\\]")):
        with pytest.raises(ValueError, match=msg):
            resolve_style(style)
    with pytest.raises(ValueError, match="--style 'wild'"):
        _cli("--out", str(tmp_path / "r"), "--preset", "debug", "--style", "wild")
    with pytest.raises(ValueError, match="--preset 'huge': unknown preset; known presets: debug, demo, paper"):
        _cli("--out", str(tmp_path / "r"), "--preset", "huge")
    with pytest.raises(ValueError, match="--envs 0 must be >= 1"):
        _cli("--out", str(tmp_path / "r"), "--preset", "debug", "--envs", "0")
    with pytest.raises(ValueError, match="--device 'tpu'"):
        _cli("--out", str(tmp_path / "r"), "--preset", "debug", "--device", "tpu")
    with pytest.raises(ValueError, match="unknown option 'bogus'"):
        parse_overrides(["bogus=1"])
    with pytest.raises(ValueError, match="n_steps takes an int .*got 'abc'"):
        parse_overrides(["n_steps=abc"])
    with pytest.raises(ValueError, match="expected KEY=VALUE"):
        parse_overrides(["n_steps"])
    assert parse_overrides(["total_timesteps=2e4", "normalize_reward=false", "scenarios=HardBrake,CutIn"]) == {
        "total_timesteps": 20000, "normalize_reward": False, "scenarios": "HardBrake,CutIn"}
    with pytest.raises(ValueError, match="image_size=32: the NatureCNN needs at least 36"):
        ModelFreeConfig(image_size=32)
    with pytest.raises(ValueError, match="scenarios='Nowhere'.*unknown scenario"):
        ModelFreeConfig(scenarios="Nowhere")
    with pytest.raises(ValueError, match="batch_size=64 exceeds a rollout"):
        DEBUG.override(batch_size=64)
