"""A tiny trained run (debug world model and PPO policy on the simulator's Bench2Drive rig at 32 x 32) and input
data in the leaderboard's format, recorded from the simulator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from crispdrive.cli.main import main


@pytest.fixture(scope="session")
def policy_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("b2d_run")
    data, run = root / "ds", root / "run"
    assert main(["collect", "--scenarios", "HardBrake", "--episodes", "2", "--out", str(data),
                 "--image-size", "32", "--max-steps", "30", "--expert-styles", "uniform", "--quiet"]) == 0
    assert main(["train-world-model", "--data", str(data), "--preset", "debug", "--run", str(run), "--device", "cpu",
                 "--quiet", "--set", "steps=4", "--set", "vae_steps=4"]) == 0
    assert main(["train-policy", "--run", str(run), "--preset", "debug", "--device", "cpu", "--quiet",
                 "--set", "updates=1"]) == 0
    return run


@pytest.fixture(scope="session")
def recording():
    """Ticks of the simulator's CutIn route as the leaderboard hands them to an agent at 20 Hz: (input_data,
    timestamp) pairs ({id: (frame, data)}: BGRA uint8 cameras of 64 x 64, GPS [lat, lon, alt], IMU 7 floats with
    the compass, SPEED {'speed': v}), and the route as the leaderboard's GPS and world plans."""
    carla = pytest.importorskip("carla", reason="the carla client wheel is not installed (pip install "
                                                "'crispdrive[carla]')")
    from crispdrive.integrations.bench2drive.geo import GeoReference
    from crispdrive.sim import make_env
    from crispdrive.sim.config import SimConfig
    from crispdrive.sim.expert import Expert
    from crispdrive.sim.route import Command

    geo = GeoReference(49.0, 8.0)
    env = make_env("CutIn", config=SimConfig(image_width=64, image_height=64))
    try:
        obs, info = env.reset(seed=3)
        world = env.unwrapped.world
        expert = Expert()
        expert.reset(world, 3)
        route = world.route
        keep = list(range(0, len(route.points), 10)) + [len(route.points) - 1]
        gps_plan, world_plan = [], []
        for k in keep:
            x, y = (float(v) for v in route.points[k])
            lat, lon = geo.to_latlon(x, y)
            opt = Command(int(route.commands[k]))
            gps_plan.append(({"lat": float(lat), "lon": float(lon), "z": 0.0}, opt))
            world_plan.append((carla.Transform(carla.Location(x=x, y=y, z=0.0)), opt))
        ticks = []
        for step in range(6):
            e = info["ego"]
            lat, lon = geo.to_latlon(e["x"], e["y"])
            compass = (e["yaw"] + math.pi / 2) % (2 * math.pi)
            bgra = np.concatenate([obs["images"][..., ::-1], np.full(obs["images"].shape[:3] + (1,), 255, np.uint8)],
                                  -1)
            names = env.unwrapped.rig.names
            for sub in range(2):  # two 20-Hz world ticks per 10-Hz simulator step
                frame = 2 * step + sub
                data = {n: (frame, bgra[i].copy()) for i, n in enumerate(names)}
                data["GPS"] = (frame, np.array([lat, lon, 0.0]))
                data["IMU"] = (frame, np.array([0.0, 0.0, 9.81, 0.0, 0.0, 0.0, compass]))
                data["SPEED"] = (frame, {"speed": float(e["speed"])})
                ticks.append((data, 0.05 * frame))
            obs, _, term, trunc, info = env.step(expert.act(world))
            assert not (term or trunc)
    finally:
        env.close()
    return {"ticks": ticks, "gps_plan": gps_plan, "world_plan": world_plan, "geo": geo}
