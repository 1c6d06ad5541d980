"""What the report asks of a trained world model: a fresh real-vs-imagined camera strip (the logic of
`world_model.visualize.rollout_strip` / `world_model.pixels.pixel_rollout_strip`, called, not copied) and the relevance
weights of its posterior over interactive episodes, drawn over the BEV of the simulator re-run to the same step.

Relevance: the posterior of the model is run over a whole recorded episode (its cached latents on the latent path,
its images through the model's VAE on the pixel path); at each step the relevance module gives the attention A_t,
the soft relevance rho_t and the weights A^r_t behind the ego-relevant summary over the N_reg regions of the latent
map — region j being row-major cell j of the simulator's ego-centred BEV label grid (sim/labels.py: row 0 far front,
column 0 far left, +-grid_extent metres). The episode is replayed in the simulator from its (scenario, seed) with
its recorded actions (the simulator is deterministic) to draw the BEV of the chosen step, ego up, over the same
+-grid_extent metres, so cell j of the heatmap lies on the ground it describes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# Interactive scenarios first (paper Fig. S1 shows a crossing pedestrian and an oncoming vehicle asking for the lane).
INTERACTIVE = ("PedestrianCrossing", "InvadingOncoming", "YieldToEmergencyVehicle", "CutIn", "HighwayMerge",
               "OppositeRedLightRunner", "UnprotectedLeftTurn", "HardBrake")
CONTEXT = 5


class Skip(Exception):
    """A part of the report that cannot be made from the inputs; the message says why (shown in the report)."""


def _control_hz(meta: dict) -> float:
    from ..data.timescale import episode_control_hz

    return episode_control_hz(meta)


def _load(run: Path):
    from ..world_model.checkpoint import load_world_model, load_world_model_vae

    wm = run / "world_model"
    if not (wm / "ckpt" / "latest.json").is_file():
        raise Skip(f"{run}: no world-model checkpoint (world_model/ckpt/latest.json)")
    model = load_world_model(wm, device="cpu")
    vae = load_world_model_vae(wm, device="cpu")
    model.eval()
    return model, vae


# ------------------------------------------------------------------------------------------------- camera strip


def camera_strip(run: Path, data: Path | None, out_png: Path, horizon_s: float = 10.0, every_s: float = 1.0,
                 context: int = CONTEXT, seed: int = 0) -> dict:
    """Render a fresh real-vs-imagined strip of the run's newest world model on the longest episode (the episode
    `rollout_strip` picks), out to `horizon_s` seconds of imagination where the episode is long enough."""
    import torch

    from ..data.format import scan_episodes

    if data is None:
        raise Skip("no --data: the real frames of the strip come from the dataset")
    model, vae = _load(run)
    cams = tuple(range(model.cfg.num_cameras))
    pixels = model.cfg.recon_target == "pixels"
    src = data if pixels else run / "world_model" / "latents"
    if not src.is_dir():
        raise Skip(f"{src}: no latent cache of the run (it holds the latents the strip's rollout starts from)")
    recs = scan_episodes(src)
    if not recs:
        raise Skip(f"{src}: no episodes")
    rec = max(recs, key=lambda r: r.length)  # the episode both strip functions choose
    if not (data / rec.path.name).is_file():
        raise Skip(f"--data {data}: has no episode {rec.path.name} (the run's world model was trained on another "
                   "dataset; pass the dataset it was trained on)")
    from ..data.timescale import model_grid
    from ..world_model.checkpoint import frame_stride

    hz = float(model.cfg.model_hz)  # the strip's steps are world-model steps (crispdrive.data.timescale)
    horizon = max(1, int(round(horizon_s * hz)))
    every = max(1, int(round(every_s * hz)))
    n_model = len(model_grid(rec.length, frame_stride(model)))
    used = min(n_model, context + horizon) - context
    if used < 1:
        raise Skip(f"episode {rec.path.name} has {n_model} model steps, too short for {context} context steps")
    torch.manual_seed(seed)
    with torch.no_grad():
        if pixels:
            from ..world_model.pixels import pixel_rollout_strip

            pixel_rollout_strip(model, vae, data, out_png, context=context, horizon=horizon, cameras=cams,
                                every=every)
        else:
            from ..world_model.visualize import rollout_strip

            rollout_strip(model, vae, src, data, out_png, context=context, horizon=horizon, cameras=cams,
                          every=every)
    names = list(rec.meta.get("camera_names") or [f"cam {c}" for c in cams])
    return {"png": out_png, "episode": rec.path.name, "scenario": rec.scenario, "seed": rec.seed,
            "length": rec.length, "context": context, "horizon_steps": used, "requested_steps": horizon,
            "every": every, "hz": hz, "steps": list(range(0, context + used, every)),
            "row_labels": [f"{names[c] if c < len(names) else c} {kind}" for c in cams for kind in ("real", "model")],
            "path": "pixels" if pixels else "latent", "trained_on": True}


# ------------------------------------------------------------------------------------------------- relevance


@dataclass
class RelevanceScene:
    scenario: str
    seed: object
    episode: str
    step: int
    hz: float
    bev: np.ndarray  # (P, P, 3) ego-up BEV over +-extent m
    extent: float
    maps: dict[str, np.ndarray]  # "attention", "rho", "w_r" -> (G, G) at the step
    labels_dist: np.ndarray  # (G, G)
    labels_ttc: np.ndarray
    stats: dict
    replay_error_m: float
    kind: str  # relevance variant


def _pick_step(labels: np.ndarray, ttc: np.ndarray, min_step: int) -> int | None:
    """The step with the most labelled regions (TTC labels count double), the earliest on ties; None if none."""
    score = 2 * ttc.reshape(len(ttc), -1).sum(1) + labels.reshape(len(labels), -1).sum(1)
    score[:min_step] = 0
    if score.max(initial=0) <= 0:
        return None
    return int(np.argmax(score))


def relevance_stats(att: np.ndarray, rho: np.ndarray | None, y: np.ndarray) -> dict:
    """Over all steps with at least one labelled region: attention mass on the labelled regions divided by their
    share of the grid (1 = no preference), and mean rho on labelled vs unlabelled regions. att, rho (T, N); y (T, N)."""
    m = y.reshape(len(y), -1) > 0
    keep = m.any(1) & ~m.all(1)
    if not keep.any():
        return {"steps": 0}
    a, m = att[keep], m[keep]
    lift = (a * m).sum(1) / m.mean(1)
    out = {"steps": int(keep.sum()), "attention_lift": float(lift.mean()),
           "labelled_share": float(m.mean())}
    if rho is not None:
        r = rho[keep]
        out["rho_labelled"] = float(r[m].mean())
        out["rho_unlabelled"] = float(r[~m].mean())
    return out


def _episode_inputs(model, vae, rec, pixels: bool):
    """Latent maps (1, T, N, C, h, w) the model observes at its rate (phase 0, crispdrive.data.timescale), the rest
    of the episode's model steps, and (the control-rate steps, the control step of each model step) for the BEV
    replay."""
    import torch

    from ..data.timescale import interval_starts, model_grid, to_model_steps
    from ..world_model.checkpoint import frame_stride

    from ..data.format import read_static, read_window
    from ..world_model.latent_cache import encode_frames

    keys = ["prev_action", "is_first", "action", "ego", "rel_grid_dist", "rel_grid_ttc", "agents", "agents_mask",
            "speed", "command", "target_point"]
    have = set(rec.steps)
    if "lat_mean" in have and not pixels:
        keys.append("lat_mean")
    elif "images" in have:
        keys.append("images")
    else:
        raise Skip(f"{rec.path.name}: neither cached latents nor images to observe")
    missing = [k for k in keys if k not in have]
    if missing:
        raise Skip(f"{rec.path.name}: lacks {missing}")
    control = read_window(rec.path, 0, rec.length, keys)
    stride = frame_stride(model)
    grid = model_grid(rec.length, stride)
    w = to_model_steps(control, 0, grid, interval_starts(grid), stride)
    if "lat_mean" in w:
        lat = torch.as_tensor(np.asarray(w["lat_mean"], np.float32))
    else:
        mean, _ = encode_frames(vae, np.asarray(w["images"]))
        lat = torch.as_tensor(mean)
    ext = torch.as_tensor(read_static(rec.path, ["extrinsics"])["extrinsics"]).float()[None]
    return lat[None], ext, w, (control, grid)


def _posterior_relevance(model, lat, ext, w):
    import torch

    from ..world_model.losses import batch_measurements

    prev = torch.as_tensor(w["prev_action"]).float()[None]
    first = torch.as_tensor(w["is_first"]).bool()[None]
    meas = None
    if model.cfg.use_measurements:
        meas = batch_measurements({k: torch.as_tensor(np.asarray(w[k]))[None]
                                   for k in ("speed", "command", "target_point")})
    traj = model.observe(lat, ext, prev, first, meas)
    rel = model.relevance(traj.z_ego[:, 0], traj.z_env[:, 0])  # (T, N_reg) each
    return {k: (None if getattr(rel, k) is None else getattr(rel, k).numpy())
            for k in ("attention", "rho", "w_r")}


def _replay_bev(rec, step: int, actions: np.ndarray, ego_rows: np.ndarray, extent: float, pixels: int = 256):
    """Re-run the recorded episode in the simulator to `step` and draw its ego-up BEV (+- extent m), relevant
    agents outlined as sim/visualize.py outlines them."""
    from ..sim import make_env
    from ..sim.config import SimConfig
    from ..sim.render_bev import render_bev
    from ..sim.visualize import relevance_highlight

    meta = rec.meta
    cfg = SimConfig.from_dict(meta["sim_config"]) if meta.get("sim_config") else SimConfig()
    env = make_env(meta["scenario"], config=cfg, render_cameras=False, render_semantic=False)
    try:
        _obs, info = env.reset(seed=int(meta["seed"]))
        for t in range(step):
            _obs, _r, term, trunc, info = env.step(np.asarray(actions[t], np.float64))
            if term or trunc:
                break
        u = env.unwrapped
        e = u.ego_vector(info)
        err = float(np.hypot(*(e[:2] - ego_rows[min(step, len(ego_rows) - 1), :2])))
        boxes = u._boxes(include_ego=False)
        highlight = relevance_highlight(env, info)
        bev = render_bev(u._static, boxes, u._ego_pose(), extent_m=extent, pixels=pixels,
                         route=u.world.route.points, highlight=highlight)
    finally:
        env.close()
    return bev, err


def relevance_scenes(run: Path, data: Path | None, max_scenes: int = 2, seed: int = 0) -> list[RelevanceScene]:
    """Up to `max_scenes` interactive episodes (different scenarios, in the order of INTERACTIVE), each at its step
    with the most labelled regions."""
    import torch

    from ..data.format import scan_episodes
    from ..world_model.losses import label_grid

    model, vae = _load(run)
    cfg = model.cfg
    if not hasattr(model, "relevance") or getattr(cfg, "architecture", "two_branch") != "two_branch":
        raise Skip(f"the run's world model ({getattr(cfg, 'architecture', '?')}) has no relevance decomposition")
    if cfg.relevance.kind in ("undivided", "split"):
        raise Skip(f"the run's relevance variant '{cfg.relevance.kind}' has no spatial weights (uniform attention)")
    pixels = cfg.recon_target == "pixels"
    latents = run / "world_model" / "latents"
    if not pixels and latents.is_dir():
        recs = scan_episodes(latents)
    elif data is not None:
        recs = scan_episodes(data)
    else:
        raise Skip("no --data and no latent cache in the run: nothing to observe")
    g = int(round(math.sqrt(cfg.n_reg)))
    if g * g != cfg.n_reg:
        raise Skip(f"n_reg={cfg.n_reg} is not a square grid")
    by_scen: dict[str, list] = {}
    for r in recs:
        by_scen.setdefault(r.scenario or "", []).append(r)
    order = [s for s in INTERACTIVE if s in by_scen] + sorted(s for s in by_scen if s not in INTERACTIVE)
    scenes: list[RelevanceScene] = []
    for scen in order:
        if len(scenes) >= max_scenes:
            break
        for rec in sorted(by_scen[scen], key=lambda r: (str(r.seed), r.path.name)):
            if not rec.meta.get("scenario") or rec.meta.get("seed") is None or "rel_grid_dist" not in rec.steps:
                continue
            w0 = None
            try:
                lat, ext, w0, (wc, grid) = _episode_inputs(model, vae, rec, pixels)
            except Skip:
                continue
            try:  # the labels as the loss sees them: max-pooled to the latent map's grid when it is coarser
                yd = label_grid(torch.as_tensor(np.asarray(w0["rel_grid_dist"])), cfg.n_reg).numpy() \
                    .reshape(-1, g, g) > 0
                yt = label_grid(torch.as_tensor(np.asarray(w0["rel_grid_ttc"])), cfg.n_reg).numpy() \
                    .reshape(-1, g, g) > 0
            except ValueError:
                continue  # label grid and latent map do not align
            step = _pick_step(yd | yt, yt, min_step=CONTEXT * 2)  # a model step
            if step is None:
                continue
            torch.manual_seed(seed)
            with torch.no_grad():
                rel = _posterior_relevance(model, lat, ext, w0)
            y = (yd | yt).reshape(len(yd), -1)
            stats = relevance_stats(rel["attention"], rel["rho"], y)
            extent = float(((rec.meta.get("sim_config") or {}).get("relevance") or {}).get("grid_extent", 32.0))
            # the BEV is replayed at the control rate, to the control step of the model step
            bev, err = _replay_bev(rec, int(grid[step]), np.asarray(wc["action"]), np.asarray(wc["ego"]), extent)
            maps = {k: v[step].reshape(g, g) for k, v in rel.items() if v is not None}
            scenes.append(RelevanceScene(scen, rec.seed, rec.path.name, int(grid[step]), _control_hz(rec.meta), bev,
                                         extent,
                                         maps, yd[step], yt[step], stats, err, cfg.relevance.kind))
            break
    if not scenes:
        raise Skip("no episode with labelled (distance / TTC relevant) regions to show")
    return scenes


# ------------------------------------------------------------------------------------------------- road maps


def road_map(scenario: str, seed: int, center: tuple[float, float], extent: float, pixels: int = 640):
    """The road layout of route (scenario, seed), non-rotated (world +x up, +y right), centred on `center`, no actors;
    and the route's polyline."""
    from ..sim import make_env
    from ..sim.render_bev import render_bev
    from ..sim.scene import Boxes, EgoPose

    env = make_env(scenario, render_cameras=False, render_semantic=False)
    try:
        env.reset(seed=int(seed))
        u = env.unwrapped
        # render_bev always draws the ego: give it a sub-pixel footprint at the map centre
        bev = render_bev(u._static, Boxes.empty(), EgoPose(float(center[0]), float(center[1]), 0.0),
                         extent_m=extent, pixels=pixels, ego_size=(1e-3, 1e-3), ego_up=False)
        route = np.asarray(u.world.route.points, float)[:, :2]
    finally:
        env.close()
    return bev, route
