"""A real crispdrive command alone and side by side, with the default torch threads and with `--threads`.

`bench_contention.py` measures the slowdown of two torch processes on a fixed synthetic workload; this script times
a real stage the same way, to size the `crispdrive --threads N` switch: the command alone (default threads, then
`--threads T`), then `--jobs` copies at once with the default threads, then at once with `--threads T` each. Each
job gets its own run directory: `{run}` in the command is replaced by it, and `--seed-run SRC` copies SRC's
`world_model/vae` and `world_model/latents` into it first (so a `train-world-model` job times the dynamics only).
Wall seconds per job; the figure is the time until all jobs are done, against running them one after another.

    python benchmarks/bench_threads.py --threads 1 --jobs 2 --seed-run RUN -- \\
        train-world-model --data DATA --preset demo --run {run} --set steps=30 --quiet
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SEEDED = ("vae", "latents")  # the parts of SRC/world_model a job starts from


def _prepare(where: Path, seed_run: Path | None) -> Path:
    if where.exists():
        shutil.rmtree(where)
    where.mkdir(parents=True)
    if seed_run is not None:
        for part in SEEDED:
            src = seed_run / "world_model" / part
            if src.exists():
                shutil.copytree(src, where / "world_model" / part)
    return where


def _start(command: list[str], run: Path, threads: int | None) -> subprocess.Popen:
    flags = [] if threads is None else ["--threads", str(threads)]
    args = [sys.executable, "-m", "crispdrive.cli.main", *flags, *(a.replace("{run}", str(run)) for a in command)]
    return subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _timed(command: list[str], runs: list[Path], threads: int | None) -> list[float]:
    """Start one job per run directory at once; each job's wall seconds."""
    t0 = time.perf_counter()
    procs = [_start(command, run, threads) for run in runs]
    out = [0.0] * len(procs)
    for i, p in enumerate(procs):
        _, err = p.communicate()
        out[i] = time.perf_counter() - t0
        if p.returncode != 0:
            raise SystemExit(f"bench_threads: job {i} failed (exit {p.returncode}): {err.strip()[-800:]}")
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=1, help="torch threads per job in the --threads variant")
    ap.add_argument("--jobs", type=int, default=2, help="copies run at once")
    ap.add_argument("--seed-run", type=Path, help="a run whose world_model/vae and latents each job starts from")
    ap.add_argument("--work", type=Path, help="where the jobs' run directories go (default: a temporary directory)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    ap.add_argument("command", nargs=argparse.REMAINDER, help="-- then the crispdrive command, with {run}")
    args = ap.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        ap.error("give the crispdrive command after --")
    if args.threads < 1 or args.jobs < 1:
        ap.error(f"--threads {args.threads} / --jobs {args.jobs}: must be at least 1")
    if args.seed_run is not None and not (args.seed_run / "world_model").is_dir():
        ap.error(f"--seed-run {args.seed_run}: no world_model/ there")
    work = args.work or Path(tempfile.mkdtemp(prefix="bench-threads-"))

    def runs(tag: str, n: int) -> list[Path]:
        return [_prepare(work / f"{tag}{k}", args.seed_run) for k in range(n)]

    alone = _timed(command, runs("alone", 1), None)[0]
    alone_t = _timed(command, runs("alone_t", 1), args.threads)[0]
    together = _timed(command, runs("together", args.jobs), None)
    together_t = _timed(command, runs("together_t", args.jobs), args.threads)
    res = {"command": command, "jobs": args.jobs, "threads": args.threads,
           "alone_s": alone, "alone_threads_s": alone_t, "together_s": together, "together_threads_s": together_t,
           "serial_s": args.jobs * alone,
           "all_done_ratio_default": max(together) / (args.jobs * alone),
           "all_done_ratio_threads": max(together_t) / (args.jobs * alone)}
    print(f"alone {alone:.1f} s (default threads), {alone_t:.1f} s (--threads {args.threads})")
    print(f"{args.jobs} at once, default threads: {', '.join(f'{t:.1f}' for t in together)} s; "
          f"--threads {args.threads}: {', '.join(f'{t:.1f}' for t in together_t)} s")
    print(f"all done after x{res['all_done_ratio_default']:.2f} (default) / x{res['all_done_ratio_threads']:.2f} "
          f"(--threads {args.threads}) of the time one after the other ({res['serial_s']:.1f} s)")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)
    return res


if __name__ == "__main__":
    main()
