"""The CLI's one error boundary: an anticipated failure is one line on stderr and exit code 2; --debug shows the
traceback."""

from __future__ import annotations

import pytest

from crispdrive.cli.main import main


def test_the_error_boundary_gives_one_line_and_debug_the_traceback(tmp_path, capsys, monkeypatch):
    import errno

    import crispdrive.cli.main as cli

    def full_disk(args):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "ckpt"))

    def read_only(args):
        raise PermissionError(errno.EACCES, "Permission denied", "/data/out")

    for fn, words in ((full_disk, "disk is full"), (read_only, "Permission denied: '/data/out' (choose a directory")):
        monkeypatch.setattr(cli, "cmd_scenarios", fn)
        assert main(["scenarios"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and words in err and "Traceback" not in err
        with pytest.raises(OSError):
            main(["--debug", "scenarios"])
    assert "out of memory" in cli.describe_error(MemoryError())
