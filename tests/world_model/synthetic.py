"""Shared pieces of the synthetic episodes the world-model tests write."""

from __future__ import annotations

import numpy as np


def road_records(rng: np.random.Generator, T: int, agents: int = 3) -> dict[str, np.ndarray]:
    """The road-user step records the lead readout reads (alpha_lead > 0): ego x, y, yaw and `agents` road users
    with world x, y in columns 2, 3 of `sim.env.AGENT_FEATURES`."""
    return {"ego": rng.normal(0, 5, (T, 3)).astype(np.float32),
            "agents": rng.normal(0, 20, (T, agents, 10)).astype(np.float32),
            "agents_mask": np.ones((T, agents), bool)}
