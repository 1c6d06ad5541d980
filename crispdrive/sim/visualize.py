"""Pictures for people: the surround-view cameras, their semantic masks and the BEV with relevance labels."""

from __future__ import annotations

import numpy as np

from .render_bev import render_bev, semantic_to_rgb, tile_images

DIST_RGB = (255, 220, 0)  # distance-relevant agents
TTC_RGB = (255, 40, 200)  # TTC-relevant agents (drawn over distance-relevant)


def _upscale(img: np.ndarray, k: int) -> np.ndarray:
    return img.repeat(k, axis=-3).repeat(k, axis=-2) if k > 1 else img


def composite(env, obs: dict, info: dict, scale: int | None = None, bev_pixels: int | None = None) -> np.ndarray:
    """One image: a 2x3 grid of camera views, the same grid of semantic masks (when rendered), and the BEV with
    relevant agents outlined (yellow: distance label, magenta: TTC label)."""
    cams = obs["images"]
    n, h, w, _ = cams.shape
    scale = scale or max(1, 128 // h)
    rgb_grid = tile_images(_upscale(cams, scale), cols=3 if n > 3 else n)
    panels = [rgb_grid]
    if "semantic" in obs:
        panels.append(tile_images(_upscale(semantic_to_rgb(obs["semantic"]), scale), cols=3 if n > 3 else n))
    left = np.concatenate([p if i == 0 else np.concatenate([np.full((4, p.shape[1], 3), 255, np.uint8), p])
                           for i, p in enumerate(panels)], axis=0)
    world = env.unwrapped.world
    boxes = env.unwrapped._boxes(include_ego=False)
    highlight = relevance_highlight(env, info)
    px = bev_pixels or left.shape[0]
    bev = render_bev(env.unwrapped._static, boxes, env.unwrapped._ego_pose(), extent_m=40.0, pixels=px,
                     route=world.route.points, highlight=highlight)
    gap = np.full((left.shape[0], 4, 3), 255, np.uint8)
    if bev.shape[0] != left.shape[0]:
        pad = np.full((left.shape[0] - bev.shape[0], bev.shape[1], 3), 255, np.uint8)
        bev = np.concatenate([bev, pad])
    return np.concatenate([left, gap, bev], axis=1)


def relevance_highlight(env, info: dict) -> dict[int, tuple]:
    """BEV box index -> outline colour for the road users the relevance labels of this step mark (TTC first, then
    distance), for render_bev(..., highlight=)."""
    agent_ids = np.where(info["agents_mask"], info["agents"][:, 0], -2).astype(int)
    rel = info["relevance"]
    by_id = {}
    for k, aid in enumerate(agent_ids):
        if rel["ttc"][k]:
            by_id[aid] = TTC_RGB
        elif rel["distance"][k]:
            by_id[aid] = DIST_RGB
    return {i: by_id[o] for i, o in enumerate(env.unwrapped.box_owners) if o in by_id}
