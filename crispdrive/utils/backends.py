"""Where a stage's independent jobs run: one interface, two implementations.

Collection episodes, evaluation routes and GRPO's K-rollout groups are lists of independent, deterministic jobs (a
job's result follows from the job alone: its scenario, seeds and settings). A stage hands them to a `Backend`:

- `LocalPool` (`--backend local`, the default): `crispdrive.utils.workers.worker_pool` — spawned processes on this
  machine that die with their parent and ignore Ctrl-C; with one worker the jobs run in this process.
- `RayActors` (`--backend ray`, the optional extra `crispdrive[ray]`): `workers` Ray actors, one CPU each, on a
  local Ray started here or on an existing cluster (`--ray-address` / `RAY_ADDRESS`; docs/scaling.md, Ray). The
  actors are owned by this process: Ray ends them when it exits.

Both give the same results for the same jobs (tests/utils/test_backends.py). A worker that dies mid-job (segfault,
OOM kill, a node lost) is replaced and every job it lost is run again, never dropped: the local pool starts a new
pool, Ray restarts the actor (`max_restarts`) and the backend resubmits the job (Ray's own task retry is off so that
each crash is counted in `restarts`). More than `max_restarts` crashes within one `map` call give up with a
RuntimeError: the fault recurs. A job that raises an exception is not retried; the exception reaches the caller.

Use a backend as a context manager: leaving it by an exception (Ctrl-C included) calls `stop()` — queued jobs
cancelled, workers ended at once — and a normal exit `close()`.

`BackendSpec.crash_marker` is a test-only hook: the first job (in a worker process, never in-process) that can
create that file kills its worker with `os._exit`, so a test sees a crash and its recovery on either backend.
"""

from __future__ import annotations

import os
import time
import warnings
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

from .errors import StageFailed
from .workers import stop_pool, worker_pool

BACKENDS = ("local", "ray")
RAY_EXTRA = "pip install 'crispdrive[ray]'"
DEFAULT_MAX_RESTARTS = 3
LOCAL_RAY_START_TRIES = 3
PROBE_INTERVAL_S = 0.2  # how often a restarting Ray actor is asked whether it is back


class WorkerReplaced(RuntimeWarning):
    """A worker process died mid-job; a new one runs that job again (`Backend._crashed`)."""


class MissingExtraError(ImportError):
    """An optional dependency is not installed; the message names the extra that installs it."""


@dataclass(frozen=True)
class BackendSpec:
    """Which backend runs a stage's jobs: `name` in BACKENDS; `address` a Ray cluster (ray only; None: RAY_ADDRESS
    if set, else a local Ray started here); `crash_marker` the test-only crash hook (module docstring)."""

    name: str = "local"
    address: str | None = None
    crash_marker: str | None = None

    def __post_init__(self) -> None:
        if self.name not in BACKENDS:
            raise ValueError(f"--backend {self.name!r}; allowed: {', '.join(BACKENDS)}")
        if self.address is not None and self.name != "ray":
            raise ValueError(f"--ray-address {self.address!r} needs --backend ray (got --backend {self.name})")
        if self.address is not None and not self.address.strip():
            raise ValueError("--ray-address '': give a cluster address (HOST:PORT, ray://HOST:PORT or auto)")


def backend_spec(backend: BackendSpec | str | None) -> BackendSpec:
    """A BackendSpec from a spec, a backend name or None (local)."""
    if backend is None:
        return BackendSpec()
    if isinstance(backend, BackendSpec):
        return backend
    if isinstance(backend, str):
        return BackendSpec(backend)
    raise ValueError(f"backend={backend!r}: expected one of {', '.join(BACKENDS)} or a BackendSpec")


def check_backend(backend: BackendSpec | str | None) -> BackendSpec:
    """`backend_spec`, and for Ray that Ray is installed (MissingExtraError otherwise): before a stage does any work."""
    spec = backend_spec(backend)
    if spec.name == "ray":
        import_ray()
    return spec


def _call(fn: Callable, job: Any, crash_marker: str | None) -> Any:
    """Run one job in a worker (either backend); the crash hook first."""
    if crash_marker is not None:
        try:
            fd = os.open(crash_marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            pass
        else:
            os.write(fd, f"worker {os.getpid()} crashed here\n".encode())
            os.close(fd)
            os._exit(3)
    return fn(job)


class Backend(ABC):
    """Runs `fn(job)` for each job; `restarts` counts the worker crashes recovered from over its life."""

    name: str

    def __init__(self, workers: int, initializer: Callable[[], None] | None = None,
                 max_restarts: int = DEFAULT_MAX_RESTARTS, crash_marker: str | None = None, what: str = "job"):
        if workers < 1:
            raise ValueError(f"--workers {workers}: must be at least 1")
        if max_restarts < 0:
            raise ValueError(f"max_restarts={max_restarts}: must be >= 0")
        self.workers, self.initializer, self.max_restarts = workers, initializer, max_restarts
        self.crash_marker, self.what, self.restarts = crash_marker, what, 0

    @abstractmethod
    def map_unordered(self, fn: Callable, jobs: Sequence) -> Iterator[tuple[int, Any]]:
        """Yield (index into `jobs`, result) as each job finishes; a job lost to a crashed worker is run again."""

    def map(self, fn: Callable, jobs: Sequence) -> list:
        """The results of `fn` over `jobs`, in the jobs' order."""
        out: list = [None] * len(jobs)
        for i, r in self.map_unordered(fn, jobs):
            out[i] = r
        return out

    @abstractmethod
    def stop(self) -> None:
        """Cancel the queued jobs and end the workers now; no worker runs a job of this backend afterwards."""

    @abstractmethod
    def close(self) -> None:
        """Release the workers once the work is done."""

    def _crashed(self, crashes: int, rerun: int) -> None:
        """A worker died and `rerun` unfinished jobs (its own; locally, every job of the broken pool) go again: a
        `WorkerReplaced` warning says so; more than `max_restarts` crashes within one batch end the stage."""
        self.restarts += 1
        if crashes > self.max_restarts:
            raise StageFailed(f"{self.what} workers ({self.name} backend) crashed {crashes} times within one batch "
                               f"of jobs ({self.restarts} over the run); giving up — the fault recurs (memory? the "
                               "simulator?)")
        warnings.warn(f"one {self.what} worker died ({self.name} backend, crash {self.restarts} of this run); "
                      f"{rerun} unfinished job{'s' if rerun != 1 else ''} run again on a new one", WorkerReplaced,
                      stacklevel=2)

    def __enter__(self) -> "Backend":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.stop()
        else:
            self.close()


class LocalPool(Backend):
    """Spawned worker processes on this machine (`crispdrive.utils.workers`); `workers == 1`: this process."""

    name = "local"

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.pool = self._new() if self.workers > 1 else None

    def _new(self):
        return worker_pool(self.workers, initializer=self.initializer)

    def map_unordered(self, fn: Callable, jobs: Sequence) -> Iterator[tuple[int, Any]]:
        if self.pool is None:  # in-process: no isolation, no crash hook
            for i, job in enumerate(jobs):
                yield i, fn(job)
            return
        pending, crashes = list(range(len(jobs))), 0
        while pending:
            futures = {self.pool.submit(_call, fn, jobs[i], self.crash_marker): i for i in pending}
            lost: list[int] = []
            while futures:
                done, _ = wait(futures, return_when=FIRST_COMPLETED)
                for f in done:
                    i = futures.pop(f)
                    try:
                        result = f.result()
                    except BrokenProcessPool:  # a worker died: every job in flight or queued is lost
                        lost.append(i)
                        continue
                    yield i, result
            if lost:
                crashes += 1
                self._crashed(crashes, len(lost))
                self.pool.shutdown(wait=False, cancel_futures=True)
                self.pool = self._new()
            pending = sorted(lost)

    def stop(self) -> None:
        if self.pool is not None:
            stop_pool(self.pool)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown()


def import_ray():
    """The `ray` module, or MissingExtraError naming the extra that installs it."""
    try:
        import ray
    except ImportError as e:
        raise MissingExtraError(f"--backend ray needs Ray, which is not installed ({e}); install the extra: "
                                f"{RAY_EXTRA}, or use --backend local") from None
    return ray


def _start_local_ray(ray, tries: int = LOCAL_RAY_START_TRIES) -> None:
    """`ray.init()` on this machine, tried again when the node fails to come up: on a loaded machine Ray's raylet
    can give up waiting for its (slowly importing) agent processes, which a second start usually gets past."""
    for attempt in range(1, tries + 1):
        try:
            ray.init(include_dashboard=False)
            return
        except Exception as e:  # Ray raises a bare Exception for a node that timed out during startup
            ray.shutdown()
            if attempt == tries or "timed out during startup" not in str(e):
                raise
            warnings.warn(f"the local Ray did not start (attempt {attempt} of {tries}: {e}); trying again",
                          RuntimeWarning, stacklevel=2)


def init_ray(address: str | None = None):
    """Connect to Ray once per process: an already initialised Ray is used as it is; else `address`, else
    RAY_ADDRESS, else a local Ray on this machine's CPUs. Returns the ray module."""
    ray = import_ray()
    if ray.is_initialized():
        return ray
    address = address or os.environ.get("RAY_ADDRESS") or None
    try:
        if address is None:
            _start_local_ray(ray)
        else:
            ray.init(address=address)
    except ConnectionError as e:
        raise ValueError(f"--ray-address / RAY_ADDRESS {address!r}: no Ray cluster reachable there ({e}); start one "
                         "with `ray start --head` (docs/scaling.md, Ray) or leave both unset for a local Ray") from None
    return ray


class _Worker:
    """The body of a Ray actor: the stage's per-process setup once, then jobs one at a time."""

    def __init__(self, initializer: Callable[[], None] | None):
        if initializer is not None:
            initializer()

    def run(self, fn: Callable, job: Any, crash_marker: str | None) -> Any:
        return _call(fn, job, crash_marker)

    def pid(self) -> int:
        return os.getpid()


class RayActors(Backend):
    """`workers` Ray actors (one CPU each); one job in flight per actor, the next job goes to the first free one."""

    name = "ray"

    def __init__(self, *args, address: str | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self.address, self.ray = address, None
        self.actors: list = []
        self._idle: deque = deque()  # the actors free for a job
        self._probes: dict = {}  # ObjectRef -> an actor not free yet: restarting after a crash, or still busy

    def _start(self) -> None:
        """Connect to Ray and create the actors (on the first batch of jobs: a resumed stage with nothing left to
        do starts no Ray)."""
        self.ray = init_ray(self.address)
        cpus = int(self.ray.cluster_resources().get("CPU", 0))
        if self.workers > cpus:  # an actor that finds no CPU would wait for one for ever
            raise ValueError(f"--workers {self.workers}: the Ray cluster has {cpus} CPUs and each worker takes one; "
                             f"use --workers {max(cpus, 1)} or fewer, or add nodes (docs/scaling.md, Ray)")
        # max_restarts=-1: Ray restarts a dead actor process whenever it dies; how many crashes one batch may take
        # is this backend's max_restarts. max_task_retries=0: the lost job comes back as an error and is resubmitted
        # here, so that each crash is counted.
        actor = self.ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=0)(_Worker)
        self.actors = [actor.remote(self.initializer) for _ in range(self.workers)]
        self._idle = deque(self.actors)

    def map_unordered(self, fn: Callable, jobs: Sequence) -> Iterator[tuple[int, Any]]:
        from ray.exceptions import RayActorError

        if not jobs:
            return
        if self.ray is None:
            self._start()
        ray = self.ray
        fn_ref = ray.put(fn)
        queue, crashes = deque(range(len(jobs))), 0
        in_flight: dict = {}  # ObjectRef -> (job index, actor)
        try:
            while queue or in_flight:
                while queue and self._idle:
                    i, actor = queue.popleft(), self._idle.popleft()
                    in_flight[actor.run.remote(fn_ref, jobs[i], self.crash_marker)] = (i, actor)
                if not in_flight and not self._probes:
                    raise RuntimeError("the Ray backend has no actors left (stopped?)")
                done, _ = ray.wait([*in_flight, *self._probes], num_returns=1)
                ref = done[0]
                if ref in self._probes:
                    self._probe(ref)
                    continue
                i, actor = in_flight.pop(ref)
                try:
                    result = ray.get(ref)
                except RayActorError:  # the actor died with the job: Ray restarts it, the job goes to the front again
                    crashes += 1
                    self._probes[actor.pid.remote()] = actor
                    queue.appendleft(i)
                    self._crashed(crashes, 1)
                    continue
                except BaseException:  # the job's own error: the actor is fine
                    self._idle.append(actor)
                    raise
                self._idle.append(actor)
                yield i, result
        finally:  # left early (an error, a job's exception): the actors still busy come back once they are done
            for ref, (_, actor) in in_flight.items():
                self._probes[ref] = actor

    def _probe(self, ref) -> None:
        """A busy or restarting actor answered: free again, or (still restarting) asked again shortly."""
        from ray.exceptions import RayActorError

        actor = self._probes.pop(ref)
        try:
            self.ray.get(ref)
        except RayActorError:  # restarting (a call fails at once then; that is not a crash) or died with old work
            time.sleep(PROBE_INTERVAL_S)
            self._probes[actor.pid.remote()] = actor
            return
        except Exception:  # a job left behind by an earlier batch failed: the actor is fine
            pass
        self._idle.append(actor)

    def stop(self) -> None:
        for a in self.actors:
            self.ray.kill(a, no_restart=True)
        self.actors, self._idle, self._probes = [], deque(), {}

    def close(self) -> None:
        self.stop()


def make_backend(spec: BackendSpec | str | None, workers: int, initializer: Callable[[], None] | None = None,
                 max_restarts: int = DEFAULT_MAX_RESTARTS, what: str = "job") -> Backend:
    """The backend `spec` names, with `workers` workers; `initializer()` runs once in every worker process (and
    again in a restarted one); `what` names the jobs in errors."""
    spec = backend_spec(spec)
    kwargs = dict(initializer=initializer, max_restarts=max_restarts, crash_marker=spec.crash_marker, what=what)
    if spec.name == "ray":
        return RayActors(workers, address=spec.address, **kwargs)
    return LocalPool(workers, **kwargs)
