"""Worker processes that never outlive their parent, and a Ctrl-C that stops them at once.

`worker_pool(n)` is a spawned `ProcessPoolExecutor` whose workers

- die with their parent: on Linux the kernel sends them SIGKILL when the parent dies (prctl PR_SET_PDEATHSIG); on
  every platform a watch thread checks the parent's pid every `WATCH_INTERVAL_S` and ends the worker when it changed
  (the parent died and the worker was re-parented) — a killed `crispdrive collect` leaves no worker writing episodes;
- ignore SIGINT: a Ctrl-C in the terminal reaches the whole process group, and the parent alone decides what it
  means (`stop_pool`: queued jobs cancelled, workers ended, finished work kept). A worker starts with SIGINT blocked
  (the parent blocks it around the start; the mask is inherited), so a Ctrl-C while it is still importing does not
  print a traceback from it either.

`stop_pool(pool)` cancels the queued jobs and ends the workers (SIGTERM, SIGKILL after a grace period); the jobs in
flight are lost, which the callers' atomic writes make safe (a job's output is complete or absent).
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor

PR_SET_PDEATHSIG = 1  # linux/prctl.h
WATCH_INTERVAL_S = 0.5
STOP_GRACE_S = 3.0


class Interrupted(KeyboardInterrupt):
    """Ctrl-C stopped a stage; the message says what was kept (`crispdrive` prints it and exits with 130)."""


def interrupted_training(what: str, step: int, total: int, ckpt) -> Interrupted:
    """The Interrupted of a training loop stopped after `step` of `total` updates, naming the newest checkpoint on
    disk in `ckpt` (read now: the signal may have landed while one was being written)."""
    from .checkpoint import checkpoint_identity

    try:
        newest = checkpoint_identity(ckpt)
    except (OSError, ValueError):
        newest = None
    kept = (f"its newest checkpoint (update {int(newest['step'])}) is kept in {ckpt}; a rerun with the same settings "
            "resumes there" if newest else "no checkpoint was written yet; a rerun starts it over")
    return Interrupted(f"{what} stopped after update {step} of {total}; {kept}")


def set_parent_death_signal(sig: int = signal.SIGKILL) -> bool:
    """Ask the kernel to send `sig` to this process when its parent dies (Linux only); True when it is set."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _watch_parent(parent_pid: int) -> None:
    while True:
        if os.getppid() != parent_pid:
            os._exit(1)
        time.sleep(WATCH_INTERVAL_S)


_CAN_MASK = hasattr(signal, "pthread_sigmask")


class _SigintBlockedStart(mp.context.SpawnProcess):
    """A spawned process started with SIGINT blocked: it cannot be interrupted before `_init_worker` ignores it."""

    def start(self) -> None:
        if not _CAN_MASK:
            return super().start()
        old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            super().start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


class _SpawnContext(mp.context.SpawnContext):
    Process = _SigintBlockedStart


def _init_worker(parent_pid: int, initializer: Callable | None, initargs: tuple) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # discards a Ctrl-C that arrived while the worker started
    if _CAN_MASK:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    set_parent_death_signal()
    if os.getppid() != parent_pid:  # the parent died before the death signal was set
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent_pid,), name="parent-watch", daemon=True).start()
    if initializer is not None:
        initializer(*initargs)


def one_torch_thread() -> None:
    """A worker initializer: one torch thread per worker process. N workers x the default thread count on N cores
    oversubscribes the CPU, and OpenMP's spinning then makes a learned agent several times slower (measured: 100 s vs
    ~20 s per route with 2 workers on 2 cores). A no-op without torch."""
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass


def worker_pool(workers: int, initializer: Callable | None = None, initargs: tuple = ()) -> ProcessPoolExecutor:
    """`workers` spawned processes (GL contexts must not be inherited through fork) tied to this process."""
    return ProcessPoolExecutor(max_workers=workers, mp_context=_SpawnContext(), initializer=_init_worker,
                               initargs=(os.getpid(), initializer, initargs))


def stop_pool(pool: ProcessPoolExecutor, grace_s: float = STOP_GRACE_S) -> None:
    """Cancel the queued jobs and end the workers now (SIGTERM, then SIGKILL after `grace_s`); waits until they are
    gone, so no worker writes anything after this returns."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    deadline = time.monotonic() + grace_s
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join(1.0)
    # The executor's manager thread closes the pool's wake-up pipe once its workers are gone; joined here, that close
    # is over before the interpreter's exit hook (concurrent.futures' _python_exit) writes to the pipe from the main
    # thread — racing it printed "Exception ignored ... Bad file descriptor" after a Ctrl-C.
    manager = getattr(pool, "_executor_manager_thread", None)
    if manager is not None and manager.is_alive():
        manager.join(max(1.0, deadline - time.monotonic()))
