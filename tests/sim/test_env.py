"""The gymnasium environment: API conformance, determinism, expert episodes of every scenario, events, bad input."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import crispdrive  # noqa: F401  (registers the environments)
from crispdrive.sim import SCENARIO_NAMES, SimConfig, env_id, make_env
from crispdrive.sim.expert import Expert
from crispdrive.sim.scenarios import ABILITIES, SCENARIO_TYPES
from crispdrive.sim.scenarios.base import spawn_obstacle, spawn_vehicle


def drive(env, seed: int, max_steps: int = 3000, expert: Expert | None = None):
    obs, info = env.reset(seed=seed)
    world = env.unwrapped.world
    ex = expert or Expert()
    ex.reset(world, seed)
    events, actions, infos = [], [], []
    for _ in range(max_steps):
        a = ex.act(world)
        obs, r, term, trunc, info = env.step(a)
        actions.append(a)
        infos.append(info)
        events += info["events"]
        if term or trunc:
            break
    return obs, info, events, np.array(actions), infos


def test_suite_covers_the_issue():
    assert len(SCENARIO_TYPES) >= 12
    covered = {a for st in SCENARIO_TYPES.values() for a in st.abilities}
    assert covered == set(ABILITIES)
    for st in SCENARIO_TYPES.values():
        assert st.bench2drive, f"{st.name} names no Bench2Drive analog"


@pytest.mark.parametrize("name", SCENARIO_NAMES)
def test_expert_completes_every_scenario(name):
    env = make_env(name, render_cameras=False)
    _, info, events, _, _ = drive(env, seed=0)
    kinds = [e["type"] for e in events]
    assert "route_completed" in kinds, f"{name}: expert ended with {kinds}"
    assert info["route"]["completion"] == 100.0
    assert not {"collision", "red_light", "stop_sign"} & set(kinds), f"{name}: infractions {kinds}"


@pytest.mark.parametrize("name", ["SignalizedJunction", "PedestrianCrossing"])
def test_same_seed_same_actions_same_episode(name):
    env = make_env(name, image_width=32, image_height=32)
    _, _, _, actions, infos = drive(env, seed=3, max_steps=120)
    obs1, _ = env.reset(seed=3)
    first = [obs1["images"]]
    traj = []
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        traj.append((info["ego"]["x"], info["ego"]["y"], r, len(info["agents"])))
        if len(first) < 30:
            first.append(obs["images"])
    traj_ref = [(i["ego"]["x"], i["ego"]["y"]) for i in infos]
    assert [t[:2] for t in traj] == traj_ref
    env2 = make_env(name, image_width=32, image_height=32)
    obs2, _ = env2.reset(seed=3)
    np.testing.assert_array_equal(obs2["images"], first[0])
    # A different seed gives a different route/traffic.
    obs3, info3 = env2.reset(seed=4)
    assert not np.array_equal(obs3["images"], first[0]) or not np.array_equal(info3["agents"], infos[0]["agents"])


def test_check_env_passes():
    from gymnasium.utils.env_checker import check_env

    env = make_env("HardBrake", image_width=32, image_height=32, render_semantic=True)
    check_env(env, skip_render_check=True)


def test_gymnasium_make_and_spaces():
    env = gym.make(env_id("CutIn"), image_width=32, image_height=32, num_cameras=4)
    obs, info = env.reset(seed=0)
    assert obs["images"].shape == (4, 32, 32, 3) and obs["images"].dtype == np.uint8
    assert env.observation_space.contains(obs)
    obs, r, term, trunc, info = env.step(np.array([0.0, 0.5], np.float32))
    assert env.observation_space.contains(obs)
    for k in ("r_wpt", "r_dest", "r_time", "r_smooth", "r_col", "r_dev", "n_pass", "v_parallel", "v_perp",
              "d_perp", "collision_speed"):
        assert k in info["reward_terms"]
    assert r == pytest.approx(sum(info["reward_terms"][k] for k in
                                  ("r_wpt", "r_dest", "r_time", "r_smooth", "r_col", "r_dev")))
    for k in ("acceleration", "angular_velocity", "forward", "right"):
        assert info["ego"][k].shape == (3,)
    assert info["relevance"]["grid_ttc"].shape == (8, 8)
    env.close()


def test_async_vector_env_runs():
    envs = gym.vector.AsyncVectorEnv(
        [lambda: make_env("HardBrake", image_width=32, image_height=32),
         lambda: make_env("CutIn", image_width=32, image_height=32)],
        context="spawn",
    )
    try:
        obs, infos = envs.reset(seed=[0, 1])
        assert obs["images"].shape == (2, 6, 32, 32, 3)
        for _ in range(3):
            obs, r, term, trunc, infos = envs.step(np.zeros((2, 2), np.float32))
        assert r.shape == (2,)
        assert obs["images"].max() > 0
    finally:
        envs.close()


def test_observation_is_camera_only_and_target_point_ahead():
    env = make_env("HardBrake", image_width=32, image_height=32)
    obs, info = env.reset(seed=0)
    assert set(obs) == {"images", "speed", "command", "target_point"}
    # The route runs straight ahead: the target point is ~15 m in front, on the centre line.
    assert obs["target_point"][0] == pytest.approx(15.0, abs=1.5)
    assert abs(obs["target_point"][1]) < 0.5
    assert obs["command"] == 3  # LANEFOLLOW (4) minus 1


@pytest.mark.parametrize("bad", [[np.nan, 0.0], [0.0, 1.5], [-2.0, 0.0], [0.0]])
def test_bad_actions_are_rejected(bad):
    env = make_env("HardBrake", render_cameras=False)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action"):
        env.step(np.array(bad))


def test_bad_configuration_is_rejected():
    with pytest.raises(ValueError, match="unknown scenario 'Nope'"):
        make_env("Nope")
    with pytest.raises(ValueError, match="num_cameras=9"):
        make_env("HardBrake", num_cameras=9)
    with pytest.raises(ValueError, match="image_width=63"):
        make_env("HardBrake", image_width=63)
    with pytest.raises(ValueError, match="image_height=0"):
        make_env("HardBrake", image_height=0)
    with pytest.raises(ValueError, match="whole multiple"):
        SimConfig(sim_hz=20.0, control_hz=15.0)
    with pytest.raises(ValueError, match="unknown SimConfig fields"):
        make_env("HardBrake", colour="red")


def test_collision_at_known_speed_gives_r_col_and_event():
    """Place a parked car in front of the ego at full throttle: one collision event, r_col = -alpha_col * |v|."""
    env = make_env("ParkedObstacle", render_cameras=False, collision_ends_episode=True)
    env.reset(seed=0)
    world = env.unwrapped.world
    ego = world.ego
    lane = ego.lane
    s = lane.local_coordinates(ego.position)[0]
    spawn_obstacle(world, lane.position(s + 12.0, 0.0), lane.heading_at(s + 12.0), length=4.6, width=1.9,
                   height=1.5, color=(1, 0, 0), kind="wall")
    alpha = env.unwrapped.config.rewards.alpha_col
    for _ in range(50):
        obs, r, term, trunc, info = env.step(np.array([0.0, 1.0]))
        if info["events"]:
            break
    cols = [e for e in info["events"] if e["type"] == "collision"]
    assert len(cols) == 1 and cols[0]["actor_class"] == "static"
    v = cols[0]["ego_speed"]
    assert v > 5.0
    assert info["reward_terms"]["r_col"] == pytest.approx(-alpha * v)
    assert info["reward_terms"]["collision_speed"] == pytest.approx(v)
    assert term


def test_lateral_offset_gives_r_dev():
    env = make_env("HardBrake", render_cameras=False)
    env.reset(seed=0)
    ego = env.unwrapped.world.ego
    ego.position = ego.position + np.array([0.0, 1.7])  # 1.7 m right of the lane centre
    ego.on_state_update()
    _, _, _, _, info = env.step(np.array([0.0, 0.0]))
    d = info["reward_terms"]["d_perp"]
    assert d == pytest.approx(1.7, abs=0.1)
    w = env.unwrapped.config.rewards
    assert info["reward_terms"]["r_dev"] == pytest.approx(-w.alpha_dev * (d - 0.5))


def test_red_light_run_is_an_event():
    env = make_env("SignalizedJunction", render_cameras=False)
    # Find a seed whose light is red when the ego gets there driving flat out.
    for seed in range(10):
        env.reset(seed=seed)
        light = next(l for l in env.unwrapped.world.road.rules.lights
                     if l.lane_index == env.unwrapped.world.ego.lane_index)
        kinds = []
        for _ in range(120):
            _, _, term, trunc, info = env.step(np.array([0.0, 0.6]))
            kinds += [e["type"] for e in info["events"]]
            if env.unwrapped.world.ego.lane_index != light.lane_index or term or trunc:
                break
        if light.state(env.unwrapped.world.time) == "red" or "red_light" in kinds:
            if "red_light" in kinds:
                return
    pytest.fail("no seed produced a red-light event when driving through")


def test_stop_sign_roll_through_is_an_event_and_expert_stops():
    env = make_env("StopSign", render_cameras=False)
    env.reset(seed=0)
    kinds = []
    for _ in range(200):
        _, _, term, trunc, info = env.step(np.array([0.0, 0.3]))
        kinds += [e["type"] for e in info["events"]]
        if term or trunc or env.unwrapped.world.ego.lane_index[0].startswith("ir"):
            break
    assert "stop_sign" in kinds
    _, _, events, _, infos = drive(make_env("StopSign", render_cameras=False), seed=0)
    assert "stop_sign" not in [e["type"] for e in events]
    assert min(i["ego"]["speed"] for i in infos) < 0.5


def test_emergency_vehicle_blocked_is_an_event():
    env = make_env("YieldToEmergencyVehicle", render_cameras=False)
    env.reset(seed=0)
    kinds = []
    for _ in range(300):  # keep the lane at cruise speed: the ambulance gets stuck behind
        _, _, term, trunc, info = env.step(np.array([0.0, 0.05]))
        kinds += [e["type"] for e in info["events"]]
        if term or trunc:
            break
    assert "yield_emergency_vehicle" in kinds


def test_background_vehicles_never_reverse_and_obey_red_lights():
    env = make_env("SignalizedJunction", render_cameras=False)
    env.reset(seed=2)
    world = env.unwrapped.world
    ex = Expert()
    ex.reset(world, 2)
    rules = world.road.rules
    for _ in range(300):
        env.step(ex.act(world))
        for v in world.road.vehicles:
            assert v.speed >= 0.0
            if v is world.ego:
                continue
            for light in rules.on_lane(v.lane_index):
                if hasattr(light, "green") and light.state(world.time) == "red":
                    s = v.lane.local_coordinates(v.position)[0]
                    # Nobody is more than a metre past a red stop line it had not already crossed at yellow.
                    assert not (light.s_stop + 1.0 < s - v.LENGTH / 2 < light.s_stop + 3.0 and v.speed > 6.0)


def test_scenario_extra_actor_helpers():
    env = make_env("HardBrake", render_cameras=False)
    env.reset(seed=0)
    world = env.unwrapped.world
    n = len(world.road.vehicles)
    v = spawn_vehicle(world, world.ego.lane_index, 5.0, 3.0, rng=np.random.default_rng(0))
    assert len(world.road.vehicles) == n + 1 and v.actor_id > 0


def test_custom_rig_is_validated_and_used():
    from crispdrive.sim.cameras import CameraRig, CameraSpec

    rig = CameraRig((CameraSpec("FRONT", 0.8, 0.0, 1.6, 0.0, 90.0, 48, 32),
                     CameraSpec("BACK", -2.0, 0.0, 1.6, 180.0, 90.0, 48, 32)))
    env = make_env("HardBrake", rig=rig.to_dict())
    obs, _ = env.reset(seed=0)
    assert obs["images"].shape == (2, 32, 48, 3)
    bad = rig.to_dict()
    bad["cameras"][0]["x"] = 3.5  # mount radius over 3 m
    with pytest.raises(ValueError, match="3"):
        make_env("HardBrake", rig=bad)
    many = {"cameras": [dict(rig.to_dict()["cameras"][0], name=f"C{k}") for k in range(9)]}
    with pytest.raises(ValueError, match="8"):
        make_env("HardBrake", rig=many)


def test_bad_seeds_complex_actions_and_steps_after_the_end_are_refused():
    env = make_env("HardBrake", SimConfig(image_width=32, image_height=32, render_cameras=False))
    for bad in (True, -1, 1.5, "3"):
        with pytest.raises(ValueError, match="the seed must be None or an integer >= 0"):
            env.reset(seed=bad)
    env.reset(seed=np.int64(3))
    with pytest.raises(ValueError, match="complex"):
        env.step(np.array([0.1 + 1j, 0.0]))
    with pytest.raises(ValueError, match="complex"):
        env.step([0.1 + 0j, 0.0])
    done = False
    for _ in range(2000):  # full throttle into the braking car: a collision ends the episode
        _, _, term, trunc, _ = env.step([0.0, 1.0])
        if term or trunc:
            done = True
            break
    assert done
    with pytest.raises(RuntimeError, match="the episode has ended"):
        env.step([0.0, 0.0])
    env.reset(seed=3)  # a reset starts the next one
    env.step([0.0, 0.0])
