"""Pictures of the simulator: a scenario's camera views, semantic masks and BEV at a chosen step of the expert's
drive (`crispdrive snapshot`), and the one example per ability the demo writes beside its summary."""

from __future__ import annotations

from pathlib import Path

ABILITY_EXAMPLES = {  # one picture per ability: (scenario, seed, step)
    "merging": ("HighwayMerge", 3, 110),
    "overtaking": ("ConstructionZoneTwoWays", 1, 170),
    "emergency_brake": ("PedestrianCrossing", 1, 90),
    "give_way": ("YieldToEmergencyVehicle", 1, 85),
    "traffic_sign": ("SignalizedJunction", 0, 150),
}


def write_snapshot(scenario: str, seed: int, step: int, out: Path, image_size: int = 64, cameras: int = 6) -> Path:
    import imageio.v3 as iio

    from ..sim import make_env
    from ..sim.expert import Expert
    from ..sim.visualize import composite

    env = make_env(scenario, render_semantic=True, image_width=image_size, image_height=image_size,
                   num_cameras=cameras)
    try:
        obs, info = env.reset(seed=seed)
        world = env.unwrapped.world
        expert = Expert()
        expert.reset(world, seed)
        for _ in range(step):
            obs, _, term, trunc, info = env.step(expert.act(world))
            if term or trunc:
                break
        img = composite(env, obs, info)
    finally:
        env.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(out, img)
    return out


__all__ = ["ABILITY_EXAMPLES", "write_snapshot"]
