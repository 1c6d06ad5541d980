"""The embedded driving simulator: highway-env roads and traffic, crispdrive's scenarios, surround-view cameras."""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from .config import RelevanceConfig, RewardWeights, SimConfig
from .scenarios import SCENARIO_NAMES, get_scenario, parse_scenarios

ENV_NAMESPACE = "crispdrive"


def env_id(scenario: str) -> str:
    return f"{ENV_NAMESPACE}/{scenario}-v0"


def make_env(scenario: str, config: SimConfig | dict | None = None, render_mode: str | None = None,
             **overrides: Any):
    """A `CrispDriveEnv` for one scenario type (validated; unknown names list the known ones)."""
    from .env import CrispDriveEnv

    get_scenario(scenario)
    return CrispDriveEnv(scenario=scenario, config=config, render_mode=render_mode, **overrides)


def register_envs() -> None:
    for name in SCENARIO_NAMES:
        if env_id(name) not in gym.registry:
            gym.register(id=env_id(name), entry_point="crispdrive.sim.env:CrispDriveEnv",
                         kwargs={"scenario": name}, max_episode_steps=None)


register_envs()

__all__ = ["SimConfig", "RewardWeights", "RelevanceConfig", "SCENARIO_NAMES", "make_env", "env_id",
           "register_envs", "parse_scenarios", "get_scenario"]
