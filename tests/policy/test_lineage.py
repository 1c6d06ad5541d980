"""Lineage: a policy whose world model or PPO initialisation was trained since is refused, by resume and by the
agent; resuming with another network is refused by name; an evaluation resumes only on the same checkpoint."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from crispdrive.eval.bench import get_bench
from crispdrive.eval.runner import evaluate
from crispdrive.policy.config import PolicyConfig, get_preset
from crispdrive.policy.grpo import finetune
from crispdrive.policy.lineage import check_same_network
from crispdrive.policy.ppo import load_policy, train_policy
from crispdrive.utils.checkpoint import checkpoint_identity, same_checkpoint

CPU = torch.device("cpu")
DEBUG = get_preset("debug")


def _run_with_ppo(wm_run, tmp_path, updates=1):
    run = tmp_path / "run"
    shutil.copytree(wm_run / "world_model", run / "world_model")
    train_policy(run, DEBUG.override(updates=updates), CPU, progress=False)
    return run


def _retrain_world_model(run):
    """Stand-in for `train-world-model --no-resume`: the same weights written as a new checkpoint (a new ckpt_id)."""
    latest = run / "world_model" / "ckpt" / "latest.json"
    d = json.loads(latest.read_text())
    d["ckpt_id"] = "0" * 32
    latest.write_text(json.dumps(d))


def test_identities_tell_checkpoints_of_the_same_step_apart():
    a = {"step": 4, "stem": "step-0000004", "ckpt_id": "a"}
    assert same_checkpoint(a, dict(a))
    assert not same_checkpoint(a, {**a, "ckpt_id": "b"})
    assert same_checkpoint({"step": 4, "stem": "step-0000004"}, a)  # recorded before ids: step and stem
    assert not same_checkpoint({"step": 3, "stem": "step-0000003"}, a)
    assert same_checkpoint(None, a) and not same_checkpoint(a, None)


def test_policy_on_a_world_model_trained_since_is_refused(wm_run, tmp_path):
    run = _run_with_ppo(wm_run, tmp_path)
    load_policy(run)  # fine as trained
    _retrain_world_model(run)
    with pytest.raises(ValueError, match="trained on the world-model checkpoint .* now holds .* train-policy"):
        load_policy(run)
    with pytest.raises(ValueError, match="world-model checkpoint"):
        train_policy(run, DEBUG.override(updates=2), CPU, progress=False)  # resume refused too
    train_policy(run, DEBUG.override(updates=1), CPU, resume=False, progress=False)  # starting over works
    assert load_policy(run)[2]["world_model"] == checkpoint_identity(run / "world_model" / "ckpt")


def test_grpo_fine_tuned_from_an_older_ppo_policy_is_refused(wm_run, tmp_path):
    run = _run_with_ppo(wm_run, tmp_path)
    finetune(run, DEBUG.override(grpo_updates=1, grpo_max_steps=5), progress=False)
    _, _, meta = load_policy(run)
    assert meta["stage"] == "grpo" and meta["ppo"] == checkpoint_identity(run / "policy" / "ckpt")
    train_policy(run, DEBUG.override(updates=1), CPU, resume=False, progress=False)  # PPO again: same step, new id
    with pytest.raises(ValueError, match=r"fine-tuned from the PPO checkpoint .* finetune .* --no-resume .*#ppo"):
        load_policy(run)  # "the newest policy" would be the stale GRPO one
    with pytest.raises(ValueError, match="fine-tuned from the PPO checkpoint"):
        finetune(run, DEBUG.override(grpo_updates=2, grpo_max_steps=5), progress=False)
    assert load_policy(run, "ppo")[2]["stage"] == "ppo"  # the PPO policy itself still loads
    finetune(run, DEBUG.override(grpo_updates=1, grpo_max_steps=5), resume=False, progress=False)
    assert load_policy(run)[2]["stage"] == "grpo"


def test_resuming_with_another_network_names_the_fields(wm_run, tmp_path):
    run = _run_with_ppo(wm_run, tmp_path)
    with pytest.raises(ValueError, match=r"hidden=32 there, 64 now.*--no-resume"):
        train_policy(run, DEBUG.override(updates=2, hidden=64), CPU, progress=False)
    check_same_network(DEBUG.to_dict(), DEBUG.override(updates=9), "x")  # other fields may change


def test_a_stored_config_with_unknown_options_is_a_clear_error():
    with pytest.raises(ValueError, match=r"does not know: \['warp_drive'\]"):
        PolicyConfig.from_dict({**DEBUG.to_dict(), "warp_drive": 1}, "the policy x")
    assert PolicyConfig.from_dict(DEBUG.to_dict()) == DEBUG


def test_evaluation_resumes_only_on_the_checkpoint_it_scored(wm_run, tmp_path):
    run = _run_with_ppo(wm_run, tmp_path)
    bench = get_bench("crisp-bench").with_seeds([1_000_000])
    from crispdrive.eval.bench import Bench

    one = Bench(bench.name, bench.version, bench.routes[:1])
    out = tmp_path / "eval"
    s = evaluate(str(run), one, out, max_steps=3, progress=False)
    assert s["agent_checkpoint"]["stage"] == "ppo"
    evaluate(str(run), one, out, max_steps=3, progress=False)  # same checkpoint: resumes
    train_policy(run, DEBUG.override(updates=2), CPU, progress=False)  # trained further
    with pytest.raises(ValueError, match=r"at checkpoint .* now loads .* choose another --out"):
        evaluate(str(run), one, out, max_steps=3, progress=False)
