"""The kinematic ego of imagination (crispdrive.policy.kinematics; PPOSection.measurements / route_penalty): the
bicycle model is the simulator's, the route polyline reads the recorded target points, and imagination carries the
policy's observed measurements and charges the route deviation with them."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from crispdrive.core.style import StyleSpace
from crispdrive.policy.config import PolicyConfig, get_preset
from crispdrive.policy.imagination import StartStates, imagine_batch
from crispdrive.policy.inputs import D_MEAS, observed_measurements
from crispdrive.policy.kinematics import (EgoKinematics, EgoPose, PolylineRoute, lane_offset, route_polylines,
                                          route_target_point, step_ego)
from crispdrive.policy.ppo import build_actor_critic
from crispdrive.sim.labels import to_ego_frame
from crispdrive.world_model.checkpoint import load_world_model

KIN = EgoKinematics.from_sim(0.5)


def test_a_model_step_is_the_simulators_integration_steps():
    assert (KIN.substeps, KIN.control_every, KIN.dt) == (10, 2, 0.05)
    with pytest.raises(ValueError, match="whole number"):
        EgoKinematics.from_sim(0.33)
    with pytest.raises(ValueError, match="max_steer"):
        EgoKinematics(dt=0.05, substeps=10, control_every=2, max_steer=0.0, max_accel=4.0, max_brake=8.0)


@pytest.mark.parametrize("action", [(0.3, 0.0), (-0.15, 0.4), (0.05, -0.6)])
def test_the_carried_ego_moves_as_the_simulators(action):
    """Held actions from a running episode: the carried pose and speed are the simulator's own (its ego is the same
    bicycle), and on the straight road the route's target point is the one the simulator observes."""
    from crispdrive.sim.env import CrispDriveEnv

    env = CrispDriveEnv("ParkedObstacle")
    obs, _ = env.reset(seed=1_000_000)
    for _ in range(20):
        obs, *_ = env.step(np.array([0.0, 0.3], np.float32))
    w = env.world
    p0, h0 = w.ego.position.copy(), float(w.ego.heading)
    k = w.tracker.lookahead(15.0)
    route = PolylineRoute(torch.tensor(np.concatenate([[[0.0, 0.0]], to_ego_frame(w.route.points, p0, h0)[k:k + 100:5]]),
                                       dtype=torch.float32)[None])
    pose = EgoPose.start(torch.tensor([float(obs["speed"][0])]))
    for _ in range(2):
        for _ in range(5):
            obs, *_ = env.step(np.array(action, np.float32))
        pose, _ = step_ego(pose, torch.tensor([action]), KIN, route)
        xy = to_ego_frame(w.ego.position[None], p0, h0)[0]
        assert float(pose.x[0]) == pytest.approx(xy[0], abs=1e-3)
        assert float(pose.y[0]) == pytest.approx(xy[1], abs=1e-3)
        assert float(pose.psi[0]) == pytest.approx(float(w.ego.heading) - h0, abs=1e-4)
        assert float(pose.v[0]) == pytest.approx(float(obs["speed"][0]), abs=1e-3)
        tp = route_target_point(pose, route, 15.0)[0].numpy()
        assert np.hypot(*(tp - obs["target_point"])) < 1.2  # the simulator's look-ahead steps by route points
    env.close()


def test_the_carried_speed_stops_at_zero_and_a_positive_steer_turns_towards_positive_y():
    pose = EgoPose.start(torch.tensor([2.0, 10.0]))
    after, dev = step_ego(pose, torch.tensor([[0.0, -1.0], [0.4, 0.0]]), KIN)
    assert float(after.v[0]) == 0.0 and float(after.x[0]) < 1.0  # 8 m/s² stops 2 m/s within a quarter second
    assert float(after.y[1]) > 0 and float(after.psi[1]) > 0 and torch.equal(dev, torch.zeros(2))
    with pytest.raises(ValueError, match="action"):
        step_ego(pose, torch.zeros(3, 2), KIN)


def test_route_coordinates_on_a_bend_with_rays_and_skipped_repeats():
    # along x to (10, 0), then up to (10, 10); the second point repeated (a waiting ego's target points)
    pts = torch.tensor([[[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [10.0, 10.0]]])
    r = PolylineRoute(pts.expand(4, -1, -1))
    s, d = r.coordinates(torch.tensor([5.0, 11.0, -3.0, 10.0]), torch.tensor([1.0, 4.0, -0.5, 20.0]))
    torch.testing.assert_close(s, torch.tensor([5.0, 14.0, -3.0, 30.0]))
    torch.testing.assert_close(d, torch.tensor([1.0, -1.0, -0.5, 0.0]))  # the side of positive y is positive
    x, y = r.point(torch.tensor([-2.0, 5.0, 15.0, 30.0]))
    torch.testing.assert_close(torch.stack([x, y], -1), torch.tensor([[-2.0, 0.0], [5.0, 0.0], [10.0, 5.0],
                                                                      [10.0, 20.0]]))
    flat = PolylineRoute(torch.zeros(1, 3, 2))  # no length at all: straight on along the start heading
    torch.testing.assert_close(torch.stack(flat.coordinates(torch.tensor([3.0]), torch.tensor([2.0]))),
                               torch.tensor([[3.0], [2.0]]))
    with pytest.raises(ValueError, match="NaN"):
        PolylineRoute(torch.full((1, 2, 2), float("nan")))


def test_lane_offset_measures_from_the_nearest_lane_of_three():
    d = torch.tensor([0.3, 3.9, -4.5, 9.0, -13.0])
    torch.testing.assert_close(lane_offset(d, 4.0), torch.tensor([0.3, -0.1, -0.5, 5.0, -9.0]))


def test_route_polylines_trace_the_recorded_target_points():
    """An ego driving along a straight road at 5 m per step (yaw 0), target point 15 m ahead: every polyline lies on
    the road's line; a moving ego's reaches behind it, a standing one's starts at the ego."""
    n = 10
    ego = np.zeros((n, 3))
    ego[:, 0] = 5.0 * np.arange(n)
    tp = np.tile([15.0, 0.0], (n, 1))
    poly = route_polylines(tp, ego)
    assert poly.shape == (n, 2 + 4 + 12, 2) and np.allclose(poly[..., 1], 0.0)
    assert poly[6, 1, 0] == pytest.approx(-5.0) and poly[6, 0, 0] == pytest.approx(-5.0)  # 4 steps back: 15 - 20
    assert poly[0, 0, 0] == 0.0 and poly[0, 1, 0] == pytest.approx(15.0)  # nothing recorded behind: the ego first
    assert np.all(np.diff(poly[-1, 1:, 0]) >= -1e-6) and poly[-1, -1, 0] > 15.0 + 40.0  # continued past the end
    turned = ego.copy()
    turned[:, 2] = math.pi / 2  # the same drive seen with the ego facing +y: the target point rotates with it
    turned[:, :2] = ego[:, [1, 0]]
    assert np.allclose(route_polylines(tp, turned), poly, atol=1e-5)
    with pytest.raises(ValueError, match="one sequence"):
        route_polylines(tp[:3], ego)


def test_kinematic_measurements_and_the_route_penalty_in_imagination(wm_run):
    model = load_world_model(wm_run / "world_model").eval()
    st = StartStates.build(model, wm_run / "world_model" / "latents", context=4, routes=True)
    assert st.route is not None and st.route.shape[0] == st.meas.shape[0]
    cfg = get_preset("debug").override(obs_measurements=True)
    ac = build_actor_critic(model, cfg)

    def roll(**kw):
        torch.manual_seed(0)
        return imagine_batch(model, ac, st, StyleSpace(), 8, 3, "features", torch.Generator().manual_seed(0), True,
                             **kw)

    held, carried, charged = roll(), roll(measurements="kinematic"), roll(measurements="kinematic", route_penalty=2.0)
    assert torch.equal(carried.actions, charged.actions)  # the penalty changes the rewards only
    m = carried.inputs[..., -D_MEAS:]
    torch.testing.assert_close(m[0], held.inputs[0, :, -D_MEAS:])  # step 0 is the observed start step
    assert not torch.allclose(m[1:, :, :3], m[:1, :, :3].expand(3, -1, -1))  # carried, not held
    assert torch.equal(m[..., 3:], m[:1, :, 3:].expand_as(m[..., 3:]))  # the command is held
    # the speed entry is the bicycle's under the rollout's own actions, from the start step's observed speed
    pose = EgoPose.start(m[0, :, 0] * 10.0)
    for k in range(3):
        pose, _ = step_ego(pose, carried.actions[k], KIN)
        torch.testing.assert_close(m[k + 1, :, 0] * 10.0, pose.v, atol=1e-4, rtol=1e-5)
    gap = carried.rewards - charged.rewards
    assert (gap >= 0).all()  # the penalty only lowers
    # a hard steer held for 1.5 s leaves the lane: charged; the penalty is 2 x the deviation step_ego reports
    route = PolylineRoute(st.route[st.valid[:4]])
    _, dev = step_ego(EgoPose.start(torch.full((4,), 8.0)), torch.tensor([[0.8, 0.0]] * 4), KIN, route)
    _, dev = step_ego(_, torch.tensor([[0.8, 0.0]] * 4), KIN, route)
    assert (dev > 0).all()


def test_the_kinematic_ego_is_refused_without_what_it_needs(wm_run):
    model = load_world_model(wm_run / "world_model").eval()
    st = StartStates.build(model, wm_run / "world_model" / "latents", context=4)  # no routes
    ac = build_actor_critic(model, get_preset("debug").override(obs_measurements=True))
    gen = torch.Generator().manual_seed(0)
    with pytest.raises(ValueError, match="routes=True"):
        imagine_batch(model, ac, st, StyleSpace(), 4, 2, "features", gen, True, route_penalty=1.0)
    with pytest.raises(ValueError, match="obs_measurements=True"):
        imagine_batch(model, ac, st, StyleSpace(), 4, 2, "features", gen, False, measurements="kinematic")
    with pytest.raises(ValueError, match="allowed: held, kinematic"):
        imagine_batch(model, ac, st, StyleSpace(), 4, 2, "features", gen, True, measurements="odometry")
    with pytest.raises(ValueError, match="obs_measurements=true"):
        PolicyConfig().override(**{"ppo.measurements": "kinematic"})
    with pytest.raises(ValueError, match="route_penalty"):
        PolicyConfig().override(route_penalty=-1.0)
    assert get_preset("bench").override(measurements="kinematic").ppo.measurements == "kinematic"


def test_observed_measurements_of_the_carried_ego_are_the_vector_the_agent_reads():
    pose = EgoPose.start(torch.tensor([6.0]))
    route = PolylineRoute(torch.tensor([[[0.0, 0.0], [40.0, 0.0]]]))
    tp = route_target_point(pose, route, 15.0)
    torch.testing.assert_close(tp, torch.tensor([[15.0, 0.0]]))
    m = observed_measurements(pose.v, torch.tensor([3]), tp)
    assert m.shape == (1, D_MEAS) and float(m[0, 0]) == pytest.approx(0.6)


def test_the_ego_lead_gap_closes_with_the_bicycle_and_clears_off_the_lane():
    from crispdrive.policy.losses import ego_lead_gap

    # a lead observed 20 -> 18 -> 16 m ahead at 0.5-s steps while the ego held 8 m/s: the lead drives 4 m/s
    gap_obs = torch.tensor([[20.0], [18.0], [16.0]])
    speed_obs = torch.full((3, 1), 8.0)
    travelled = torch.tensor([[4.0], [8.0], [12.0]])  # the ego 8 m/s on
    gap = ego_lead_gap(gap_obs, speed_obs, travelled, torch.zeros(3, 1), 0.5, 2.5, 40.0)
    torch.testing.assert_close(gap, torch.tensor([[14.0], [12.0], [10.0]]))
    rammed = ego_lead_gap(gap_obs, speed_obs, travelled * 3, torch.zeros(3, 1), 0.5, 2.5, 40.0)
    assert float(rammed[-1, 0]) == 0.0  # clamped at contact
    swerved = ego_lead_gap(gap_obs, speed_obs, travelled, torch.tensor([[0.5], [2.6], [-3.0]]), 0.5, 2.5, 40.0)
    torch.testing.assert_close(swerved, torch.tensor([[14.0], [40.0], [40.0]]))
    with pytest.raises(ValueError, match="travelled"):
        ego_lead_gap(gap_obs, speed_obs, travelled[:, :0], torch.zeros(3, 1), 0.5, 2.5, 40.0)


def test_the_ego_gap_penalty_in_imagination_reads_the_carried_ego(wm_run):
    from crispdrive.world_model.road_users import LEAD_MAX

    model = load_world_model(wm_run / "world_model").eval()
    st = StartStates.build(model, wm_run / "world_model" / "latents", context=4, routes=True)
    ac = build_actor_critic(model, get_preset("debug"))

    def roll(**kw):
        torch.manual_seed(0)
        return imagine_batch(model, ac, st, StyleSpace(), 6, 3, "features", torch.Generator().manual_seed(0), **kw)

    plain, charged = roll(), roll(lead_penalty=2.0, lead_margin=LEAD_MAX + 1, lead_gap="ego")
    assert torch.equal(plain.actions, charged.actions)
    gap = plain.rewards - charged.rewards
    assert (gap > 0).any() and (gap >= 0).all() and (gap <= 2.0 + 1e-6).all()
    with pytest.raises(ValueError, match="routes=True"):
        imagine_batch(model, ac, StartStates.build(model, wm_run / "world_model" / "latents", context=4),
                      StyleSpace(), 4, 2, "features", torch.Generator().manual_seed(0), lead_penalty=1.0,
                      lead_gap="ego")
