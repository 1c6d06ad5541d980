""""Base WM + PPO" (paper Table 3, first row): the single-branch world model trained from the CLI, PPO in its
imagination, one GRPO update, the camera-only agent driving on it; resume; a policy of the other architecture is
refused."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from crispdrive.cli.main import main
from crispdrive.policy.agent import PolicyAgent
from crispdrive.policy.config import get_preset
from crispdrive.policy.grpo import finetune
from crispdrive.policy.imagination import StartStates
from crispdrive.policy.ppo import load_policy, train_policy
from crispdrive.world_model.baselines import SingleBranchWorldModel, SingleObservedStates
from crispdrive.world_model.config import get_preset as wm_preset
from crispdrive.world_model.checkpoint import load_world_model
from crispdrive.world_model.train import train_world_model

CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def base_run(wm_run, tmp_path_factory):
    """A debug-preset single-branch world model trained through the CLI on the policy tests' tiny dataset."""
    run = tmp_path_factory.mktemp("base_wm") / "run"
    data = wm_run.parent / "ds"
    assert main(["train-world-model", "--data", str(data), "--preset", "debug", "--run", str(run), "--device", "cpu",
                 "--quiet", "--set", "steps=4", "--set", "architecture=single_branch"]) == 0
    return run


@pytest.fixture(scope="module")
def base_ppo(base_run, tmp_path_factory):
    run = tmp_path_factory.mktemp("base_ppo") / "run"
    shutil.copytree(base_run / "world_model", run / "world_model")
    m = train_policy(run, get_preset("debug").override(updates=2), CPU, progress=False)
    assert m["updates"] == 2
    return run


def test_train_world_model_single_branch(base_run, wm_run):
    wm = base_run / "world_model"
    model = load_world_model(wm)
    assert isinstance(model, SingleBranchWorldModel) and model.cfg.architecture == "single_branch"
    metrics = json.loads((wm / "metrics.json").read_text())
    assert metrics["steps"] == 4 and np.isfinite(metrics["last"]["total"]) and "kl" in metrics["last"]
    assert len(metrics["images"]) == 1 and Path(metrics["images"][0]).is_file()
    assert any((wm / "tb").iterdir()) and (wm / "latents").is_dir()
    # Resuming finds nothing new to do; resuming it as the other architecture is refused.
    cfg = wm_preset("debug").override(steps=4, architecture="single_branch")
    again = train_world_model(wm_run.parent / "ds", base_run, cfg, CPU, progress=False)
    assert again["new_steps"] == 0
    # (the run's settings record refuses it before any work, naming the setting)
    with pytest.raises(ValueError, match="config.architecture single_branch there, two_branch now"):
        train_world_model(wm_run.parent / "ds", base_run, cfg.override(architecture="two_branch"), CPU,
                          progress=False)


def test_start_states_of_the_single_branch_model(base_run):
    model = load_world_model(base_run / "world_model")
    st = StartStates.build(model, base_run / "world_model" / "latents", context=4)
    assert isinstance(st.states, SingleObservedStates) and st.h.shape[1] == model.rssm.d_h
    from .conftest import expected_starts, sequence_lengths

    lengths = sequence_lengths(model, base_run / "world_model" / "latents", 4)
    assert set(st.valid.tolist()) == expected_starts(lengths, 4)
    idx = torch.tensor([3, sum(lengths) - 1])
    traj = st.gather(idx)
    assert traj.h.shape == (4, 2, model.rssm.d_h) and torch.equal(traj.z[-1], st.z[idx])
    feats = st.decision_features(model, idx, "features")
    torch.testing.assert_close(feats, torch.cat([st.h[idx], st.z[idx]], -1))  # [h; z] of the step itself
    with pytest.raises(ValueError, match="no decision representation"):
        st.decision_features(model, idx, "e_tilde")


def test_ppo_on_the_single_branch_model_runs_and_resumes_exactly(base_run, base_ppo, tmp_path):
    ac, _, meta = load_policy(base_ppo, "ppo")
    model = load_world_model(base_run / "world_model")
    assert meta["wm_architecture"] == "single_branch" and ac.d_feature == model.d_e
    run = tmp_path / "b"
    shutil.copytree(base_run / "world_model", run / "world_model")
    cfg = get_preset("debug").override(updates=2, checkpoint_every=1)
    train_policy(run, cfg, CPU, progress=False, stop_after=1)
    assert train_policy(run, cfg, CPU, progress=False)["new_updates"] == 1
    wa, wb = load_policy(base_ppo)[0].state_dict(), load_policy(run)[0].state_dict()
    for k in wa:
        assert torch.allclose(wa[k], wb[k], atol=1e-6), k
    with pytest.raises(ValueError, match="policy_input='e_tilde'.*single-branch"):
        train_policy(tmp_path / "b", cfg.override(policy_input="e_tilde"), CPU, progress=False, resume=False)


def test_grpo_and_the_camera_only_agent_on_the_single_branch_model(base_ppo):
    from crispdrive.eval.agents import make_agent
    from crispdrive.eval.bench import RouteSpec
    from crispdrive.eval.runner import run_route
    from crispdrive.sim.config import SimConfig

    m = finetune(base_ppo, get_preset("debug").override(grpo_updates=1, grpo_max_steps=8), progress=False)
    assert m["updates"] == 1 and m["last"]["rollouts"] == 2 and np.isfinite(m["last"]["loss"])
    _, _, meta = load_policy(base_ppo)
    assert meta["stage"] == "grpo" and meta["wm_architecture"] == "single_branch"
    agent = make_agent(f"{base_ppo}#grpo")
    assert isinstance(agent, PolicyAgent) and isinstance(agent.model, SingleBranchWorldModel)
    sim = SimConfig(image_width=32, image_height=32)
    route = RouteSpec("t/HardBrake/1000000", "HardBrake", 1_000_000)
    agent.setup(0.3)
    first = run_route(agent, route, sim, 0.3, max_steps=6)
    assert len(first.speed) == 6 and [len(w) for w in agent.slots] == [2, 1, 1, 1, 1]  # 6 steps over 5 phases
    again = run_route(agent, route, sim, 0.3, max_steps=6)
    assert np.allclose(again.speed, first.speed)  # deterministic per route


def test_a_policy_of_the_other_architecture_is_refused(base_ppo, wm_run, tmp_path):
    """A single-branch PPO policy beside a two-branch world model (and the reverse) is refused by the agent, GRPO
    and a resumed PPO run."""
    run = tmp_path / "mixed"
    shutil.copytree(wm_run / "world_model", run / "world_model")  # two-branch
    shutil.copytree(base_ppo / "policy", run / "policy")  # trained on the single-branch model
    match = "architecture='single_branch'; the run's world model has architecture='two_branch'"
    with pytest.raises(ValueError, match=match):
        PolicyAgent(run, "ppo")
    with pytest.raises(ValueError, match=match):
        finetune(run, get_preset("debug"), progress=False)
    with pytest.raises(ValueError, match=match):
        train_policy(run, get_preset("debug").override(updates=3), CPU, progress=False)
    # A policy checkpoint from before the field existed was trained on the two-branch model.
    for p in (run / "policy" / "ckpt").glob("step-*.json"):
        meta = json.loads(p.read_text())
        del meta["wm_architecture"]
        p.write_text(json.dumps(meta))
    shutil.rmtree(run / "world_model")
    shutil.copytree(base_ppo / "world_model", run / "world_model")  # now single-branch beside a "two-branch" policy
    with pytest.raises(ValueError, match="architecture='two_branch'; the run's world model has "
                                         "architecture='single_branch'"):
        PolicyAgent(run, "ppo")
