"""The world model's time scale: control-rate episodes read at the model rate (crispdrive.data.timescale)."""

import numpy as np
import pytest

from crispdrive.data.dataset import WindowDataset
from crispdrive.data.format import open_dataset, synthetic_episode, write_episode
from crispdrive.data.timescale import (
    STEP_VALID,
    SUBSTEP_VALID,
    aggregation,
    interval_starts,
    model_grid,
    model_stride,
    read_model_steps,
    to_model_steps,
)


def test_stride_of_rates():
    assert model_stride(10.0, 2.0) == 5
    assert model_stride(10.0, 10.0) == 1
    with pytest.raises(ValueError, match="model_hz=3"):
        model_stride(10.0, 3.0)
    with pytest.raises(ValueError, match="faster"):
        model_stride(10.0, 20.0)
    with pytest.raises(ValueError, match="model_hz"):
        model_stride(10.0, float("nan"))


def test_grid_ends_on_the_last_step_and_starts_at_the_phase():
    assert model_grid(12, 5, 0).tolist() == [0, 5, 10, 11]
    assert model_grid(11, 5, 0).tolist() == [0, 5, 10]
    assert model_grid(12, 5, 3).tolist() == [3, 8, 11]
    assert model_grid(2, 5, 4).tolist() == [1]
    assert interval_starts(np.array([3, 8, 11])).tolist() == [0, 4, 9]
    with pytest.raises(ValueError, match="phase"):
        model_grid(10, 5, 5)


def test_rules():
    assert aggregation("is_terminal") == "any" and aggregation("is_first") == "any"
    assert aggregation("prev_action") == "mean" and aggregation("reward") == "sum"
    assert aggregation("rt_collision") == "substeps"
    assert aggregation("lat_mean") == "sample" and aggregation("expert_action") == "sample"


def test_to_model_steps_aggregates_each_interval():
    T, k = 12, 5
    t = np.arange(T)
    w = {"speed": t.astype(np.float32), "prev_action": np.stack([t, -t], 1).astype(np.float32),
         "is_terminal": t == T - 1, "is_first": t == 0, "reward": np.ones(T, np.float32),
         "rt_n_pass": t.astype(np.float32)}
    g = model_grid(T, k, 2)  # [2, 7, 11]
    out = to_model_steps(w, 0, g, interval_starts(g), k)
    assert out["speed"].tolist() == [2, 7, 11]  # sampled at the grid point
    assert out["is_first"].tolist() == [True, False, False]  # step 0 lies in model step 0's interval [0, 2]
    assert out["is_terminal"].tolist() == [False, False, True]  # the terminal is never skipped
    assert out["reward"].tolist() == [3, 5, 4]  # summed over (g_{i-1}, g_i]
    np.testing.assert_allclose(out["prev_action"][:, 0], [1.0, 5.0, 9.5])  # mean of [0..2], [3..7], [8..11]
    assert out["rt_n_pass"].shape == (3, k)
    assert out[SUBSTEP_VALID].tolist() == [[True] * 3 + [False] * 2, [True] * 5, [True] * 4 + [False]]
    assert out["rt_n_pass"][0, :3].tolist() == [0, 1, 2] and out["rt_n_pass"][2, :4].tolist() == [8, 9, 10, 11]
    # stride 1 reads every control step unchanged
    one = to_model_steps(w, 0, np.arange(T), np.arange(T), 1)
    assert one["prev_action"].tolist() == w["prev_action"].tolist() and one["rt_n_pass"].shape == (T, 1)


def test_to_model_steps_refuses_a_grid_outside_the_window():
    with pytest.raises(ValueError, match="not inside"):
        to_model_steps({"speed": np.zeros(4)}, 0, np.array([2, 7]), np.array([0, 3]), 5)


def _dataset(tmp_path, lengths):
    root = tmp_path / "ds"
    open_dataset(root, create=True)
    for i, n in enumerate(lengths):
        ep = synthetic_episode(length=n, seed=i)
        ep.steps["speed"] = np.arange(n, dtype=np.float32)  # the control step, to read the grid back
        write_episode(root, ep)
    return root


def test_window_dataset_reads_every_phase_at_the_model_rate(tmp_path):
    root = _dataset(tmp_path, [40])
    ds = WindowDataset(root, seq_len=4, keys=["speed", "is_first", "prev_action"], frame_stride=5, with_index=True)
    phases = {ds.window_phase(i) for i in range(len(ds))}
    assert phases == set(range(5))
    for i in range(len(ds)):
        it = ds[i]
        sp = it["speed"].numpy()
        assert np.all(np.diff(sp) == 5) or sp[-1] == 39  # 0.5 s apart (the last interval may be shorter)
        assert int(it["_start"]) == int(sp[0])
        assert bool(it["is_first"][0]) == (sp[0] < 5)
    direct = read_model_steps(ds.episode_path(0), 40, ["speed"], 5, phase=2)
    assert direct["speed"].tolist() == [2, 7, 12, 17, 22, 27, 32, 37, 39]


def test_short_episodes_are_padded_not_dropped(tmp_path):
    root = _dataset(tmp_path, [12, 60])
    dropped = WindowDataset(root, seq_len=8, keys=["speed"], frame_stride=5)
    assert dropped.num_episodes == 1 and dropped.skipped_short == 1
    ds = WindowDataset(root, seq_len=8, keys=["speed", "is_terminal"], frame_stride=5, pad_short=True)
    assert ds.num_episodes == 2 and ds.skipped_short == 0
    short = [ds[i] for i in range(len(ds)) if ds.window_index(i)[0] == ds._paths.index(
        next(p for p in ds._paths if ds._lengths[ds._paths.index(p)] == 12))]
    assert short, "the 12-step episode gives windows"
    for it in short:
        valid = it[STEP_VALID].numpy()
        n = int(valid.sum())
        assert 1 <= n < 8 and valid[:n].all() and not valid[n:].any()
        assert bool(it["is_terminal"][n - 1]) == bool(it["is_terminal"][-1])  # padding repeats the last step


def test_terminal_windows_are_exactly_the_windows_holding_a_collision(tmp_path):
    root = tmp_path / "ds"
    open_dataset(root, create=True)
    for i, (n, term) in enumerate([(60, True), (75, False), (12, True)]):  # 12: shorter than a window, padded
        write_episode(root, synthetic_episode(length=n, seed=i, terminal=term))
    ds = WindowDataset(root, seq_len=6, keys=["is_terminal"], frame_stride=5, pad_short=True, stride=2)
    found = set(ds.terminal_windows().tolist())
    holds = {i for i in range(len(ds)) if bool(ds[i]["is_terminal"].numpy().any())}
    assert found == holds
    assert len(found) == 5 + 5  # the last window of each of the 5 phases of the 60-step episode, and the short one's 5
    assert all(ds.ends_terminal(ds.window_index(i)[0]) for i in found)


def test_sample_windows_draws_the_terminal_share_and_is_uniform_without_it():
    from crispdrive.world_model.train import sample_windows

    term = np.array([3, 17, 40])
    a = sample_windows(np.random.default_rng(0), 100, 16, term, 0.25)
    assert len(a) == 16 and set(a[-4:].tolist()) <= set(term.tolist())
    plain = sample_windows(np.random.default_rng(0), 100, 16, term, 0.0)
    assert plain.tolist() == np.random.default_rng(0).integers(0, 100, 16).tolist()  # fraction 0: the old draw
    assert sample_windows(np.random.default_rng(0), 100, 16, np.zeros(0, np.int64), 0.5).tolist() == plain.tolist()
