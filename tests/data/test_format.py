"""Tests of the on-disk episode format (crispdrive.data.format)."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import tempfile
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from crispdrive.data import format as fmt
from crispdrive.data.format import (
    DATASET_MARKER,
    FORMAT_VERSION,
    CorruptEpisodeWarning,
    DatasetFormatError,
    DuplicateEpisodeError,
    DuplicateEpisodeWarning,
    Episode,
    EpisodeCorruptError,
    EpisodeReader,
    EpisodeValidationError,
    cleanup_partial,
    open_dataset,
    read_episode,
    read_header,
    read_static,
    read_window,
    scan_episodes,
    synthetic_episode,
    write_episode,
)

REPO_ROOT = Path(__file__).resolve().parents[2]


def assert_same_arrays(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert list(a) == list(b)
    for k in a:
        assert a[k].dtype == b[k].dtype, k
        assert a[k].shape == b[k].shape, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def visible_files(root: Path) -> list[str]:
    return sorted(p.name for p in root.iterdir())


# ------------------------------------------------------------------------------------------------------ round trip
def test_round_trip_all_keys(tmp_path: Path) -> None:
    ep = synthetic_episode(77, seed=5, semantic=True, terminal=True)
    path = write_episode(tmp_path, ep, chunk_len=8)
    assert path.parent == tmp_path and path.name.startswith("ep-synthetic-00000005-") and path.suffix == ".zip"
    back = read_episode(path)
    assert_same_arrays(ep.steps, back.steps)
    assert_same_arrays(ep.static, back.static)
    assert back.meta == ep.meta
    assert back.length == 77
    back.validate()
    # results are fresh, writable arrays
    assert all(a.flags.writeable for a in back.steps.values())


def test_header_describes_layout(tmp_path: Path) -> None:
    ep = synthetic_episode(70, seed=1)
    path = write_episode(tmp_path, ep, chunk_len=16, whole_max_bytes=1024)
    h = read_header(path)
    assert h.format_version == FORMAT_VERSION and h.length == 70 and h.chunk_len == 16
    assert h.keys == tuple(ep.steps)
    img = h.steps["images"]
    assert img.dtype == np.uint8 and img.shape == (2, 16, 16, 3) and img.chunk_len == 16 and img.n_chunks == 5
    # small arrays (70 * 4 bytes <= 1024) are stored whole
    assert h.steps["reward"].chunk_len == 70 and h.steps["reward"].n_chunks == 1
    assert h.static["extrinsics"].shape == (2, 3, 4)
    assert h.meta["scenario"] == "synthetic" and h.seed == 1
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        assert all(i.compress_type == zipfile.ZIP_DEFLATED for i in zf.infolist())
    assert "header.json" in names and "steps/images/00004" in names and "static/extrinsics" in names
    assert read_static(path)["intrinsics"].shape == (2, 3, 3)


def test_the_writer_is_kept_in_the_header_outside_the_meta(tmp_path: Path) -> None:
    ep = synthetic_episode(10, seed=3)
    a = read_header(write_episode(tmp_path / "a", ep, writer="call-1"))
    b = read_header(write_episode(tmp_path / "b", ep))
    assert a.writer == "call-1" and b.writer == ""  # none given: none recorded
    assert a.meta == b.meta == ep.meta  # the episode itself is the same


def test_read_episode_key_subset(tmp_path: Path) -> None:
    ep = synthetic_episode(20)
    path = write_episode(tmp_path, ep)
    back = read_episode(path, keys=["reward", "images"])
    assert list(back.steps) == ["reward", "images"]
    np.testing.assert_array_equal(back.steps["images"], ep.steps["images"])


_DTYPES = ["bool", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64", "float16", "float32",
           "float64", "complex64", ">f8", ">i4"]


@st.composite
def episodes(draw):
    T = draw(st.integers(1, 70))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    ep = synthetic_episode(T, n_cam=draw(st.integers(1, 3)), hw=(draw(st.integers(1, 6)), draw(st.integers(1, 6))),
                           seed=seed, terminal=draw(st.booleans()))
    for i in range(draw(st.integers(0, 4))):
        dtype = np.dtype(draw(st.sampled_from(_DTYPES)))
        trailing = tuple(draw(st.lists(st.integers(0, 4), max_size=3)))
        shape = (T, *trailing)
        if dtype.kind == "b":
            arr = rng.random(shape) < 0.5
        elif dtype.kind in "iu":
            info = np.iinfo(dtype)
            arr = rng.integers(info.min, info.max, size=shape, dtype=dtype.newbyteorder("="), endpoint=True)
        else:
            arr = rng.normal(size=shape) * 1e3
            if dtype.kind == "c":
                arr = arr + 1j * rng.normal(size=shape)
        ep.steps[f"extra_{i}.k-{dtype.str[1:]}"] = np.asarray(arr).astype(dtype)
    if draw(st.booleans()):
        ep.static["scalar"] = np.array(draw(st.floats(allow_nan=False)), dtype=np.float64)
        ep.static["empty"] = np.zeros((0, 3), np.int16)
    ep.meta["note"] = draw(st.text(max_size=10))
    return ep


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ep=episodes(), chunk_len=st.integers(1, 12), whole=st.sampled_from([0, 200, 1 << 20]),
       level=st.sampled_from([0, 1, 6]), data=st.data())
def test_round_trip_property(ep: Episode, chunk_len: int, whole: int, level: int, data) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = write_episode(d, ep, chunk_len=chunk_len, whole_max_bytes=whole, compresslevel=level)
        back = read_episode(path)
        assert_same_arrays(ep.steps, back.steps)
        assert_same_arrays(ep.static, back.static)
        assert back.meta == json.loads(json.dumps(ep.meta))
        T = ep.length
        start = data.draw(st.integers(0, T - 1))
        length = data.draw(st.integers(1, T - start))
        w = read_window(path, start, length)
        assert_same_arrays({k: v[start:start + length] for k, v in ep.steps.items()}, w)


# ---------------------------------------------------------------------------------------------------------- windows
@pytest.mark.parametrize("start,length", [(0, 10), (0, 1), (7, 1), (7, 2), (8, 1), (7, 20), (3, 50), (90, 10),
                                          (99, 1), (0, 100), (60, 40)])
def test_window_equals_slice_at_chunk_boundaries(tmp_path: Path, start: int, length: int) -> None:
    ep = synthetic_episode(100, seed=2)
    path = write_episode(tmp_path, ep, chunk_len=8, whole_max_bytes=0)  # chunk everything
    w = read_window(path, start, length)
    assert_same_arrays({k: v[start:start + length] for k, v in ep.steps.items()}, w)
    w2 = read_window(path, start, length, keys=["images", "is_last"])
    assert list(w2) == ["images", "is_last"]


def test_window_decompresses_only_overlapping_chunks(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ep = synthetic_episode(100, seed=2)
    path = write_episode(tmp_path, ep, chunk_len=8)  # images (150 KB) chunked, reward (400 B) stored whole
    read: list[str] = []
    orig = EpisodeReader._read_member

    def spy(self, name, nbytes):
        read.append(name)
        return orig(self, name, nbytes)

    monkeypatch.setattr(EpisodeReader, "_read_member", spy)
    read_window(path, 7, 2, keys=["images", "reward"])
    assert read == ["steps/images/00000", "steps/images/00001", "steps/reward/00000"]
    read.clear()
    read_window(path, 96, 4, keys=["images"])
    assert read == ["steps/images/00012"]


def test_window_out_of_range_and_unknown_key(tmp_path: Path) -> None:
    path = write_episode(tmp_path, synthetic_episode(20))
    for start, length in [(-1, 2), (19, 2), (0, 21), (5, 0)]:
        with pytest.raises(IndexError, match="out of range"):
            read_window(path, start, length)
    with pytest.raises(KeyError, match="nope"):
        read_window(path, 0, 2, keys=["nope"])


# ------------------------------------------------------------------------------------------------------- validation
def _mutations():
    def drop(key):
        def f(ep):
            del ep.steps[key]
        return f

    def setk(key, fn):
        def f(ep):
            ep.steps[key] = fn(ep.steps[key])
        return f

    def first_true(a):
        a = a.copy()
        a[3] = True
        return a

    def last_false(a):
        a = a.copy()
        a[-1] = False
        return a

    def nan_at(a):
        a = a.copy()
        a[2] = np.nan
        return a

    def nonzero_first(a):
        a = a.copy()
        a[0] = 1
        return a

    muts = [(f"missing-{k}", k, drop(k)) for k in fmt.REQUIRED_KEYS]
    muts += [
        ("short-agents", "agents", setk("agents", lambda a: a[:-1])),
        ("images-float", "images", setk("images", lambda a: a.astype(np.float32))),
        ("images-no-rgb", "images", setk("images", lambda a: a[..., :2])),
        ("images-4d", "images", setk("images", lambda a: a[:, 0])),
        ("is_first-twice", "is_first", setk("is_first", first_true)),
        ("is_first-int", "is_first", setk("is_first", lambda a: a.astype(np.int8))),
        ("is_last-missing-at-end", "is_last", setk("is_last", last_false)),
        ("is_last-early", "is_last", setk("is_last", first_true)),
        ("is_terminal-not-last", "is_terminal", setk("is_terminal", first_true)),
        ("reward-nan", "reward", setk("reward", nan_at)),
        ("reward-first", "reward", setk("reward", nonzero_first)),
        ("reward-2d", "reward", setk("reward", lambda a: a[:, None])),
        ("action-int", "action", setk("action", lambda a: a.astype(np.int32))),
        ("prev_action-first", "prev_action", setk("prev_action", nonzero_first)),
        ("prev_action-shape", "prev_action", setk("prev_action", lambda a: a[:, :1])),
        ("semantic-shape", "semantic", lambda ep: ep.steps.__setitem__("semantic", np.zeros((ep.length, 1), np.uint8))),
        ("semantic-dtype", "semantic",
         lambda ep: ep.steps.__setitem__("semantic", np.zeros(ep.steps["images"].shape[:4], np.int32))),
        ("object-dtype", "weird", lambda ep: ep.steps.__setitem__("weird", np.array([None] * ep.length))),
        ("string-dtype", "names", lambda ep: ep.steps.__setitem__("names", np.array(["a"] * ep.length))),
        ("list-not-array", "lst", lambda ep: ep.steps.__setitem__("lst", [0.0] * ep.length)),
        ("scalar-step", "zero_d", lambda ep: ep.steps.__setitem__("zero_d", np.float32(1.0))),
        ("bad-key-name", "a/b", lambda ep: ep.steps.__setitem__("a/b", np.zeros(ep.length))),
        ("static-object", "cams", lambda ep: ep.static.__setitem__("cams", np.array([object()]))),
        ("meta-not-json", "meta", lambda ep: ep.meta.__setitem__("x", object())),
    ]
    return muts


@pytest.mark.parametrize("name,key,mutate", _mutations(), ids=[m[0] for m in _mutations()])
def test_validation_error_names_key(tmp_path: Path, name: str, key: str, mutate) -> None:
    ep = synthetic_episode(12)
    ep.validate()
    mutate(ep)
    with pytest.raises(EpisodeValidationError) as ei:
        ep.validate()
    assert repr(key) in str(ei.value) or key in str(ei.value)
    assert ei.value.key == key
    with pytest.raises(EpisodeValidationError):
        write_episode(tmp_path, ep)
    assert not list(tmp_path.glob("ep-*")) and not list(tmp_path.glob(".tmp-*"))


def test_validation_accepts_length_one_and_numpy_meta() -> None:
    ep = synthetic_episode(1)
    ep.meta["seed"] = np.int64(3)
    ep.meta["arr"] = np.arange(3)
    ep.validate()
    assert ep.length == 1


def test_numpy_meta_round_trips_as_python(tmp_path: Path) -> None:
    ep = synthetic_episode(5)
    ep.meta.update(seed=np.int64(7), gains=np.array([1.5, 2.0]), path=Path("/x"))
    path = write_episode(tmp_path, ep)
    assert "-00000007-" in path.name
    assert read_header(path).meta["gains"] == [1.5, 2.0]


# ----------------------------------------------------------------------------------------------- dataset directory
def test_open_dataset_create_and_check(tmp_path: Path) -> None:
    root = tmp_path / "a" / "b"
    with pytest.raises(FileNotFoundError, match=str(root)):
        open_dataset(root)
    info = open_dataset(root, create=True, info={"purpose": "test"})
    assert info.format_version == FORMAT_VERSION and info.root == root and info.info == {"purpose": "test"}
    marker = json.loads((root / DATASET_MARKER).read_text())
    assert marker["format_version"] == FORMAT_VERSION and marker["created"]
    assert open_dataset(root).created == info.created  # idempotent, keeps the marker
    assert open_dataset(root, create=True).created == info.created
    assert scan_episodes(root) == []


def test_missing_marker_is_clear_error(tmp_path: Path) -> None:
    with pytest.raises(DatasetFormatError, match="empty") as ei:
        open_dataset(tmp_path)
    assert str(tmp_path) in str(ei.value)
    (tmp_path / "something.txt").write_text("x")
    with pytest.raises(DatasetFormatError, match="dataset.json") as ei:
        scan_episodes(tmp_path)
    assert str(tmp_path) in str(ei.value)
    assert isinstance(ei.value, ValueError)


def test_wrong_format_version(tmp_path: Path) -> None:
    (tmp_path / DATASET_MARKER).write_text(json.dumps({"format": fmt.FORMAT_NAME, "format_version": 999}))
    for call in (lambda: open_dataset(tmp_path), lambda: open_dataset(tmp_path, create=True),
                 lambda: scan_episodes(tmp_path), lambda: write_episode(tmp_path, synthetic_episode(3))):
        with pytest.raises(DatasetFormatError) as ei:
            call()
        msg = str(ei.value)
        assert str(tmp_path) in msg and "999" in msg and f"supports format_version {FORMAT_VERSION}" in msg
    assert not list(tmp_path.glob("ep-*"))


def test_garbage_marker(tmp_path: Path) -> None:
    (tmp_path / DATASET_MARKER).write_text("{not json")
    with pytest.raises(DatasetFormatError, match="unreadable"):
        open_dataset(tmp_path)
    (tmp_path / DATASET_MARKER).write_text(json.dumps({"format": "other", "format_version": FORMAT_VERSION}))
    with pytest.raises(DatasetFormatError, match="not a crispdrive dataset marker"):
        open_dataset(tmp_path)


def test_file_names_sort_stably(tmp_path: Path) -> None:
    names = []
    for seed, scen in [(2, "b"), (10, "a"), (1, "a"), (3, "weird name/../x")]:
        ep = synthetic_episode(3, seed=seed, scenario=scen)
        names.append(write_episode(tmp_path, ep).name)
    recs = scan_episodes(tmp_path)
    assert [r.name for r in recs] == sorted(names)
    assert [(r.scenario, r.seed) for r in recs] == [("a", 1), ("a", 10), ("b", 2), ("weird name/../x", 3)]
    assert all("/" not in n and n.startswith("ep-") for n in names)
    ep = synthetic_episode(3)
    ep.meta["seed"] = -4
    assert "-n00000004-" in write_episode(tmp_path, ep).name
    ep.meta.pop("seed")
    assert "-noseed-" in write_episode(tmp_path, ep).name
    write_episode(tmp_path, ep, name="ep-fixed.zip")
    with pytest.raises(FileExistsError):
        write_episode(tmp_path, ep, name="ep-fixed.zip")
    with pytest.raises(ValueError):
        write_episode(tmp_path, ep, name="other.zip")


def test_scan_records(tmp_path: Path) -> None:
    ep = synthetic_episode(33, seed=4, scenario="merge")
    path = write_episode(tmp_path, ep)
    (rec,) = scan_episodes(tmp_path)
    assert rec.path == path and rec.length == 33 and rec.scenario == "merge" and rec.seed == 4
    assert rec.n_bytes == path.stat().st_size and rec.keys == tuple(ep.steps)
    assert rec.meta["camera_names"] == ["cam0", "cam1"]


# ------------------------------------------------------------------------------------------- one file per identity
def test_duplicate_identity_is_refused_at_write_time(tmp_path: Path) -> None:
    first = write_episode(tmp_path, synthetic_episode(5, seed=3, scenario="CutIn"))
    with pytest.raises(DuplicateEpisodeError, match=f"CutIn seed 3 \\({first.name}\\)") as ei:
        write_episode(tmp_path, synthetic_episode(7, seed=3, scenario="CutIn"))
    assert ei.value.existing == first and isinstance(ei.value, FileExistsError)
    styled = synthetic_episode(5, seed=3, scenario="CutIn")
    styled.meta["expert_style"] = 0.25  # another style: another episode
    write_episode(tmp_path, styled)
    with pytest.raises(DuplicateEpisodeError, match="CutIn seed 3 style 0.25"):
        write_episode(tmp_path, styled)
    write_episode(tmp_path, synthetic_episode(5, seed=4, scenario="CutIn"))
    assert fmt.find_episode(tmp_path, {"scenario": "CutIn", "seed": 3, "expert_style": None}) == first
    assert len(scan_episodes(tmp_path)) == 3 and not list(tmp_path.glob(fmt.TMP_PREFIX + "*"))


def test_scan_counts_a_repeated_identity_once(tmp_path: Path) -> None:
    """A duplicate written around the check (an older crispdrive, a copy) is counted once, with a warning naming it."""
    first = write_episode(tmp_path, synthetic_episode(5, seed=1, scenario="HardBrake"))
    twin = tmp_path / (first.name[:-len(".zip")][:-8] + "zzzzzzzz.zip")
    twin.write_bytes(first.read_bytes())
    write_episode(tmp_path, synthetic_episode(5, seed=2, scenario="HardBrake"))
    with pytest.warns(DuplicateEpisodeWarning, match=f"{twin.name} repeats episode HardBrake seed 1 of {first.name}"):
        recs = scan_episodes(tmp_path)
    assert [(r.scenario, r.seed) for r in recs] == [("HardBrake", 1), ("HardBrake", 2)]
    assert recs[0].path == first


# ---------------------------------------------------------------------------------------------------- atomic writes
def test_crash_inside_write_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    good = write_episode(tmp_path, synthetic_episode(10, seed=0))
    calls = {"n": 0}
    orig = zipfile.ZipFile.writestr

    def failing(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 4:
            raise OSError("disk full (simulated)")
        return orig(self, *a, **k)

    monkeypatch.setattr(zipfile.ZipFile, "writestr", failing)
    with pytest.raises(OSError, match="simulated"):
        write_episode(tmp_path, synthetic_episode(50, seed=1))
    monkeypatch.undo()
    assert visible_files(tmp_path) == sorted([DATASET_MARKER, good.name])
    assert [r.path for r in scan_episodes(tmp_path)] == [good]


def test_crash_at_rename_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    open_dataset(tmp_path, create=True)

    def boom(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(fmt.os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        write_episode(tmp_path, synthetic_episode(10))
    monkeypatch.undo()
    assert visible_files(tmp_path) == [DATASET_MARKER]


def test_killed_writer_leaves_only_temp_file(tmp_path: Path) -> None:
    """A process killed mid-write (no cleanup runs) leaves a .tmp- file that readers ignore and cleanup removes."""
    good = write_episode(tmp_path, synthetic_episode(10, seed=0))
    script = f"""
import os, zipfile
from crispdrive.data import format as fmt
orig = zipfile.ZipFile.writestr
n = [0]
def die(self, *a, **k):
    n[0] += 1
    if n[0] == 5:
        os._exit(9)
    return orig(self, *a, **k)
zipfile.ZipFile.writestr = die
fmt.write_episode({str(tmp_path)!r}, fmt.synthetic_episode(60, seed=1))
"""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 9, proc.stderr
    temps = sorted(tmp_path.glob(fmt.TMP_PREFIX + "*"))
    assert len(temps) == 1 and temps[0].stat().st_size > 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a temp file must not even produce a warning
        assert [r.path for r in scan_episodes(tmp_path)] == [good]
    assert cleanup_partial(tmp_path, older_than_s=3600) == []  # too fresh: could be a live writer
    assert cleanup_partial(tmp_path) == temps
    assert visible_files(tmp_path) == sorted([DATASET_MARKER, good.name])
    assert cleanup_partial(tmp_path / "missing") == []


# --------------------------------------------------------------------------------------------------- corrupt files
def _member_data_offset(path: Path, member: str) -> tuple[int, int]:
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo(member)
    with open(path, "rb") as f:
        f.seek(info.header_offset)
        local = f.read(30)
    n, m = struct.unpack("<HH", local[26:30])
    return info.header_offset + 30 + n + m, info.compress_size


def test_truncated_and_random_files_are_skipped_with_warning(tmp_path: Path) -> None:
    good = [write_episode(tmp_path, synthetic_episode(40, seed=s)) for s in range(2)]
    data = good[0].read_bytes()
    trunc = tmp_path / "ep-trunc-0-aaaaaaaa.zip"
    trunc.write_bytes(data[: len(data) // 2])
    rand = tmp_path / "ep-random-0-bbbbbbbb.zip"
    rand.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    empty = tmp_path / "ep-empty-0-cccccccc.zip"
    empty.write_bytes(b"")
    nohdr = tmp_path / "ep-nohdr-0-dddddddd.zip"
    with zipfile.ZipFile(nohdr, "w") as zf:
        zf.writestr("something", b"x")
    badhdr = tmp_path / "ep-badhdr-0-eeeeeeee.zip"
    with zipfile.ZipFile(badhdr, "w") as zf:
        zf.writestr("header.json", b"{oops")
    with pytest.warns(CorruptEpisodeWarning) as rec:
        records = scan_episodes(tmp_path)
    assert [r.path for r in records] == sorted(good)
    messages = [str(w.message) for w in rec]
    for bad in (trunc, rand, empty, nohdr, badhdr):
        assert sum(str(bad) in m for m in messages) == 1, (bad, messages)
    assert any("header.json is missing" in m for m in messages)
    with pytest.raises(EpisodeCorruptError, match="trunc"):
        read_header(trunc)


def test_member_missing_from_header_is_corrupt(tmp_path: Path) -> None:
    src = write_episode(tmp_path, synthetic_episode(40, seed=0), chunk_len=8, whole_max_bytes=0)
    dst = tmp_path / "ep-partial-0-ffffffff.zip"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            if info.filename != "steps/images/00003":
                zout.writestr(info, zin.read(info.filename))
    with pytest.raises(EpisodeCorruptError, match="steps/images/00003"):
        read_header(dst)
    with pytest.warns(CorruptEpisodeWarning, match="ep-partial"):
        assert [r.path for r in scan_episodes(tmp_path)] == [src]


def test_other_version_episode_file_is_skipped(tmp_path: Path) -> None:
    src = write_episode(tmp_path, synthetic_episode(10, seed=0))
    dst = tmp_path / "ep-future-0-99999999.zip"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info.filename)
            if info.filename == "header.json":
                h = json.loads(data)
                h["format_version"] = FORMAT_VERSION + 1
                data = json.dumps(h).encode()
            zout.writestr(info, data)
    with pytest.raises(DatasetFormatError, match=f"format_version {FORMAT_VERSION + 1}"):
        read_header(dst)
    with pytest.warns(CorruptEpisodeWarning, match="ep-future"):
        assert [r.path for r in scan_episodes(tmp_path)] == [src]


def test_bit_rot_in_a_chunk_is_detected(tmp_path: Path) -> None:
    ep = synthetic_episode(40, seed=0)
    path = write_episode(tmp_path, ep, chunk_len=8, whole_max_bytes=0)
    off, size = _member_data_offset(path, "steps/images/00002")
    raw = bytearray(path.read_bytes())
    raw[off + size // 2] ^= 0xFF
    path.write_bytes(bytes(raw))
    read_header(path)  # the header is intact
    np.testing.assert_array_equal(read_window(path, 0, 16)["images"], ep.steps["images"][:16])
    with pytest.raises(EpisodeCorruptError, match="steps/images/00002") as ei:
        read_window(path, 10, 8)
    assert str(path) in str(ei.value)
