"""Recorder and collection: expert episodes round-trip through the on-disk format; collection is resumable and
keeps training seeds away from evaluation seeds."""

from __future__ import annotations

import numpy as np
import pytest

from crispdrive.data.collect import CollectConfig, collect, job_list, run_episode
from crispdrive.data.dataset import WindowDataset
from crispdrive.data.format import read_episode, scan_episodes
from crispdrive.sim.config import RewardWeights, SimConfig
from crispdrive.sim.expert import ExpertConfig
from crispdrive.sim.reward import RAW_NAMES, TERM_NAMES, reward_terms
from crispdrive.sim.seeds import EVAL_SEEDS

SMALL = SimConfig(image_width=32, image_height=32)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    # without inattention bursts (the collection default), so every episode must complete
    cfg = CollectConfig(episodes=3, scenarios=("HardBrake", "PedestrianCrossing", "StopSign"), workers=1,
                        record_semantic=True, sim=SMALL,
                        expert=ExpertConfig(noise_std=0.05, perturb_prob=0.02, brake_prob=0.004))
    results = collect(out, cfg, progress=False)
    return out, results


def test_collected_episodes_read_back(dataset):
    out, results = dataset
    recs = scan_episodes(out)
    assert {(r.scenario, r.seed) for r in recs} == {("HardBrake", 0), ("PedestrianCrossing", 0), ("StopSign", 0)}
    for r in results:
        assert r["end_reason"] == "route_completed", r
    ep = read_episode(recs[0].path)
    T = ep.length
    assert ep.steps["images"].shape == (T, 6, 32, 32, 3)
    assert ep.steps["semantic"].shape == (T, 6, 32, 32)
    assert ep.static["extrinsics"].shape == (6, 3, 4) and ep.static["intrinsics"].shape == (6, 3, 3)
    # Dreamer convention: prev_action[t] == action[t-1].
    np.testing.assert_array_equal(ep.steps["prev_action"][1:], ep.steps["action"][:-1])
    assert ep.steps["is_terminal"][-1] and ep.steps["is_last"][-1] and ep.steps["is_first"][0]
    assert ep.meta["end_reason"] == "route_completed"
    assert ep.meta["events"][-1]["type"] == "route_completed"
    assert ep.steps["agents"].shape[1:] == (32, 10)
    assert ep.steps["rel_grid_ttc"].shape[1:] == (8, 8)


def test_logged_terms_rescore_to_the_logged_reward(dataset):
    out, _ = dataset
    ep = read_episode(scan_episodes(out)[0].path)
    raw = {k: ep.steps[f"rt_{k}"][1:] for k in RAW_NAMES}
    w = RewardWeights(**ep.meta["sim_config"]["rewards"])
    terms = reward_terms(raw, w)
    total = sum(terms[k] for k in TERM_NAMES)
    np.testing.assert_allclose(total, ep.steps["reward"][1:], rtol=1e-5, atol=1e-5)
    # Another style's weights give a different return from the same logged quantities.
    other = reward_terms(raw, RewardWeights(alpha_wpt=2.0, alpha_dest=1.0))
    assert not np.allclose(sum(other[k] for k in TERM_NAMES), total)


def test_rerun_resumes_without_duplicates(dataset):
    out, _ = dataset
    n = len(scan_episodes(out))
    cfg = CollectConfig(episodes=4, scenarios=("HardBrake", "PedestrianCrossing", "StopSign"), sim=SMALL,
                        max_steps=20)
    new = collect(out, cfg, progress=False)
    assert [(r["scenario"], r["seed"]) for r in new] == [("HardBrake", 1)]
    assert len(scan_episodes(out)) == n + 1


def test_window_dataset_over_collected_data(dataset):
    out, _ = dataset
    ds = WindowDataset(out, seq_len=16, keys=["images", "action", "rel_grid_ttc"], static_keys=["extrinsics"])
    item = ds[0]
    assert item["images"].shape == (16, 6, 32, 32, 3)
    assert item["extrinsics"].shape == (6, 3, 4)


def test_job_list_round_robin_and_training_seeds_only():
    cfg = CollectConfig(episodes=5, scenarios=("A", "B"))
    assert job_list(cfg) == [("A", 0), ("B", 0), ("A", 1), ("B", 1), ("A", 2)]
    with pytest.raises(ValueError, match="reserved for evaluation"):
        CollectConfig(episodes=1, seed_start=EVAL_SEEDS.start)
    with pytest.raises(ValueError, match="episodes=0"):
        CollectConfig(episodes=0)


def test_run_episode_without_writing():
    r = run_episode("CutIn", 2, CollectConfig(sim=SMALL, max_steps=15))
    assert r["path"] is None and r["steps"] == 15 and r["end_reason"] == "max_steps"


def test_expert_action_is_the_decision_before_the_collection_noise(dataset, tmp_path):
    """`action` is what was executed (noise and steering bursts included); `expert_action` the expert's own decision
    — the imitation label. With the default collection noise they differ on most steps, by a burst on some."""
    out, _ = dataset
    ep = read_episode(scan_episodes(out)[0].path)
    a, e = ep.steps["action"][:-1], ep.steps["expert_action"][:-1]
    assert e.shape == a.shape and np.all(np.abs(e) <= 1.0)
    gap = np.abs(a - e)
    assert (gap[:, 1] > 1e-6).mean() > 0.5  # Gaussian noise on the pedal at (almost) every step
    quiet_cfg = CollectConfig(episodes=1, sim=SMALL, max_steps=30, expert=ExpertConfig(noise_std=0.0, perturb_prob=0.0))
    collect(tmp_path, quiet_cfg, progress=False)
    quiet = read_episode(scan_episodes(tmp_path)[0].path)
    np.testing.assert_array_equal(quiet.steps["expert_action"], quiet.steps["action"])


def test_expert_styles_per_episode_are_drawn_from_the_job_and_recorded(tmp_path):
    from crispdrive.data.collect import episode_style

    cfg = CollectConfig(episodes=4, scenarios=("HardBrake", "CutIn"), sim=SMALL, max_steps=12,
                        expert_styles="uniform")
    styles = {job: episode_style(*job, cfg) for job in job_list(cfg)}
    assert all(0.0 <= s <= 1.0 for s in styles.values()) and len(set(styles.values())) == 4
    assert styles == {job: episode_style(*job, cfg) for job in job_list(cfg)}  # a resumed run draws the same
    collect(tmp_path, cfg, progress=False)
    for rec in scan_episodes(tmp_path):
        assert rec.meta["expert_style"] == styles[(rec.scenario, rec.seed)] == rec.meta["expert"]["style"]
    plain = CollectConfig(episodes=1, sim=SMALL)
    assert episode_style("CutIn", 0, plain) is None
    with pytest.raises(ValueError, match="expert_styles='sometimes'"):
        CollectConfig(expert_styles="sometimes")
