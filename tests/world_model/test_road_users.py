"""The optional auxiliary lead / nearest road-user readout: its targets, its loss term (present only when alpha_lead > 0,
trained by both world models) and the data it asks for."""

from __future__ import annotations

import math

import pytest
import torch

from crispdrive.core.style import StyleSpace
from crispdrive.world_model.baselines import SingleBranchWorldModel, single_branch_loss
from crispdrive.world_model.config import get_preset
from crispdrive.world_model.losses import world_model_loss
from crispdrive.world_model.model import WorldModel
from crispdrive.sim.actors import ActorClass
from crispdrive.world_model.road_users import (LEAD_MAX, NEAR_MAX, ROAD_KEYS, lead_and_nearest, lead_step_weights,
                                              static_lead)
from crispdrive.world_model.train import step_keys

from .synthetic import fit_steps
from .test_model import HW, batch

BUILD = {"two_branch": (WorldModel, world_model_loss), "single_branch": (SingleBranchWorldModel, single_branch_loss)}


def _agent(x, y, cls=ActorClass.VEHICLE):
    row = torch.zeros(10)
    row[1], row[2], row[3] = float(cls), x, y
    return row


def with_road_users(bt, seed=0):
    """A batch with ego poses and three road users per step whose distances vary over the window."""
    g = torch.Generator().manual_seed(seed)
    b, t = bt["prev_action"].shape[:2]
    ego = torch.zeros(b, t, 3)
    ego[..., 0] = torch.arange(t).float() * 2.0
    agents = torch.zeros(b, t, 3, 10)
    agents[..., 2] = ego[..., None, 0] + torch.rand(b, t, 3, generator=g) * 50 - 10
    agents[..., 3] = torch.randn(b, t, 3, generator=g) * 3
    return {**bt, "ego": ego, "agents": agents, "agents_mask": torch.ones(b, t, 3, dtype=torch.bool)}


def test_targets_in_the_ego_frame_with_leading_dims_and_no_agents():
    # the ego at (10, 0) heading +y: a car 12 m further along +y is the lead, one 5 m behind it is the nearest
    ego = torch.tensor([[[10.0, 0.0, math.pi / 2]]])  # (1, 1, 3)
    agents = torch.stack([_agent(10, 12), _agent(10, -5), _agent(25, 0)])[None, None]  # (1, 1, 3, 10)
    y = lead_and_nearest(ego, agents, torch.ones(1, 1, 3, dtype=torch.bool))
    assert y.shape == (1, 1, 2)
    assert y[0, 0, 0].item() == pytest.approx(12 / LEAD_MAX, abs=1e-5)
    assert y[0, 0, 1].item() == pytest.approx(5 / NEAR_MAX, abs=1e-5)
    masked = lead_and_nearest(ego, agents, torch.tensor([[[False, True, True]]]))  # the lead is padding
    assert masked[0, 0, 0].item() == pytest.approx(1.0)
    empty = lead_and_nearest(ego, torch.zeros(1, 1, 0, 10), torch.zeros(1, 1, 0, dtype=torch.bool))
    assert torch.equal(empty, torch.ones(1, 1, 2))  # nobody around: both at their far values
    far = lead_and_nearest(ego, torch.stack([_agent(10, 200)])[None, None], torch.ones(1, 1, 1, dtype=torch.bool))
    assert far[0, 0, 1].item() == pytest.approx(1.0)  # clipped at 30 m
    with pytest.raises(ValueError, match="same steps"):
        lead_and_nearest(torch.zeros(2, 3), torch.zeros(3, 4, 10), torch.ones(3, 4, dtype=torch.bool))


def test_a_static_lead_is_the_nearest_in_the_corridor_and_weighs_its_steps():
    ego = torch.zeros(1, 4, 3)  # four steps at the origin, heading +x
    mask = torch.ones(1, 4, 2, dtype=torch.bool)
    rows = [[_agent(20, 0.5, ActorClass.STATIC), _agent(30, 0, ActorClass.VEHICLE)],  # the parked car leads
            [_agent(20, 0.5, ActorClass.VEHICLE), _agent(30, 0, ActorClass.STATIC)],  # a car before the blocker
            [_agent(20, 3.5, ActorClass.STATIC), _agent(-5, 0, ActorClass.STATIC)],  # beside, behind: no lead
            [_agent(39, -2.0, ActorClass.STATIC), _agent(45, 0, ActorClass.VEHICLE)]]  # at the corridor's edge
    agents = torch.stack([torch.stack(r) for r in rows])[None]  # (1, 4, 2, 10)
    assert static_lead(ego, agents, mask).tolist() == [[True, False, False, True]]
    masked = mask.clone()
    masked[0, 0, 0] = False  # the blocker's row is padding: the car behind it leads
    assert static_lead(ego, agents, masked)[0, 0].item() is False
    assert static_lead(ego, torch.zeros(1, 4, 0, 10), torch.zeros(1, 4, 0, dtype=torch.bool)).tolist() == [[False] * 4]
    bt = {"ego": ego, "agents": agents, "agents_mask": mask}
    assert lead_step_weights(bt, 0.0) is None  # every step alike
    w = lead_step_weights(bt, 10.0)
    assert w.shape == (4, 1) and w[:, 0].tolist() == [11.0, 1.0, 1.0, 11.0]  # time-major, like the targets


def test_the_static_weight_multiplies_only_the_lead_steps_of_static_road_users():
    cfg = get_preset("debug").override(alpha_lead=1.0)
    models = {}
    for w in (0.0, 10.0):
        torch.manual_seed(0)  # the weight changes no parameter: the same network twice
        models[w] = WorldModel(cfg.override(**{"loss.lead_static_weight": w}), HW)
    bt = with_road_users(batch(cfg, b=2, t=6))

    def terms(w):
        torch.manual_seed(1)  # the posterior samples draw from the global generator
        return world_model_loss(models[w], bt, StyleSpace(), torch.Generator().manual_seed(0)).terms

    assert terms(10.0) == terms(0.0)  # no static road user in the batch: nothing changes
    bt["agents"][..., 1] = float(ActorClass.STATIC)
    plain, weighted = terms(0.0), terms(10.0)
    assert weighted["post/recon"] == plain["post/recon"]  # only the lead term is weighted
    assert weighted["post/lead"] > 2.0 * plain["post/lead"]
    with pytest.raises(ValueError, match="lead_static_weight"):
        cfg.override(**{"loss.lead_static_weight": -1.0})


@pytest.mark.parametrize("arch", sorted(BUILD))
def test_the_readout_is_absent_at_zero_weight_and_trains_when_weighted(arch):
    cls, loss = BUILD[arch]
    torch.manual_seed(0)
    plain = cls(get_preset("debug").override(architecture=arch, alpha_lead=0.0), HW)
    assert plain.road_head is None
    out = loss(plain, batch(plain.cfg), StyleSpace(), torch.Generator().manual_seed(0))  # no road-user records needed
    assert not any(k.endswith("/lead") for k in out.terms)

    torch.manual_seed(0)
    m = cls(get_preset("debug").override(architecture=arch, alpha_lead=10.0), HW)
    bt = with_road_users(batch(m.cfg, b=4, t=8))

    def reaches_the_encoder(model):
        assert model.road_head.net[0].weight.grad.abs().sum() > 0
        assert model.encoder.w_v.weight.grad.abs().sum() > 0  # the readout's error reaches the encoder

    first, last = fit_steps(m, loss, bt, on_first_backward=reaches_the_encoder)
    assert "post/lead" in first and "prior/lead" in first
    assert last["post/lead"] < 0.5 * first["post/lead"], (first["post/lead"], last["post/lead"])


def test_missing_records_and_bad_weights_are_named():
    torch.manual_seed(0)
    m = WorldModel(get_preset("debug").override(alpha_lead=1.0), HW)
    bt = {k: v for k, v in batch(m.cfg).items() if k != "agents"}  # data recorded without the road users
    with pytest.raises(ValueError, match="alpha_lead"):
        world_model_loss(m, bt, StyleSpace(), torch.Generator().manual_seed(0))
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="alpha_lead"):
            get_preset("debug").override(alpha_lead=bad)


def test_step_keys_ask_for_the_road_user_records_only_when_weighted():
    cfg = get_preset("debug").override(alpha_lead=0.0)
    assert get_preset("paper").alpha_lead == 0.0  # the paper's L_w
    assert not set(ROAD_KEYS) & set(step_keys(cfg))
    assert set(ROAD_KEYS) <= set(step_keys(cfg.override(alpha_lead=1.0)))
    assert set(ROAD_KEYS) <= set(step_keys(cfg.override(alpha_lead=1.0, recon_target="pixels")))


@pytest.mark.parametrize("arch", sorted(BUILD))
def test_the_policy_may_read_the_readout_only_when_it_exists(arch):
    cls, _ = BUILD[arch]
    model = cls(get_preset("debug").override(architecture=arch, alpha_lead=10.0), HW)
    f = torch.randn(5, model.d_e)
    x = model.policy_input(f, "features_road")
    assert model.policy_input_dim("features_road") == model.d_e + 2 == x.shape[-1]
    assert torch.equal(x[:, :model.d_e], f) and torch.allclose(x[:, model.d_e:], model.road_head(f))
    plain = cls(get_preset("debug").override(architecture=arch, alpha_lead=0.0), HW)
    with pytest.raises(ValueError, match="alpha_lead > 0"):
        plain.policy_input_dim("features_road")
    with pytest.raises(ValueError, match="alpha_lead > 0"):
        plain.policy_input(f, "features_road")
