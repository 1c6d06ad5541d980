"""The road-user map (agent_map.py): its targets from the semantic masks, its decoder channel, its two terms (the
map's BCE and the road-user cells' weight in the reconstruction), present only when weighted, and the data it asks for."""

from __future__ import annotations

import pytest
import torch

from crispdrive.core.style import StyleSpace
from crispdrive.sim.scene import Semantic
from crispdrive.world_model.agent_map import SEMANTIC_KEY, agent_cells, agent_map_bce, cell_weights
from crispdrive.world_model.baselines import SingleBranchWorldModel, single_branch_loss
from crispdrive.world_model.config import get_preset
from crispdrive.world_model.losses import mse, world_model_loss
from crispdrive.world_model.model import WorldModel
from crispdrive.world_model.train import step_keys

from .synthetic import fit_steps
from .test_model import HW, batch

BUILD = {"two_branch": (WorldModel, world_model_loss), "single_branch": (SingleBranchWorldModel, single_branch_loss)}
PX = 4 * HW  # mask pixels per side: 4 x 4 pixels per latent cell


def test_cells_hold_vehicles_and_pedestrians_only():
    sem = torch.full((2, PX, PX), int(Semantic.ROAD), dtype=torch.uint8)
    sem[0, 1, 1] = Semantic.VEHICLE  # cell (0, 0)
    sem[0, 13, 6] = Semantic.PEDESTRIAN  # cell (3, 1)
    sem[0, 8, 8] = Semantic.TRAFFIC_SIGN  # not a road user
    sem[1, 5, 9] = Semantic.OBSTACLE  # a cone is not a road user either
    y = agent_cells(sem, HW)
    assert y.shape == (2, HW, HW) and y.dtype == torch.float32
    expect = torch.zeros(2, HW, HW)
    expect[0, 0, 0] = expect[0, 3, 1] = 1
    assert torch.equal(y, expect)
    assert agent_cells(sem[None, None], HW).shape == (1, 1, 2, HW, HW)  # leading dims kept


def test_bad_masks_are_named():
    with pytest.raises(ValueError, match="uint8"):
        agent_cells(torch.zeros(PX, PX), HW)
    with pytest.raises(ValueError, match="multiple of 4"):
        agent_cells(torch.zeros(PX + 2, PX, dtype=torch.uint8), HW)


def test_bce_sums_cells_and_skips_padded_steps():
    target = torch.zeros(3, 2, 1, HW, HW)
    target[0, 0, 0, 1, 1] = 1
    good = (target * 2 - 1) * 20  # confident and right
    assert agent_map_bce(good, target).item() < 1e-6
    bad = -good
    full = agent_map_bce(bad, target).item()
    assert full == pytest.approx(20 * HW * HW, rel=1e-3)  # every cell wrong by ~20 nats, summed over cells
    mask = torch.ones(3, 2)
    mask[1:] = 0  # only steps of the first row count: the same per-step sum
    assert agent_map_bce(bad, target, mask).item() == pytest.approx(full, rel=1e-6)


def test_an_error_on_a_road_user_costs_more():
    target = torch.zeros(1, 1, 1, HW, HW)
    target[..., 2, 2] = 1
    w = cell_weights(target, 9.0)  # (T, B, N, 1, h, w): broadcast over the latent channels
    assert w.shape == (1, 1, 1, 1, HW, HW)
    pred = torch.zeros(1, 1, 1, 3, HW, HW)
    on_car, on_road = pred.clone(), pred.clone()
    on_car[..., 2, 2] = 1
    on_road[..., 0, 0] = 1
    assert mse(on_car, pred, weight=w).item() == pytest.approx(3 * 10.0)
    assert mse(on_road, pred, weight=w).item() == pytest.approx(3 * 1.0)
    pix = torch.zeros(1, 1, 1, 3, 2 * HW, 2 * HW)  # the pixel path: each cell's weight covers its pixels
    pix_err = pix.clone()
    pix_err[..., 4:6, 4:6] = 1
    assert mse(pix_err, pix, weight=w).item() == pytest.approx(3 * 4 * 10.0)
    with pytest.raises(ValueError, match="do not tile"):
        mse(torch.zeros(1, 1, 1, 3, 6, 6), torch.zeros(1, 1, 1, 3, 6, 6), weight=w)


def with_masks(bt, seed=0):
    """A batch with semantic masks: one vehicle per camera whose cell wanders over the window."""
    g = torch.Generator().manual_seed(seed)
    b, t, n = bt["lat_mean"].shape[:3]
    sem = torch.full((b, t, n, PX, PX), int(Semantic.ROAD), dtype=torch.uint8)
    rows = torch.randint(0, PX, (b, t, n), generator=g)
    cols = torch.randint(0, PX, (b, t, n), generator=g)
    for i in range(b):
        for k in range(t):
            for c in range(n):
                sem[i, k, c, rows[i, k, c], cols[i, k, c]] = Semantic.VEHICLE
    return {**bt, SEMANTIC_KEY: sem}


@pytest.mark.parametrize("arch", sorted(BUILD))
def test_the_map_is_absent_at_zero_weight_and_trains_when_weighted(arch):
    cls, loss = BUILD[arch]
    torch.manual_seed(0)
    plain = cls(get_preset("debug").override(architecture=arch), HW)
    assert plain.decoder.map_ch == 0
    e = torch.randn(3, plain.d_e)
    e_ext = plain.encoder.ext(torch.randn(plain.cfg.num_cameras, 3, 4))
    lat, logits = plain.decoder.decode(e, e_ext)
    assert logits is None and torch.equal(lat, plain.decoder(e, e_ext))
    out = loss(plain, batch(plain.cfg), StyleSpace(), torch.Generator().manual_seed(0))  # no masks needed
    assert not any(k.endswith("/agents") for k in out.terms)

    torch.manual_seed(0)
    m = cls(get_preset("debug").override(architecture=arch, alpha_agent_map=1.0), HW)
    lat, logits = m.decoder.decode(e, e_ext)
    assert lat.shape == (3, m.cfg.num_cameras, m.cfg.vae_latent_ch, HW, HW)
    assert logits.shape == (3, m.cfg.num_cameras, HW, HW)
    bt = with_masks(batch(m.cfg, b=4, t=8))

    def reaches_the_encoder(model):
        assert model.encoder.w_v.weight.grad.abs().sum() > 0  # the map's error reaches the encoder

    first, last = fit_steps(m, loss, bt, on_first_backward=reaches_the_encoder)
    assert "post/agents" in first and "prior/agents" in first
    assert last["post/agents"] < 0.5 * first["post/agents"], (first["post/agents"], last["post/agents"])


def test_the_cell_weight_alone_changes_the_reconstruction_term():
    torch.manual_seed(0)
    cfg = get_preset("debug")
    bt = with_masks(batch(cfg))
    plain = WorldModel(cfg, HW)
    weighted = WorldModel(cfg.override(agent_recon_weight=50.0), HW)
    weighted.load_state_dict(plain.state_dict())  # no map channel: the same weights
    assert weighted.decoder.map_ch == 0
    torch.manual_seed(1)  # the same posterior and prior samples for both
    a = world_model_loss(plain, bt, StyleSpace(), torch.Generator().manual_seed(0)).terms
    torch.manual_seed(1)
    b = world_model_loss(weighted, bt, StyleSpace(), torch.Generator().manual_seed(0)).terms
    assert b["post/recon"] > 1.2 * a["post/recon"]
    assert b["post/reward"] == pytest.approx(a["post/reward"])
    assert "post/agents" not in b


def test_missing_masks_and_bad_weights_are_named_and_step_keys_ask_for_masks_only_when_weighted():
    torch.manual_seed(0)
    m = WorldModel(get_preset("debug").override(alpha_agent_map=1.0), HW)
    with pytest.raises(ValueError, match="--semantic"):
        world_model_loss(m, batch(m.cfg), StyleSpace(), torch.Generator().manual_seed(0))
    for name in ("alpha_agent_map", "agent_recon_weight"):
        for bad in (-1.0, float("nan")):
            with pytest.raises(ValueError, match=name):
                get_preset("debug").override(**{name: bad})
    cfg = get_preset("debug")
    assert get_preset("paper").alpha_agent_map == 0 and get_preset("paper").agent_recon_weight == 0  # the paper's L_w
    assert SEMANTIC_KEY not in step_keys(cfg)
    assert SEMANTIC_KEY in step_keys(cfg.override(alpha_agent_map=1.0))
    assert SEMANTIC_KEY in step_keys(cfg.override(agent_recon_weight=1.0, recon_target="pixels"))


def test_the_stages_that_collect_know_when_the_masks_are_needed():
    cfg = get_preset("demo")
    assert not cfg.needs_semantic  # the default recipe reads no masks: collections stay as small as before
    assert cfg.override(alpha_agent_map=1.0).needs_semantic
    assert cfg.override(agent_recon_weight=1.0).needs_semantic
    assert cfg.override(vae_agent_weight=1.0).needs_semantic and not cfg.override(vae_agent_weight=1.0).uses_agent_map
