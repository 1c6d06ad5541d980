"""PPO in imagination: runs, resumes exactly, the update moves the policy the way the advantages say."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from crispdrive.policy.actor_critic import ActorCritic
from crispdrive.policy.config import PolicyConfig, get_preset
from crispdrive.policy.imagination import Rollout, StartStates
from crispdrive.policy.ppo import (CODE_VERSION, ExpertBatch, advantages, flatten_rollout, load_policy, ppo_update,
                                   train_policy)
from crispdrive.core.style import StyleSpace
from crispdrive.utils.checkpoint import CheckpointFallbackWarning, CorruptCheckpointError
from crispdrive.world_model.checkpoint import load_world_model

from ..utils.corrupt import flip_tensor_bytes

CPU = torch.device("cpu")


def _weights(ac):
    return {k: v.clone() for k, v in ac.state_dict().items()}


def test_train_policy_runs_and_resumes_exactly(wm_run, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        shutil.copytree(wm_run / "world_model", d / "world_model")
    cfg = get_preset("debug").override(updates=4, checkpoint_every=2)
    m = train_policy(a, cfg, CPU, progress=False)
    assert m["updates"] == 4 and m["start_states"] > 0 and m["imagined_steps_per_s"] > 0
    assert (a / "policy" / "ckpt" / "latest.json").exists() and (a / "policy" / "config.json").exists()
    assert any((a / "policy" / "tb").iterdir())
    train_policy(b, cfg, CPU, progress=False, stop_after=2)
    resumed = train_policy(b, cfg, CPU, progress=False)
    assert resumed["new_updates"] == 2
    wa, wb = _weights(load_policy(a)[0]), _weights(load_policy(b)[0])
    for k in wa:
        assert torch.allclose(wa[k], wb[k], atol=1e-6), k
    # A corrupt newest checkpoint: refused for use (naming the intact step 2); resume falls back to step 2 and
    # recomputes the uninterrupted run's updates 3-4.
    flip_tensor_bytes(b / "policy" / "ckpt" / "step-0000004.safetensors")
    with pytest.raises(CorruptCheckpointError, match=r"step-0000004.safetensors does not match its recorded sha256"
                                                     r".*older intact checkpoint exists: .*step-0000002"):
        load_policy(b)
    with pytest.warns(CheckpointFallbackWarning, match="step-0000002: skipped .*step-0000004.safetensors"):
        assert train_policy(b, cfg, CPU, progress=False)["new_updates"] == 2
    wb = _weights(load_policy(b)[0])
    for k in wa:
        assert torch.allclose(wa[k], wb[k], atol=1e-6), k


def test_a_resume_under_other_settings_is_named_in_a_warning(wm_run, tmp_path):
    """Resuming a PPO checkpoint with more updates says nothing; with another objective (the expert term off, as
    BENCHMARKS.md's continuation runs do) it continues but warns naming each changed setting, recorded and now."""
    import warnings

    from crispdrive.policy.lineage import ResumedWithOtherSettings

    run = tmp_path / "r"
    shutil.copytree(wm_run / "world_model", run / "world_model")
    cfg = get_preset("debug").override(updates=2, checkpoint_every=2, bc_coef=1.0)
    train_policy(run, cfg, CPU, progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ResumedWithOtherSettings)
        assert train_policy(run, cfg.override(updates=4), CPU, progress=False)["new_updates"] == 2
    with pytest.warns(ResumedWithOtherSettings, match=r"bc\.coef 1\.0 there, 0\.0 now; bc\.final 0\.0 there, 0\.5 now"):
        m = train_policy(run, cfg.override(updates=6, bc_coef=0.0, bc_final=0.5), CPU, progress=False)
    assert m["new_updates"] == 2


def test_a_corrupt_world_model_is_refused_by_train_policy(wm_run, tmp_path, capsys):
    """The finding of issue 22: 64 flipped bytes in a world-model tensor were trained on (exit 0)."""
    from crispdrive.cli.main import main

    run = tmp_path / "r"
    shutil.copytree(wm_run / "world_model", run / "world_model")
    ckpt = run / "world_model" / "ckpt"
    newest = ckpt / f"{json.loads((ckpt / 'latest.json').read_text())['stem']}.safetensors"
    flip_tensor_bytes(newest)
    assert main(["train-policy", "--run", str(run), "--preset", "debug", "--device", "cpu", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{newest} does not match its recorded sha256" in err
    assert not (run / "policy" / "ckpt").exists()


def test_start_states_never_cross_episodes(wm_run):
    model = load_world_model(wm_run / "world_model")
    st = StartStates.build(model, wm_run / "world_model" / "latents", context=4)
    from .conftest import expected_starts, sequence_lengths

    lengths = sequence_lengths(model, wm_run / "world_model" / "latents", 4)
    assert len(lengths) == 2 * 5  # two episodes, five 2-Hz phases each
    # each sequence's starts from its 4th step on: never one whose context reaches into the previous sequence
    assert set(st.valid.tolist()) == expected_starts(lengths, 4)
    last = sum(lengths) - 1
    traj = st.gather(torch.tensor([3, last]))
    assert traj.z_ego.shape[:2] == (4, 2)
    assert torch.equal(traj.z_ego[-1, 1], st.z_ego[last]) and torch.equal(traj.z_ego[0, 0], st.z_ego[0])


def _rollout(tau=3, b=64, d=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    acts = torch.rand(tau, b, 2, generator=g) * 2 - 1
    return Rollout(inputs=torch.randn(tau + 1, b, d, generator=g), actions=acts, logp=torch.zeros(tau, b),
                   values=torch.zeros(tau + 1, b), rewards=acts[..., 1].clone(),  # reward = throttle
                   continues=torch.ones(tau, b), style=torch.rand(b, generator=g), alpha_norm=torch.rand(b, 5, generator=g))


def test_update_moves_the_policy_towards_rewarded_actions():
    torch.manual_seed(0)
    ac = ActorCritic(6, hidden=32, layers=2, d_style=4)
    cfg = PolicyConfig().override(batch=64, minibatches=2, epochs=4, lr=3e-3, entropy_coef=0.0)
    ro = _rollout()
    with torch.no_grad():
        h = ac.policy_feature(ro.inputs[:-1], ro.alpha_norm[None])
        ro.logp = ac.dist(h).log_prob(ro.actions)
        before = ac.dist(h).mean()[..., 1].mean()
    for k in range(5):
        ppo_update(ac, torch.optim.Adam(ac.parameters(), lr=cfg.lr), ro, cfg, torch.Generator().manual_seed(k))
    with torch.no_grad():
        after = ac.dist(ac.policy_feature(ro.inputs[:-1], ro.alpha_norm[None])).mean()[..., 1].mean()
    assert after > before + 0.05


def test_trajectory_return_variant_gives_one_advantage_per_trajectory():
    ro = _rollout()
    adv, ret = advantages(ro, PolicyConfig().override(variant="trajectory_return"))
    assert torch.allclose(adv, adv[:1].expand_as(adv))
    assert abs(float(adv[0].mean())) < 1e-5 and abs(float(adv[0].std(unbiased=False)) - 1) < 1e-3
    gae_adv, _ = advantages(ro, PolicyConfig())
    assert not torch.allclose(gae_adv, gae_adv[:1].expand_as(gae_adv))


def test_flatten_rollout_keeps_each_sample_with_its_own_step_and_trajectory():
    tau, b = 3, 64
    ro = _rollout(tau, b)
    ro.continues = torch.rand(tau, b, generator=torch.Generator().manual_seed(5))
    cfg = PolicyConfig().override(adv_norm="batch")
    flat = flatten_rollout(ro, cfg)
    adv, ret = advantages(ro, cfg)
    t, i = 2, 17  # sample n = t * B + i is step t of trajectory i
    n = t * b + i
    assert torch.equal(flat.x[n], ro.inputs[t, i]) and torch.equal(flat.a[n], ro.actions[t, i])
    assert torch.equal(flat.alpha[n], ro.alpha_norm[i]) and torch.equal(flat.ret[n], ret[t, i])
    assert torch.allclose(flat.adv, (adv.reshape(-1) - adv.mean()) / (adv.std(unbiased=False) + 1e-8), atol=1e-4)
    assert flat.w[0] == 1.0 and 0 < float(flat.w[n]) < 1  # reached with the product of earlier continuations
    off = flatten_rollout(ro, cfg.override(weight_by_continuation=False))
    assert torch.equal(off.w, torch.ones(tau * b))


def test_ppo_longer_and_bad_options():
    assert PolicyConfig().override(variant="ppo_longer", updates=10, longer_factor=2.0).ppo_updates == 20
    with pytest.raises(ValueError, match="variant='sac'"):
        PolicyConfig().override(variant="sac")
    with pytest.raises(ValueError, match="group_size"):
        PolicyConfig().override(group_size=1)
    with pytest.raises(ValueError, match="unknown policy options"):
        get_preset("debug").override(colour=1)
    with pytest.raises(ValueError, match="unknown preset"):
        get_preset("huge")


def test_checkpoint_of_another_version_is_refused(wm_run, tmp_path):
    run = tmp_path / "r"
    shutil.copytree(wm_run / "world_model", run / "world_model")
    train_policy(run, get_preset("debug").override(updates=1), CPU, progress=False)
    latest = json.loads((run / "policy" / "ckpt" / "latest.json").read_text())
    meta_path = run / "policy" / "ckpt" / f"{latest['stem']}.json"
    meta = json.loads(meta_path.read_text())
    meta["code_version"] = "crispdrive-policy-0"
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=f"model version 'crispdrive-policy-0'; this code reads '{CODE_VERSION}'"):
        load_policy(run)
    with pytest.raises(ValueError, match="no policy checkpoint"):
        load_policy(tmp_path / "nothing")


def _expert_term_setup():
    """A fresh actor-critic, a zero-reward imagined batch (its log-probs under that actor) and 128 expert steps."""
    torch.manual_seed(0)
    ac = ActorCritic(6, hidden=32, layers=2, d_style=4)
    ro = _rollout()
    ro.rewards.zero_()
    g = torch.Generator().manual_seed(3)
    feats, an = torch.randn(128, 6, generator=g), torch.rand(128, 5, generator=g)
    expert = torch.tensor([[0.5, -0.6]]).expand(128, -1)
    with torch.no_grad():
        ro.logp = ac.dist(ac.policy_feature(ro.inputs[:-1], ro.alpha_norm[None])).log_prob(ro.actions)
    return ac, ro, feats, an, expert


def test_expert_action_term_pulls_the_actor_towards_the_expert():
    ac, ro, feats, an, expert = _expert_term_setup()
    with torch.no_grad():
        before = ac.dist(ac.policy_feature(feats, an)).log_prob(expert).mean()
    cfg = PolicyConfig().override(batch=64, minibatches=2, epochs=4, lr=3e-3)
    opt = torch.optim.Adam(ac.parameters(), lr=cfg.lr)
    for k in range(5):
        stats = ppo_update(ac, opt, ro, cfg, torch.Generator().manual_seed(k), ExpertBatch(feats, expert, an), bc_weight=1.0)
    with torch.no_grad():
        after = ac.dist(ac.policy_feature(feats, an)).log_prob(expert).mean()
    assert after > before + 0.5 and "bc_nll" in stats


def test_dreamer_return_scale_never_amplifies_small_returns():
    from crispdrive.policy.ppo import return_scale

    assert float(return_scale(torch.linspace(0, 0.1, 100))) == 1.0
    assert abs(float(return_scale(torch.linspace(0, 20, 1001))) - 18.0) < 0.1


def test_expert_steps_leave_out_standstill(wm_run):
    model = load_world_model(wm_run / "world_model")
    st = StartStates.build(model, wm_run / "world_model" / "latents", context=4)
    moving = st.expert_steps(0.5)
    assert len(moving) <= len(st.valid) and bool((st.speed[moving] >= 0.5).all())
    assert torch.equal(st.expert_steps(0.0), st.valid)


def test_expert_steps_can_keep_the_expert_pulling_away():
    """keep_starts: slow steps stay in the pool when the expert accelerates there (throttle > 0), not when it waits."""
    speed = torch.tensor([0.0, 0.0, 0.2, 3.0, 5.0])
    actions = torch.tensor([[0.0, -1.0], [0.0, 0.6], [0.1, -0.2], [0.0, 0.3], [0.0, -0.5]])
    st = StartStates(None, torch.arange(5), context=1, actions=actions, speed=speed)
    assert st.expert_steps(0.5).tolist() == [3, 4]
    assert st.expert_steps(0.5, keep_starts=True).tolist() == [1, 3, 4]


@pytest.mark.parametrize("kind,extra", [("features_meas", 9), ("features_road", 2)])
def test_policy_reading_decoded_measurements_trains_and_drives(wm_run, tmp_path, kind, extra):
    """policy_input=features_meas / features_road: the actor reads the head features and the measurement head's /
    the lead readout's decoding of them, in imagination and in closed loop."""
    import numpy as np

    from crispdrive.eval.agents import make_agent
    from crispdrive.eval.bench import RouteSpec
    from crispdrive.eval.runner import run_route
    from crispdrive.sim.config import SimConfig

    run = tmp_path / "fm"
    shutil.copytree(wm_run / "world_model", run / "world_model")
    cfg = get_preset("debug").override(updates=2, policy_input=kind, bc_coef=1.0)
    m = train_policy(run, cfg, CPU, progress=False)
    assert m["updates"] == 2
    model = load_world_model(run / "world_model")
    ac, pcfg, _ = load_policy(run)
    assert pcfg.policy_input == kind and ac.d_feature == model.d_e + extra
    agent = make_agent(str(run))
    agent.setup(0.5)
    log = run_route(agent, RouteSpec("t/HardBrake/1000000", "HardBrake", 1_000_000),
                    SimConfig(image_width=32, image_height=32), 0.5, max_steps=4)
    assert len(log.speed) == 4 and np.isfinite(log.speed).all()
    with pytest.raises(ValueError, match="policy_input"):
        PolicyConfig().override(policy_input="measurements")


def test_start_states_with_the_agents_filter_match_step_by_step_filtering(wm_run):
    """recurrence="means": the start states are what the driving agent computes step by step (encoder per step,
    filter_step on posterior means), not the sample-driven training filter."""
    import numpy as np

    from crispdrive.data.format import read_static, scan_episodes
    from crispdrive.data.timescale import read_model_steps
    from crispdrive.world_model.measurements import measurement_vector
    from crispdrive.world_model.checkpoint import frame_stride

    model = load_world_model(wm_run / "world_model").eval()
    lat_dir = wm_run / "world_model" / "latents"
    means = StartStates.build(model, lat_dir, context=4, recurrence="means")
    samples = StartStates.build(model, lat_dir, context=4)
    rec = sorted(scan_episodes(lat_dir), key=lambda r: r.path.name)[0]
    # the first sequence: phase 0 of the first episode, at the model rate
    w = read_model_steps(rec.path, rec.length, ["lat_mean", "prev_action", "speed", "command", "target_point"],
                         frame_stride(model), 0)
    ext = torch.as_tensor(read_static(rec.path, ["extrinsics"])["extrinsics"]).float()[None]
    st = None
    with torch.no_grad():
        for k in range(3):
            meas = measurement_vector(torch.as_tensor(np.asarray(w["speed"][k])).reshape(1).float(),
                                      torch.as_tensor(np.asarray(w["command"][k])).reshape(1).long(),
                                      torch.as_tensor(np.asarray(w["target_point"][k])).float()[None])
            v = model.encoder(torch.as_tensor(np.asarray(w["lat_mean"][k])).float()[None], ext, meas)
            st = model.filter_step(st, v, torch.as_tensor(np.asarray(w["prev_action"][k])).float()[None])
    first = [r for r in sorted(scan_episodes(lat_dir), key=lambda r: r.path.name)]
    assert first[0].path.name == rec.path.name
    assert torch.allclose(means.h_env[2], st.h_env[0], atol=1e-5)
    assert torch.allclose(means.z_env[2], st.z_env[0], atol=1e-5)
    assert not torch.allclose(samples.h_env[2], st.h_env[0], atol=1e-5)  # the sample-driven filter differs
    with pytest.raises(ValueError, match="start_states"):
        StartStates.build(model, lat_dir, context=4, recurrence="mode")


def test_turn_weighted_expert_steps(wm_run, tmp_path):
    run = tmp_path / "tw"
    shutil.copytree(wm_run / "world_model", run / "world_model")
    cfg = get_preset("debug").override(updates=2, bc_coef=1.0, bc_turn_weight=4.0, bc_keyframe_weight=5.0)
    m = train_policy(run, cfg, CPU, progress=False)
    assert m["updates"] == 2 and m["last"]["bc_nll"] == m["last"]["bc_nll"]  # finite, the term ran
    with pytest.raises(ValueError, match="bc.turn_weight"):
        PolicyConfig().override(bc_turn_weight=-1.0)


def test_keyframe_weights_favour_the_steps_where_the_expert_changes_its_action():
    """imitation_weights: 1 + turn_weight |steer_t| + keyframe_weight |a_t - a_{t-1}|_1 over the pool, None when
    both are off; a constant action gets weight 1, its onset the most."""
    actions = torch.tensor([[0.0, 0.5], [0.0, 0.5], [0.0, 0.5], [-0.4, 0.5], [-0.4, -1.0], [-0.4, -1.0]])
    st = StartStates(states=None, valid=torch.arange(2, 6), context=3, actions=actions)
    pool = st.valid
    assert st.imitation_weights(pool) is None
    w = st.imitation_weights(pool, keyframe_weight=2.0)
    assert torch.allclose(w, torch.tensor([1.0, 1.0 + 2 * 0.4, 1.0 + 2 * 1.5, 1.0]))
    w = st.imitation_weights(pool, turn_weight=1.0, keyframe_weight=2.0)
    assert torch.allclose(w, torch.tensor([1.0, 1.4 + 0.8, 1.4 + 3.0, 1.4]))
    with pytest.raises(ValueError, match="bc.keyframe_weight"):
        PolicyConfig().override(bc_keyframe_weight=-1.0)
    assert PolicyConfig().override(**{"bc.keyframe_weight": 3.0}).bc.keyframe_weight == 3.0


def test_expert_action_term_imitates_the_clean_expert_decision(wm_run):
    """StartStates.actions (the expert-action term's labels) are the logged `expert_action`, not the executed, noisy
    `action`."""
    import numpy as np

    from crispdrive.data.format import scan_episodes
    from crispdrive.data.timescale import read_model_steps
    from crispdrive.world_model.checkpoint import frame_stride

    model = load_world_model(wm_run / "world_model")
    lat = wm_run / "world_model" / "latents"
    st = StartStates.build(model, lat, context=4)
    rec = scan_episodes(lat)[0]
    w = read_model_steps(rec.path, rec.length, ["action", "expert_action"], frame_stride(model), 0)  # at each step
    n = len(w["action"]) - 1
    assert torch.equal(st.actions[:n], torch.as_tensor(np.asarray(w["expert_action"][:n])))
    assert not torch.equal(st.actions[:n], torch.as_tensor(np.asarray(w["action"][:n])))


def test_steering_only_expert_term_pulls_the_steering_more_than_the_pedal():
    """bc_dims="steer": the expert term raises the steering's likelihood of the expert's action and leaves the
    throttle to the (here zero) advantages; "both" raises both."""
    gains = {}
    for dims in ("steer", "both"):
        ac, ro, feats, an, expert = _expert_term_setup()
        with torch.no_grad():
            before = ac.dist(ac.policy_feature(feats, an)).log_prob_dims(expert).mean(0)
        cfg = PolicyConfig().override(batch=64, minibatches=2, epochs=4, lr=3e-3, bc_dims=dims, entropy_coef=0.0)
        opt = torch.optim.Adam(ac.parameters(), lr=cfg.lr)
        for k in range(5):
            ppo_update(ac, opt, ro, cfg, torch.Generator().manual_seed(k), ExpertBatch(feats, expert, an), bc_weight=1.0)
        with torch.no_grad():
            gains[dims] = ac.dist(ac.policy_feature(feats, an)).log_prob_dims(expert).mean(0) - before
    assert gains["steer"][0] > 0.5 and gains["both"][0] > 0.5 and gains["both"][1] > 0.5
    assert gains["steer"][1] < 0.5 * gains["both"][1]
    with pytest.raises(ValueError, match="bc.dims"):
        PolicyConfig().override(bc_dims="pedal")


def test_world_model_trained_on_another_style_space_is_refused(wm_run, tmp_path):
    """The reward head learned the rewards of the style space recorded in its checkpoint; PPO, GRPO and the agent
    refuse a world model whose record differs from this code's StyleSpace (here: an older checkpoint, no record)."""
    from crispdrive.policy.agent import load_parts
    from crispdrive.policy.grpo import finetune

    run = tmp_path / "r"
    shutil.copytree(wm_run / "world_model", run / "world_model")
    latest = json.loads((run / "world_model" / "ckpt" / "latest.json").read_text())
    meta_path = run / "world_model" / "ckpt" / f"{latest['stem']}.json"
    meta = json.loads(meta_path.read_text())
    assert meta["style_space"]["conservative"] == list(map(float, StyleSpace().conservative))
    del meta["style_space"]
    meta_path.write_text(json.dumps(meta))
    for stage in (lambda: train_policy(run, get_preset("debug"), CPU, progress=False),
                  lambda: finetune(run, get_preset("debug"), progress=False), lambda: load_parts(run)):
        with pytest.raises(ValueError, match="style space.*train the world model again"):
            stage()
    assert not (run / "policy" / "ckpt").exists()


def test_expert_steps_are_imitated_in_the_style_their_expert_drove(wm_run):
    """The policy fixture's data was collected with expert_styles="uniform": every step carries its episode's
    style; "auto" imitates a step in it, "random" (and data without styles) in the drawn one."""
    from crispdrive.data.format import scan_episodes

    model = load_world_model(wm_run / "world_model")
    lat = wm_run / "world_model" / "latents"
    st = StartStates.build(model, lat, context=4)
    from crispdrive.policy.imagination import model_rate_sequences
    from crispdrive.world_model.checkpoint import frame_stride

    want = torch.cat([torch.full((len(w["is_first"]),), float(r.meta["expert_style"]))
                      for r, _, w in model_rate_sequences(lat, frame_stride(model), 4, ["is_first"])])
    assert torch.equal(st.expert_style, want)
    idx = torch.tensor([0, len(want) - 1])
    drawn = torch.tensor([0.9, 0.1])
    assert torch.equal(st.imitation_styles(idx, drawn), want[idx])
    assert torch.equal(st.imitation_styles(idx, drawn, "random"), drawn)
    partial = StartStates(None, torch.arange(2), context=1, expert_style=torch.tensor([0.3, float("nan")]))
    assert partial.imitation_styles(torch.arange(2), drawn).tolist() == pytest.approx([0.3, 0.1])
    assert torch.equal(StartStates(None, torch.arange(2), context=1).imitation_styles(torch.arange(2), drawn), drawn)
    with pytest.raises(ValueError, match="bc.style=.episode."):
        PolicyConfig().override(bc_style="episode")


def test_value_clipping_limits_how_far_the_critic_moves_in_one_update():
    """Returns far above the critic's values: clipped, a sample stops pulling once its value is value_clip away from
    its rollout-time value (others still move it through the shared network); unclipped (value_clip=0) the values
    move several times further towards the returns."""
    moved = {}
    for clip in (0.2, 0.0):
        torch.manual_seed(0)
        ac = ActorCritic(6, hidden=32, layers=2, d_style=4)
        cfg = PolicyConfig().override(batch=64, minibatches=2, epochs=8, lr=1e-2, entropy_coef=0.0, value_clip=clip,
                           adv_norm="batch")
        ro = _rollout()
        ro.rewards = ro.rewards + 20.0  # lambda-returns ~ 20 per step summed, far from the critic
        with torch.no_grad():
            h = ac.policy_feature(ro.inputs, ro.alpha_norm[None])
            ro.values = ac.value(h)
            ro.logp = ac.dist(h[:-1]).log_prob(ro.actions)
        ppo_update(ac, torch.optim.Adam(ac.parameters(), lr=cfg.lr), ro, cfg, torch.Generator().manual_seed(0))
        with torch.no_grad():
            moved[clip] = float((ac.value(ac.policy_feature(ro.inputs[:-1], ro.alpha_norm[None]))
                                 - ro.values[:-1]).mean())
    assert 0 < moved[0.2] < 3.0 and moved[0.0] > 3 * moved[0.2], moved
    with pytest.raises(ValueError, match="value_clip=-1"):
        PolicyConfig().override(value_clip=-1)


def test_a_minibatch_with_a_non_finite_gradient_is_skipped_counted_and_never_applied(monkeypatch):
    """A NaN injected into one minibatch's loss: that step is not taken (the parameters stay finite and equal to a
    run without that minibatch's step), it is counted in the update's `skipped_minibatches` and warned about; an update
    whose every minibatch is non-finite gives up by name (StageFailed) with the parameters untouched."""
    import math

    import crispdrive.policy.ppo as ppo_mod
    from crispdrive.utils.errors import StageFailed

    cfg = PolicyConfig().override(batch=64, minibatches=2, epochs=2, lr=3e-3)
    real = ppo_mod.MinibatchObjective.forward
    calls = {"n": 0}

    def poisoned(self, *a, poison=(2,), **k):
        loss, st = real(self, *a, **k)
        calls["n"] += 1
        return (loss * float("nan") if calls["n"] in poison else loss), st

    torch.manual_seed(0)
    ac = ActorCritic(6, hidden=32, layers=2, d_style=4)
    ro = _rollout()
    monkeypatch.setattr(ppo_mod.MinibatchObjective, "forward", poisoned)
    with pytest.warns(RuntimeWarning, match="1 minibatch"):
        stats = ppo_update(ac, torch.optim.Adam(ac.parameters(), lr=cfg.lr), ro, cfg, torch.Generator().manual_seed(0))
    assert stats["skipped_minibatches"] == 1.0 and math.isfinite(stats["policy_loss"])
    assert all(torch.isfinite(p).all() for p in ac.parameters())
    before = [p.detach().clone() for p in ac.parameters()]
    monkeypatch.setattr(ppo_mod.MinibatchObjective, "forward",
                        lambda self, *a, **k: poisoned(self, *a, poison=range(10**6), **k))
    with pytest.raises(StageFailed, match="every one of its 4 minibatches"):
        ppo_update(ac, torch.optim.Adam(ac.parameters(), lr=cfg.lr), ro, cfg, torch.Generator().manual_seed(1))
    assert all(torch.equal(a, b) for a, b in zip(before, ac.parameters()))


@pytest.fixture(scope="module")
def extra_data(tmp_path_factory):
    """Episodes the world model of `wm_run` did not train on (other routes; the same rig)."""
    from crispdrive.cli.main import main

    d = tmp_path_factory.mktemp("extra") / "ds"
    assert main(["collect", "--scenarios", "ParkedObstacle", "--episodes", "1", "--seed-start", "7", "--out", str(d),
                 "--image-size", "32", "--max-steps", "40", "--expert-styles", "uniform", "--quiet"]) == 0
    return d


def test_extra_data_joins_the_start_state_table(wm_run, extra_data, tmp_path):
    from crispdrive.policy.ppo import EXTRA_LATENTS, extra_latents

    from .conftest import expected_starts, sequence_lengths

    run = tmp_path / "dagger"
    shutil.copytree(wm_run / "world_model", run / "world_model")
    (cache,) = extra_latents(run, (str(extra_data),))
    assert cache.parent == run / "policy" / EXTRA_LATENTS and cache.name.startswith("ds-")
    model = load_world_model(run / "world_model")
    own = run / "world_model" / "latents"
    # the agent's filter (posterior means: no noise drawn), so the tables compare exactly
    base, extra = (StartStates.build(model, d, context=4, recurrence="means") for d in (own, cache))
    both = StartStates.build(model, [own, cache], context=4, recurrence="means")
    # the extra episodes' states follow the world model's own, each sequence's starts from its context-th step
    assert len(both) == len(base) + len(extra) and len(extra) > 0
    lengths = sequence_lengths(model, own, 4) + sequence_lengths(model, cache, 4)
    assert set(both.valid.tolist()) == expected_starts(lengths, 4)
    n = base.z_ego.shape[0]
    assert torch.equal(both.z_ego[:n], base.z_ego) and torch.equal(both.z_ego[n:], extra.z_ego)
    assert torch.equal(both.actions[n:], extra.actions)
    # max_steps counts over all the caches: a cap inside the first leaves the second out
    assert len(StartStates.build(model, [own, cache], context=4, max_steps=1)) < len(both)
    # PPO trains on the joined table (its expert-action term and its starts), and reuses the cache
    stamp = {p: p.stat().st_mtime_ns for p in cache.glob("*")}
    cfg = get_preset("debug").override(updates=1, bc_coef=1.0, extra_data=(str(extra_data),))
    m = train_policy(run, cfg, CPU, progress=False)
    assert m["start_states"] == len(both)
    assert {p: p.stat().st_mtime_ns for p in cache.glob("*")} == stamp
    assert json.loads((run / "policy" / "config.json").read_text())["extra_data"] == [str(extra_data)]


def test_bad_extra_data_is_refused_by_name(wm_run, tmp_path):
    from crispdrive.cli.main import main
    from crispdrive.policy.ppo import extra_latents

    run = tmp_path / "bad"
    shutil.copytree(wm_run / "world_model", run / "world_model")
    with pytest.raises(ValueError, match="extra data .*nowhere: no such directory"):
        extra_latents(run, (str(tmp_path / "nowhere"),))
    with pytest.raises(ValueError, match="nowhere: no such directory"):  # refused before the stage writes anything
        train_policy(run, get_preset("debug").override(extra_data=str(tmp_path / "nowhere")), CPU, progress=False)
    assert not (run / "policy" / "config.json").exists()
    (tmp_path / "plain").mkdir()
    with pytest.raises(ValueError, match="extra data .*plain: not a crispdrive dataset"):
        extra_latents(run, (str(tmp_path / "plain"),))
    two = tmp_path / "two_cams"
    assert main(["collect", "--scenarios", "HardBrake", "--episodes", "1", "--seed-start", "9", "--out", str(two),
                 "--image-size", "32", "--max-steps", "12", "--cameras", "2", "--quiet"]) == 0
    with pytest.raises(ValueError, match=r"\(2, 32, 32, 3\) per step; the world model .* reads 6 cameras"):
        extra_latents(run, (str(two),))
    assert not (run / "policy" / "extra-latents").exists() or not any((run / "policy" / "extra-latents").iterdir())


def test_extra_data_config():
    assert PolicyConfig().extra_data == ()
    assert PolicyConfig().override(extra_data="D").extra_data == ("D",)
    assert PolicyConfig.from_dict({**PolicyConfig().to_dict(), "extra_data": ["a", "b"]}).extra_data == ("a", "b")
    from crispdrive.utils.overrides import parse_overrides

    cfg = PolicyConfig()
    assert cfg.override(**parse_overrides(["extra_data=a,b"], cfg)).extra_data == ("a", "b")
    with pytest.raises(ValueError, match="extra_data"):
        PolicyConfig().override(extra_data=("a", " "))
