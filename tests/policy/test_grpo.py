"""GRPO: group advantages, the update direction, a frozen critic, crashed workers re-run, the camera-only agent."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from crispdrive.policy.actor_critic import ActorCritic
from crispdrive.core.style import check_style
from crispdrive.policy.agent import PolicyAgent
from crispdrive.policy.config import PolicyConfig, get_preset
from crispdrive.policy.grpo import ClosedLoopRollout, finetune, group_advantages, grpo_step
from crispdrive.policy.ppo import load_policy, train_policy
from crispdrive.utils.checkpoint import CheckpointFallbackWarning, CorruptCheckpointError
from crispdrive.utils.backends import WorkerReplaced

from ..utils.corrupt import flip_tensor_bytes, truncate

CPU = torch.device("cpu")


def _traj(n, d, ret, seed):
    g = np.random.default_rng(seed)
    return ClosedLoopRollout(inputs=g.normal(size=(n, d)).astype(np.float32),
                             actions=g.uniform(-0.9, 0.9, (n, 2)).astype(np.float32), logp=np.zeros(n, np.float32),
                             rewards=np.full(n, ret / n, np.float32), driving_score=0.0, completion=0.0,
                             collided=False, steps=n)


def test_group_advantages_normalise_within_each_group_and_count_flat_groups():
    groups = [[_traj(5, 4, r, i) for i, r in enumerate((1.0, 2.0, 3.0))], [_traj(5, 4, 7.0, i) for i in range(3)],
              [_traj(5, 4, r, i) for i, r in enumerate((100.0, 200.0, 300.0))]]
    advs, zero = group_advantages(groups, gamma=1.0)
    assert zero == 1 and np.allclose(advs[1], 0.0)
    assert np.allclose(advs[0], advs[2], atol=1e-4)  # scale-free: returns x100 give the same advantages
    assert advs[0][2] > advs[0][1] > advs[0][0]


def test_grpo_step_raises_the_likelihood_of_the_better_trajectory_and_keeps_the_critic():
    torch.manual_seed(0)
    ac = ActorCritic(4, hidden=32, layers=2, d_style=4)
    ref = ActorCritic(4, hidden=32, layers=2, d_style=4)
    ref.load_state_dict(ac.state_dict())
    group = [_traj(20, 4, 0.0, 1), _traj(20, 4, 10.0, 2)]
    from crispdrive.policy.actor_critic import style_tensor
    from crispdrive.core.style import StyleSpace

    _, an = style_tensor(StyleSpace(), 0.3)
    with torch.no_grad():
        for r in group:
            r.logp = ac.dist(ac.policy_feature(torch.as_tensor(r.inputs), an[None])).log_prob(
                torch.as_tensor(r.actions)).numpy()
    critic_before = {k: v.clone() for k, v in ac.critic.state_dict().items()}
    opt = torch.optim.Adam(list(ac.actor.parameters()) + list(ac.style.parameters()), lr=1e-2)
    cfg = PolicyConfig().override(grpo_epochs=5, beta_kl=0.0)
    stats = grpo_step(ac, ref, opt, [group], [0.3], cfg)
    assert stats["zero_var_groups"] == 0 and stats["steps"] == 40
    with torch.no_grad():
        lp = [float(ac.dist(ac.policy_feature(torch.as_tensor(r.inputs), an[None])).log_prob(
            torch.as_tensor(r.actions)).sum()) for r in group]
    assert lp[1] - lp[0] > float(group[1].logp.sum() - group[0].logp.sum()) + 1.0
    for k, v in ac.critic.state_dict().items():
        assert torch.equal(v, critic_before[k])
    # With a KL weight the policy stays closer to the reference.
    ac2 = ActorCritic(4, hidden=32, layers=2, d_style=4)
    ac2.load_state_dict(ref.state_dict())
    opt2 = torch.optim.Adam(list(ac2.actor.parameters()) + list(ac2.style.parameters()), lr=1e-2)
    stats2 = grpo_step(ac2, ref, opt2, [group], [0.3], PolicyConfig().override(grpo_epochs=5, beta_kl=5.0))
    x = torch.as_tensor(np.concatenate([r.inputs for r in group]))
    with torch.no_grad():
        def kl(m):
            return float(m.dist(m.policy_feature(x, an[None])).kl(ref.dist(ref.policy_feature(x, an[None]))).mean())
        assert kl(ac2) < kl(ac)
    assert stats2["kl"] >= 0


def test_a_grpo_epoch_with_a_non_finite_gradient_is_skipped_counted_and_never_applied(monkeypatch):
    """A NaN injected into one epoch's GRPO loss: that step is not taken (the parameters stay finite), it is counted
    in `skipped_epochs` and warned about; an update whose every epoch is non-finite gives up by name with the
    parameters untouched."""
    import crispdrive.policy.grpo as grpo_mod
    from crispdrive.utils.errors import StageFailed

    torch.manual_seed(0)
    ac = ActorCritic(4, hidden=32, layers=2, d_style=4)
    ref = ActorCritic(4, hidden=32, layers=2, d_style=4)
    ref.load_state_dict(ac.state_dict())
    group = [_traj(20, 4, 0.0, 1), _traj(20, 4, 10.0, 2)]
    real, calls = grpo_mod.grpo_loss, {"n": 0}

    def poisoned(*a, poison=(2,), **k):
        loss, st = real(*a, **k)
        calls["n"] += 1
        return (loss * float("nan") if calls["n"] in poison else loss), st

    monkeypatch.setattr(grpo_mod, "grpo_loss", poisoned)
    opt = torch.optim.Adam(list(ac.actor.parameters()) + list(ac.style.parameters()), lr=1e-2)
    cfg = PolicyConfig().override(grpo_epochs=3)
    with pytest.warns(RuntimeWarning, match="1 epoch"):
        stats = grpo_step(ac, ref, opt, [group], [0.3], cfg)
    assert stats["skipped_epochs"] == 1 and np.isfinite(stats["loss"])
    assert all(torch.isfinite(p).all() for p in ac.parameters())
    before = [p.detach().clone() for p in ac.parameters()]
    monkeypatch.setattr(grpo_mod, "grpo_loss", lambda *a, **k: poisoned(*a, poison=range(10**6), **k))
    with pytest.raises(StageFailed, match="every one of its 3 epochs"):
        grpo_step(ac, ref, opt, [group], [0.3], cfg)
    assert all(torch.equal(a, b) for a, b in zip(before, ac.parameters()))


@pytest.fixture(scope="module")
def ppo_run(wm_run, tmp_path_factory):
    run = tmp_path_factory.mktemp("grpo") / "run"
    shutil.copytree(wm_run / "world_model", run / "world_model")
    train_policy(run, get_preset("debug").override(updates=2), CPU, progress=False)
    return run


def test_finetune_writes_a_grpo_policy_with_the_ppo_critic(ppo_run):
    cfg = get_preset("debug").override(grpo_updates=1, grpo_max_steps=10)
    m = finetune(ppo_run, cfg, progress=False)
    assert m["updates"] == 1 and m["restarts"] == 0 and m["last"]["rollouts"] == cfg.group_size
    grpo, _, meta = load_policy(ppo_run)  # newest = GRPO
    ppo, _, _ = load_policy(ppo_run, "ppo")
    assert meta["stage"] == "grpo"
    for k, v in ppo.critic.state_dict().items():
        assert torch.equal(v, grpo.critic.state_dict()[k])


def test_grpo_resume_falls_back_past_a_corrupt_checkpoint(ppo_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(ppo_run / "world_model", run / "world_model")
    shutil.copytree(ppo_run / "policy", run / "policy")
    cfg = get_preset("debug").override(grpo_updates=2, grpo_max_steps=5)  # a checkpoint every update
    finetune(run, cfg, progress=False)
    final = {k: v.clone() for k, v in load_policy(run)[0].state_dict().items()}
    truncate(run / "grpo" / "ckpt" / "step-0000002.opt.pt")
    load_policy(run)  # for use only the weights are read, and they are intact
    with pytest.warns(CheckpointFallbackWarning, match="step-0000001: skipped .*step-0000002.opt.pt"):
        assert finetune(run, cfg, progress=False)["new_updates"] == 1
    for k, v in load_policy(run)[0].state_dict().items():
        assert torch.allclose(v, final[k], atol=1e-6), k
    flip_tensor_bytes(run / "grpo" / "ckpt" / "step-0000002.safetensors")
    with pytest.raises(CorruptCheckpointError, match=r"grpo/ckpt/step-0000002.safetensors .*older intact "
                                                     r"checkpoint exists: .*step-0000001"):
        load_policy(run)  # the newest policy is refused, never the PPO one or GRPO step 1 instead


def test_a_crashed_worker_is_replaced_and_its_group_rerun(ppo_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(ppo_run / "world_model", run / "world_model")
    shutil.copytree(ppo_run / "policy", run / "policy")
    marker = tmp_path / "crashed"
    cfg = get_preset("debug").override(grpo_updates=1, grpo_max_steps=5, workers=2)
    with pytest.warns(WorkerReplaced, match="one rollout worker died"):
        m = finetune(run, cfg, progress=False, crash_marker=str(marker))
    assert marker.exists() and m["restarts"] == 1
    assert m["last"]["rollouts"] == cfg.group_size  # nothing dropped


def test_grpo_on_ray_with_a_dead_actor_gives_the_local_policy(ppo_run, ray_local, tmp_path):
    """The same update on 2 Ray actors, one of which dies mid-rollout, and in this process: the same policy."""
    runs = {}
    for name in ("local", "ray"):
        run = runs[name] = tmp_path / name
        shutil.copytree(ppo_run / "world_model", run / "world_model")
        shutil.copytree(ppo_run / "policy", run / "policy")
    marker = tmp_path / "crashed"
    cfg = get_preset("debug").override(grpo_updates=1, grpo_max_steps=5)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as in a worker: the rollouts' floats are the same
    try:
        local = finetune(runs["local"], cfg.override(workers=1), progress=False)
    finally:
        torch.set_num_threads(threads)
    with pytest.warns(WorkerReplaced, match="one rollout worker died"):
        ray = finetune(runs["ray"], cfg.override(workers=2), progress=False, crash_marker=str(marker), backend="ray")
    assert marker.exists() and ray["restarts"] == 1 and local["restarts"] == 0
    assert ray["last"]["rollouts"] == local["last"]["rollouts"] == cfg.group_size
    for k in ("mean_return", "driving_score", "steps"):
        assert ray["last"][k] == local["last"][k], k
    ray_policy = load_policy(runs["ray"])[0].state_dict()
    for k, v in load_policy(runs["local"])[0].state_dict().items():
        assert torch.allclose(v, ray_policy[k], atol=1e-6), k


def test_agent_drives_from_cameras_with_any_style(ppo_run):
    from crispdrive.eval.agents import make_agent
    from crispdrive.eval.bench import RouteSpec
    from crispdrive.eval.runner import run_route
    from crispdrive.sim.config import SimConfig

    agent = make_agent(f"{ppo_run}#ppo")
    assert isinstance(agent, PolicyAgent) and not agent.privileged
    sim = SimConfig(image_width=32, image_height=32)
    route = RouteSpec("t/HardBrake/1000000", "HardBrake", 1_000_000)
    speeds = {}
    for s in (0.0, 0.37, 1.0):
        agent.setup(s)
        log = run_route(agent, route, sim, s, max_steps=8)
        speeds[s] = log.speed
    agent.setup(0.37)
    again = run_route(agent, route, sim, 0.37, max_steps=8)
    assert np.allclose(again.speed, speeds[0.37])  # deterministic per route
    for bad in (float("nan"), 1.5, -0.1, "fast"):
        with pytest.raises(ValueError, match="style"):
            check_style(bad)
    with pytest.raises(ValueError, match="stage after '#'"):
        make_agent(f"{ppo_run}#sac")
    with pytest.raises(ValueError, match="observation images"):
        agent.act(type("O", (), {"images": np.zeros((3, 32, 32, 3), np.uint8)})())
