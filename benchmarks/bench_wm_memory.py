"""Peak RAM of world-model training against the size of the latent cache.

The claim checked: training memory does not grow with the dataset, because `WindowDataset` keeps only a compact
index in memory and reads windows lazily (decompressed chunks go to an LRU cache bounded by `cache_bytes`, 256 MiB by
default). Two synthetic latent caches of the preset's shapes are written, of N and factor * N episodes (random float16
latents: the worst case for compression); `train_dynamics` (crispdrive.world_model.train) runs a few updates on each
in its own subprocess, and the child's peak resident set size (ru_maxrss from os.wait4) is reported with the cache's
size on disk, the RSS right after the imports (the floor) and the bytes in the dataset's chunk cache at the end.

    python benchmarks/bench_wm_memory.py [--preset demo] [--episodes 20] [--factor 10] [--length 150]
                                         [--train-steps 30] [--threads N] [--dir DIR] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing (the child too)


AGENTS = 16  # road-user slots per step, as the recorder writes


def _maxrss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def write_cache(root: Path, cfg, episodes: int, length: int, seed: int = 0) -> Path:
    """A synthetic latent cache with every key `train_dynamics` reads (as tests/world_model/test_train.py)."""
    import numpy as np

    from crispdrive.data.format import Episode, write_episode
    from crispdrive.sim.env import AGENT_FEATURES
    from crispdrive.core.reward import RAW_NAMES

    n, c, hw, t = cfg.num_cameras, cfg.vae_latent_ch, cfg.image_size // 8, length
    rng = np.random.default_rng(seed)
    for e in range(episodes):
        steps = {
            "images": np.zeros((t, n, 2, 2, 3), np.uint8),
            "lat_mean": rng.normal(size=(t, n, c, hw, hw)).astype(np.float16),
            "action": rng.uniform(-1, 1, (t, 2)).astype(np.float32),
            "reward": np.zeros(t, np.float32),
            "is_first": np.arange(t) == 0, "is_last": np.arange(t) == t - 1,
            "is_terminal": np.zeros(t, bool),
            "rel_grid_dist": (rng.random((t, 8, 8)) < 0.2).astype(np.uint8),
            "rel_grid_ttc": (rng.random((t, 8, 8)) < 0.1).astype(np.uint8),
            "speed": rng.uniform(0, 12, t).astype(np.float32), "command": rng.integers(0, 6, t),
            "target_point": rng.normal(0, 10, (t, 2)).astype(np.float32),
            # the road-user records the lead readout reads (alpha_lead > 0, as on the debug and demo presets)
            "ego": rng.normal(0, 5, (t, 3)).astype(np.float32),
            "agents": rng.normal(0, 20, (t, AGENTS, len(AGENT_FEATURES))).astype(np.float32),
            "agents_mask": np.ones((t, AGENTS), bool),
        }
        steps["prev_action"] = np.concatenate([np.zeros((1, 2), np.float32), steps["action"][:-1]])
        for k in RAW_NAMES:
            steps[f"rt_{k}"] = rng.random(t).astype(np.float32)
        write_episode(root, Episode(steps=steps, static={"extrinsics": rng.normal(size=(n, 3, 4)).astype(np.float32)},
                                    meta={"scenario": "Synthetic", "seed": e}))
    return root


def disk_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def child(cache: str, out: str, preset: str, steps: int, threads: int) -> None:
    """Runs in the subprocess: train on `cache`, print one JSON line."""
    import torch

    if threads:
        torch.set_num_threads(threads)
    import crispdrive.world_model.train as tr
    from crispdrive.world_model.config import get_preset

    floor = _maxrss_mib()
    seen = []

    class SpyDataset(tr.WindowDataset):  # only to read the chunk cache's size after training
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            seen.append(self)

    tr.WindowDataset = SpyDataset
    cfg = get_preset(preset).override(steps=steps)
    t0 = time.perf_counter()
    m = tr.train_dynamics(cache, out, cfg, torch.device("cpu"), resume=False, progress=False, checkpoint_every=10**9)
    ds = seen[0]
    print(json.dumps({"floor_rss_mib": floor, "peak_rss_self_mib": _maxrss_mib(), "seconds": time.perf_counter() - t0,
                      "steps": m["new_steps"], "sequence_steps_per_s": m["sequence_steps_per_s"],
                      "windows": len(ds), "episodes": ds.num_episodes,
                      "chunk_cache_mib": ds.cache.current_bytes / 2**20,
                      "chunk_cache_limit_mib": ds.cache_bytes / 2**20}))


def measure(cache: Path, out: Path, preset: str, steps: int, threads: int) -> dict:
    proc = subprocess.Popen([sys.executable, __file__, "--child", str(cache), str(out), "--preset", preset,
                             "--train-steps", str(steps), "--threads", str(threads)], stdout=subprocess.PIPE, text=True)
    stdout = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"training child failed (exit {proc.returncode}) on {cache}")
    res = json.loads(stdout.strip().splitlines()[-1])
    res["peak_rss_mib"] = usage.ru_maxrss / 1024
    return res


def main(argv: list[str] | None = None) -> dict | None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="demo")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--factor", type=int, default=10)
    p.add_argument("--length", type=int, default=150, help="steps per synthetic episode")
    p.add_argument("--train-steps", type=int, default=30)
    p.add_argument("--threads", type=int, default=0,
                   help="torch threads of the training child (0: torch's choice; 1 is robust to other jobs on a "
                        "shared machine)")
    p.add_argument("--dir", default=None, help="where to write the caches (default: a temporary directory)")
    p.add_argument("--json", default=None)
    p.add_argument("--child", nargs=2, metavar=("CACHE", "OUT"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        child(args.child[0], args.child[1], args.preset, args.train_steps, args.threads)
        return None
    from crispdrive.world_model.config import get_preset

    for flag, v, lo in (("--episodes", args.episodes, 1), ("--factor", args.factor, 1),
                        ("--train-steps", args.train_steps, 1), ("--threads", args.threads, 0)):
        if v < lo:
            p.error(f"{flag} {v} must be >= {lo}")
    try:
        cfg = get_preset(args.preset)
    except ValueError as e:
        p.error(f"--preset: {e}")
    if args.length < 2:
        p.error(f"--length {args.length} must be >= 2")
    base = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="bench_wm_memory_"))
    res = {"preset": args.preset, "threads": args.threads, "batch": cfg.batch_size, "seq_len": cfg.seq_len,
           "train_steps": args.train_steps, "episode_length": args.length, "runs": []}
    try:
        for n in (args.episodes, args.episodes * args.factor):
            cache = base / f"cache-{n}"
            t0 = time.perf_counter()
            write_cache(cache, cfg, n, args.length)
            write_s = time.perf_counter() - t0
            r = measure(cache, base / f"run-{n}", args.preset, args.train_steps, args.threads)
            r.update({"cache_episodes": n, "cache_steps": n * args.length, "disk_mib": disk_bytes(cache) / 2**20,
                      "write_s": write_s})
            res["runs"].append(r)
            print(r, flush=True)
            shutil.rmtree(cache)
    finally:
        if not args.dir:
            shutil.rmtree(base, ignore_errors=True)
    small, large = res["runs"]
    res["disk_ratio"] = large["disk_mib"] / small["disk_mib"]
    res["peak_rss_ratio"] = large["peak_rss_mib"] / small["peak_rss_mib"]
    print(json.dumps(res))
    print("| episodes | steps | on disk | windows | peak RSS | RSS after imports | chunk cache at end | seq. steps/s |")
    print("|---|---|---|---|---|---|---|---|")
    for r in res["runs"]:
        print(f"| {r['cache_episodes']} | {r['cache_steps']} | {r['disk_mib']:.1f} MiB | {r['windows']} | "
              f"{r['peak_rss_mib']:.0f} MiB | {r['floor_rss_mib']:.0f} MiB | {r['chunk_cache_mib']:.1f} MiB | "
              f"{r['sequence_steps_per_s']:.0f} |")
    print(f"disk ratio {res['disk_ratio']:.2f}, peak RSS ratio {res['peak_rss_ratio']:.3f}")
    if args.json:
        Path(args.json).write_text(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
