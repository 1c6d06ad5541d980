"""The exported function in PyTorch (no onnx needed): the style features are the style space's, and the step with
the driver's bookkeeping is the PolicyAgent's step."""

from __future__ import annotations

import numpy as np
import torch

from crispdrive.deploy.export import synthetic_observations, untrained_agent
from crispdrive.deploy.graph import AgentStep, StyleFeatures
from crispdrive.policy.actor_critic import style_tensor
from crispdrive.core.style import StyleSpace


def test_style_features_are_the_style_spaces():
    space = StyleSpace()
    s = torch.linspace(0, 1, 21)
    got = torch.cat([StyleFeatures(space)(x[None]) for x in s])
    want = style_tensor(space, s)[1]
    assert got.dtype == torch.float32 and torch.allclose(got, want, atol=1e-6, rtol=0)


def test_the_step_is_the_agents_step():
    """AgentStep with a driver's phase bookkeeping in torch gives the PolicyAgent's actions and windows exactly."""
    agent = untrained_agent("debug", "debug")
    with torch.no_grad():
        agent.ac.actor[-1].weight.mul_(100)
    step = AgentStep.from_agent(agent)
    assert step.state_dim == sum(w for _, w in step.state_fields) and not any(
        n.startswith("prior") for n, _ in step.state_fields)
    agent.setup(0.8)
    slots, executed = [None] * agent.stride, []
    for t, obs in enumerate(synthetic_observations(2 * agent.stride * step.context, 6, 32)):
        ref = agent.act(obs)
        ph = t % agent.stride
        if slots[ph] is None:
            state, valid, prev = torch.zeros(step.context, step.state_dim), torch.zeros(step.context), torch.zeros(1, 2)
        else:
            state, valid = slots[ph]
            prev = torch.stack(executed[-agent.stride:]).mean(0)
        with torch.no_grad():
            a, state, valid = step(torch.from_numpy(obs.images), torch.from_numpy(obs.extrinsics),
                                   torch.tensor([obs.speed]), torch.tensor([obs.command]),
                                   torch.from_numpy(obs.target_point)[None], prev, torch.tensor([0.8]), state, valid)
        slots[ph] = (state, valid)
        executed = (executed + [a])[-agent.stride:]
        np.testing.assert_allclose(a[0].numpy(), ref, atol=1e-6)
        n = len(agent.slots[ph])
        assert int(valid.sum()) == n
        rows = torch.cat([torch.cat([getattr(st, f) for f, _ in step.state_fields], -1) for st in agent.slots[ph]])
        assert (state[-n:] - rows).abs().max() <= 1e-6, float((state[-n:] - rows).abs().max())
