"""On-disk episode format: one zip file per episode, chunked and compressed along time.

Layout of a dataset directory::

    <root>/
      dataset.json                                  marker: {"format": "crispdrive-episodes", "format_version", created...}
      ep-<scenario>-<seed>-<uuid8>.zip              one complete episode per file
      .tmp-<final name>.<pid>.<rand>                an unfinished write (ignored by readers, removed by cleanup_partial)

Layout of an episode file (a zip container, members compressed independently with DEFLATE)::

    header.json                 format_version, length T, chunk_len, compression, per-key dtype/shape/chunking,
                                static specs, meta (JSON)
    steps/<key>/<c:05d>         raw C-order bytes of rows [c*chunk_len, min((c+1)*chunk_len, T)) of steps[key]
    static/<key>                raw C-order bytes of static[key]

Every per-step array is split along time into chunks of ``chunk_len`` rows. Arrays whose whole size is at most
``whole_max_bytes`` (scalars per step, small vectors) are stored as a single chunk (their ``chunk_len`` in the header
is then ``T``), so a window read touches one member for them. Reading a window of L steps decompresses only the chunks
it overlaps. The zip CRC of each member is checked on every read, so bit rot is detected, never returned.

Writes are atomic: the file is written to a ``.tmp-`` name in the same directory, fsynced, and ``os.replace``d to its
final name, then the directory is fsynced. Readers only ever look at ``ep-*.zip`` names.

One file per episode identity: an episode whose meta names a scenario and a seed is identified by
(scenario, seed, ``expert_style``) (``episode_identity``). ``write_episode`` refuses, with a DuplicateEpisodeError
naming the file already there, an episode whose identity the directory holds (it looks at the files named
``ep-<scenario>-<seed>-*``, the names every writer gives unless ``name=`` overrides it); ``scan_episodes`` counts a
repeated identity once (the first file by name) and names the other file in a DuplicateEpisodeWarning. The check is
not atomic across processes: two writers of one directory are kept apart by the caller (``crispdrive collect`` ends
its workers with it and skips the episodes a rerun finds).

Dreamer convention for steps (index t): observation o_t, ``prev_action`` a_{t-1} (zeros at t=0), ``reward`` r_t for
the transition into o_t (0 at t=0), ``is_first`` (t==0), ``is_last`` (t==T-1), ``is_terminal`` (a true terminal state,
only where ``is_last``), and ``action`` a_t, the action taken at t.

Why one module of this length: it is the one definition of the episode file format — the writer, the reader, the
header's validation and the directory rules change together with its format_version, and split they would hold one
format in two places.
"""

from __future__ import annotations

import datetime as _dt
import io
import json
import os
import platform
import re
import time
import uuid
import warnings
import zipfile
import zlib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..utils.atomic import atomic_write

__all__ = [
    "FORMAT_VERSION",
    "FORMAT_NAME",
    "DATASET_MARKER",
    "EPISODE_GLOB",
    "TMP_PREFIX",
    "DEFAULT_CHUNK_LEN",
    "DEFAULT_COMPRESSLEVEL",
    "DEFAULT_WHOLE_MAX_BYTES",
    "REQUIRED_KEYS",
    "FLAG_KEYS",
    "DatasetFormatError",
    "EpisodeValidationError",
    "EpisodeCorruptError",
    "CorruptEpisodeWarning",
    "DuplicateEpisodeError",
    "DuplicateEpisodeWarning",
    "Episode",
    "ArraySpec",
    "EpisodeHeader",
    "EpisodeRecord",
    "DatasetInfo",
    "EpisodeReader",
    "assemble_window",
    "open_dataset",
    "update_dataset_info",
    "write_episode",
    "read_header",
    "read_episode",
    "read_window",
    "read_static",
    "scan_episodes",
    "cleanup_partial",
    "episode_filename",
    "episode_identity",
    "find_episode",
    "synthetic_episode",
]

FORMAT_VERSION = 1
FORMAT_NAME = "crispdrive-episodes"
EPISODE_FORMAT_NAME = "crispdrive-episode"
DATASET_MARKER = "dataset.json"
EPISODE_PREFIX = "ep-"
EPISODE_SUFFIX = ".zip"
EPISODE_GLOB = EPISODE_PREFIX + "*" + EPISODE_SUFFIX
TMP_PREFIX = ".tmp-"
HEADER_MEMBER = "header.json"

DEFAULT_CHUNK_LEN = 32
# zlib level 6 (see benchmarks/bench_data.py): on rendered 64x64 camera images files are ~30% smaller than at level 1
# and read (decompress) slightly faster; writing is ~2x slower than level 1 but still ~0.2 s per 300-step episode.
DEFAULT_COMPRESSLEVEL = 6
# Per-step arrays of at most this many bytes in total are stored whole (one member) instead of chunked.
DEFAULT_WHOLE_MAX_BYTES = 64 * 1024

REQUIRED_KEYS = ("images", "action", "prev_action", "reward", "is_first", "is_last", "is_terminal")
FLAG_KEYS = ("is_first", "is_last", "is_terminal")
_ALLOWED_KINDS = frozenset("biufc")  # bool, signed, unsigned, float, complex
_KEY_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*$")
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)  # fixed member timestamps: identical episodes give identical bytes


# ----------------------------------------------------------------------------------------------------------- errors
class DatasetFormatError(ValueError):
    """A directory or file is not a dataset/episode of the supported format (missing marker, other version)."""


class EpisodeValidationError(ValueError):
    """An in-memory episode breaks the format's rules; the message names the offending key."""

    def __init__(self, message: str, key: str | None = None):
        super().__init__(message)
        self.key = key


class EpisodeCorruptError(ValueError):
    """An episode file cannot be read: truncated, not a zip, bad CRC, missing member, inconsistent header."""

    def __init__(self, path: os.PathLike | str, reason: str):
        super().__init__(f"corrupt episode file {path}: {reason}")
        self.path = Path(path)
        self.reason = reason


class CorruptEpisodeWarning(UserWarning):
    """Emitted when a corrupt episode file is skipped (scan) or replaced (dataset reads)."""


class DuplicateEpisodeError(FileExistsError):
    """``write_episode`` refused an episode whose identity (``episode_identity``) the directory already holds."""

    def __init__(self, message: str, identity: tuple, existing: Path):
        super().__init__(message)
        self.identity = identity
        self.existing = existing


class DuplicateEpisodeWarning(UserWarning):
    """Emitted when ``scan_episodes`` finds two files of one episode identity and counts only the first."""


# ---------------------------------------------------------------------------------------------------------- helpers
def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serialisable")


def _dumps(obj: Any) -> str:
    return json.dumps(obj, default=_json_default, sort_keys=False)


def _check_key(key: Any, where: str) -> None:
    if not isinstance(key, str) or not _KEY_RE.match(key):
        raise EpisodeValidationError(
            f"{where} key {key!r} is not a valid name (letters, digits, '_', '.', '-'; not starting with '.' or '-')",
            key=str(key),
        )


def _check_dtype(arr: np.ndarray, key: str, where: str) -> None:
    if arr.dtype.kind not in _ALLOWED_KINDS or arr.dtype.fields is not None or arr.dtype.subdtype is not None:
        raise EpisodeValidationError(
            f"{where}[{key!r}] has dtype {arr.dtype}; only bool/integer/float/complex dtypes are allowed", key=key
        )


def _utcnow() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _sanitize_name_part(value: Any, default: str) -> str:
    if value is None:
        return default
    s = re.sub(r"[^A-Za-z0-9_.]+", "_", str(value)).strip("._")
    return s[:64] or default


# ---------------------------------------------------------------------------------------------------------- episode
@dataclass
class Episode:
    """One recorded episode.

    steps:  per-step arrays, all with the same leading length T (see the module docstring for the convention).
    static: per-episode arrays (camera extrinsics/intrinsics, ...), any shape.
    meta:   JSON-able dict (scenario, seed, config, camera names, column names, ...).
    """

    steps: dict[str, np.ndarray]
    static: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def length(self) -> int:
        """T, the number of steps (leading length of every per-step array)."""
        if "images" in self.steps:
            return int(np.shape(self.steps["images"])[0])
        for v in self.steps.values():
            return int(np.shape(v)[0])
        return 0

    @property
    def scenario(self) -> str | None:
        s = self.meta.get("scenario")
        return None if s is None else str(s)

    @property
    def seed(self) -> Any:
        return self.meta.get("seed")

    def validate(self) -> "Episode":
        """Check the episode against the format's rules; raises EpisodeValidationError naming the key. Returns self."""
        if not isinstance(self.steps, Mapping) or not self.steps:
            raise EpisodeValidationError("steps must be a non-empty dict of arrays")
        missing = [k for k in REQUIRED_KEYS if k not in self.steps]
        if missing:
            raise EpisodeValidationError(f"steps is missing required key(s) {missing}", key=missing[0])
        T: int | None = None
        ref_key = ""
        for key, arr in self.steps.items():
            _check_key(key, "steps")
            if not isinstance(arr, np.ndarray):
                raise EpisodeValidationError(
                    f"steps[{key!r}] must be a numpy array, got {type(arr).__name__}", key=key
                )
            _check_dtype(arr, key, "steps")
            if arr.ndim < 1:
                raise EpisodeValidationError(f"steps[{key!r}] must have a leading time axis, got a 0-d array", key=key)
            if T is None:
                T, ref_key = int(arr.shape[0]), key
            elif arr.shape[0] != T:
                raise EpisodeValidationError(
                    f"steps[{key!r}] has length {arr.shape[0]} but steps[{ref_key!r}] has length {T}", key=key
                )
        assert T is not None
        if T < 1:
            raise EpisodeValidationError(f"episode has length {T}; at least 1 step is required", key=ref_key)

        img = self.steps["images"]
        if img.dtype != np.uint8 or img.ndim != 5 or img.shape[-1] != 3:
            raise EpisodeValidationError(
                f"steps['images'] must be uint8 of shape (T, N_cam, H, W, 3), got {img.dtype} {img.shape}",
                key="images",
            )
        if "semantic" in self.steps:
            sem = self.steps["semantic"]
            if sem.dtype != np.uint8 or sem.shape != img.shape[:4]:
                raise EpisodeValidationError(
                    f"steps['semantic'] must be uint8 of shape (T, N_cam, H, W) = {img.shape[:4]}, got {sem.dtype} "
                    f"{sem.shape}",
                    key="semantic",
                )
        for key in ("action", "prev_action"):
            a = self.steps[key]
            if a.dtype.kind != "f" or a.ndim != 2:
                raise EpisodeValidationError(
                    f"steps[{key!r}] must be float of shape (T, action_dim), got {a.dtype} {a.shape}", key=key
                )
            if not np.all(np.isfinite(a)):
                raise EpisodeValidationError(f"steps[{key!r}] contains non-finite values", key=key)
        if self.steps["prev_action"].shape != self.steps["action"].shape:
            raise EpisodeValidationError(
                f"steps['prev_action'] shape {self.steps['prev_action'].shape} != "
                f"steps['action'] shape {self.steps['action'].shape}",
                key="prev_action",
            )
        if np.any(self.steps["prev_action"][0] != 0):
            raise EpisodeValidationError("steps['prev_action'][0] must be zeros (no action precedes o_0)",
                                         key="prev_action")
        rew = self.steps["reward"]
        if rew.dtype.kind != "f" or rew.shape != (T,):
            raise EpisodeValidationError(f"steps['reward'] must be float of shape (T,), got {rew.dtype} {rew.shape}",
                                         key="reward")
        if not np.all(np.isfinite(rew)):
            raise EpisodeValidationError("steps['reward'] contains non-finite values", key="reward")
        if rew[0] != 0:
            raise EpisodeValidationError("steps['reward'][0] must be 0 (no transition leads to o_0)", key="reward")
        for key in FLAG_KEYS:
            f = self.steps[key]
            if f.dtype != np.bool_ or f.shape != (T,):
                raise EpisodeValidationError(f"steps[{key!r}] must be bool of shape (T,), got {f.dtype} {f.shape}",
                                             key=key)
        first, last, term = (self.steps[k] for k in FLAG_KEYS)
        expect = np.zeros(T, dtype=bool)
        expect[0] = True
        if not np.array_equal(first, expect):
            raise EpisodeValidationError("steps['is_first'] must be True at t=0 and False elsewhere", key="is_first")
        expect[0] = False
        expect[-1] = True
        if not np.array_equal(last, expect):
            raise EpisodeValidationError("steps['is_last'] must be True at t=T-1 and False elsewhere", key="is_last")
        if np.any(term & ~last):
            raise EpisodeValidationError("steps['is_terminal'] may only be True where is_last is True",
                                         key="is_terminal")

        if not isinstance(self.static, Mapping):
            raise EpisodeValidationError("static must be a dict of arrays")
        for key, arr in self.static.items():
            _check_key(key, "static")
            if not isinstance(arr, np.ndarray):
                raise EpisodeValidationError(f"static[{key!r}] must be a numpy array, got {type(arr).__name__}",
                                             key=key)
            _check_dtype(arr, key, "static")
        if not isinstance(self.meta, Mapping):
            raise EpisodeValidationError("meta must be a dict")
        try:
            _dumps(self.meta)
        except (TypeError, ValueError) as e:
            raise EpisodeValidationError(f"meta is not JSON-serialisable: {e}", key="meta") from e
        return self


# ----------------------------------------------------------------------------------------------------------- header
@dataclass(frozen=True)
class ArraySpec:
    """dtype and shape of one stored array. For per-step arrays ``shape`` is the trailing shape (without T) and
    rows are stored in ``n_chunks`` chunks of ``chunk_len`` rows (the last may be shorter)."""

    dtype: np.dtype
    shape: tuple[int, ...]
    chunk_len: int = 0
    n_chunks: int = 0

    @property
    def row_bytes(self) -> int:
        return int(self.dtype.itemsize * int(np.prod(self.shape, dtype=np.int64)))

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"dtype": self.dtype.str, "shape": list(self.shape)}
        if self.chunk_len:
            d["chunk_len"] = self.chunk_len
            d["n_chunks"] = self.n_chunks
        return d

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> "ArraySpec":
        return ArraySpec(np.dtype(d["dtype"]), tuple(int(s) for s in d["shape"]), int(d.get("chunk_len", 0)),
                         int(d.get("n_chunks", 0)))


@dataclass(frozen=True)
class EpisodeHeader:
    """Decoded ``header.json`` of an episode file."""

    format_version: int
    length: int
    chunk_len: int
    steps: dict[str, ArraySpec]
    static: dict[str, ArraySpec]
    meta: dict[str, Any]
    compression: dict[str, Any]
    created: str = ""
    writer: str = ""  # who wrote the file (`write_episode(writer=...)`): a write-time record, like `created`

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(self.steps)

    @property
    def scenario(self) -> str | None:
        s = self.meta.get("scenario")
        return None if s is None else str(s)

    @property
    def seed(self) -> Any:
        return self.meta.get("seed")

    def chunk_range(self, key: str, start: int, length: int) -> range:
        """Indices of the chunks of ``key`` that rows [start, start+length) overlap."""
        cl = self.steps[key].chunk_len
        return range(start // cl, (start + length - 1) // cl + 1)

    def chunk_rows(self, key: str, c: int) -> int:
        cl = self.steps[key].chunk_len
        return min(cl, self.length - c * cl)


def _member(key: str, c: int) -> str:
    return f"steps/{key}/{c:05d}"


def _static_member(key: str) -> str:
    return f"static/{key}"


def _parse_header(raw: bytes, path: Path, names: set[str]) -> EpisodeHeader:
    try:
        d = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise EpisodeCorruptError(path, f"header.json is not valid JSON ({e})") from e
    if not isinstance(d, dict) or d.get("format") != EPISODE_FORMAT_NAME:
        raise EpisodeCorruptError(path, "header.json is not a crispdrive episode header")
    version = d.get("format_version")
    if version != FORMAT_VERSION:
        raise DatasetFormatError(
            f"episode file {path} has format_version {version}; this crispdrive supports format_version "
            f"{FORMAT_VERSION}"
        )
    try:
        T = int(d["length"])
        steps = {str(k): ArraySpec.from_json(v) for k, v in d["steps"].items()}
        static = {str(k): ArraySpec.from_json(v) for k, v in d.get("static", {}).items()}
        header = EpisodeHeader(
            format_version=int(version), length=T, chunk_len=int(d["chunk_len"]), steps=steps, static=static,
            meta=dict(d.get("meta", {})), compression=dict(d.get("compression", {})), created=str(d.get("created", "")),
            writer=str(d.get("writer", "")),
        )
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise EpisodeCorruptError(path, f"header.json is malformed ({type(e).__name__}: {e})") from e
    if T < 1 or not steps:
        raise EpisodeCorruptError(path, f"header declares length {T} with {len(steps)} keys")
    for key, spec in steps.items():
        if spec.chunk_len < 1 or spec.n_chunks != -(-T // spec.chunk_len):
            raise EpisodeCorruptError(path, f"header chunking of {key!r} is inconsistent with length {T}")
        for c in range(spec.n_chunks):
            if _member(key, c) not in names:
                raise EpisodeCorruptError(path, f"member {_member(key, c)} is missing")
    for key in static:
        if _static_member(key) not in names:
            raise EpisodeCorruptError(path, f"member {_static_member(key)} is missing")
    return header


# ----------------------------------------------------------------------------------------------------------- reader
class EpisodeReader:
    """An open episode file. Reads single chunks (``read_chunk``) or windows; not thread-safe across processes —
    open one per process. Use as a context manager or call ``close()``."""

    def __init__(self, path: os.PathLike | str):
        self.path = Path(path)
        self._zf: zipfile.ZipFile | None = None
        try:
            self._zf = zipfile.ZipFile(self.path, "r")
            names = set(self._zf.namelist())
            if HEADER_MEMBER not in names:
                raise EpisodeCorruptError(self.path, "header.json is missing")
            raw = self._zf.read(HEADER_MEMBER)
            self.header = _parse_header(raw, self.path, names)
        except FileNotFoundError:
            self.close()
            raise
        except (EpisodeCorruptError, DatasetFormatError):
            self.close()
            raise
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, RuntimeError) as e:
            self.close()
            raise EpisodeCorruptError(self.path, f"{type(e).__name__}: {e}") from e

    # --- raw member access
    def _read_member(self, name: str, nbytes: int) -> bytes:
        if self._zf is None:
            raise ValueError(f"reader for {self.path} is closed")
        try:
            data = self._zf.read(name)
        except (zipfile.BadZipFile, zlib.error, EOFError, KeyError, OSError, ValueError, RuntimeError) as e:
            raise EpisodeCorruptError(self.path, f"member {name}: {type(e).__name__}: {e}") from e
        if len(data) != nbytes:
            raise EpisodeCorruptError(self.path, f"member {name} has {len(data)} bytes, expected {nbytes}")
        return data

    def read_chunk(self, key: str, c: int) -> np.ndarray:
        """Chunk ``c`` of steps[key] as a read-only array of shape (rows, *trailing)."""
        spec = self.header.steps[key]
        if not 0 <= c < spec.n_chunks:
            raise IndexError(f"chunk {c} of {key!r} out of range [0, {spec.n_chunks}) in {self.path}")
        rows = self.header.chunk_rows(key, c)
        data = self._read_member(_member(key, c), rows * spec.row_bytes)
        return np.frombuffer(data, dtype=spec.dtype).reshape((rows, *spec.shape))

    def read_static(self, key: str) -> np.ndarray:
        spec = self.header.static[key]
        nbytes = int(spec.dtype.itemsize * int(np.prod(spec.shape, dtype=np.int64)))
        data = self._read_member(_static_member(key), nbytes)
        return np.frombuffer(data, dtype=spec.dtype).reshape(spec.shape).copy()

    def window(self, start: int, length: int, keys: Iterable[str] | None = None,
               get_chunk: Callable[[str, int], np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """Rows [start, start+length) of each key (default: all keys) as fresh writable arrays."""
        return assemble_window(self.header, get_chunk or self.read_chunk, start, length, keys, self.path)

    def close(self) -> None:
        if self._zf is not None:
            try:
                self._zf.close()
            finally:
                self._zf = None

    def __enter__(self) -> "EpisodeReader":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass


def assemble_window(header: EpisodeHeader, get_chunk: Callable[[str, int], np.ndarray], start: int, length: int,
                    keys: Iterable[str] | None = None, path: Path | str = "<episode>") -> dict[str, np.ndarray]:
    """Build rows [start, start+length) of each key from chunks supplied by ``get_chunk(key, c)``."""
    start, length = int(start), int(length)
    if length < 1 or start < 0 or start + length > header.length:
        raise IndexError(f"window [{start}, {start + length}) out of range for episode of length {header.length} "
                         f"({path})")
    keys = header.keys if keys is None else tuple(keys)
    out: dict[str, np.ndarray] = {}
    for key in keys:
        if key not in header.steps:
            raise KeyError(f"key {key!r} not in episode {path} (has {list(header.steps)})")
        spec = header.steps[key]
        cl = spec.chunk_len
        chunks = header.chunk_range(key, start, length)
        if len(chunks) == 1:
            c = chunks[0]
            arr = get_chunk(key, c)
            lo = start - c * cl
            out[key] = np.array(arr[lo:lo + length], copy=True)
            continue
        buf = np.empty((length, *spec.shape), dtype=spec.dtype)
        for c in chunks:
            arr = get_chunk(key, c)
            c0 = c * cl
            lo, hi = max(start, c0), min(start + length, c0 + arr.shape[0])
            buf[lo - start:hi - start] = arr[lo - c0:hi - c0]
        out[key] = buf
    return out


# ---------------------------------------------------------------------------------------------------- reading API
def read_header(path: os.PathLike | str) -> EpisodeHeader:
    """Decode only the header of an episode file (raises EpisodeCorruptError / DatasetFormatError)."""
    with EpisodeReader(path) as r:
        return r.header


def read_static(path: os.PathLike | str, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    with EpisodeReader(path) as r:
        return {k: r.read_static(k) for k in (r.header.static if keys is None else keys)}


def read_episode(path: os.PathLike | str, keys: Iterable[str] | None = None) -> Episode:
    """The whole episode (or only ``keys`` of its steps; static and meta are always included)."""
    with EpisodeReader(path) as r:
        h = r.header
        steps = r.window(0, h.length, keys)
        static = {k: r.read_static(k) for k in h.static}
        return Episode(steps=steps, static=static, meta=dict(h.meta))


def read_window(path: os.PathLike | str, start: int, length: int,
                keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    """Rows [start, start+length) of each key; decompresses only the chunks the window overlaps."""
    with EpisodeReader(path) as r:
        return r.window(start, length, keys)


# ---------------------------------------------------------------------------------------------------- dataset dir
@dataclass(frozen=True)
class DatasetInfo:
    root: Path
    format_version: int
    created: str
    info: dict[str, Any]


def _write_bytes_atomic(final: Path, write: Callable[[io.BufferedWriter], None]) -> Path:
    """Write via ``write(fileobj)`` to a temp file beside ``final`` (readers ignore ``TMP_PREFIX`` names)."""
    return atomic_write(final, write, tmp_prefix=TMP_PREFIX)


def open_dataset(root: os.PathLike | str, *, create: bool = False,
                 info: Mapping[str, Any] | None = None) -> DatasetInfo:
    """Check (or with ``create=True`` create) the ``dataset.json`` marker of a dataset directory.

    Raises FileNotFoundError if ``root`` does not exist (and not create), DatasetFormatError if it has no marker, an
    unreadable marker, or a marker of another ``format_version``.
    """
    root = Path(root)
    marker = root / DATASET_MARKER
    if not root.exists():
        if not create:
            raise FileNotFoundError(f"dataset directory {root} does not exist")
        root.mkdir(parents=True, exist_ok=True)
    elif not root.is_dir():
        raise DatasetFormatError(f"dataset path {root} is not a directory")
    if not marker.exists():
        if not create:
            entries = [p.name for p in root.iterdir()]
            what = "is empty" if not entries else f"has {len(entries)} entries but no {DATASET_MARKER}"
            raise DatasetFormatError(
                f"{root} is not a crispdrive dataset: it {what} (create one with open_dataset(root, create=True) "
                f"or by writing an episode)"
            )
        d = {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "created": _utcnow(),
            "created_by": "crispdrive.data.format",
            "host": platform.node(),
            "python": platform.python_version(),
            "numpy": np.__version__,
            "info": dict(info or {}),
        }
        payload = (json.dumps(d, indent=2, default=_json_default) + "\n").encode()
        try:
            _write_bytes_atomic(marker, lambda f: f.write(payload))
        except FileExistsError:  # pragma: no cover - concurrent creator used the same temp name
            pass
    try:
        d = json.loads(marker.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetFormatError(f"{marker} is unreadable ({type(e).__name__}: {e})") from e
    if not isinstance(d, dict) or d.get("format") != FORMAT_NAME:
        raise DatasetFormatError(f"{marker} is not a crispdrive dataset marker (format={d.get('format')!r})"
                                 if isinstance(d, dict) else f"{marker} is not a crispdrive dataset marker")
    version = d.get("format_version")
    if version != FORMAT_VERSION:
        raise DatasetFormatError(
            f"dataset {root} has format_version {version}; this crispdrive supports format_version {FORMAT_VERSION}"
        )
    return DatasetInfo(root=root, format_version=int(version), created=str(d.get("created", "")),
                       info=dict(d.get("info", {})))


def update_dataset_info(root: os.PathLike | str, info: Mapping[str, Any]) -> DatasetInfo:
    """Replace the ``info`` of the ``dataset.json`` marker of an existing dataset (atomically)."""
    root = Path(root)
    open_dataset(root)
    marker = root / DATASET_MARKER
    d = json.loads(marker.read_text())
    d["info"] = dict(info)
    payload = (json.dumps(d, indent=2, default=_json_default) + "\n").encode()
    _write_bytes_atomic(marker, lambda f: f.write(payload))
    return open_dataset(root)


def _name_stem(meta: Mapping[str, Any]) -> str:
    """``ep-<scenario>-<seed>-``: the part of an episode's file name its meta fixes."""
    scen = _sanitize_name_part(meta.get("scenario"), "unknown")
    seed = meta.get("seed")
    if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
        seed_s = f"{int(seed):08d}" if int(seed) >= 0 else f"n{-int(seed):08d}"
    else:
        seed_s = _sanitize_name_part(seed, "noseed")
    return f"{EPISODE_PREFIX}{scen}-{seed_s}-"


def episode_filename(episode: Episode) -> str:
    """``ep-<scenario>-<seed>-<uuid8>.zip`` (scenario/seed sanitised; sorting is stable and groups by scenario)."""
    return f"{_name_stem(episode.meta)}{uuid.uuid4().hex[:8]}{EPISODE_SUFFIX}"


def episode_identity(meta: Mapping[str, Any]) -> tuple | None:
    """(scenario, seed, expert_style) of an episode: what one directory holds at most once. None when the meta names
    no scenario or no (integer or string) seed — such episodes are not checked."""
    scen, seed, style = meta.get("scenario"), meta.get("seed"), meta.get("expert_style")
    if scen is None or isinstance(seed, bool) or not isinstance(seed, (int, np.integer, str)):
        return None
    if style is not None and not isinstance(style, (int, float, np.number)):
        return None
    return (str(scen), int(seed) if isinstance(seed, (int, np.integer)) else seed,
            None if style is None else float(style))


def _describe_identity(identity: tuple) -> str:
    scen, seed, style = identity
    return f"{scen} seed {seed}" + ("" if style is None else f" style {style:g}")


def find_episode(root: os.PathLike | str, meta: Mapping[str, Any]) -> Path | None:
    """The episode file in ``root`` with the identity of ``meta`` (``episode_identity``), or None."""
    identity = episode_identity(meta)
    if identity is None:
        return None
    for path in sorted(Path(root).glob(_name_stem(meta) + "*" + EPISODE_SUFFIX)):
        try:
            other = read_header(path).meta
        except (EpisodeCorruptError, DatasetFormatError, OSError):
            continue  # not an episode readers count (scan_episodes warns about it)
        if episode_identity(other) == identity:
            return path
    return None


def _check_unique(root: Path, episode: Episode) -> None:
    twin = find_episode(root, episode.meta)
    if twin is not None:
        identity = episode_identity(episode.meta)
        raise DuplicateEpisodeError(
            f"{root} already holds episode {_describe_identity(identity)} ({twin.name}); refusing to write it twice "
            "(a rerun of crispdrive collect skips the episodes it finds)", identity, twin)


def write_episode(root: os.PathLike | str, episode: Episode, *, chunk_len: int = DEFAULT_CHUNK_LEN,
                  compresslevel: int = DEFAULT_COMPRESSLEVEL, whole_max_bytes: int = DEFAULT_WHOLE_MAX_BYTES,
                  name: str | None = None, validate: bool = True, writer: str | None = None) -> Path:
    """Validate and atomically write ``episode`` into dataset ``root`` (created if missing). Returns the final path.

    ``writer`` (optional) names who writes it — `crispdrive collect` gives its call's id — and is kept in the header
    beside ``created`` (``EpisodeHeader.writer``), outside the episode's meta: two writes of the same episode differ
    in these two fields only.

    ``name`` overrides the generated file name (must match ``ep-*.zip``). Raises FileExistsError if a file of that
    name exists, DuplicateEpisodeError (a FileExistsError) if the directory holds an episode of the same identity
    (``episode_identity``).
    """
    if validate:
        episode.validate()
    if chunk_len < 1:
        raise ValueError(f"chunk_len must be >= 1, got {chunk_len}")
    if not 0 <= compresslevel <= 9:
        raise ValueError(f"compresslevel must be in [0, 9], got {compresslevel}")
    root = Path(root)
    open_dataset(root, create=True)
    fname = name or episode_filename(episode)
    if not (fname.startswith(EPISODE_PREFIX) and fname.endswith(EPISODE_SUFFIX)) or "/" in fname:
        raise ValueError(f"episode file name {fname!r} must look like {EPISODE_GLOB}")
    final = root / fname
    if final.exists():
        raise FileExistsError(f"episode file {final} already exists")
    _check_unique(root, episode)

    T = episode.length
    arrays = {k: np.asarray(v, order="C") for k, v in episode.steps.items()}
    steps_spec: dict[str, ArraySpec] = {}
    for key, arr in arrays.items():
        cl = T if arr.nbytes <= whole_max_bytes else min(chunk_len, T)
        steps_spec[key] = ArraySpec(arr.dtype, tuple(arr.shape[1:]), cl, -(-T // cl))
    statics = {k: np.asarray(v, order="C") for k, v in episode.static.items()}
    static_spec = {k: ArraySpec(v.dtype, tuple(v.shape)) for k, v in statics.items()}
    header = {
        "format": EPISODE_FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "length": T,
        "chunk_len": chunk_len,
        "compression": {"method": "deflate", "level": compresslevel},
        "created": _utcnow(),
        **({"writer": writer} if writer else {}),
        "steps": {k: s.to_json() for k, s in steps_spec.items()},
        "static": {k: s.to_json() for k, s in static_spec.items()},
        "meta": episode.meta,
    }
    header_bytes = _dumps(header).encode("utf-8")

    def member(name_: str) -> zipfile.ZipInfo:
        zi = zipfile.ZipInfo(name_, date_time=_ZIP_EPOCH)
        zi.compress_type = zipfile.ZIP_DEFLATED
        zi.external_attr = 0o644 << 16
        return zi

    def write(f: io.BufferedWriter) -> None:
        with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=compresslevel) as zf:
            zf.writestr(member(HEADER_MEMBER), header_bytes, compresslevel=compresslevel)
            for key, arr in arrays.items():
                spec = steps_spec[key]
                for c in range(spec.n_chunks):
                    part = arr[c * spec.chunk_len:(c + 1) * spec.chunk_len]
                    zf.writestr(member(_member(key, c)), part.tobytes(), compresslevel=compresslevel)
            for key, arr in statics.items():
                zf.writestr(member(_static_member(key)), arr.tobytes(), compresslevel=compresslevel)

    return _write_bytes_atomic(final, write)


@dataclass(frozen=True)
class EpisodeRecord:
    """What ``scan_episodes`` knows about one episode file (from its header only)."""

    path: Path
    length: int
    scenario: str | None
    seed: Any
    n_bytes: int
    steps: dict[str, ArraySpec]
    static: dict[str, ArraySpec]
    meta: dict[str, Any]

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(self.steps)


def scan_episodes(root: os.PathLike | str) -> list[EpisodeRecord]:
    """Headers of all complete episode files in ``root``, sorted by file name.

    The directory must be a dataset (``open_dataset``). Corrupt, truncated or other-version episode files are
    reported with a CorruptEpisodeWarning naming the file and the reason, and skipped. A file repeating the identity
    (``episode_identity``) of an earlier one is reported with a DuplicateEpisodeWarning naming both, and skipped.
    """
    root = Path(root)
    open_dataset(root)
    records: list[EpisodeRecord] = []
    for path in sorted(root.glob(EPISODE_GLOB)):
        if not path.is_file():
            continue
        try:
            h = read_header(path)
            n_bytes = path.stat().st_size
        except FileNotFoundError:  # removed between glob and open
            continue
        except (EpisodeCorruptError, DatasetFormatError, OSError) as e:
            reason = e.reason if isinstance(e, EpisodeCorruptError) else str(e)
            warnings.warn(f"skipping corrupt episode file {path}: {reason}", CorruptEpisodeWarning, stacklevel=2)
            continue
        records.append(EpisodeRecord(path=path, length=h.length, scenario=h.scenario, seed=h.seed, n_bytes=n_bytes,
                                     steps=h.steps, static=h.static, meta=h.meta))
    return _once_each(records, root)


def _once_each(records: list[EpisodeRecord], root: Path) -> list[EpisodeRecord]:
    """``records`` without the repeats of an episode identity (the first file by name is kept, with a warning)."""
    first: dict[tuple, EpisodeRecord] = {}
    kept: list[EpisodeRecord] = []
    for r in records:
        identity = episode_identity(r.meta)
        if identity is None or first.setdefault(identity, r) is r:
            kept.append(r)
            continue
        warnings.warn(f"{root}: {r.name} repeats episode {_describe_identity(identity)} of {first[identity].name}; "
                      "counted once (delete one of the two files)", DuplicateEpisodeWarning, stacklevel=3)
    return kept


def cleanup_partial(root: os.PathLike | str, *, older_than_s: float = 0.0) -> list[Path]:
    """Remove unfinished writes (``.tmp-*`` files) left in ``root`` by a crash; returns the removed paths.

    Only call while no writer is active, or pass ``older_than_s`` larger than the longest episode write so that
    in-progress writes of other processes are kept.
    """
    root = Path(root)
    removed: list[Path] = []
    if not root.is_dir():
        return removed
    now = time.time()
    for path in sorted(root.glob(TMP_PREFIX + "*")):
        try:
            if not path.is_file() or now - path.stat().st_mtime < older_than_s:
                continue
            path.unlink()
            removed.append(path)
        except FileNotFoundError:
            continue
    return removed


# -------------------------------------------------------------------------------------------------------- synthetic
def synthetic_episode(length: int = 40, *, n_cam: int = 2, hw: tuple[int, int] = (16, 16), n_agents: int = 3,
                      seed: int = 0, scenario: str = "synthetic", terminal: bool = False,
                      semantic: bool = False) -> Episode:
    """A small valid episode with random content and every typical key (for tests and benchmarks)."""
    rng = np.random.default_rng(seed)
    T = int(length)
    H, W = hw
    action = rng.uniform(-1, 1, size=(T, 2)).astype(np.float32)
    prev_action = np.zeros_like(action)
    prev_action[1:] = action[:-1]
    reward = rng.normal(size=T).astype(np.float32)
    reward[0] = 0.0
    is_first = np.zeros(T, bool)
    is_first[0] = True
    is_last = np.zeros(T, bool)
    is_last[-1] = True
    steps: dict[str, np.ndarray] = {
        "images": rng.integers(0, 256, size=(T, n_cam, H, W, 3), dtype=np.uint8),
        "action": action,
        "prev_action": prev_action,
        "reward": reward,
        "rt_n_pass": rng.normal(size=T).astype(np.float32),
        "rt_v_parallel": rng.normal(size=T).astype(np.float32),
        "is_first": is_first,
        "is_last": is_last,
        "is_terminal": is_last.copy() if terminal else np.zeros(T, bool),
        "ego": rng.normal(size=(T, 6)).astype(np.float32),
        "agents": rng.normal(size=(T, n_agents, 5)).astype(np.float32),
        "agents_mask": rng.random((T, n_agents)) < 0.7,
        "command": rng.integers(0, 4, size=T, dtype=np.int64),
        "target_point": rng.normal(size=(T, 2)).astype(np.float32),
        "rel_grid_dist": rng.integers(0, 256, size=(T, 4, 4), dtype=np.uint8),
    }
    if semantic:
        steps["semantic"] = rng.integers(0, 8, size=(T, n_cam, H, W), dtype=np.uint8)
    static = {
        "extrinsics": rng.normal(size=(n_cam, 3, 4)).astype(np.float32),
        "intrinsics": rng.normal(size=(n_cam, 3, 3)).astype(np.float32),
    }
    meta = {"scenario": scenario, "seed": int(seed), "camera_names": [f"cam{i}" for i in range(n_cam)],
            "config": {"hz": 10}}
    return Episode(steps=steps, static=static, meta=meta)
