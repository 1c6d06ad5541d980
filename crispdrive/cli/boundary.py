"""The CLI's boundary: anticipated failures as one line (`describe_error`), warnings as one line each
(`one_line_warnings`), and the process-wide `--threads` (`set_threads`). `cli.main.main` applies them around every
command; `crispdrive --debug ...` keeps Python's tracebacks and warning format."""

from __future__ import annotations

import errno


def one_line_warnings(command: str):
    """A `warnings.formatwarning` for the CLI: each warning one line, `crispdrive COMMAND: warning: MESSAGE
    (Category)`, without Python's file, line number and source line (`--debug` keeps Python's format)."""

    def formatwarning(message, category, filename, lineno, line=None) -> str:
        return f"crispdrive {command}: warning: {message} ({category.__name__})\n"

    return formatwarning


def set_threads(n: int) -> None:
    """`--threads N`: torch's intra-op threads in this process (worker processes keep their one thread each)."""
    if n < 1:
        raise ValueError(f"--threads {n}: must be at least 1")
    import torch

    torch.set_num_threads(n)


def describe_error(e: BaseException) -> str:
    """One line for an anticipated failure: the message, with what to do for the operating system's errors (a path
    that cannot be written, a full disk) and for memory; `crispdrive --debug ...` shows the traceback."""

    if isinstance(e, MemoryError):
        return ("out of memory" + (f" ({e})" if str(e) else "") + "; use smaller sizes (--image-size, batch, "
                "workers) or a machine with more memory")
    if isinstance(e, OSError) and not isinstance(e, (FileNotFoundError, FileExistsError)) and e.errno is not None:
        where = f" {e.filename!r}" if e.filename else ""
        reason = e.strerror or str(e)
        hint = {errno.EACCES: "choose a directory you may write to, or change its permissions",
                errno.EPERM: "choose a directory you may write to, or change its permissions",
                errno.EROFS: "the file system is read-only; choose another output directory",
                errno.ENOSPC: "the disk is full; free space (finished files are kept) and rerun to resume",
                errno.EDQUOT: "the disk quota is used up; free space and rerun to resume",
                errno.EISDIR: "give a file path, not a directory",
                errno.ENOTDIR: "a parent of the path is a file, not a directory"}.get(e.errno)
        return f"{reason}:{where}" + (f" ({hint})" if hint else "")
    return str(e) or type(e).__name__
