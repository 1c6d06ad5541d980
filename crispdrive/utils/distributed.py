"""Data-parallel training under torchrun: the process group, this rank's share of a global batch, and random draws
that do not depend on how many ranks share the batch.

`torchrun --nproc_per_node=N crispdrive train-world-model ...` (or `train-policy`) starts N processes with RANK,
WORLD_SIZE and LOCAL_RANK set; `setup(device)` joins them into one process group (NCCL on CUDA, one GPU per local
rank; gloo on CPU) and returns this rank's `Dist` and device. Without those variables it is a no-op: one process,
`Dist()` (rank 0 of 1).

What the trainers do with it (docs/scaling.md): the batch of step k is drawn for the *global* batch from (seed, k), as
in one process; rank r reads and computes rows `shard(B)` of it; DistributedDataParallel averages the gradients; rank
0 alone writes checkpoints, logs and metrics. Random draws inside the loss (the RSSM's reparameterised samples, the
per-sequence style) come from `batch_randn` / `batch_rand`: inside `batch_shard(...)` they draw the global batch's
numbers on every rank (the generators advance identically everywhere) and keep this rank's rows — so N ranks compute
the same update as one process, and a run resumes on any number of ranks.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as tdist

from .device import resolve_device

# Rank 0 pretrains the VAE and builds the latent cache while the others wait at a barrier: allow it hours.
TIMEOUT_ENV = "CRISPDRIVE_DIST_TIMEOUT_MIN"
DEFAULT_TIMEOUT_MIN = 24 * 60


@dataclass(frozen=True)
class Dist:
    """Where this process stands in the process group (rank 0 of 1 without torchrun)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Whether this rank writes checkpoints, logs, metrics and progress bars (rank 0)."""
        return self.rank == 0

    def shard(self, global_batch: int, what: str = "batch_size") -> slice:
        """This rank's contiguous rows of a global batch of `global_batch` rows (which the ranks must share
        equally: a ValueError naming `what` otherwise)."""
        if global_batch % self.world_size:
            raise ValueError(f"{what}={global_batch} is the global batch and must be divisible by the "
                             f"{self.world_size} torchrun processes (WORLD_SIZE); use a multiple of {self.world_size}")
        n = global_batch // self.world_size
        return slice(self.rank * n, (self.rank + 1) * n)

    def barrier(self) -> None:
        if self.enabled:
            tdist.barrier()

    def all_reduce_sum(self, t: torch.Tensor) -> torch.Tensor:
        """`t` summed over the ranks (in place; `t` itself in one process)."""
        if self.enabled:
            tdist.all_reduce(t, op=tdist.ReduceOp.SUM)
        return t

    def all_gather_cat(self, t: torch.Tensor) -> torch.Tensor:
        """Every rank's `t` (same shape on each) concatenated along dim 0 in rank order."""
        if not self.enabled:
            return t
        parts = [torch.empty_like(t) for _ in range(self.world_size)]
        tdist.all_gather(parts, t.contiguous())
        return torch.cat(parts)


def env_dist() -> Dist:
    """The `Dist` the torchrun variables describe (RANK, WORLD_SIZE, LOCAL_RANK); one process without them."""
    if "WORLD_SIZE" not in os.environ:
        return Dist()
    values = {}
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        raw = os.environ.get(name, "0")
        try:
            values[name] = int(raw)
        except ValueError:
            raise ValueError(f"environment variable {name}={raw!r}: expected an integer (set by torchrun)") from None
    d = Dist(values["RANK"], values["WORLD_SIZE"], values["LOCAL_RANK"])
    if d.world_size < 1 or not 0 <= d.rank < d.world_size or d.local_rank < 0:
        raise ValueError(f"RANK={d.rank}, WORLD_SIZE={d.world_size}, LOCAL_RANK={d.local_rank}: need "
                         "0 <= RANK < WORLD_SIZE and LOCAL_RANK >= 0 (as torchrun sets them)")
    return d


def current() -> Dist:
    """This process's place in the initialised process group (`Dist()` when there is none)."""
    if not (tdist.is_available() and tdist.is_initialized()):
        return Dist()
    return Dist(tdist.get_rank(), tdist.get_world_size(), int(os.environ.get("LOCAL_RANK", tdist.get_rank())))


def setup(device_spec: str = "auto") -> tuple[Dist, torch.device]:
    """Join the torchrun process group when there is one and pick this rank's device: `device_spec` ("auto",
    "cpu", "cuda") resolved as in one process, with CUDA ranks on GPU LOCAL_RANK (NCCL) and CPU ranks on gloo."""
    d = env_dist()
    device = resolve_device(device_spec)
    if not d.enabled:
        return d, device
    if device.type == "cuda":
        if device_spec.startswith("cuda:"):
            raise ValueError(f"--device {device_spec!r} under torchrun: use --device cuda (each rank takes GPU "
                             "LOCAL_RANK)")
        if d.local_rank >= torch.cuda.device_count():
            raise ValueError(f"LOCAL_RANK={d.local_rank} but only {torch.cuda.device_count()} GPUs are visible; "
                             "use --nproc_per_node <= the GPU count")
        device = torch.device("cuda", d.local_rank)
        torch.cuda.set_device(device)
    if not tdist.is_initialized():
        minutes = float(os.environ.get(TIMEOUT_ENV, DEFAULT_TIMEOUT_MIN))
        tdist.init_process_group("nccl" if device.type == "cuda" else "gloo", timeout=timedelta(minutes=minutes))
    return current(), device


def shutdown() -> None:
    if tdist.is_available() and tdist.is_initialized():
        tdist.destroy_process_group()


# The global batch this rank computes a share of, while a `batch_shard` block runs: (global rows, this rank's slice).
_SHARD: tuple[int, slice] | None = None


@contextlib.contextmanager
def batch_shard(global_batch: int, rows: slice):
    """Inside the block, `batch_randn` / `batch_rand` of a tensor with `rows` rows draw `global_batch` rows and keep
    `rows` (the caller seeds the generators identically on every rank)."""
    global _SHARD
    before, _SHARD = _SHARD, (int(global_batch), rows)
    try:
        yield
    finally:
        _SHARD = before


def _global_shape(shape: tuple[int, ...]) -> tuple[tuple[int, ...], slice | None]:
    if _SHARD is None:
        return shape, None
    total, rows = _SHARD
    local = rows.stop - rows.start
    if not shape or shape[0] != local:
        raise RuntimeError(f"a random draw of shape {tuple(shape)} inside batch_shard(global_batch={total}, "
                           f"rows={rows.start}:{rows.stop}): its first dimension must be this rank's {local} rows")
    return (total, *shape[1:]), rows


def batch_randn(like: torch.Tensor) -> torch.Tensor:
    """Standard normal noise shaped like `like` (batch first): `torch.randn_like` in one process; this rank's rows
    of the global batch's noise inside `batch_shard`."""
    shape, rows = _global_shape(tuple(like.shape))
    if rows is None:
        return torch.randn_like(like)
    return torch.randn(shape, dtype=like.dtype, device=like.device)[rows]


def batch_rand(shape: tuple[int, ...], generator: torch.Generator | None = None) -> torch.Tensor:
    """Uniform [0, 1) numbers of `shape` (batch first) from `generator` (on its device), sharded as `batch_randn`."""
    full, rows = _global_shape(tuple(shape))
    out = torch.rand(full, generator=generator)
    return out if rows is None else out[rows]


def batch_sample(sampler, *params: torch.Tensor) -> torch.Tensor:
    """`sampler(*params)` (each param batch first; the draw's first dimension the batch's) as one process draws it
    for the global batch: inside `batch_shard` under torchrun the ranks' params are gathered, every rank draws the
    global batch's sample from its identically seeded generator and keeps its rows — for samplers whose draws cannot
    be split by rows (a Beta's rejection sampling consumes a varying amount of randomness per element). A collective:
    every rank calls it at the same point. In one process (or outside `batch_shard`): `sampler(*params)`."""
    d = current()
    if _SHARD is None or not d.enabled:
        return sampler(*params)
    total, rows = _SHARD
    local = rows.stop - rows.start
    for p in params:
        if p.shape[0] != local:
            raise RuntimeError(f"batch_sample inside batch_shard(global_batch={total}, rows={rows.start}:{rows.stop}): "
                               f"a parameter of shape {tuple(p.shape)} must have this rank's {local} rows first")
    return sampler(*(d.all_gather_cat(p) for p in params))[rows]


__all__ = ["Dist", "env_dist", "current", "setup", "shutdown", "batch_shard", "batch_randn", "batch_rand",
           "batch_sample"]
