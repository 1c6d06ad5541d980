"""Shared pieces of the synthetic episodes the world-model tests write."""

from __future__ import annotations

import numpy as np


def road_records(rng: np.random.Generator, T: int, agents: int = 3) -> dict[str, np.ndarray]:
    """The road-user step records the lead readout reads (alpha_lead > 0): ego x, y, yaw and `agents` road users
    with world x, y in columns 2, 3 of `sim.env.AGENT_FEATURES`."""
    return {"ego": rng.normal(0, 5, (T, 3)).astype(np.float32),
            "agents": rng.normal(0, 20, (T, agents, 10)).astype(np.float32),
            "agents_mask": np.ones((T, agents), bool)}


def fit_steps(model, loss, batch: dict, steps: int = 30, lr: float = 3e-3, on_first_backward=None):
    """`steps` seeded Adam updates of `model` on one fixed `batch` with `loss` (a world-model loss function);
    `on_first_backward(model)` runs after the first backward pass (gradient checks). Returns the loss terms of the
    first and the last step."""
    import torch

    from crispdrive.core.style import StyleSpace

    opt = torch.optim.Adam(model.parameters(), lr=lr)
    first = last = None
    for step in range(steps):
        torch.manual_seed(step)
        out = loss(model, batch, StyleSpace(), torch.Generator().manual_seed(step))
        opt.zero_grad()
        out.total.backward()
        if step == 0:
            first = out.terms
            if on_first_backward is not None:
                on_first_backward(model)
        opt.step()
        last = out.terms
    return first, last
