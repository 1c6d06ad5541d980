"""A real full disk and a real read-only directory, through the CLI: small tmpfs mounts (ENOSPC once full; EROFS when
mounted read-only, which binds root too, unlike file permissions). Needs the right to mount (root with
CAP_SYS_ADMIN, as on the dev machine and in CI's container); skipped elsewhere — the same failures are also tested
by injection (tests/faults/test_disk_full.py, tests/cli/test_errors.py), which runs everywhere."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from crispdrive.data.format import scan_episodes

REPO_ROOT = Path(__file__).resolve().parents[2]


def _mount(where: Path, options: str) -> bool:
    where.mkdir(parents=True, exist_ok=True)
    if shutil.which("mount") is None or os.geteuid() != 0:
        return False
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", options, f"crispdrive-test-{uuid.uuid4().hex[:8]}", str(where)],
                       capture_output=True, text=True)
    return r.returncode == 0


def _umount(where: Path) -> None:
    subprocess.run(["umount", "-l", str(where)], capture_output=True)


@pytest.fixture
def tmpfs(tmp_path):
    """mount(options) -> a fresh tmpfs directory under tmp_path (skips the test when mounting is not allowed)."""
    mounted: list[Path] = []

    def mount(options: str) -> Path:
        where = tmp_path / f"mnt{len(mounted)}"
        if not _mount(where, options):
            pytest.skip("cannot mount a tmpfs here (needs root with CAP_SYS_ADMIN)")
        mounted.append(where)
        return where

    yield mount
    for where in mounted:
        _umount(where)


def _cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run([sys.executable, "-m", "crispdrive.cli.main", *args], env=env, capture_output=True,
                          text=True, timeout=timeout)


def _one_line_error(r: subprocess.CompletedProcess, command: str) -> str:
    err = r.stderr.strip()
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr and len(err.splitlines()) == 1, r.stderr[-2000:]
    assert err.startswith(f"crispdrive {command}: error: "), err
    return err


COLLECT = ("--scenarios", "HardBrake,CutIn", "--image-size", "32", "--max-steps", "30", "--expert-styles",
           "uniform", "--quiet")


def test_a_full_disk_during_collect_is_one_line_keeps_the_written_episodes_and_a_rerun_with_room_finishes(tmpfs):
    disk = tmpfs("size=64k")  # room for the settings file and two or three 32-px episodes of ~22 KB
    out = disk / "ds"
    r = _cli("collect", "--episodes", "8", "--workers", "1", "--out", str(out), *COLLECT)
    err = _one_line_error(r, "collect")
    assert "No space left on device" in err and str(disk) in err, err
    kept = scan_episodes(out)  # every episode left there reads whole (CRC-checked); no temporary left behind
    assert 1 <= len(kept) < 8 and not list(out.glob(".tmp-*")), (len(kept), sorted(p.name for p in out.iterdir()))
    subprocess.run(["mount", "-o", "remount,size=16m", str(disk)], check=True, capture_output=True)
    r = _cli("collect", "--episodes", "8", "--workers", "1", "--out", str(out), *COLLECT)
    assert r.returncode == 0, r.stderr[-2000:]
    recs = scan_episodes(out)
    assert len(recs) == 8 and len({(e.scenario, e.seed) for e in recs}) == 8  # each once


def test_a_read_only_directory_is_a_one_line_error_for_every_writing_command(tmpfs, tmp_path):
    data = tmp_path / "ds"
    assert _cli("collect", "--episodes", "1", "--out", str(data), "--semantic", *COLLECT).returncode == 0
    ro = tmpfs("ro,size=1m")
    for command, args in (
            ("collect", ["--episodes", "1", "--out", str(ro / "ds"), *COLLECT]),
            ("evaluate", ["--agent", "lane-keep", "--seeds", "1000000", "--scenarios", "CutIn", "--max-steps", "5",
                          "--out", str(ro / "ev"), "--quiet"]),
            ("train-world-model", ["--data", str(data), "--preset", "debug", "--run", str(ro / "run"), "--device",
                                   "cpu", "--quiet", "--set", "steps=2"]),
            ("snapshot", ["--scenario", "CutIn", "--out", str(ro / "snap.png"), "--image-size", "32"]),
            ("train-segmenter", ["--data", str(data), "--out", str(ro / "seg.safetensors"), "--steps", "2", "--quiet"])):
        err = _one_line_error(_cli(command, *args), command)
        assert "Read-only file system" in err and str(ro) in err, (command, err)
    assert not any(ro.iterdir())


NOBODY = 65534


def _as_nobody(*args: str, home: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    """The CLI run as an unprivileged user (uid/gid 65534) through util-linux's setpriv."""
    env = dict(os.environ, HOME=str(home),
               PYTHONPATH=os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run(["setpriv", f"--reuid={NOBODY}", f"--regid={NOBODY}", "--clear-groups", sys.executable,
                           "-m", "crispdrive.cli.main", *args], env=env, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture
def shared_dir():
    """A root-owned directory others may read but not write (0755), outside pytest's private (0700) tmp tree."""
    if os.geteuid() != 0 or shutil.which("setpriv") is None:
        pytest.skip("needs root and setpriv to run a command as another user")
    import tempfile

    where = Path(tempfile.mkdtemp(prefix="crispdrive-perm-"))
    where.chmod(0o755)
    yield where
    shutil.rmtree(where, ignore_errors=True)


def test_a_directory_the_user_may_not_write_is_a_one_line_error_for_every_writing_command(shared_dir):
    """File permissions, really: root bypasses them (the read-only mount above binds it), so each writing command runs
    as an unprivileged user into a directory it may read but not write — EACCES from the kernel, not injected."""
    data = shared_dir / "ds"
    assert _cli("collect", "--episodes", "1", "--out", str(data), "--semantic", *COLLECT).returncode == 0
    home = shared_dir / "home"
    home.mkdir()
    os.chown(home, NOBODY, NOBODY)
    locked = shared_dir / "locked"
    locked.mkdir(mode=0o755)
    before = sorted(p.name for p in data.iterdir())
    for command, args in (
            ("collect", ["--episodes", "1", "--out", str(locked / "ds"), *COLLECT]),
            ("collect", ["--episodes", "2", "--out", str(data), *COLLECT[:-1], "--semantic", "--quiet"]),  # add to it
            ("evaluate", ["--agent", "lane-keep", "--seeds", "1000000", "--scenarios", "CutIn", "--max-steps", "5",
                          "--out", str(locked / "ev"), "--quiet"]),
            ("train-world-model", ["--data", str(data), "--preset", "debug", "--run", str(locked / "run"), "--device",
                                   "cpu", "--quiet", "--set", "steps=2"]),
            ("snapshot", ["--scenario", "CutIn", "--out", str(locked / "snap.png"), "--image-size", "32"]),
            ("train-segmenter", ["--data", str(data), "--out", str(locked / "seg.safetensors"), "--steps", "2",
                                 "--quiet"])):
        err = _one_line_error(_as_nobody(command, *args, home=home), command)
        assert "Permission denied" in err and str(shared_dir) in err, (command, err)
    assert not any(locked.iterdir())
    assert sorted(p.name for p in data.iterdir()) == before  # the dataset it could read is untouched
