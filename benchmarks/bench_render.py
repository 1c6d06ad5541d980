"""Renderer throughput: 6 cameras (Bench2Drive rig) at 64x64 and 128x128, a 4-lane road and ~15 vehicle boxes.

    python benchmarks/bench_render.py                 # prints frames/s (a "frame" = all 6 cameras)
    python benchmarks/bench_render.py --example out.png   # also saves a 6-camera atlas + BEV picture
    python benchmarks/bench_render.py --seconds 0.2 --sizes 32 --bev-reps 2 --json F   # a smoke test

Numbers depend on the OpenGL driver (Mesa llvmpipe on CPU-only machines; set LP_NUM_THREADS to control its
rasteriser threads).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run from a checkout too

from crispdrive.sim.cameras import CameraRig
from crispdrive.sim.render_bev import render_bev, semantic_to_rgb, tile_images
from crispdrive.sim.render_gl import MultiCameraRenderer
from crispdrive.sim.scene import Boxes, EgoPose, Semantic, StaticScene

LANE_W = 4.0


def _quads(x0, x1, y0, y1, z) -> np.ndarray:
    """Axis-aligned rectangles [x0,x1]x[y0,y1] (arrays) at height z -> (2*len, 3, 3) triangles."""
    x0, x1, y0, y1 = (np.atleast_1d(np.asarray(a, np.float32)) for a in (x0, x1, y0, y1))
    x0, x1, y0, y1 = np.broadcast_arrays(x0, x1, y0, y1)
    zz = np.full_like(x0, z)
    a = np.stack([x0, y0, zz], -1)
    b = np.stack([x1, y0, zz], -1)
    c = np.stack([x1, y1, zz], -1)
    d = np.stack([x0, y1, zz], -1)
    t1 = np.stack([a, b, c], 1)
    t2 = np.stack([a, c, d], 1)
    return np.concatenate([t1, t2]).astype(np.float32)


def toy_scene(seed: int = 0, n_vehicles: int = 15, x_range=(-300.0, 500.0)) -> tuple[StaticScene, Boxes, EgoPose]:
    """A straight 4-lane road along +x (lane centres y = -4, 0, 4, 8), dashed/solid markings, random vehicles,
    the ego at the origin in lane y = 0."""
    rng = np.random.default_rng(seed)
    xs = np.arange(x_range[0], x_range[1], 10.0)
    parts = []
    road = _quads(xs, xs + 10.0, -2 - LANE_W, 8 + LANE_W / 2, 0.01)
    parts.append(StaticScene(road, np.tile([[0.38, 0.38, 0.40]], (len(road), 1)).astype(np.float32),
                             np.full(len(road), Semantic.ROAD, np.uint8)))
    mk = []
    for y in (-6.0, 10.0):  # solid edges
        mk.append(_quads(xs, xs + 10.0, y - 0.08, y + 0.08, 0.02))
    dash = np.arange(x_range[0], x_range[1], 12.0)
    for y in (-2.0, 2.0, 6.0):
        mk.append(_quads(dash, dash + 4.0, y - 0.07, y + 0.07, 0.02))
    mk = np.concatenate(mk)
    parts.append(StaticScene(mk, np.ones((len(mk), 3), np.float32), np.full(len(mk), Semantic.LANE_MARKING, np.uint8)))
    static = StaticScene.concat(parts)

    lanes = rng.choice([-4.0, 0.0, 4.0, 8.0], n_vehicles)
    vx = rng.uniform(-60, 80, n_vehicles)
    vx[np.abs(vx) < 7] += 15.0  # keep clear of the ego
    centers = np.stack([vx, lanes + rng.normal(0, 0.2, n_vehicles), np.full(n_vehicles, 0.75)], 1)
    sizes = np.tile([[4.6, 2.0, 1.5]], (n_vehicles, 1))
    yaws = rng.normal(0, 0.05, n_vehicles)
    colors = rng.uniform(0.15, 0.95, (n_vehicles, 3))
    boxes = Boxes(centers.astype(np.float32), sizes.astype(np.float32), yaws.astype(np.float32),
                  colors.astype(np.float32), np.full(n_vehicles, Semantic.VEHICLE, np.uint8))
    return static, boxes, EgoPose(0.0, 0.0, 0.0)


def bench(width: int, height: int, semantic: bool, seconds: float = 2.0) -> float:
    static, boxes, ego = toy_scene()
    with MultiCameraRenderer(CameraRig.bench2drive(width, height)) as r:
        r.set_static(static)
        for _ in range(10):
            r.render(ego, boxes, semantic=semantic)
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            # move the ego a little every frame so nothing is cached by accident
            r.render(EgoPose(0.1 * (n % 50), 0.0, 0.001 * (n % 7)), boxes, semantic=semantic)
            n += 1
        return n / (time.perf_counter() - t0)


def bench_bev(pixels: int = 256, reps: int = 50) -> float:
    """Milliseconds per BEV picture."""
    static, boxes, ego = toy_scene()
    route = np.stack([np.linspace(0, 100, 50), np.zeros(50)], 1)
    render_bev(static, boxes, ego, pixels=pixels, route=route, highlight={0: (255, 0, 0)})
    t0 = time.perf_counter()
    for _ in range(reps):
        render_bev(static, boxes, ego, pixels=pixels, route=route, highlight={0: (255, 0, 0)})
    return (time.perf_counter() - t0) / reps * 1e3


def save_example(path: str, size: int = 128) -> None:
    import imageio.v2 as imageio

    static, boxes, ego = toy_scene()
    # a marker box at ego-frame (12, +3): must be in the RIGHT half of CAM_FRONT and right of the BEV centre
    boxes = Boxes(
        np.concatenate([boxes.centers, [[12.0, 3.0, 0.75]]]).astype(np.float32),
        np.concatenate([boxes.sizes, [[2.0, 1.5, 1.5]]]).astype(np.float32),
        np.concatenate([boxes.yaws, [0.0]]).astype(np.float32),
        np.concatenate([boxes.colors, [[1.0, 0.1, 0.8]]]).astype(np.float32),
        np.concatenate([boxes.semantic, [Semantic.OBSTACLE]]).astype(np.uint8),
    )
    rig = CameraRig.bench2drive(size, size)
    with MultiCameraRenderer(rig) as r:
        r.set_static(static)
        out = r.render(ego, boxes, semantic=True)
    # arrange as seen from above: front-left, front, front-right / back-left, back, back-right
    order = [rig.index(nm) for nm in ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT",
                                      "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")]
    cams = tile_images(out.rgb[order], cols=3)
    sems = tile_images(semantic_to_rgb(out.semantic[order]), cols=3)
    left = np.concatenate([cams, np.full((4, cams.shape[1], 3), 255, np.uint8), sems])
    route = np.stack([np.linspace(0, 60, 30), np.linspace(0, 4, 30)], 1)
    bev = render_bev(static, boxes, ego, pixels=left.shape[0], route=route, highlight={len(boxes) - 1: (255, 0, 0)})
    img = np.concatenate([left, np.full((left.shape[0], 4, 3), 255, np.uint8), bev], 1)
    imageio.imwrite(path, img)
    print(f"wrote {path} ({img.shape[1]}x{img.shape[0]})")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=2.0, help="timed seconds per camera configuration")
    ap.add_argument("--sizes", default="64,128", help="camera resolutions (square), comma-separated")
    ap.add_argument("--bev-reps", type=int, default=50, help="timed BEV pictures")
    ap.add_argument("--example", default=None, help="save an example atlas + BEV PNG here")
    ap.add_argument("--json", default=None, help="also write the figures here")
    args = ap.parse_args(argv)
    try:
        sizes = [int(x) for x in args.sizes.split(",") if x]
    except ValueError:
        sizes = []
    if not sizes or any(x < 8 for x in sizes):
        ap.error(f"--sizes {args.sizes!r} must be comma-separated resolutions >= 8")
    if args.seconds <= 0 or args.bev_reps < 1:
        ap.error(f"--seconds ({args.seconds}) must be > 0 and --bev-reps ({args.bev_reps}) >= 1")
    static, boxes, _ = toy_scene()
    print(f"scene: {static.triangles.shape[0]} static triangles, {len(boxes)} boxes; rig: Bench2Drive 6 cameras")
    out: dict = {"triangles": int(static.triangles.shape[0]), "boxes": len(boxes), "cameras": []}
    for res in sizes:
        for sem in (False, True):
            fps = bench(res, res, sem, args.seconds)
            out["cameras"].append({"size": res, "semantic": sem, "frames_per_s": fps, "ms_per_frame": 1e3 / fps})
            print(f"6 cams {res}x{res} {'rgb+semantic' if sem else 'rgb         '}: {fps:8.1f} frames/s "
                  f"({1e3 / fps:.2f} ms/frame)")
    out["bev_256_ms"] = bench_bev(reps=args.bev_reps)
    print(f"BEV 256x256 (numpy): {out['bev_256_ms']:.2f} ms/frame")
    if args.example:
        save_example(args.example)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
