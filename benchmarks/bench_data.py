"""Benchmark of the episode format and the window dataset.

Builds a synthetic dataset shaped like the real one (6 cameras x 64x64x3 uint8 images per step, ~300 steps per
episode, plus the usual low-dimensional keys) whose images are rendered like the simulator's (flat-shaded road,
lane markings, vehicles, sky, 2x2 supersampled edges) so that compression ratios are realistic, then prints

  * bytes on disk per step, and write throughput, for several zlib levels;
  * windows/s read: cold (no chunk cache), warm (LRU cache), read_window() per call, and a DataLoader with workers.

Usage:  .venv/bin/python benchmarks/bench_data.py [--episodes 6] [--steps 300] [--seq-len 64] [--quick] [--json F]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from crispdrive.data.dataset import WindowDataset, make_loader
from crispdrive.data.format import (
    DEFAULT_CHUNK_LEN,
    DEFAULT_COMPRESSLEVEL,
    Episode,
    read_window,
    scan_episodes,
    write_episode,
)


def render_cameras(T: int, n_cam: int, H: int, W: int, seed: int = 0) -> np.ndarray:
    """(T, n_cam, H, W, 3) uint8 frames of a flat-shaded driving scene seen by cameras at different yaws."""
    rng = np.random.default_rng(seed)
    ss = 2  # supersampling factor (the simulator renders with multisampling)
    Hs, Ws = H * ss, W * ss
    yy, xx = np.meshgrid(np.arange(Hs, dtype=np.float32) + 0.5, np.arange(Ws, dtype=np.float32) + 0.5,
                         indexing="ij")
    horizon = 0.45 * Hs
    below = yy > horizon + 0.5
    dy = np.maximum(yy - horizon, 0.5)
    depth = (0.6 * Hs) / dy  # metres-ish along the ground plane for rows below the horizon
    sky_t = np.clip(yy / horizon, 0, 1)[..., None]
    sky = (1 - sky_t) * np.array([90, 140, 215], np.float32) + sky_t * np.array([185, 205, 235], np.float32)
    fog = np.clip(depth / 40.0, 0, 1)[..., None]
    grass = (1 - fog) * np.array([70, 115, 55], np.float32) + fog * np.array([150, 170, 150], np.float32)
    asphalt = (1 - fog) * np.array([80, 80, 85], np.float32) + fog * np.array([150, 160, 170], np.float32)
    paint = (1 - fog) * np.array([235, 235, 225], np.float32) + fog * np.array([170, 180, 185], np.float32)

    out = np.empty((T, n_cam, H, W, 3), np.uint8)
    speed = rng.uniform(0.6, 1.4)  # metres per step
    n_veh = 4
    veh_lat = rng.choice([-1.0, 0.0, 1.0], size=(n_cam, n_veh)) * 3.5 + rng.normal(0, 0.3, (n_cam, n_veh))
    veh_z0 = rng.uniform(6, 60, size=(n_cam, n_veh))
    veh_v = rng.uniform(-0.5, 0.5, size=(n_cam, n_veh))
    veh_col = rng.integers(30, 230, size=(n_cam, n_veh, 3)).astype(np.float32)
    n_bld = 6
    bld_lat = rng.choice([-1.0, 1.0], size=(n_cam, n_bld)) * rng.uniform(9, 20, size=(n_cam, n_bld))
    bld_z0 = rng.uniform(0, 90, size=(n_cam, n_bld))
    bld_size = np.stack([rng.uniform(2, 6, (n_cam, n_bld)), rng.uniform(3, 12, (n_cam, n_bld))], axis=-1)
    bld_col = rng.integers(60, 200, size=(n_cam, n_bld, 3)).astype(np.float32)
    for c in range(n_cam):
        yaw_shift = (c - (n_cam - 1) / 2) * 0.9 * Ws  # a different part of the scene per camera
        for t in range(T):
            curve = 0.15 * np.sin(0.01 * t + c)
            lateral = 0.8 * np.sin(0.03 * t)  # ego weaving inside its lane
            # ground-plane lateral coordinate (metres) of each pixel
            lat = (xx - Ws / 2 - yaw_shift * 0.02) * depth / (0.6 * Hs) * 4.0 + lateral + curve * depth
            img = np.where(below[..., None], grass, sky)
            road = below & (np.abs(lat) < 5.25)
            img = np.where(road[..., None], asphalt, img)
            phase = (depth + speed * t) % 6.0
            dashes = below & (np.abs(np.abs(lat) - 1.75) < 0.12) & (phase < 3.0)
            edges = below & (np.abs(np.abs(lat) - 5.1) < 0.12)
            img = np.where((dashes | edges)[..., None], paint, img)
            # roadside buildings and vehicles: boxes standing on the ground, far ones first
            zb = (bld_z0[c] - speed * t) % 90.0 + 4.0
            z = np.concatenate([veh_z0[c] + veh_v[c] * t, zb])
            lats = np.concatenate([veh_lat[c], bld_lat[c]])
            sizes = np.concatenate([np.tile([[0.9, 1.5]], (n_veh, 1)), bld_size[c]])
            cols = np.concatenate([veh_col[c], bld_col[c]])
            for i in np.argsort(-z):
                if not 3.0 < z[i] < 80.0:
                    continue
                y_bot = horizon + 0.6 * Hs / z[i]
                scale = (y_bot - horizon) / (0.6 * Hs) * (0.6 * Hs) / 4.0  # pixels per metre at that depth
                x_mid = Ws / 2 + yaw_shift * 0.02 + (lats[i] - lateral - curve * z[i]) * scale
                half_w, height = sizes[i, 0] * scale, sizes[i, 1] * scale
                box = (np.abs(xx - x_mid) < half_w) & (yy < y_bot) & (yy > y_bot - height)
                roof = box & (yy < y_bot - 0.6 * height)
                img = np.where(box[..., None], cols[i], img)
                img = np.where(roof[..., None], cols[i] * 0.6, img)
            small = img.reshape(H, ss, W, ss, 3).mean(axis=(1, 3))
            out[t, c] = np.clip(small + 0.5, 0, 255).astype(np.uint8)
    return out


def make_episode(images: np.ndarray, seed: int, semantic: bool = True) -> Episode:
    """An episode with the real recorder's keys; low-dimensional content is smooth/sparse like real signals."""
    rng = np.random.default_rng(seed)
    T = images.shape[0]
    A, G, K = 16, 16, 12

    def smooth(*shape: int) -> np.ndarray:
        return np.cumsum(rng.normal(0, 0.05, size=(T, *shape)), axis=0).astype(np.float32)

    action = np.clip(smooth(2), -1, 1)
    prev_action = np.zeros_like(action)
    prev_action[1:] = action[:-1]
    reward = smooth()
    reward[0] = 0
    flags = {k: np.zeros(T, bool) for k in ("is_first", "is_last", "is_terminal")}
    flags["is_first"][0] = flags["is_last"][-1] = True
    agents_mask = np.zeros((T, A), bool)
    agents_mask[:, : rng.integers(3, A)] = True
    agents = smooth(A, 10) * agents_mask[..., None]
    grid = np.zeros((T, G, G), np.float32)
    cells = rng.integers(0, G, size=(T, 6, 2))
    for j in range(6):
        grid[np.arange(T), cells[:, j, 0], cells[:, j, 1]] = rng.uniform(0, 1, T).astype(np.float32)
    steps = {
        "images": images,
        "action": action,
        "prev_action": prev_action,
        "reward": reward,
        **{f"rt_{n}": smooth() for n in ("n_pass", "v_parallel", "collision", "offroad", "lane", "speed",
                                          "comfort", "progress", "ttc", "red_light", "route", "heading")},
        **flags,
        "ego": smooth(K),
        "agents": agents,
        "agents_mask": agents_mask,
        "rel_dist": agents_mask & (rng.random((T, A)) < 0.1),
        "rel_ttc": agents_mask & (rng.random((T, A)) < 0.05),
        "rel_grid_dist": grid,
        "rel_grid_ttc": (grid * 255).astype(np.uint8),
        "command": rng.integers(0, 4, size=T).astype(np.int64),
        "target_point": smooth(2),
    }
    if semantic:
        # piecewise-constant class ids with the same edges as the images
        steps["semantic"] = (images.astype(np.uint16).sum(-1) // 97 % 8).astype(np.uint8)
    n_cam = images.shape[1]
    static = {"extrinsics": rng.normal(size=(n_cam, 3, 4)).astype(np.float32),
              "intrinsics": rng.normal(size=(n_cam, 3, 3)).astype(np.float32)}
    meta = {"scenario": "bench", "seed": seed, "camera_names": [f"cam{i}" for i in range(n_cam)]}
    return Episode(steps, static, meta)


def key_bytes(paths: list[Path]) -> dict[str, int]:
    import zipfile

    out: dict[str, int] = {}
    for p in paths:
        with zipfile.ZipFile(p) as zf:
            for info in zf.infolist():
                parts = info.filename.split("/")
                k = parts[1] if parts[0] == "steps" else parts[0]
                out[k] = out.get(k, 0) + info.compress_size + 30 + 46 + 2 * len(info.filename)
    return out


def bench_reads(root: Path, seq_len: int, n: int, batch: int, workers: int, keys=None) -> dict[str, float]:
    rng = np.random.default_rng(0)
    res: dict[str, float] = {}
    recs = scan_episodes(root)
    picks = [(recs[int(rng.integers(len(recs)))],) for _ in range(n)]
    t = time.perf_counter()
    for (r,) in picks:
        s = int(rng.integers(0, r.length - seq_len + 1))
        read_window(r.path, s, seq_len, keys)
    res["read_window (open file per call)"] = n / (time.perf_counter() - t)

    cold = WindowDataset(root, seq_len, keys, cache_bytes=0)
    idx = rng.integers(0, len(cold), size=n)
    t = time.perf_counter()
    for i in idx:
        cold[int(i)]
    res["WindowDataset, no cache (cold)"] = n / (time.perf_counter() - t)

    warm = WindowDataset(root, seq_len, keys)
    for i in range(len(warm)):
        warm[i]
    t = time.perf_counter()
    for i in idx:
        warm[int(i)]
    res["WindowDataset, 256 MiB cache (warm)"] = n / (time.perf_counter() - t)
    res["_warm_hit_rate"] = warm.cache.hits / max(1, warm.cache.hits + warm.cache.misses)
    res["_warm_cache_mib"] = warm.cache.current_bytes / 2**20

    ds = WindowDataset(root, seq_len, keys)
    loader = make_loader(ds, batch, shuffle=True, seed=0, num_workers=workers)
    for rounds, label in ((1, "first epoch incl. worker start-up"), (max(1, -(-n // len(ds))), "later epochs, warm")):
        got, t = 0, time.perf_counter()
        for _ in range(rounds):
            for b in loader:
                got += len(b["reward"])
        res[f"DataLoader batch={batch} workers={workers}, {label}"] = got / (time.perf_counter() - t)
    return res


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--cams", type=int, default=6)
    ap.add_argument("--hw", type=int, default=64)
    ap.add_argument("--seq-len", type=int, default=64)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--reads", type=int, default=200)
    ap.add_argument("--levels", default="1,3,6,9")
    ap.add_argument("--no-semantic", action="store_true")
    ap.add_argument("--dataset", type=Path, help="benchmark reads of an existing dataset instead")
    ap.add_argument("--quick", action="store_true", help="tiny sizes, for a smoke test")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args(argv)
    if args.quick:
        args.episodes, args.steps, args.reads, args.levels = 2, 80, 20, "1,6"
    for name in ("episodes", "steps", "cams", "hw", "seq_len", "batch", "reads"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} {getattr(args, name)} must be >= 1")
    if args.workers < 0:
        ap.error(f"--workers {args.workers} must be >= 0")
    if args.dataset is None and args.seq_len > args.steps:
        ap.error(f"--seq-len {args.seq_len} must be <= --steps {args.steps}")
    try:
        levels = [int(x) for x in args.levels.split(",")]
    except ValueError:
        levels = []
    if not levels or not all(0 <= lv <= 9 for lv in levels):
        ap.error(f"--levels {args.levels!r} must be comma-separated zlib levels in 0..9")
    out: dict = {}

    if args.dataset is not None:
        recs = scan_episodes(args.dataset)
        steps = sum(r.length for r in recs)
        print(f"{args.dataset}: {len(recs)} episodes, {steps} steps, "
              f"{sum(r.n_bytes for r in recs) / steps:,.0f} bytes/step on disk")
        out = {"dataset": str(args.dataset), "episodes": len(recs), "steps": steps,
               "reads": bench_reads(args.dataset, args.seq_len, args.reads, args.batch, args.workers)}
        for k, v in out["reads"].items():
            print(f"  {k:<64s} {v:10.1f}")
        return _write(out, args.json)

    print(f"synthetic dataset: {args.episodes} episodes x {args.steps} steps, {args.cams} cameras x "
          f"{args.hw}x{args.hw}x3 uint8, semantic={'no' if args.no_semantic else 'yes'}, chunk_len="
          f"{DEFAULT_CHUNK_LEN}; default zlib level {DEFAULT_COMPRESSLEVEL}; {os.cpu_count()} CPUs")
    t = time.perf_counter()
    n_distinct = min(args.episodes, 2)
    renders = [render_cameras(args.steps, args.cams, args.hw, args.hw, seed=s) for s in range(n_distinct)]
    eps = [make_episode(renders[i % n_distinct], seed=i, semantic=not args.no_semantic)
           for i in range(args.episodes)]
    print(f"rendered {n_distinct} distinct image sequences in {time.perf_counter() - t:.1f}s")
    raw_step = sum(a.nbytes for a in eps[0].steps.values()) / args.steps
    img_step = eps[0].steps["images"].nbytes / args.steps
    print(f"raw bytes/step: {raw_step:,.0f} (images {img_step:,.0f})")
    out.update({"episodes": args.episodes, "steps": args.steps, "raw_bytes_per_step": raw_step, "levels": {}})
    total_steps = args.episodes * args.steps
    tmp = Path(tempfile.mkdtemp(prefix="bench_data_"))
    try:
        print(f"\n{'zlib level':>10s} {'bytes/step':>11s} {'images':>9s} {'semantic':>9s} {'rest':>8s} "
              f"{'ratio':>6s} {'write steps/s':>14s} {'cold windows/s':>15s}")
        roots = {}
        for level in levels:
            root = tmp / f"level{level}"
            t = time.perf_counter()
            paths = [write_episode(root, ep, compresslevel=level) for ep in eps]
            wt = time.perf_counter() - t
            size = sum(p.stat().st_size for p in paths)
            kb = key_bytes(paths)
            img = kb.get("images", 0) / total_steps
            sem = kb.get("semantic", 0) / total_steps
            rest = size / total_steps - img - sem
            cold = WindowDataset(root, args.seq_len, cache_bytes=0)
            rng = np.random.default_rng(0)
            t = time.perf_counter()
            n_cold = max(10, args.reads // 2)
            for i in rng.integers(0, len(cold), size=n_cold):
                cold[int(i)]
            cold_rate = n_cold / (time.perf_counter() - t)
            print(f"{level:>10d} {size / total_steps:>11,.0f} {img:>9,.0f} {sem:>9,.0f} {rest:>8,.0f} "
                  f"{raw_step * total_steps / size:>6.1f} {total_steps / wt:>14,.0f} {cold_rate:>15.1f}")
            roots[level] = root
            out["levels"][level] = {"bytes_per_step": size / total_steps, "image_bytes_per_step": img,
                                    "semantic_bytes_per_step": sem, "ratio": raw_step * total_steps / size,
                                    "write_steps_per_s": total_steps / wt, "cold_windows_per_s": cold_rate}
        level = DEFAULT_COMPRESSLEVEL if DEFAULT_COMPRESSLEVEL in roots else max(roots)
        print(f"\nreads at level {level}, seq_len={args.seq_len}, all keys (windows/s):")
        out["read_level"] = level
        out["reads_all_keys"] = bench_reads(roots[level], args.seq_len, args.reads, args.batch, args.workers)
        for k, v in out["reads_all_keys"].items():
            if k.startswith("_"):
                continue
            print(f"  {k:<64s} {v:10.1f}")
        print(f"\nreads at level {level}, seq_len={args.seq_len}, keys=images+action+reward+flags (windows/s):")
        keys = ["images", "action", "prev_action", "reward", "is_first", "is_last", "is_terminal"]
        out["reads_some_keys"] = bench_reads(roots[level], args.seq_len, args.reads, args.batch, args.workers, keys)
        for k, v in out["reads_some_keys"].items():
            if k.startswith("_"):
                continue
            print(f"  {k:<64s} {v:10.1f}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return _write(out, args.json)


def _write(out: dict, path: Path | None) -> dict:
    if path is not None:
        path.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
