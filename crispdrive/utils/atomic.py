"""Atomic file writes: write a temporary file in the same directory, fsync, rename over the target, fsync the
directory. A crash at any point leaves either the old file or the new one, never a torn one."""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def fsync_dir(path: Path) -> None:
    """fsync a directory so a rename in it is durable (best effort where the OS does not allow it)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(final: Path, write: Callable[[BinaryIO], None], tmp_prefix: str = ".tmp-") -> Path:
    """Write via ``write(fileobj)`` to a temp file beside ``final``, fsync, rename; no temp file survives an error."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f"{tmp_prefix}{final.name}.{os.getpid()}.{secrets.token_hex(4)}")
    try:
        with open(tmp, "xb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(e, OSError) and e.errno is not None and not e.filename:  # a failed write() names no file:
            raise OSError(e.errno, e.strerror or str(e), str(final)) from e  # name the one being written
        raise
    fsync_dir(final.parent)
    return final


def atomic_write_bytes(final: Path, data: bytes) -> None:
    atomic_write(final, lambda f: f.write(data))


def atomic_write_text(final: Path, text: str) -> None:
    atomic_write_bytes(final, text.encode())
