import numpy as np
import pytest
import torch

from crispdrive.eval.probes import LEAD_MAX, NEAR_MAX, lead_and_nearest, mlp_probe, ridge_cells_iou, ridge_probe


def _agents(rows):
    """(1, A, 10) agent rows from (x, y) world positions (columns 2, 3)."""
    a = np.zeros((1, len(rows), 10))
    for i, (x, y) in enumerate(rows):
        a[0, i, 2:4] = x, y
    return a


def test_lead_is_the_nearest_road_user_in_the_corridor_ahead():
    ego = np.array([[10.0, 5.0, 0.0]])  # facing +x
    agents = _agents([(30.0, 5.5), (15.0, 9.0), (5.0, 5.0), (22.0, 4.0)])  # ahead 20 m, beside, behind, ahead 12 m
    y = lead_and_nearest(ego, agents, np.ones((1, 4), bool))
    assert y[0, 0] == pytest.approx(12.0 / LEAD_MAX)
    assert y[0, 1] == pytest.approx(5.0 / NEAR_MAX)  # the car behind, 5 m away, is the nearest


def test_lead_follows_the_ego_heading_and_the_mask():
    ego = np.array([[0.0, 0.0, np.pi / 2]])  # facing +y: a car at (0, 8) is ahead, one at (8, 0) is beside
    agents = _agents([(8.0, 0.0), (0.0, 8.0)])
    assert lead_and_nearest(ego, agents, np.array([[True, True]]))[0, 0] == pytest.approx(8.0 / LEAD_MAX)
    masked = lead_and_nearest(ego, agents, np.array([[True, False]]))  # the car ahead is padding
    assert masked[0, 0] == pytest.approx(1.0) and masked[0, 1] == pytest.approx(8.0 / NEAR_MAX)
    none = lead_and_nearest(ego, agents, np.zeros((1, 2), bool))
    assert none.tolist() == [[1.0, 1.0]]


def test_lead_and_nearest_names_mismatched_shapes():
    with pytest.raises(ValueError, match="same steps"):
        lead_and_nearest(np.zeros((2, 3)), np.zeros((3, 4, 10)), np.ones((3, 4), bool))


def test_probes_recover_a_linear_target_and_not_noise():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(600, 5, generator=g)
    y = torch.stack([x @ torch.tensor([1.0, -2.0, 0.5, 0.0, 0.0]), torch.randn(600, generator=g)], 1)
    (lin, noise), lam = ridge_probe(x[:400], y[:400], x[400:], y[400:])
    assert lin > 0.99 and noise < 0.05 and lam in (1.0, 10.0, 100.0, 1000.0, 10000.0)
    lin_m, noise_m = mlp_probe(x[:400], y[:400], x[400:], y[400:], steps=400)
    assert lin_m > 0.9 and noise_m < 0.1


def test_probes_name_mismatched_inputs():
    with pytest.raises(ValueError, match="do not match"):
        ridge_probe(torch.zeros(10, 3), torch.zeros(10, 2), torch.zeros(10, 4), torch.zeros(10, 2))


def test_the_cells_probe_finds_cells_an_input_holds_and_not_others():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(600, 6, generator=g)
    cells = torch.stack([x[:, 0] > 0.8, x[:, 1] < -0.8, x[:, 2] > 1.2], 1).float()  # each cell a threshold of x
    iou, lam = ridge_cells_iou(x[:400], cells[:400], x[400:], cells[400:])
    assert iou > 0.3 and lam > 0
    noise = torch.randn(600, 6, generator=g)
    blind, _ = ridge_cells_iou(noise[:400], cells[:400], noise[400:], cells[400:])
    assert blind < 0.5 * iou
    with pytest.raises(ValueError, match="do not match"):
        ridge_cells_iou(x[:400], cells[:300], x[400:], cells[400:])
