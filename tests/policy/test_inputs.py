"""Observed measurements in the policy input (PolicyConfig.obs_measurements): the vector, the expert steps, the
imagined rollouts (start observation held), the driving agent and GRPO all read the same m_t."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from crispdrive.data.format import scan_episodes
from crispdrive.policy.config import get_preset
from crispdrive.policy.imagination import StartStates, imagine_batch
from crispdrive.policy.inputs import D_MEAS, observed_measurements, with_observed
from crispdrive.policy.ppo import build_actor_critic, load_policy, train_policy
from crispdrive.core.style import StyleSpace
from crispdrive.world_model.checkpoint import load_world_model

CPU = torch.device("cpu")


def test_observed_vector_scales_the_target_point_to_metres_over_five():
    m = observed_measurements(torch.tensor([5.0]), torch.tensor([3]), torch.tensor([[10.0, -2.5]]))
    assert m.shape == (1, D_MEAS)
    assert torch.allclose(m[0, :3], torch.tensor([0.5, 2.0, -0.5]))
    assert m[0, 3:].tolist() == [0, 0, 0, 1, 0, 0]
    with pytest.raises(ValueError, match="command"):
        observed_measurements(torch.tensor([5.0]), torch.tensor([6]), torch.tensor([[1.0, 0.0]]))
    with pytest.raises(ValueError, match="target_point"):
        observed_measurements(torch.tensor([5.0]), torch.tensor([1]), torch.tensor([[float("nan"), 0.0]]))


def test_with_observed_appends_and_broadcasts_over_time():
    x = torch.zeros(3, 2, 5)
    m = torch.arange(2 * D_MEAS, dtype=torch.float32).reshape(2, D_MEAS)
    y = with_observed(x, m)
    assert y.shape == (3, 2, 5 + D_MEAS) and torch.equal(y[2, 1, 5:], m[1])
    assert with_observed(x, None) is x
    with pytest.raises(ValueError, match="expected 9"):
        with_observed(x, torch.zeros(2, 4))


def test_start_states_hold_the_logged_measurements(wm_run):
    model = load_world_model(wm_run / "world_model")
    lat = wm_run / "world_model" / "latents"
    st = StartStates.build(model, lat, context=4)
    rec = scan_episodes(lat)[0]
    from crispdrive.data.timescale import read_model_steps
    from crispdrive.world_model.checkpoint import frame_stride

    w = read_model_steps(rec.path, rec.length, ["speed", "command", "target_point"], frame_stride(model), 0)
    k = 3  # model step 3 of the first sequence (phase 0 of the first episode)
    expect = observed_measurements(torch.tensor(np.asarray(w["speed"][k], np.float32)).reshape(1),
                                   torch.tensor(np.asarray(w["command"][k])).reshape(1),
                                   torch.tensor(np.asarray(w["target_point"][k], np.float32))[None])
    assert torch.allclose(st.observed(torch.tensor([k])), expect)
    x = st.decision_features(model, st.valid[:5], "features", obs_measurements=True)
    assert x.shape == (5, model.d_e + D_MEAS) and torch.allclose(x[:, -D_MEAS:], st.meas[st.valid[:5]])


def test_imagination_holds_the_start_observation(wm_run):
    model = load_world_model(wm_run / "world_model").eval()
    st = StartStates.build(model, wm_run / "world_model" / "latents", context=4)
    cfg = get_preset("debug").override(obs_measurements=True)
    ac = build_actor_critic(model, cfg)
    assert ac.d_feature == model.d_e + D_MEAS
    ro = imagine_batch(model, ac, st, StyleSpace(), 6, 3, "features", torch.Generator().manual_seed(0), True)
    tail = ro.inputs[..., -D_MEAS:]
    assert ro.inputs.shape == (4, 6, model.d_e + D_MEAS)
    assert torch.equal(tail, tail[:1].expand_as(tail))  # held over the horizon
    rows = [i for i in range(len(st.meas)) if torch.equal(st.meas[i], tail[0, 0])]
    assert rows, "the held vector is some start step's observation"


def test_policy_with_observed_measurements_trains_and_drives_on_its_observation(wm_run, tmp_path):
    from crispdrive.eval.agents import CameraObservation
    from crispdrive.policy.agent import PolicyAgent

    run = tmp_path / "obs"
    shutil.copytree(wm_run / "world_model", run / "world_model")
    cfg = get_preset("debug").override(updates=2, obs_measurements=True, bc_coef=1.0)
    assert train_policy(run, cfg, CPU, progress=False)["updates"] == 2
    ac, pcfg, meta = load_policy(run)
    assert pcfg.obs_measurements and meta["d_feature"] == load_world_model(run / "world_model").d_e + D_MEAS
    agent = PolicyAgent(run, record=True)
    mcfg = agent.model.cfg
    imgs = np.zeros((mcfg.num_cameras, 32, 32, 3), np.uint8)
    ext = np.tile(np.eye(4)[:3], (mcfg.num_cameras, 1, 1))
    obs = CameraObservation(imgs, ext, np.tile(np.eye(3), (mcfg.num_cameras, 1, 1)), 4.0, 2,
                            np.array([12.0, 3.0], np.float32), 0.0)
    agent.act(obs)
    recorded = torch.as_tensor(agent.trace.inputs[0][-D_MEAS:])
    expect = observed_measurements(torch.tensor([4.0]), torch.tensor([2]), torch.tensor([[12.0, 3.0]]))[0]
    assert torch.allclose(recorded, expect)


def test_finetune_inherits_the_input_of_the_ppo_policy(wm_run, tmp_path):
    """GRPO fine-tunes the PPO network: a preset without obs_measurements still rolls out with the PPO policy's
    input (else every rollout would fail on the input width)."""
    from crispdrive.policy.grpo import finetune

    run = tmp_path / "obs_grpo"
    shutil.copytree(wm_run / "world_model", run / "world_model")
    train_policy(run, get_preset("debug").override(updates=1, obs_measurements=True), CPU, progress=False)
    m = finetune(run, get_preset("debug").override(grpo_updates=1, grpo_max_steps=6), progress=False)
    assert m["updates"] == 1 and m["last"]["rollouts"] == 2
    _, cfg, meta = load_policy(run)
    assert meta["stage"] == "grpo" and cfg.obs_measurements


def test_the_imagined_proximity_penalty_lowers_exactly_the_close_steps(wm_run):
    from crispdrive.policy.losses import lead_proximity_penalty
    from crispdrive.world_model.road_users import LEAD_MAX

    model = load_world_model(wm_run / "world_model").eval()
    st = StartStates.build(model, wm_run / "world_model" / "latents", context=4)
    ac = build_actor_critic(model, get_preset("debug"))

    def roll(**kw):
        torch.manual_seed(0)
        return imagine_batch(model, ac, st, StyleSpace(), 6, 3, "features", torch.Generator().manual_seed(0), **kw)

    plain, charged = roll(), roll(lead_penalty=2.0, lead_margin=LEAD_MAX)  # a margin every gap is inside
    assert torch.equal(plain.actions, charged.actions)  # the same rollouts: only their rewards change
    with torch.no_grad():  # the rewards of steps 1..tau come from those steps' features (the policy's inputs here)
        d_lead = model.road_head(plain.inputs[1:])[..., 0].clamp(min=0.0) * LEAD_MAX
    expect = lead_proximity_penalty(d_lead, 2.0, LEAD_MAX)
    assert (expect > 0).any()
    torch.testing.assert_close(plain.rewards - charged.rewards, expect, rtol=1e-5, atol=1e-5)
    # the pure function: 0 beyond the margin, the weight at contact, linear between
    d = torch.tensor([0.0, 5.0, 10.0, 20.0])
    assert torch.allclose(lead_proximity_penalty(d, 4.0, 10.0), torch.tensor([4.0, 2.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="margin=0"):
        lead_proximity_penalty(d, 1.0, 0.0)


def test_the_proximity_penalty_needs_the_lead_readout(wm_run):
    model = load_world_model(wm_run / "world_model").eval()
    st = StartStates.build(model, wm_run / "world_model" / "latents", context=4)
    ac = build_actor_critic(model, get_preset("debug"))
    model.road_head = None  # a world model trained with alpha_lead = 0
    with pytest.raises(ValueError, match="lead_penalty=1.0: the world model has no lead readout"):
        imagine_batch(model, ac, st, StyleSpace(), 6, 3, "features", torch.Generator().manual_seed(0),
                      lead_penalty=1.0)
    with pytest.raises(ValueError, match="lead_penalty=-1"):
        get_preset("debug").override(lead_penalty=-1)


def test_the_kinematic_gap_closes_under_throttle_and_holds_behind_a_lead_at_the_same_speed():
    """losses.kinematic_lead_gap: the lead keeps the speed its observed gap and the ego's speed give; the gap then
    shrinks by what the ego gains on it — faster imagined speeds close it, slower ones open it."""
    from crispdrive.policy.losses import kinematic_lead_gap

    # observed: the gap falls 1 m per 0.5-s step while the ego drives 6 m/s -> the lead drives 4 m/s
    gap_obs = torch.tensor([[12.0], [11.0], [10.0]])
    speed_obs = torch.full((3, 1), 6.0)
    hold = kinematic_lead_gap(gap_obs, speed_obs, torch.full((4, 1), 6.0), 0.5)
    torch.testing.assert_close(hold[:, 0], torch.tensor([9.0, 8.0, 7.0, 6.0]))
    brake = kinematic_lead_gap(gap_obs, speed_obs, torch.tensor([[4.0], [2.0], [0.0], [0.0]]), 0.5)
    throttle = kinematic_lead_gap(gap_obs, speed_obs, torch.tensor([[7.0], [8.0], [9.0], [10.0]]), 0.5)
    assert (throttle < hold).all() and (brake > hold).all()  # the pedal answers the right way
    torch.testing.assert_close(brake[:, 0], torch.tensor([9.5, 10.0, 11.5, 13.5]))  # (4 - (6 + 4) / 2) * 0.5 = -0.5, ...
    assert kinematic_lead_gap(gap_obs, speed_obs, torch.full((8, 1), 30.0), 0.5).min() == 0.0  # clamped at contact
    # a lead that the observed gap says is reversing drives at 0 m/s, not backwards
    rev = kinematic_lead_gap(torch.tensor([[20.0], [10.0]]), torch.zeros(2, 1), torch.zeros(2, 1), 0.5)
    torch.testing.assert_close(rev[:, 0], torch.tensor([10.0, 10.0]))
    with pytest.raises(ValueError, match="K >= 2"):
        kinematic_lead_gap(gap_obs[:1], speed_obs[:1], torch.zeros(2, 1), 0.5)
    with pytest.raises(ValueError, match="speed_imagined"):
        kinematic_lead_gap(gap_obs, speed_obs, torch.zeros(2, 3), 0.5)
    with pytest.raises(ValueError, match="dt=0"):
        kinematic_lead_gap(gap_obs, speed_obs, torch.zeros(2, 1), 0.0)


def test_the_kinematic_penalty_charges_the_imagined_gap_from_the_observed_steps(wm_run):
    from crispdrive.policy.imagination import KINEMATIC_STEPS
    from crispdrive.policy.losses import kinematic_lead_gap, lead_proximity_penalty
    from crispdrive.world_model.measurements import SPEED_SCALE
    from crispdrive.world_model.road_users import LEAD_MAX

    model = load_world_model(wm_run / "world_model").eval()
    st = StartStates.build(model, wm_run / "world_model" / "latents", context=4)
    ac = build_actor_critic(model, get_preset("debug"))
    idx_gen = torch.Generator().manual_seed(0)
    idx = st.valid[torch.randint(len(st), (6,), generator=idx_gen)]

    def roll(**kw):
        torch.manual_seed(0)
        return imagine_batch(model, ac, st, StyleSpace(), 6, 3, "features", torch.Generator().manual_seed(0), **kw)

    plain = roll()
    charged = roll(lead_penalty=2.0, lead_margin=LEAD_MAX, lead_gap="kinematic")
    assert torch.equal(plain.actions, charged.actions)
    with torch.no_grad():
        k = min(KINEMATIC_STEPS, st.context)
        gap_obs = model.road_head(model.decision_features(st.gather(idx))[-k:])[..., 0].clamp(min=0.0) * LEAD_MAX
        steps = idx[None] - torch.arange(k - 1, -1, -1)[:, None]
        speed = (model.meas_head(plain.inputs[1:])[..., 0] * SPEED_SCALE).clamp(min=0.0)
        expect = lead_proximity_penalty(kinematic_lead_gap(gap_obs, st.speed[steps], speed, model.cfg.model_dt),
                                        2.0, LEAD_MAX)
    assert (expect > 0).any()
    torch.testing.assert_close(plain.rewards - charged.rewards, expect, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="lead_gap='ahead'"):
        roll(lead_penalty=1.0, lead_gap="ahead")
    with pytest.raises(ValueError, match="ppo.lead_gap='ahead'"):
        get_preset("debug").override(lead_gap="ahead")
    model.meas_head = None  # a world model without the measurement head cannot move the ego
    with pytest.raises(ValueError, match="no measurement head"):
        roll(lead_penalty=1.0, lead_gap="kinematic")
