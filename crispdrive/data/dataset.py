"""PyTorch dataset of fixed-length windows over a directory of episode files (see ``crispdrive.data.format``).

* Index: one entry ``(episode, start)`` per window, held in two int arrays; windows never cross episode boundaries.
  Starts are ``0, stride, 2*stride, ...`` (default ``stride = max(1, seq_len // 2)``: windows overlap by half) plus
  one window ending exactly at the episode's last step when the stride does not land there, so every step — in
  particular the rare ``is_last``/``is_terminal`` ones — is covered. Episodes shorter than ``seq_len`` are skipped
  and counted (``skipped_short``).
* Model rate (``frame_stride`` k > 1, ``crispdrive.data.timescale``): an item holds ``seq_len`` *model* steps, k
  control steps apart, of one phase of an episode; each key is read by its rule (observations sampled, flags any,
  ``prev_action`` averaged, the raw reward quantities as (seq_len, k) sub-steps with ``_substep_valid``). The index
  holds every phase of every episode, so all recorded frames serve as observations.
* ``pad_short``: an episode (phase) shorter than ``seq_len`` steps gives one window padded by repeating its last
  step, and every item carries ``_valid`` (seq_len,) bool marking the real steps (the losses weight by it). Without
  it such episodes are skipped, as before.
* Memory: decompressed chunks live in a per-process LRU cache bounded by ``cache_bytes``; at most
  ``max_open_files`` zip files are open per process, opened lazily. Nothing open is pickled, and a forked worker
  drops whatever it inherited, so ``DataLoader(num_workers=N)`` is safe. Total cache memory is at most
  ``(num_workers + 1) * cache_bytes``.
* Corruption at read time: a CorruptEpisodeWarning naming the file, and the item is replaced by the first readable
  window of a fixed probe sequence ``(i + k * step) % len`` (``step`` coprime with ``len``), so the replacement only
  depends on ``i`` and on which chunks are corrupt, never on the order of reads.
* Items: ``dict[str, torch.Tensor]`` of shape ``(seq_len, ...)`` per step key, dtypes kept (images uint8, flags
  bool, floats float32), plus each requested static key with its own shape.
"""

from __future__ import annotations

import logging
import os
import random
import warnings
from collections import OrderedDict
from collections.abc import Hashable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from ..utils.errors import StageFailed
from .timescale import STEP_VALID, interval_starts, model_grid, to_model_steps
from .format import (
    CorruptEpisodeWarning,
    DatasetFormatError,
    EpisodeCorruptError,
    EpisodeReader,
    assemble_window,
    open_dataset,
    scan_episodes,
)

__all__ = ["ChunkCache", "WindowDataset", "make_loader", "DEFAULT_CACHE_BYTES"]

log = logging.getLogger(__name__)

DEFAULT_CACHE_BYTES = 256 * 1024 * 1024


class ChunkCache:
    """LRU cache of numpy arrays bounded by the sum of their ``nbytes``.

    An array larger than the whole budget is returned to the caller but not cached. ``current_bytes`` is always the
    sum of the cached arrays' ``nbytes`` and never exceeds ``max_bytes``.
    """

    def __init__(self, max_bytes: int):
        if max_bytes < 0:
            raise ValueError(f"max_bytes must be >= 0, got {max_bytes}")
        self.max_bytes = int(max_bytes)
        self.current_bytes = 0
        self._data: OrderedDict[Hashable, np.ndarray] = OrderedDict()
        self.hits = 0
        self.misses = 0
        self.evictions = 0

    def __len__(self) -> int:
        return len(self._data)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._data

    def get(self, key: Hashable) -> np.ndarray | None:
        arr = self._data.get(key)
        if arr is None:
            self.misses += 1
            return None
        self._data.move_to_end(key)
        self.hits += 1
        return arr

    def put(self, key: Hashable, arr: np.ndarray) -> None:
        n = int(arr.nbytes)
        old = self._data.pop(key, None)
        if old is not None:
            self.current_bytes -= int(old.nbytes)
        if n > self.max_bytes:
            return
        while self.current_bytes + n > self.max_bytes:
            _, ev = self._data.popitem(last=False)
            self.current_bytes -= int(ev.nbytes)
            self.evictions += 1
        self._data[key] = arr
        self.current_bytes += n

    def clear(self) -> None:
        self._data.clear()
        self.current_bytes = 0

    def stats(self) -> dict[str, int]:
        return {"bytes": self.current_bytes, "max_bytes": self.max_bytes, "entries": len(self._data),
                "hits": self.hits, "misses": self.misses, "evictions": self.evictions}


def _is_prime(n: int) -> bool:
    if n < 2:
        return False
    if n % 2 == 0:
        return n == 2
    f = 3
    while f * f <= n:
        if n % f == 0:
            return False
        f += 2
    return True


def _probe_step(n: int) -> int:
    """A step in [1, n) coprime with n, roughly n * 0.618, so probes jump far away from a corrupt region."""
    if n <= 2:
        return 1
    p = max(2, int(n * 0.618))
    while not (_is_prime(p) and n % p != 0):
        p += 1
    return p % n or 1


class WindowDataset(Dataset):
    """Windows of ``seq_len`` consecutive steps from the episodes of a dataset directory.

    Args:
        root: dataset directory (must contain ``dataset.json``).
        seq_len: window length L; items have shape (L, ...).
        keys: step keys to return (default: the keys common to all selected episodes, in first-episode order).
        min_length: also skip episodes shorter than this (default: seq_len).
        scenarios: keep only episodes whose ``meta['scenario']`` is in this collection.
        cache_bytes: byte budget of the per-process decompressed-chunk LRU cache (0 disables caching).
        stride: distance between window starts (default ``max(1, seq_len // 2)``).
        static_keys: per-episode static arrays (e.g. ``extrinsics``) to add to every item.
        max_open_files: zip files kept open per process.
        with_index: add ``_episode`` and ``_start`` (int64 scalars) to each item (``_start``: the window's first
            control step).
        frame_stride: control steps per model step (``crispdrive.data.timescale``); 1 = every control step.
        pad_short: keep episodes shorter than ``seq_len`` (model) steps as one padded window with ``_valid``.
    """

    def __init__(self, root: os.PathLike | str, seq_len: int, keys: Sequence[str] | None = None, *,
                 min_length: int | None = None, scenarios: Iterable[str] | None = None,
                 cache_bytes: int = DEFAULT_CACHE_BYTES, stride: int | None = None,
                 static_keys: Sequence[str] = (), max_open_files: int = 8, with_index: bool = False,
                 frame_stride: int = 1, pad_short: bool = False):
        if seq_len < 1:
            raise ValueError(f"seq_len must be >= 1, got {seq_len}")
        if int(frame_stride) < 1:
            raise ValueError(f"frame_stride must be >= 1, got {frame_stride}")
        self.frame_stride = int(frame_stride)
        self.pad_short = bool(pad_short)
        self.root = Path(root)
        self.seq_len = int(seq_len)
        self.stride = int(stride) if stride is not None else max(1, self.seq_len // 2)
        if self.stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        self.cache_bytes = int(cache_bytes)
        self.max_open_files = max(1, int(max_open_files))
        self.with_index = bool(with_index)
        open_dataset(self.root)
        records = scan_episodes(self.root)
        self.n_files = len(records)
        # control steps an episode needs: seq_len model steps of one phase, unless short episodes are padded
        need = max(1 if self.pad_short else (self.seq_len - 1) * self.frame_stride + 1, int(min_length or 0))
        wanted = None if scenarios is None else {str(s) for s in scenarios}
        self.skipped_scenario = 0
        self.skipped_short = 0
        self.skipped_missing_keys = 0
        selected = []
        for r in records:
            if wanted is not None and r.scenario not in wanted:
                self.skipped_scenario += 1
            elif r.length < need:
                self.skipped_short += 1
            else:
                selected.append(r)
        if keys is None:
            common = [k for k in selected[0].steps] if selected else []
            for r in selected[1:]:
                common = [k for k in common if k in r.steps]
            self.keys = tuple(common)
        else:
            self.keys = tuple(keys)
        self.static_keys = tuple(static_keys)
        clash = set(self.keys) & set(self.static_keys)
        if clash:
            raise ValueError(f"static_keys {sorted(clash)} clash with step keys of the same name")
        if self.with_index and {"_episode", "_start"} & (set(self.keys) | set(self.static_keys)):
            raise ValueError("with_index=True adds '_episode' and '_start', which clash with stored keys")
        if self.pad_short and STEP_VALID in set(self.keys) | set(self.static_keys):
            raise ValueError(f"pad_short=True adds {STEP_VALID!r}, which clashes with a stored key")
        kept, absent = [], set()
        for r in selected:
            lacks = {k for k in self.keys if k not in r.steps} | {k for k in self.static_keys if k not in r.static}
            if not lacks:
                kept.append(r)
            else:
                self.skipped_missing_keys += 1
                absent |= lacks
        if self.skipped_missing_keys:
            warnings.warn(f"{self.skipped_missing_keys} episode(s) in {self.root} lack the keys {sorted(absent)} "
                          "and are skipped", stacklevel=2)
        if not kept:
            raise ValueError(
                f"no usable episodes in {self.root}: {self.n_files} readable file(s), {self.skipped_short} shorter "
                f"than {need} steps, {self.skipped_scenario} of other scenarios, {self.skipped_missing_keys} missing "
                f"keys" + (f" (absent: {sorted(absent)})" if absent else "")
            )
        # every episode must agree on dtype/trailing shape, or batches could not be collated
        ref = kept[0]
        for r in kept[1:]:
            for k in self.keys:
                a, b = ref.steps[k], r.steps[k]
                if a.dtype != b.dtype or a.shape != b.shape:
                    raise ValueError(f"key {k!r} is {b.dtype}{list(b.shape)} in {r.path} but {a.dtype}"
                                     f"{list(a.shape)} in {ref.path}")
            for k in self.static_keys:
                a, b = ref.static[k], r.static[k]
                if a.dtype != b.dtype or a.shape != b.shape:
                    raise ValueError(f"static key {k!r} is {b.dtype}{list(b.shape)} in {r.path} but {a.dtype}"
                                     f"{list(a.shape)} in {ref.path}")
        self.specs = {k: ref.steps[k] for k in self.keys}
        self.static_specs = {k: ref.static[k] for k in self.static_keys}

        # compact index: per-episode path/length, per-window (episode, start)
        self._paths: list[str] = [os.fspath(r.path) for r in kept]
        self._lengths = np.array([r.length for r in kept], dtype=np.int64)
        self.scenario_names: list[str | None] = [r.scenario for r in kept]
        eps, starts, phases = [], [], []
        k, L = self.frame_stride, self.seq_len
        for e, T in enumerate(self._lengths.tolist()):
            for p in range(min(k, T)) if k > 1 else (0,):
                n = len(model_grid(T, k, p)) if k > 1 else T  # model steps of this phase
                if n >= L:
                    s = np.arange(0, n - L + 1, self.stride, dtype=np.int64)
                    if s[-1] != n - L:
                        s = np.append(s, n - L)
                else:  # only with pad_short (or min_length below seq_len with stride 1): one padded window
                    s = np.zeros(1, np.int64)
                eps.append(np.full(len(s), e, dtype=np.int32))
                starts.append(s.astype(np.int32))
                phases.append(np.full(len(s), p, dtype=np.int16))
        self._phase = np.concatenate(phases)
        self._ep = np.concatenate(eps)
        self._start = np.concatenate(starts)
        self._probe = _probe_step(len(self._ep))
        log.info("WindowDataset %s: %d windows of %d steps from %d episodes (skipped: %d shorter than %d, "
                 "%d other scenarios, %d missing keys)", self.root, len(self._ep), self.seq_len, len(kept),
                 self.skipped_short, need, self.skipped_scenario, self.skipped_missing_keys)
        self._init_process_state()

    # --- per-process state (never pickled) ---------------------------------------------------------------------
    def _init_process_state(self) -> None:
        self._pid = os.getpid()
        self._cache = ChunkCache(self.cache_bytes)
        self._readers: OrderedDict[int, EpisodeReader] = OrderedDict()
        self._bad_files: set[int] = set()
        self._bad_chunks: set[tuple[int, str, int]] = set()
        self._warned: set[int] = set()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        for k in ("_pid", "_cache", "_readers", "_bad_files", "_bad_chunks", "_warned"):
            state.pop(k, None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._init_process_state()

    def _check_process(self) -> None:
        if self._pid != os.getpid():  # forked: inherited zip handles share file offsets with the parent
            self._readers.clear()  # drop without closing: closing would not harm the parent, but is not needed
            self._init_process_state()

    def close(self) -> None:
        for r in self._readers.values():
            r.close()
        self._readers.clear()
        self._cache.clear()

    # --- info ---------------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(len(self._ep))

    @property
    def num_episodes(self) -> int:
        return len(self._paths)

    @property
    def cache(self) -> ChunkCache:
        self._check_process()
        return self._cache

    def episode_path(self, e: int) -> Path:
        return Path(self._paths[e])

    def window_index(self, i: int) -> tuple[int, int]:
        """(episode, start) of item ``i`` (start in model steps of its phase, ``window_phase``)."""
        return int(self._ep[i]), int(self._start[i])

    def window_phase(self, i: int) -> int:
        """The phase (first control step mod frame_stride) of item ``i``."""
        return int(self._phase[i])


    def ends_terminal(self, e: int) -> bool:
        """Whether episode ``e`` ends in a true terminal state (``is_terminal`` on its last step: a collision or the
        destination reached)."""
        reader = self._reader(e)
        spec = reader.header.steps.get("is_terminal")
        if spec is None:
            raise KeyError(f"{self._paths[e]} has no 'is_terminal' steps (not a crispdrive episode?)")
        return bool(reader.read_chunk("is_terminal", spec.n_chunks - 1)[-1])

    def terminal_windows(self) -> np.ndarray:
        """Indices of the windows whose span holds their episode's terminal step (episodes that end in a collision or
        at the destination).

        Every phase's model grid ends on the episode's last step (``timescale.model_grid``), so these are the last
        window of each phase (start = n - seq_len) and the padded window of a short episode."""
        out = []
        k, L = self.frame_stride, self.seq_len
        for e in range(self.num_episodes):
            if not self.ends_terminal(e):
                continue
            T = int(self._lengths[e])
            for i in np.flatnonzero(self._ep == e):
                n = len(model_grid(T, k, int(self._phase[i]))) if k > 1 else T
                if int(self._start[i]) + L >= n:  # the window reaches the last model step n - 1
                    out.append(int(i))
        return np.asarray(sorted(out), dtype=np.int64)
    def summary(self) -> str:
        return (f"{len(self)} windows x {self.seq_len} steps from {self.num_episodes} episodes in {self.root} "
                f"(skipped {self.skipped_short} short, {self.skipped_scenario} other-scenario, "
                f"{self.skipped_missing_keys} missing-key episodes)")

    # --- reading ------------------------------------------------------------------------------------------------
    def _reader(self, e: int) -> EpisodeReader:
        r = self._readers.get(e)
        if r is not None:
            self._readers.move_to_end(e)
            return r
        path = self._paths[e]
        try:
            r = EpisodeReader(path)
        except FileNotFoundError as exc:
            raise EpisodeCorruptError(path, f"file disappeared ({exc})") from exc
        if r.header.length != int(self._lengths[e]):
            r.close()
            raise EpisodeCorruptError(path, f"length changed from {int(self._lengths[e])} to {r.header.length} "
                                            f"since the dataset was indexed")
        while len(self._readers) >= self.max_open_files:
            _, old = self._readers.popitem(last=False)
            old.close()
        self._readers[e] = r
        return r

    def _read(self, e: int, start: int, phase: int = 0) -> dict[str, np.ndarray]:
        reader = self._reader(e)

        def get_chunk(key: str, c: int) -> np.ndarray:
            ck = (e, key, c)
            if ck in self._bad_chunks:
                raise EpisodeCorruptError(self._paths[e], f"chunk {c} of {key!r} is corrupt (seen before)")
            arr = self._cache.get(ck)
            if arr is None:
                try:
                    arr = reader.read_chunk(key, c)
                except EpisodeCorruptError:
                    self._bad_chunks.add(ck)
                    raise
                self._cache.put(ck, arr)
            return arr

        T, k = int(self._lengths[e]), self.frame_stride
        if k == 1:
            grid = np.arange(start, min(T, start + self.seq_len), dtype=np.int64)
            lo, n = int(grid[0]), len(grid)
            out = assemble_window(reader.header, get_chunk, lo, n, self.keys, self._paths[e])
        else:
            full = model_grid(T, k, phase)
            grid = full[start:start + self.seq_len]
            starts = interval_starts(full)[start:start + self.seq_len]
            lo = int(starts[0])
            raw = assemble_window(reader.header, get_chunk, lo, int(grid[-1]) - lo + 1, self.keys, self._paths[e])
            out = to_model_steps(raw, lo, grid, starts, k)
        if self.pad_short:
            m = len(grid)
            if m < self.seq_len:
                out = {key: np.concatenate([a, np.repeat(a[-1:], self.seq_len - m, axis=0)]) for key, a in out.items()}
            out[STEP_VALID] = np.arange(self.seq_len) < m
        for k in self.static_keys:
            ck = (e, "\0static", k)
            arr = self._cache.get(ck)
            if arr is None:
                arr = reader.read_static(k)
                self._cache.put(ck, arr)
            out[k] = arr.copy()
        return out

    def _try_read(self, e: int, start: int, phase: int = 0) -> dict[str, np.ndarray] | None:
        if e in self._bad_files:
            return None
        try:
            return self._read(e, start, phase)
        except (EpisodeCorruptError, DatasetFormatError, OSError, KeyError) as exc:
            # KeyError: the file was replaced by one without the indexed keys
            reason = exc.reason if isinstance(exc, EpisodeCorruptError) else f"{type(exc).__name__}: {exc}"
            if e not in self._readers:  # could not even open it: the whole file is unusable
                self._bad_files.add(e)
            if e not in self._warned:
                self._warned.add(e)
                warnings.warn(f"corrupt episode file {self._paths[e]}: {reason}; replacing its windows",
                              CorruptEpisodeWarning, stacklevel=3)
            return None

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        self._check_process()
        n = len(self)
        i = int(i)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"index {i} out of range for dataset of {n} windows")
        for k in range(n):
            j = (i + k * self._probe) % n
            e, start, phase = int(self._ep[j]), int(self._start[j]), int(self._phase[j])
            arrays = self._try_read(e, start, phase)
            if arrays is not None:
                item = {key: torch.from_numpy(_native(a)) for key, a in arrays.items()}
                if self.with_index:
                    first = start if self.frame_stride == 1 else int(model_grid(int(self._lengths[e]),
                                                                                 self.frame_stride, phase)[start])
                    item["_episode"] = torch.tensor(e, dtype=torch.int64)
                    item["_start"] = torch.tensor(first, dtype=torch.int64)
                return item
        raise StageFailed(f"no readable window left in {self.root}: every episode file is corrupt")


def _native(a: np.ndarray) -> np.ndarray:
    """torch only takes native byte order."""
    return a if a.dtype.isnative else a.astype(a.dtype.newbyteorder("="))


def _seed_worker(worker_id: int) -> None:
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


def make_loader(dataset: Dataset, batch_size: int, shuffle: bool = True, seed: int = 0, num_workers: int = 0, *,
                drop_last: bool = False, pin_memory: bool = False, persistent_workers: bool | None = None,
                prefetch_factor: int | None = None) -> DataLoader:
    """A DataLoader whose shuffling and worker RNGs are determined by ``seed``.

    Same seed, dataset and settings → same batches in the same order, whatever ``num_workers`` is.
    """
    g = torch.Generator()
    g.manual_seed(int(seed))
    kwargs: dict[str, Any] = {}
    if num_workers > 0:
        kwargs["persistent_workers"] = True if persistent_workers is None else persistent_workers
        if prefetch_factor is not None:
            kwargs["prefetch_factor"] = prefetch_factor
    return DataLoader(dataset, batch_size=batch_size, shuffle=shuffle, num_workers=num_workers, generator=g,
                      worker_init_fn=_seed_worker, drop_last=drop_last, pin_memory=pin_memory, **kwargs)
