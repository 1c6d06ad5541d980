"""Relevance pseudo-labels per agent (distance- and time-to-collision-based) and their rasterisation onto the
ego-centred BEV grid of N_reg = G x G regions that the world model's interactive latent map is aligned with.

Grid convention: ego frame (x forward, y right); row 0 is the far front, column 0 the far left; cell (r, c) covers
x in [E - (r+1)·cell, E - r·cell), y in [-E + c·cell, -E + (c+1)·cell) with E = grid_extent, cell = 2E / G.
"""

from __future__ import annotations

import numpy as np

from .config import RelevanceConfig


def time_to_collision(rel_pos: np.ndarray, rel_vel: np.ndarray, radius: float) -> np.ndarray:
    """Constant-velocity TTC of discs of combined `radius`: smallest t >= 0 with |p + v t| = radius.

    rel_pos, rel_vel: (A, 2) agent minus ego. Returns (A,) seconds; 0 when already overlapping; inf if never.
    """
    p, v = np.asarray(rel_pos, float), np.asarray(rel_vel, float)
    a = np.sum(v * v, axis=-1)
    b = 2.0 * np.sum(p * v, axis=-1)
    c = np.sum(p * p, axis=-1) - radius**2
    ttc = np.full(p.shape[0], np.inf)
    overlap = c <= 0
    ttc[overlap] = 0.0
    disc = b * b - 4 * a * c
    ok = (~overlap) & (a > 1e-9) & (disc >= 0)
    root = (-b[ok] - np.sqrt(disc[ok])) / (2 * a[ok])
    root = np.where(root >= 0, root, np.inf)
    ttc[ok] = root
    return ttc


def relevance_labels(ego_xy, ego_vel, agent_xy, agent_vel, cfg: RelevanceConfig) -> tuple[np.ndarray, np.ndarray]:
    """(distance label, TTC label), each (A,) bool."""
    if len(agent_xy) == 0:
        return np.zeros(0, bool), np.zeros(0, bool)
    rel = np.asarray(agent_xy) - np.asarray(ego_xy)
    dist = np.linalg.norm(rel, axis=1) < cfg.distance_threshold
    ttc = time_to_collision(rel, np.asarray(agent_vel) - np.asarray(ego_vel), cfg.ttc_radius) < cfg.ttc_threshold
    return dist, ttc


def to_ego_frame(xy: np.ndarray, ego_xy: np.ndarray, ego_yaw: float) -> np.ndarray:
    """World (K, 2) -> ego frame (x forward, y right)."""
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    d = np.asarray(xy, float) - np.asarray(ego_xy, float)
    return np.stack([d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c], axis=-1)


def rasterize(labels: np.ndarray, agent_xy: np.ndarray, agent_yaw: np.ndarray, agent_size: np.ndarray,
              ego_xy: np.ndarray, ego_yaw: float, cfg: RelevanceConfig) -> np.ndarray:
    """(G, G) float32 grid: 1 where the footprint (centre, corners and edge midpoints) of a labelled agent falls."""
    g = cfg.grid_size
    grid = np.zeros((g, g), np.float32)
    idx = np.flatnonzero(labels)
    if idx.size == 0:
        return grid
    offs = np.array([[0, 0], [1, 1], [1, -1], [-1, 1], [-1, -1], [1, 0], [-1, 0], [0, 1], [0, -1]], float) * 0.5
    pts = []
    for k in idx:
        l, w = agent_size[k]
        c, s = np.cos(agent_yaw[k]), np.sin(agent_yaw[k])
        local = offs * np.array([l, w])
        world = agent_xy[k] + np.stack([local[:, 0] * c - local[:, 1] * s, local[:, 0] * s + local[:, 1] * c], 1)
        pts.append(world)
    e = to_ego_frame(np.concatenate(pts), ego_xy, ego_yaw)
    cell = 2 * cfg.grid_extent / g
    rows = (np.ceil((cfg.grid_extent - e[:, 0]) / cell) - 1).astype(int)
    cols = np.floor((e[:, 1] + cfg.grid_extent) / cell).astype(int)
    ok = (rows >= 0) & (rows < g) & (cols >= 0) & (cols < g)
    grid[rows[ok], cols[ok]] = 1.0
    return grid
