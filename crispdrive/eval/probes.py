"""Probes of a learned state: how much of a ground-truth quantity a linear or small-MLP readout recovers (R²).

`benchmarks/probe_world_model.py` uses them to ask what the world model's state knows about the other road users:
the targets (`lead_and_nearest`) come from an episode's privileged `ego` and `agents` records, the inputs are the
world model's features, its encoder output, the observed measurements or the VAE latents. Probes are fitted on one
set of steps and scored on held-out steps; R² = 1 − MSE / Var(target) (0: no better than the held-out mean).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ..world_model import road_users
from ..world_model.road_users import LEAD_MAX, NEAR_MAX  # noqa: F401  (re-exported for the probes' users)

RIDGE_LAMBDAS = (1.0, 10.0, 100.0, 1000.0, 10000.0)


def lead_and_nearest(ego: np.ndarray, agents: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(T, 2) per step: the lead distance / 40 and the nearest road user's distance / 30 of one episode's records
    (`world_model.road_users.lead_and_nearest`, the same targets the optional auxiliary readout trains on).
    `ego` (T, ≥3), `agents` (T, A, ≥4), `mask` (T, A)."""
    ego, agents, mask = (torch.as_tensor(np.asarray(a)) for a in (ego, agents, mask))
    return road_users.lead_and_nearest(ego, agents, mask).numpy()


def r2(pred: Tensor, target: Tensor) -> float:
    """1 − MSE / Var(target) of one column."""
    return float(1 - ((pred - target) ** 2).mean() / target.var())


def _check(xtr: Tensor, ytr: Tensor, xte: Tensor, yte: Tensor) -> None:
    if xtr.dim() != 2 or xte.dim() != 2 or xtr.shape[1] != xte.shape[1] or ytr.shape[1:] != yte.shape[1:] \
            or len(xtr) != len(ytr) or len(xte) != len(yte) or len(xtr) < 2 or len(xte) < 2:
        raise ValueError(f"probe: inputs {tuple(xtr.shape)} / {tuple(xte.shape)} and targets {tuple(ytr.shape)} / "
                         f"{tuple(yte.shape)} do not match (2-D, same widths, at least 2 steps each)")


def _standardise(xtr: Tensor, xte: Tensor) -> tuple[Tensor, Tensor]:
    """Both sets scaled by the fitting set's mean and std."""
    mu, sd = xtr.mean(0), xtr.std(0) + 1e-4
    return (xtr - mu) / sd, (xte - mu) / sd


def ridge_probe(xtr: Tensor, ytr: Tensor, xte: Tensor, yte: Tensor,
                lambdas: tuple[float, ...] = RIDGE_LAMBDAS) -> tuple[list[float], float]:
    """Ridge regression on standardised inputs, closed form; the λ of `lambdas` with the best summed held-out R².
    Returns (held-out R² per target column, that λ)."""
    _check(xtr, ytr, xte, yte)
    xtr, xte = _standardise(xtr, xte)
    a = torch.cat([xtr, torch.ones(len(xtr), 1)], 1).double()
    b = torch.cat([xte, torch.ones(len(xte), 1)], 1).double()
    g, rhs = a.T @ a, a.T @ ytr.double()
    best: tuple[list[float], float] | None = None
    for lam in lambdas:
        p = (b @ torch.linalg.solve(g + lam * torch.eye(len(g), dtype=g.dtype), rhs)).float()
        scores = [r2(p[:, k], yte[:, k]) for k in range(yte.shape[1])]
        if best is None or sum(scores) > sum(best[0]):
            best = (scores, lam)
    return best


def mlp_probe(xtr: Tensor, ytr: Tensor, xte: Tensor, yte: Tensor, steps: int = 3000, hidden: int = 256,
              seed: int = 0) -> list[float]:
    """A one-hidden-layer SiLU MLP (Adam 1e-3, weight decay 1e-4, batch 256, `steps` updates, seeded) on standardised
    inputs; held-out R² per target column."""
    _check(xtr, ytr, xte, yte)
    xtr, xte = _standardise(xtr, xte)
    gen = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng(devices=[]):  # seeded initialisation without touching the caller's global RNG
        torch.manual_seed(seed)
        net = torch.nn.Sequential(torch.nn.Linear(xtr.shape[1], hidden), torch.nn.SiLU(),
                                  torch.nn.Linear(hidden, ytr.shape[1]))
    opt = torch.optim.Adam(net.parameters(), 1e-3, weight_decay=1e-4)
    for _ in range(steps):
        j = torch.randint(len(xtr), (min(256, len(xtr)),), generator=gen)
        loss = ((net(xtr[j]) - ytr[j]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        p = net(xte)
    return [r2(p[:, k], yte[:, k]) for k in range(yte.shape[1])]


def ridge_cells_iou(xtr: Tensor, ytr: Tensor, xte: Tensor, yte: Tensor,
                    lambdas: tuple[float, ...] = RIDGE_LAMBDAS) -> tuple[float, float]:
    """Ridge regression on standardised inputs to binary cell targets (the road-user map's cells,
    `world_model.agent_map.agent_cells`, one column per camera and cell); a cell is called occupied where the
    prediction exceeds 0.5. Returns (held-out IoU of the occupied cells pooled over steps and cells, the λ of
    `lambdas` giving the best one)."""
    _check(xtr, ytr, xte, yte)
    xtr, xte = _standardise(xtr, xte)
    a = torch.cat([xtr, torch.ones(len(xtr), 1)], 1).double()
    b = torch.cat([xte, torch.ones(len(xte), 1)], 1).double()
    g, rhs = a.T @ a, a.T @ ytr.double()
    truth = yte > 0.5
    best: tuple[float, float] | None = None
    for lam in lambdas:
        hit = (b @ torch.linalg.solve(g + lam * torch.eye(len(g), dtype=g.dtype), rhs)) > 0.5
        iou = float((hit & truth).sum()) / max(float((hit | truth).sum()), 1.0)
        if best is None or iou > best[0]:
            best = (iou, lam)
    return best
