"""The Bench2Drive connection's own costs on this machine (one thread):

- the agent's camera preprocessing per control step: six 1600x900 BGRA frames -> 64x64 RGB by area averaging
  (bgra_resized_to_rgb), against the naive channel swap on the full frame before the resize, and with the JPEG q20
  round trip (`jpeg_quality: 20`); the policy step after it is bench_policy.py's "policy latency";
- GNSS -> metres and the route planner per control step (geo.GeoReference, RoutePlanner on a 200-m route);
- the importer's throughput on a synthetic clip of 1600x900 JPEGs (q20, random pixels: larger files than real ones,
  so decoding is slower than on real clips).

    python benchmarks/bench_bench2drive.py [--frames 10] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from crispdrive.data.bench2drive import (RoutePlanner, bgra_resized_to_rgb, convert_clip, jpeg_roundtrip,  # noqa: E402
                                         resize_rgb)
from crispdrive.integrations.bench2drive.geo import GeoReference  # noqa: E402


def timed(fn, repeat: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t0) / repeat


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=10, help="frames of the synthetic clip to import")
    ap.add_argument("--repeats", type=int, default=10, help="timed repeats of the preprocessing (10; 5 for the others)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.frames < 1 or args.repeats < 1:
        ap.error(f"--frames {args.frames} and --repeats {args.repeats} must be >= 1")
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (900, 1600, 4), dtype=np.uint8) for _ in range(6)]

    def preprocess(mode: str):
        for f in frames:
            if mode == "bgra":  # what the agent does without jpeg_quality
                bgra_resized_to_rgb(f, (64, 64))
            elif mode == "jpeg":
                resize_rgb(jpeg_roundtrip(f[:, :, 2::-1], 20), (64, 64))
            else:  # the naive path: swap channels on the full frame, then resize
                resize_rgb(f[:, :, 2::-1], (64, 64))

    res = {"machine": platform.node(), "threads": 1}
    res["preprocess_ms"] = 1e3 * timed(lambda: preprocess("bgra"), args.repeats)
    res["preprocess_naive_ms"] = 1e3 * timed(lambda: preprocess("naive"), max(1, args.repeats // 2))
    res["preprocess_jpeg20_ms"] = 1e3 * timed(lambda: preprocess("jpeg"), max(1, args.repeats // 2))
    geo = GeoReference(49.0, 8.0)
    pts = np.stack([np.linspace(0, 200, 5), np.zeros(5)], 1)
    planner = RoutePlanner(pts, [4] * 5)
    ll = geo.to_latlon(50.0, 0.3)
    res["route_ms"] = 1e3 * timed(lambda: planner.step(geo.to_xy(ll[0], ll[1])), 1000)
    from tests.data.b2d_synthetic import write_clip

    with tempfile.TemporaryDirectory() as tmp:
        clip = write_clip(Path(tmp), frames=args.frames, size=(1600, 900))
        t0 = time.perf_counter()
        ep = convert_clip(clip, image_size=64)
        dt = time.perf_counter() - t0
    res["import_frames_per_s"] = ep.length / dt
    for k, v in res.items():
        print(f"{k:24s} {v:.2f}" if isinstance(v, float) else f"{k:24s} {v}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
