"""Atomic, versioned, digest-checked training checkpoints shared by the stages:

    DIR/step-XXXXXXX.safetensors   module weights (safetensors)
    DIR/step-XXXXXXX.opt.pt        optimiser state(s)
    DIR/step-XXXXXXX.json          metadata: resolved config, code version, step, a unique `ckpt_id`, the sha256 and
                                   size of every file above (`files`), anything the stage adds (a later stage
                                   records the `ckpt_id` it was trained from)
    DIR/latest.json                pointer to the newest complete checkpoint, written last

Every file goes through `atomic_write_bytes`, and `latest.json` is replaced only after the checkpoint's files are
complete, so a kill at any moment leaves the previous checkpoint loadable.

Integrity (docs/reliability.md). The digest of a weights or optimiser file is the sha256 of the file's bytes,
recorded with its size in the step JSON when the checkpoint is written (`files`: {file name: {"sha256", "size"}}),
and checked against the bytes read on every load, before they are parsed. A file that is missing, truncated, does
not match its digest, or does not parse, an unreadable or incomplete step JSON and a garbage `latest.json` are all
refused with one `CorruptCheckpointError` (a ValueError) naming the file and what is wrong. Checkpoints written
before the digests existed carry no `files` and are loaded unchecked (they are still refused when they do not
parse). Which checkpoint a stage then uses is `resolve_checkpoint`'s rule: resuming training falls back to the
newest older intact one, loading for use refuses.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
import uuid
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import torch
from safetensors.torch import load, save
from torch import nn

from .atomic import atomic_write_bytes

T = TypeVar("T")
FILES_KEY = "files"  # step JSON: {file name: {"sha256": hex digest of its bytes, "size": bytes}}
_STEP_JSON = re.compile(r"step-(\d+)\.json")


class CorruptCheckpointError(ValueError):
    """A checkpoint file is missing, unreadable, truncated, garbled or does not match the digest recorded for it.
    The message names the file and what is wrong; the stage-specific subclasses (VAE, segmenter) derive from it."""


class CheckpointFallbackWarning(UserWarning):
    """Resume skipped a corrupt checkpoint and continues from an older one (the message names both)."""


# ------------------------------------------------------------------------------------------------------- digests
def file_record(data: bytes) -> dict:
    """What the step JSON records of a file's bytes: {"sha256": hex digest, "size": length}."""
    return {"sha256": hashlib.sha256(data).hexdigest(), "size": len(data)}


def check_bytes(path: Path, data: bytes, record: dict | None) -> None:
    """Refuse `data` (the bytes read from `path`) when they differ from the `record` written with them (None:
    written before digests existed, not checked)."""
    if record is None:
        return
    if "size" in record and len(data) != int(record["size"]):
        raise CorruptCheckpointError(f"checkpoint file {path} is {len(data)} bytes, {int(record['size'])} were "
                                     f"written (truncated or overwritten)")
    got = hashlib.sha256(data).hexdigest()
    if got != record.get("sha256"):
        raise CorruptCheckpointError(f"checkpoint file {path} does not match its recorded sha256 (corrupted: "
                                     f"{got[:12]}... read, {str(record.get('sha256'))[:12]}... written)")


def state_digest(obj: Any) -> str:
    """sha256 (hex) of a nested structure of dicts, lists/tuples, tensors and plain values (a torch.save'd training
    state): keys in sorted order, tensors by dtype, shape and bytes. Equal for a state and its torch.load'ed copy."""
    h = hashlib.sha256()

    def feed(o: Any) -> None:
        if isinstance(o, dict):
            h.update(b"{")
            for k in sorted(o, key=repr):
                h.update(repr(k).encode() + b":")
                feed(o[k])
            h.update(b"}")
        elif isinstance(o, (list, tuple)):
            h.update(b"[")
            for v in o:
                feed(v)
            h.update(b"]")
        elif isinstance(o, torch.Tensor):
            t = o.detach().to("cpu").contiguous()
            h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
            t = t.view(torch.int16) if t.dtype == torch.bfloat16 else t
            h.update(t.numpy().tobytes())
        else:
            h.update(repr(o).encode())
        h.update(b";")

    feed(obj)
    return h.hexdigest()


# ------------------------------------------------------------------------------------------------------- reading
def read_json(path: Path, what: str) -> dict:
    """The JSON object in `path` (`what` says which file it is), or CorruptCheckpointError saying what is wrong."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise CorruptCheckpointError(f"{what} {path} is missing (incomplete checkpoint)") from None
    except OSError as e:
        raise CorruptCheckpointError(f"{what} {path} is unreadable ({e})") from None
    try:
        d = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CorruptCheckpointError(f"{what} {path} is not valid JSON ({e}): a corrupted or foreign file") from None
    if not isinstance(d, dict):
        raise CorruptCheckpointError(f"{what} {path} holds a JSON {type(d).__name__}, not an object")
    return d


def read_latest(ckpt_dir: Path | str) -> dict | None:
    """{"step", "stem", "ckpt_id"} of DIR/latest.json (ckpt_id None when written before ids existed); None when
    there is none; CorruptCheckpointError when it is garbled."""
    latest = Path(ckpt_dir) / "latest.json"
    if not latest.exists():
        return None
    d = read_json(latest, "checkpoint pointer")
    try:
        step, stem = int(d["step"]), d["stem"]
    except (KeyError, TypeError, ValueError) as e:
        raise CorruptCheckpointError(f"checkpoint pointer {latest} has no valid step and stem ({e!r})") from None
    if stem != f"step-{step:07d}":
        raise CorruptCheckpointError(f"checkpoint pointer {latest} names step {step} and file {stem!r}: garbled")
    return {"step": step, "stem": stem, "ckpt_id": d.get("ckpt_id")}


def read_meta(stem: Path) -> dict:
    """The metadata of checkpoint `stem` (DIR/step-XXXXXXX.json); CorruptCheckpointError when it is unreadable."""
    path = stem.with_suffix(".json")
    meta = read_json(path, "checkpoint metadata")
    try:
        int(meta["step"])
    except (KeyError, TypeError, ValueError):
        raise CorruptCheckpointError(f"checkpoint metadata {path} has no valid step: incomplete or garbled") from None
    if not isinstance(meta.get(FILES_KEY, {}), dict):
        raise CorruptCheckpointError(f"checkpoint metadata {path} has a garbled {FILES_KEY!r} record")
    return meta


def check_code_version(stem: Path, meta: dict, code_version: str,
                       advice: str = "retrain, or use the code version that wrote it") -> None:
    if meta.get("code_version") != code_version:
        raise ValueError(f"checkpoint {stem} is from model version {meta.get('code_version')!r}; this code reads "
                         f"{code_version!r} ({advice})")


def read_file(stem: Path, meta: dict, suffix: str) -> bytes:
    """The bytes of the checkpoint's file `stem` + `suffix`, checked against the digest its metadata records."""
    path = stem.with_name(stem.name + suffix)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CorruptCheckpointError(f"checkpoint file {path} is missing (incomplete checkpoint)") from None
    except OSError as e:
        raise CorruptCheckpointError(f"checkpoint file {path} is unreadable ({e})") from None
    check_bytes(path, data, meta.get(FILES_KEY, {}).get(path.name))
    return data


def parse_safetensors(data: bytes, path: Path) -> dict[str, torch.Tensor]:
    try:
        return load(data)
    except Exception as e:  # safetensors raises its own error types
        raise CorruptCheckpointError(f"checkpoint file {path} is not readable safetensors ({type(e).__name__}: "
                                     f"{e})") from None


def parse_torch(data: bytes, path: Path) -> Any:
    try:
        return torch.load(io.BytesIO(data), weights_only=False)
    except Exception as e:  # torch raises RuntimeError, UnpicklingError, EOFError, ...
        raise CorruptCheckpointError(f"checkpoint file {path} is not a readable torch file ({type(e).__name__}: "
                                     f"{e})") from None


def read_weights(stem: Path, meta: dict, suffix: str = ".safetensors") -> dict[str, torch.Tensor]:
    return parse_safetensors(read_file(stem, meta, suffix), stem.with_name(stem.name + suffix))


def read_torch(stem: Path, meta: dict, suffix: str = ".opt.pt") -> Any:
    return parse_torch(read_file(stem, meta, suffix), stem.with_name(stem.name + suffix))


# ------------------------------------------------------------------------------------------- which checkpoint
def older_stems(ckpt_dir: Path, below: int | None) -> list[Path]:
    """Stems of the step checkpoints in DIR with a step below `below` (all when None), newest first."""
    steps = sorted((int(m.group(1)) for p in ckpt_dir.glob("step-*.json") if (m := _STEP_JSON.fullmatch(p.name))),
                   reverse=True)
    return [ckpt_dir / f"step-{s:07d}" for s in steps if below is None or s < below]


def resolve_checkpoint(ckpt_dir: Path | str, read: Callable[[Path], T], fallback: bool) -> tuple[Path, T] | None:
    """(stem, read(stem)) of the checkpoint of DIR a stage should load; None when DIR has none (no latest.json).

    `read(stem)` reads and verifies one checkpoint completely, raising CorruptCheckpointError when it is damaged
    (other errors, e.g. another code version, propagate at once). The newest checkpoint is the one latest.json
    names. The rule:

    * fallback=True (resuming training): a corrupt newest checkpoint — or a garbled latest.json — is skipped with a
      CheckpointFallbackWarning naming it, and the newest older intact checkpoint in DIR is used instead (with a
      garbled latest.json: the intact one of highest step); training then recomputes and rewrites the skipped
      steps, exactly as an uninterrupted run would (exact resume). No intact one: CorruptCheckpointError.
    * fallback=False (loading for use: evaluation, the next stage): a corrupt newest checkpoint is refused by name,
      and the message names the newest older intact step if there is one. Silently using an older checkpoint would
      evaluate or build on something else than what the run says it holds (and than what the next stage records).
    """
    ckpt_dir = Path(ckpt_dir)
    try:
        latest = read_latest(ckpt_dir)
    except CorruptCheckpointError as e:
        first, newest, below = e, None, None
    else:
        if latest is None:
            return None
        newest, below = ckpt_dir / latest["stem"], latest["step"]
        try:
            return newest, read(newest)
        except CorruptCheckpointError as e:
            first = e
    skipped = [str(first)]
    for stem in older_stems(ckpt_dir, below):
        try:
            found = read(stem)
        except CorruptCheckpointError as e:
            skipped.append(str(e))
            continue
        if not fallback:
            raise CorruptCheckpointError(f"{first}. {'An older' if newest else 'An'} intact checkpoint exists: "
                                         f"{stem} (step {int(stem.name[5:])}); resuming the training continues from "
                                         "it and rewrites the newer steps") from None
        warnings.warn(f"resuming from {stem}: skipped the newer corrupt checkpoint(s): " + "; ".join(skipped),
                      CheckpointFallbackWarning, stacklevel=3)
        return stem, found
    none = f"no older checkpoint in {ckpt_dir} is intact" if len(skipped) > 1 else f"no older checkpoint in {ckpt_dir}"
    raise CorruptCheckpointError(f"{first}; {none} (train the stage that wrote it again: --no-resume)") from None


# ------------------------------------------------------------------------------------------------------- writing
def write_checkpoint(ckpt_dir: Path | str, step: int, files: dict[str, bytes], meta: dict, code_version: str) -> Path:
    """Write checkpoint `step` of DIR: each of `files` ({suffix: bytes}) atomically as step-XXXXXXX<suffix>, then
    the step JSON (`meta` + step, code version, a new ckpt_id and each file's digest), then latest.json."""
    ckpt_dir = Path(ckpt_dir)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    stem = ckpt_dir / f"step-{step:07d}"
    records = {}
    for suffix, data in files.items():
        atomic_write_bytes(stem.with_name(stem.name + suffix), data)
        records[stem.name + suffix] = file_record(data)
    ckpt_id = uuid.uuid4().hex  # tells two checkpoints of the same step apart (a stage trained again from scratch)
    atomic_write_bytes(stem.with_suffix(".json"), json.dumps(
        {**meta, "step": step, "code_version": code_version, "ckpt_id": ckpt_id, FILES_KEY: records},
        indent=1).encode())
    atomic_write_bytes(ckpt_dir / "latest.json",
                       json.dumps({"step": step, "stem": stem.name, "ckpt_id": ckpt_id}).encode())
    return stem


def weights_bytes(module: nn.Module, metadata: dict[str, str]) -> bytes:
    return save({k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}, metadata=metadata)


def torch_bytes(obj: Any) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


# ------------------------------------------------------------------------------------------ the stages' layout
def save_checkpoint(ckpt_dir: Path | str, module: nn.Module, optimisers: dict[str, Any], step: int, meta: dict,
                    code_version: str) -> Path:
    files = {".safetensors": weights_bytes(module, {"step": str(step), "code_version": code_version}),
             ".opt.pt": torch_bytes({k: o.state_dict() for k, o in optimisers.items()})}
    return write_checkpoint(ckpt_dir, step, files, meta, code_version)


def checkpoint_identity(ckpt_dir: Path | str) -> dict | None:
    """{"step", "stem", "ckpt_id"} of the newest checkpoint in DIR (ckpt_id None when written before ids existed);
    None when DIR has none. What a later stage records to know what it was trained from."""
    return read_latest(ckpt_dir)


def same_checkpoint(recorded: dict | None, now: dict | None) -> bool:
    """Whether a recorded identity names the checkpoint `now`; ids are compared when both have one, else the step and
    file name (identities written before ids existed). A missing record (older runs) is not a mismatch."""
    if recorded is None:
        return True
    if now is None:
        return False
    if recorded.get("ckpt_id") and now.get("ckpt_id"):
        return recorded["ckpt_id"] == now["ckpt_id"]
    return int(recorded["step"]) == int(now["step"]) and recorded.get("stem", now["stem"]) == now["stem"]


def latest_meta(ckpt_dir: Path | str, code_version: str) -> tuple[Path, dict] | None:
    """(stem, metadata) of the newest checkpoint, None when there is none; a clear error for another version or a
    garbled pointer / metadata file (the weights are not read: `read_checkpoint` does)."""
    latest = read_latest(ckpt_dir)
    if latest is None:
        return None
    stem = Path(ckpt_dir) / latest["stem"]
    meta = read_meta(stem)
    check_code_version(stem, meta, code_version)
    return stem, meta


@dataclass(frozen=True)
class Checkpoint:
    """One checkpoint read and verified: its metadata, weights and (when asked for) optimiser states."""

    stem: Path
    meta: dict
    weights: dict[str, torch.Tensor]
    optimisers: dict | None = None


def read_checkpoint(stem: Path, code_version: str, optimisers: bool = False) -> Checkpoint:
    """Read checkpoint `stem` completely (weights, and the optimiser file when `optimisers`), every digest checked."""
    meta = read_meta(stem)
    check_code_version(stem, meta, code_version)
    weights = read_weights(stem, meta)
    opt = read_torch(stem, meta) if optimisers else None
    if opt is not None and not isinstance(opt, dict):
        raise CorruptCheckpointError(f"checkpoint file {stem}.opt.pt holds no optimiser states")
    return Checkpoint(stem, meta, weights, opt)


def find_checkpoint(ckpt_dir: Path | str, code_version: str, resume: bool) -> Checkpoint | None:
    """The checkpoint of DIR to continue training from (`resume`: optimiser states too, a corrupt newest one skipped
    for the newest intact older one) or to use (the newest, refused when corrupt); `resolve_checkpoint`'s rule."""
    found = resolve_checkpoint(ckpt_dir, lambda s: read_checkpoint(s, code_version, optimisers=resume), resume)
    return None if found is None else found[1]


def restore(ck: Checkpoint, module: nn.Module, optimisers: dict[str, Any] | None = None) -> int:
    """Load a read checkpoint into `module` (and `optimisers`); its step."""
    module.load_state_dict(ck.weights)
    for k, o in (optimisers or {}).items():
        if ck.optimisers is None or k not in ck.optimisers:
            raise CorruptCheckpointError(f"checkpoint file {ck.stem}.opt.pt has no state for optimiser {k!r}")
        o.load_state_dict(ck.optimisers[k])
    return int(ck.meta["step"])


def load_checkpoint(ckpt_dir: Path | str, module: nn.Module, code_version: str,
                    optimisers: dict[str, Any] | None = None, resume: bool | None = None) -> tuple[int, dict]:
    """Load the checkpoint `find_checkpoint` picks into `module` (and `optimisers`); (step, metadata), (0, {}) when
    there is none. `resume` defaults to whether optimisers are given (training continues)."""
    ck = find_checkpoint(ckpt_dir, code_version, bool(optimisers) if resume is None else resume)
    if ck is None:
        return 0, {}
    return restore(ck, module, optimisers), ck.meta
