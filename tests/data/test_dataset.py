"""Tests of the window dataset (crispdrive.data.dataset)."""

from __future__ import annotations

import pickle
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from crispdrive.data.dataset import ChunkCache, WindowDataset, make_loader
from crispdrive.data.format import (
    CorruptEpisodeWarning,
    read_episode,
    synthetic_episode,
    write_episode,
)

SEQ = 16


@pytest.fixture
def dataset_dir(tmp_path: Path) -> Path:
    root = tmp_path / "ds"
    lengths = [40, 25, 10, 33]  # the 10-step episode is shorter than SEQ
    for i, T in enumerate(lengths):
        ep = synthetic_episode(T, seed=i, scenario="merge" if i % 2 else "cruise", terminal=i == 0)
        write_episode(root, ep, chunk_len=8, whole_max_bytes=0)
    return root


def episodes_by_path(ds: WindowDataset) -> list:
    return [read_episode(ds.episode_path(e)) for e in range(ds.num_episodes)]


def assert_item_matches(item: dict, ep, start: int, ds: WindowDataset) -> None:
    for k in ds.keys:
        expect = ep.steps[k][start:start + ds.seq_len]
        got = item[k]
        assert isinstance(got, torch.Tensor)
        assert tuple(got.shape) == expect.shape, k
        np.testing.assert_array_equal(got.numpy(), expect, err_msg=k)
    for k in ds.static_keys:
        np.testing.assert_array_equal(item[k].numpy(), ep.static[k])


def test_index_covers_episodes_and_skips_short(dataset_dir: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level("INFO", logger="crispdrive.data.dataset"):
        ds = WindowDataset(dataset_dir, SEQ)
    assert ds.stride == SEQ // 2
    assert ds.num_episodes == 3 and ds.skipped_short == 1 and ds.n_files == 4
    assert "1 shorter than 16" in caplog.text
    starts: dict[int, list[int]] = {}
    for i in range(len(ds)):
        e, s = ds.window_index(i)
        starts.setdefault(e, []).append(s)
    lengths = {e: read_episode(ds.episode_path(e), keys=["reward"]).length for e in starts}
    for e, ss in starts.items():
        T = lengths[e]
        expect = list(range(0, T - SEQ + 1, SEQ // 2))
        if expect[-1] != T - SEQ:
            expect.append(T - SEQ)  # a final window ending at the last step
        assert ss == expect
    assert sorted(lengths.values()) == [25, 33, 40]
    assert "3 episodes" in ds.summary()


def test_items_equal_episode_slices(dataset_dir: Path) -> None:
    ds = WindowDataset(dataset_dir, SEQ, static_keys=["extrinsics"])
    eps = episodes_by_path(ds)
    for i in range(len(ds)):
        e, s = ds.window_index(i)
        item = ds[i]
        assert_item_matches(item, eps[e], s, ds)
    item = ds[-1]
    assert item["images"].dtype == torch.uint8 and item["images"].shape == (SEQ, 2, 16, 16, 3)
    assert item["is_first"].dtype == torch.bool and item["is_terminal"].dtype == torch.bool
    assert item["reward"].dtype == torch.float32 and item["action"].shape == (SEQ, 2)
    assert item["command"].dtype == torch.int64
    assert item["extrinsics"].shape == (2, 3, 4)
    # the last window of each episode ends on is_last
    last_items = [ds[i] for i in range(len(ds)) if ds.window_index(i)[1] + SEQ == eps[ds.window_index(i)[0]].length]
    assert len(last_items) == 3 and all(bool(it["is_last"][-1]) for it in last_items)
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_key_selection_stride_and_filters(dataset_dir: Path) -> None:
    ds = WindowDataset(dataset_dir, SEQ, keys=["images", "is_first"], stride=1)
    assert set(ds[0]) == {"images", "is_first"}
    assert len(ds) == (40 - SEQ + 1) + (25 - SEQ + 1) + (33 - SEQ + 1)
    ds = WindowDataset(dataset_dir, SEQ, scenarios=["merge"])
    assert ds.num_episodes == 2 and ds.skipped_scenario == 2
    assert set(ds.scenario_names) == {"merge"}
    ds = WindowDataset(dataset_dir, SEQ, min_length=30)
    assert ds.num_episodes == 2 and ds.skipped_short == 2
    ds = WindowDataset(dataset_dir, 40, stride=100)
    assert len(ds) == 1 and ds.window_index(0) == (0, 0)
    with pytest.raises(ValueError, match="no usable episodes"):
        WindowDataset(dataset_dir, 41)
    with pytest.raises(ValueError, match="clash"):
        WindowDataset(dataset_dir, SEQ, keys=["images"], static_keys=["images"])
    with pytest.warns(UserWarning, match="lack the keys"), pytest.raises(ValueError, match="no_such_key"):
        WindowDataset(dataset_dir, SEQ, keys=["no_such_key"])


def test_with_index_and_empty_dataset(tmp_path: Path, dataset_dir: Path) -> None:
    ds = WindowDataset(dataset_dir, SEQ, with_index=True)
    it = ds[3]
    assert (int(it["_episode"]), int(it["_start"])) == ds.window_index(3)
    from crispdrive.data.format import open_dataset

    open_dataset(tmp_path / "empty", create=True)
    with pytest.raises(ValueError, match=str(tmp_path / "empty")):
        WindowDataset(tmp_path / "empty", SEQ)


def test_any_dtype_becomes_a_tensor(tmp_path: Path) -> None:
    ep = synthetic_episode(20)
    extra = {"big_endian": np.arange(20 * 3, dtype=">f8").reshape(20, 3), "u16": np.arange(20, dtype=np.uint16),
             "half": np.ones((20, 2), np.float16), "empty": np.zeros((20, 0), np.float32)}
    ep.steps.update(extra)
    write_episode(tmp_path, ep)
    ds = WindowDataset(tmp_path, 8, keys=list(extra))
    item = ds[1]
    s = ds.window_index(1)[1]
    for k, v in extra.items():
        np.testing.assert_array_equal(item[k].numpy(), v[s:s + 8])
    assert item["big_endian"].dtype == torch.float64 and item["half"].dtype == torch.float16
    assert item["u16"].dtype == torch.uint16 and item["empty"].shape == (8, 0)


def test_mismatched_shapes_are_rejected(tmp_path: Path) -> None:
    write_episode(tmp_path, synthetic_episode(20, hw=(8, 8), seed=0))
    write_episode(tmp_path, synthetic_episode(20, hw=(8, 9), seed=1))
    with pytest.raises(ValueError, match="'images'"):
        WindowDataset(tmp_path, 8)
    WindowDataset(tmp_path, 8, keys=["reward"])  # other keys are fine


def test_dataloader_with_workers_returns_correct_windows(dataset_dir: Path) -> None:
    ds = WindowDataset(dataset_dir, SEQ, with_index=True, static_keys=["intrinsics"], cache_bytes=1 << 20)
    ds[0]  # the parent has an open file and a warm cache before forking: workers must not share them
    assert len(ds._readers) == 1
    eps = episodes_by_path(ds)
    loader = make_loader(ds, batch_size=3, shuffle=True, seed=123, num_workers=2)
    seen = []
    for batch in loader:
        assert batch["images"].dtype == torch.uint8 and batch["images"].shape[1:] == (SEQ, 2, 16, 16, 3)
        for b in range(batch["images"].shape[0]):
            e, s = int(batch["_episode"][b]), int(batch["_start"][b])
            assert_item_matches({k: v[b] for k, v in batch.items()}, eps[e], s, ds)
            seen.append((e, s))
    assert sorted(seen) == sorted(ds.window_index(i) for i in range(len(ds)))
    # same seed -> same order, with or without workers; another seed -> another order
    order0 = [tuple(zip(b["_episode"].tolist(), b["_start"].tolist()))
              for b in make_loader(ds, batch_size=3, shuffle=True, seed=123, num_workers=0)]
    assert [p for batch in order0 for p in batch] == seen
    order1 = [p for b in make_loader(ds, batch_size=3, shuffle=True, seed=124) for p in
              zip(b["_episode"].tolist(), b["_start"].tolist())]
    assert order1 != seen


def test_pickle_holds_no_open_state(dataset_dir: Path) -> None:
    ds = WindowDataset(dataset_dir, SEQ)
    ds[0]
    ds[5]
    state = ds.__getstate__()
    assert not {"_readers", "_cache", "_pid"} & set(state)
    clone = pickle.loads(pickle.dumps(ds))
    assert len(clone._readers) == 0 and clone.cache.current_bytes == 0
    for i in (0, 5, len(ds) - 1):
        for k in ds.keys:
            assert torch.equal(clone[i][k], ds[i][k])
    ds.close()
    assert len(ds._readers) == 0


def test_open_files_are_bounded(dataset_dir: Path) -> None:
    ds = WindowDataset(dataset_dir, SEQ, max_open_files=2)
    for i in range(len(ds)):
        ds[i]
        assert len(ds._readers) <= 2


# ------------------------------------------------------------------------------------------------------ LRU cache
def test_chunk_cache_accounting_property() -> None:
    rng = np.random.default_rng(0)
    cache = ChunkCache(10_000)
    for step in range(2000):
        key = int(rng.integers(0, 60))
        if rng.random() < 0.5:
            got = cache.get(key)
            assert got is None or got.shape[0] == key % 7 * 300 + 1
        else:
            arr = np.zeros(key % 7 * 300 + 1, np.uint8)  # 1 .. 1801 bytes
            cache.put(key, arr)
        assert cache.current_bytes <= cache.max_bytes
        assert cache.current_bytes == sum(a.nbytes for a in cache._data.values())
    assert cache.evictions > 0 and cache.hits > 0
    big = np.zeros(20_000, np.uint8)
    cache.put("big", big)
    assert "big" not in cache and cache.current_bytes <= cache.max_bytes
    cache.clear()
    assert cache.current_bytes == 0 and len(cache) == 0
    zero = ChunkCache(0)
    zero.put(1, np.zeros(1))
    assert len(zero) == 0


def test_chunk_cache_is_lru() -> None:
    cache = ChunkCache(300)
    for k in "abc":
        cache.put(k, np.zeros(100, np.uint8))
    cache.get("a")  # a is now most recent
    cache.put("d", np.zeros(100, np.uint8))
    assert "b" not in cache and {"a", "c", "d"} <= set(cache._data)
    cache.put("a", np.zeros(50, np.uint8))  # replacing an entry re-accounts it
    assert cache.current_bytes == 250


def test_dataset_cache_stays_within_budget(dataset_dir: Path) -> None:
    chunk_bytes = 8 * 2 * 16 * 16 * 3  # one images chunk
    budget = 3 * chunk_bytes
    ds = WindowDataset(dataset_dir, SEQ, cache_bytes=budget)
    eps = episodes_by_path(ds)
    rng = np.random.default_rng(1)
    for i in rng.integers(0, len(ds), size=60):
        e, s = ds.window_index(int(i))
        assert_item_matches(ds[int(i)], eps[e], s, ds)
        c = ds.cache
        assert c.current_bytes <= budget
        assert c.current_bytes == sum(a.nbytes for a in c._data.values())
    assert ds.cache.evictions > 0 and ds.cache.hits > 0
    ds0 = WindowDataset(dataset_dir, SEQ, cache_bytes=0)
    assert_item_matches(ds0[2], eps[ds0.window_index(2)[0]], ds0.window_index(2)[1], ds0)
    assert ds0.cache.current_bytes == 0


# ------------------------------------------------------------------------------------------------------ corruption
def _flip_member(path: Path, member: str) -> None:
    from tests.data.test_format import _member_data_offset

    off, size = _member_data_offset(path, member)
    raw = bytearray(path.read_bytes())
    raw[off + size // 2] ^= 0xFF
    path.write_bytes(bytes(raw))


def test_corrupt_file_at_read_time_is_replaced_deterministically(dataset_dir: Path) -> None:
    ds = WindowDataset(dataset_dir, SEQ, with_index=True)
    eps = episodes_by_path(ds)
    bad_e = 1
    bad_path = ds.episode_path(bad_e)
    bad_path.write_bytes(b"\0" * 100)  # the file breaks after the dataset indexed it
    bad_items = [i for i in range(len(ds)) if ds.window_index(i)[0] == bad_e]
    assert bad_items
    clone = pickle.loads(pickle.dumps(ds))  # a fresh process-state copy, to check determinism
    with pytest.warns(CorruptEpisodeWarning) as rec:
        got = {i: ds[i] for i in bad_items}
    assert len(rec) == 1 and str(bad_path) in str(rec[0].message)
    for i, item in got.items():
        e, s = int(item["_episode"]), int(item["_start"])
        assert e != bad_e
        assert_item_matches(item, eps[e], s, ds)
    with pytest.warns(CorruptEpisodeWarning):
        for i in reversed(bad_items):  # other order, other process state: same replacements
            c = clone[i]
            assert (int(c["_episode"]), int(c["_start"])) == (int(got[i]["_episode"]), int(got[i]["_start"]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once per file and process
        ds[bad_items[0]]


def test_corrupt_chunk_replaces_only_overlapping_windows(dataset_dir: Path) -> None:
    ds = WindowDataset(dataset_dir, SEQ, with_index=True, cache_bytes=0)
    eps = episodes_by_path(ds)
    e = 0  # 40 steps, chunks of 8: starts 0, 8, 16, 24
    _flip_member(ds.episode_path(e), "steps/images/00004")  # rows 32..39: only the window starting at 24
    ok = {}
    with pytest.warns(CorruptEpisodeWarning, match=ds.episode_path(e).name):
        for i in range(len(ds)):
            item = ds[i]
            ok[ds.window_index(i)] = (int(item["_episode"]), int(item["_start"]))
            assert_item_matches(item, eps[ok[ds.window_index(i)][0]], ok[ds.window_index(i)][1], ds)
    for (we, ws), served in ok.items():
        if we == e and ws + SEQ > 32:
            assert served != (we, ws)
        else:
            assert served == (we, ws)


def test_all_corrupt_raises(tmp_path: Path) -> None:
    p = write_episode(tmp_path, synthetic_episode(20))
    ds = WindowDataset(tmp_path, 8)
    p.write_bytes(b"junk")
    with pytest.warns(CorruptEpisodeWarning), pytest.raises(RuntimeError, match="no readable window"):
        ds[0]


def test_corrupt_files_at_scan_time_are_skipped(dataset_dir: Path) -> None:
    (dataset_dir / "ep-broken-0-00000000.zip").write_bytes(b"PK\x03\x04garbage")
    with pytest.warns(CorruptEpisodeWarning, match="ep-broken"):
        ds = WindowDataset(dataset_dir, SEQ)
    assert ds.num_episodes == 3
