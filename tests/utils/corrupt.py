"""Ways a checkpoint file gets damaged, for the integrity tests of every stage."""

from __future__ import annotations

from pathlib import Path


def tensor_data_offset(path: Path) -> int:
    """Where a safetensors file's tensor bytes start (after the 8-byte length and the JSON header)."""
    return 8 + int.from_bytes(Path(path).read_bytes()[:8], "little")


def flip_bytes(path: Path, start: int, n: int = 64) -> None:
    """Invert `n` bytes of `path` from `start` (fewer where the file ends first)."""
    b = bytearray(Path(path).read_bytes())
    for i in range(start, min(start + n, len(b))):
        b[i] ^= 0xFF
    Path(path).write_bytes(bytes(b))


def flip_tensor_bytes(path: Path, n: int = 64) -> None:
    """Invert `n` bytes inside the first tensor of a safetensors file (the header stays valid)."""
    flip_bytes(path, tensor_data_offset(path), n)


def flip_header_byte(path: Path) -> None:
    """Garble the opening brace of a safetensors file's JSON header."""
    flip_bytes(path, 8, 1)


def truncate(path: Path) -> None:
    """Keep the first half of `path` (a write cut short)."""
    b = Path(path).read_bytes()
    Path(path).write_bytes(b[:len(b) // 2])
