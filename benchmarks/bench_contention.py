"""Two torch trainings on one small machine: how much each slows the other, and what the OpenMP wait policy does.

Issue 25 asks why a `make demo` ran three times slower beside other jobs. Each process here runs the same small
training loop (the shapes of a world-model update at the demo preset: a 3x3 convolution over 48 feature maps of
64 x 8 x 8, then a recurrence of small matrix products at batch 8, backward and Adam) with `--threads` torch threads,
first alone, then `--copies` of it at once; its rate is iterations per second of wall time, measured after a warm-up.
Variants: the default environment, `OMP_WAIT_POLICY=PASSIVE` (OpenMP's idle threads sleep instead of spinning) and
one thread per process. The figure is the ratio of a process's rate beside the others to its rate alone, per variant,
all in one run.

    python benchmarks/bench_contention.py [--iters 60] [--copies 2] [--threads 2] [--json F]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

# name -> (environment added, torch threads per process; None: --threads)
VARIANTS = {"default": ({}, None), "passive": ({"OMP_WAIT_POLICY": "PASSIVE"}, None), "one_thread": ({}, 1)}


def workload(iters: int, threads: int) -> float:
    """Iterations per second of the training loop (after 5 warm-up iterations)."""
    import torch

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    conv = torch.nn.Sequential(torch.nn.Conv2d(64, 64, 3, padding=1), torch.nn.SiLU(), torch.nn.Conv2d(64, 64, 3,
                                                                                                       padding=1))
    cell = torch.nn.GRUCell(256, 256)
    head = torch.nn.Linear(256, 64 * 8 * 8 // 16)
    params = [*conv.parameters(), *cell.parameters(), *head.parameters()]
    opt = torch.optim.Adam(params, lr=1e-4)
    x = torch.randn(48, 64, 8, 8)
    seq = torch.randn(16, 8, 256)

    def step() -> None:
        f = conv(x).mean()
        h = torch.zeros(8, 256)
        out = []
        for t in range(seq.shape[0]):
            h = cell(seq[t] + f, h)
            out.append(head(h))
        loss = torch.stack(out).pow(2).mean() + f.pow(2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(5):
        step()
    t0 = time.perf_counter()
    for _ in range(iters):
        step()
    return iters / (time.perf_counter() - t0)


def _launch(iters: int, threads: int, env_extra: dict) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--worker", "--iters", str(iters),
                             "--threads", str(threads)], env={**os.environ, **env_extra}, stdout=subprocess.PIPE,
                            text=True)


def _rates(procs: list[subprocess.Popen]) -> list[float]:
    out = []
    for p in procs:
        stdout, _ = p.communicate(timeout=1800)
        if p.returncode != 0:
            raise RuntimeError(f"a workload process exited with {p.returncode}")
        out.append(float(json.loads(stdout.strip().splitlines()[-1])["rate"]))
    return out


def measure(iters: int, copies: int, threads: int) -> dict:
    res = {"iters": iters, "copies": copies, "threads": threads, "cpus": os.cpu_count(), "variants": {}}
    for name, (extra, own_threads) in VARIANTS.items():
        t = own_threads or threads
        alone = _rates([_launch(iters, t, extra)])[0]
        together = _rates([_launch(iters, t, extra) for _ in range(copies)])
        res["variants"][name] = {"alone_it_per_s": alone, "together_it_per_s": together,
                                 "slowdown": alone / (sum(together) / len(together)),
                                 "throughput_ratio": sum(together) / alone}
    return res


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iters", type=int, default=60)
    ap.add_argument("--copies", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    for name in ("iters", "copies", "threads"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be >= 1")
    if args.worker:
        print(json.dumps({"rate": workload(args.iters, args.threads)}), flush=True)
        return {}
    res = measure(args.iters, args.copies, args.threads)
    print(f"{args.copies} copies x {args.threads} threads on {res['cpus']} CPUs, {args.iters} iterations each")
    print("| variant | alone it/s | each, together it/s | slowdown per process | total throughput / alone |")
    print("|---|---|---|---|---|")
    for name, v in res["variants"].items():
        print(f"| {name} | {v['alone_it_per_s']:.1f} | {', '.join(f'{r:.1f}' for r in v['together_it_per_s'])} | "
              f"x{v['slowdown']:.2f} | x{v['throughput_ratio']:.2f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
