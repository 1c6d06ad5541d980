"""Recorder and collection: expert episodes round-trip through the on-disk format; collection is resumable, refuses
a rerun with other settings, keeps training seeds away from evaluation seeds, and leaves no worker behind when it is
killed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from crispdrive.data.collect import CollectConfig, collect, job_list, run_episode
from crispdrive.data.dataset import WindowDataset
from crispdrive.data.format import read_episode, scan_episodes
from crispdrive.core.reward import RewardWeights
from crispdrive.sim.config import SimConfig
from crispdrive.sim.expert import ExpertConfig
from crispdrive.core.reward import RAW_NAMES, TERM_NAMES, reward_terms
from crispdrive.sim.seeds import EVAL_SEEDS

SMALL = SimConfig(image_width=32, image_height=32)
REPO_ROOT = Path(__file__).resolve().parents[2]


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


def test_rerun_resumes_without_duplicates(tmp_path):
    cfg = CollectConfig(episodes=3, scenarios=("HardBrake", "PedestrianCrossing", "StopSign"), sim=SMALL,
                        max_steps=12)
    collect(tmp_path, cfg, progress=False)
    new = collect(tmp_path, replace(cfg, episodes=4, workers=2), progress=False)  # more jobs: same content
    assert [(r["scenario"], r["seed"]) for r in new] == [("HardBrake", 1)]
    assert collect(tmp_path, cfg, progress=False) == []
    assert len(scan_episodes(tmp_path)) == 4


def test_rerun_with_other_settings_is_refused_naming_them(tmp_path):
    cfg = CollectConfig(episodes=1, scenarios=("CutIn",), sim=SMALL, max_steps=5)
    collect(tmp_path, cfg, progress=False)
    before = sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(ValueError, match=r"--image-size \(sim.image_width\) 32 there, 64 now"):
        collect(tmp_path, replace(cfg, episodes=2, sim=SimConfig()), progress=False)
    with pytest.raises(ValueError, match="--max-steps 5 there, 6 now; rerun with the recorded settings"):
        collect(tmp_path, replace(cfg, episodes=2, max_steps=6), progress=False)
    with pytest.raises(ValueError, match=r"--semantic \(record_semantic\) false there, true now; --inattention "
                                         r"\(expert.inattentive_prob\) 0.05 there, 0.0 now"):
        collect(tmp_path, replace(cfg, record_semantic=True, expert=replace(cfg.expert, inattentive_prob=0.0)),
                progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # refused before any work
    with pytest.raises(ValueError, match="max_steps=0 must be >= 1"):
        CollectConfig(max_steps=0)


def _children(pid: int) -> list[int]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"  # a zombie runs no code; its new parent reaps it when it gets to it


def _wait_for(cond, timeout: float, step: float = 0.1) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step)
    return cond()


def collect_command(out: Path, episodes: int, max_steps: int) -> list[str]:
    return [sys.executable, "-m", "crispdrive.cli.main", "collect", "--scenarios", "HardBrake,CutIn", "--episodes",
            str(episodes), "--workers", "2", "--out", str(out), "--image-size", "32", "--max-steps", str(max_steps),
            "--quiet"]


def repo_env() -> dict:
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]))


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
def test_killed_collect_leaves_no_worker_and_a_rerun_no_duplicate(tmp_path):
    """`kill -9` of a 2-worker collect: its workers die with it (none writes on), and a rerun gives exactly the
    requested episodes, each (scenario, seed) once."""
    out = tmp_path / "ds"
    cmd = collect_command(out, episodes=8, max_steps=25)
    proc = subprocess.Popen(cmd, env=repo_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert _wait_for(lambda: any(out.glob("ep-*.zip")), timeout=120), "no episode written"
        workers = _children(proc.pid)
        assert len(workers) >= 2  # the two workers (and multiprocessing's resource tracker)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        proc.kill()
    assert _wait_for(lambda: not any(_alive(w) for w in workers), timeout=5), \
        [w for w in workers if _alive(w)]
    left = sorted(out.glob("ep-*.zip"))
    time.sleep(1.0)
    assert sorted(out.glob("ep-*.zip")) == left  # nobody writes on
    assert len(left) < 8
    rerun = subprocess.run(cmd, env=repo_env(), capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert f"collected {8 - len(left)} new episodes" in rerun.stdout
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no duplicate (nor corrupt) file to warn about
        recs = scan_episodes(out)
    assert sorted((r.scenario, r.seed) for r in recs) == sorted(job_list(CollectConfig(
        episodes=8, scenarios=("HardBrake", "CutIn"))))
    assert len(list(out.glob("ep-*.zip"))) == 8 and not list(out.glob(".tmp-*"))


def test_a_duplicate_written_by_a_worker_is_refused(tmp_path):
    """The write-time check backs the resume's skip: an episode already in the directory is never written again."""
    from crispdrive.data.format import DuplicateEpisodeError

    cfg = CollectConfig(episodes=1, scenarios=("CutIn",), sim=SMALL, max_steps=5)
    collect(tmp_path, cfg, progress=False)
    with pytest.raises(DuplicateEpisodeError, match="already holds episode CutIn seed 0"):
        run_episode("CutIn", 0, cfg, str(tmp_path))
    assert len(list(tmp_path.glob("ep-*.zip"))) == 1


def test_a_job_run_again_after_its_worker_died_finds_the_episode_it_wrote(tmp_path):
    """A worker can die after writing its episode and before returning it; the job runs again and must find that
    episode rather than fail on the duplicate (tests/faults/test_kill.py kills workers of a real collect). Only the
    same collect call's episode counts: one another writer put there is still refused by the write."""
    from crispdrive.data.collect import _worker, written_summary
    from crispdrive.data.format import DuplicateEpisodeError

    cfg = CollectConfig(episodes=1, scenarios=("CutIn",), sim=SMALL, max_steps=5)
    assert written_summary("CutIn", 0, cfg, tmp_path, "call-1") is None
    first = _worker(("CutIn", 0, cfg, str(tmp_path), None, "call-1"))
    again = _worker(("CutIn", 0, cfg, str(tmp_path), None, "call-1"))  # as the new worker runs the lost job
    assert again["found"] is True and "found" not in first
    keys = ("scenario", "seed", "steps", "path", "end_reason", "collisions")
    assert {k: again[k] for k in keys} == {k: first[k] for k in keys}
    assert len(list(tmp_path.glob("ep-*.zip"))) == 1
    assert written_summary("CutIn", 1, cfg, tmp_path, "call-1") is None  # another job is not done
    assert written_summary("CutIn", 0, cfg, tmp_path, "call-2") is None  # another call's episode is not this one's
    with pytest.raises(DuplicateEpisodeError):
        _worker(("CutIn", 0, cfg, str(tmp_path), None, "call-2"))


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


class _BrakingAgent:
    """A camera-only agent that brakes gently and records what it was shown (run_episode's driver)."""

    name = "braking"
    privileged = False
    needs_images = True

    def __init__(self):
        self.styles, self.shapes, self.resets = [], [], []

    def setup(self, style=None):
        self.styles.append(style)

    def reset(self, route_id, seed):
        self.resets.append((route_id, seed))

    def act(self, obs):
        self.shapes.append(obs.images.shape)
        return np.array([0.0, -0.4], np.float32)

    def close(self):
        pass


def test_an_agent_drives_and_the_expert_labels():
    """With an agent driver the recorded action is the agent's and the label the expert's decision in the state the
    agent reached; the agent sees the rig's cameras and drives in the episode's style (moderate without one)."""
    agent = _BrakingAgent()
    cfg = CollectConfig(sim=SMALL, max_steps=25, driver="braking", expert=ExpertConfig(noise_std=0.0, perturb_prob=0.0))
    r = run_episode("CutIn", 2, cfg, driver=agent)
    assert r["steps"] == 25 and agent.styles == [0.5] and agent.resets == [("CutIn/2", 2)]
    assert agent.shapes[0] == (SMALL.num_cameras, 32, 32, 3) and len(agent.shapes) == 25
    styled = replace(cfg, expert_styles="uniform")
    from crispdrive.data.collect import episode_style

    run_episode("CutIn", 2, styled, driver=agent)
    assert agent.styles[-1] == episode_style("CutIn", 2, styled)
    with pytest.raises(ValueError, match="needs that agent"):
        run_episode("CutIn", 2, cfg)
    with pytest.raises(ValueError, match="driver='expert'"):
        run_episode("CutIn", 2, CollectConfig(sim=SMALL, max_steps=5), driver=agent)
    with pytest.raises(ValueError, match="driver=''"):
        CollectConfig(driver="")


def test_collect_with_an_agent_records_its_actions_and_refuses_another_driver(tmp_path):
    import functools

    from crispdrive.agents import make_agent

    cfg = CollectConfig(episodes=2, scenarios=("HardBrake", "CutIn"), sim=SMALL, max_steps=20, driver="constant",
                        expert=ExpertConfig(noise_std=0.0, perturb_prob=0.0))
    with pytest.raises(ValueError, match="make_driver"):
        collect(tmp_path, cfg, progress=False)
    collect(tmp_path, cfg, progress=False, make_driver=functools.partial(make_agent, "constant"))
    recs = scan_episodes(tmp_path)
    assert len(recs) == 2
    for rec in recs:
        ep = read_episode(rec.path)
        assert rec.meta["driver"] == "constant" and rec.meta["driver_style"] == 0.5
        np.testing.assert_allclose(ep.steps["action"][:-1], np.tile([0.0, 0.3], (20, 1)), atol=1e-6)
        assert np.abs(ep.steps["expert_action"][:-1] - ep.steps["action"][:-1]).max() > 0.05  # the expert's own
    with pytest.raises(ValueError, match="--agent"):  # a rerun with another driver into the same directory
        collect(tmp_path, replace(cfg, driver="lane-keep"), progress=False,
                make_driver=functools.partial(make_agent, "lane-keep"))
    with pytest.raises(ValueError, match="make_driver"):
        collect(tmp_path / "x", replace(cfg, driver="expert"), progress=False,
                make_driver=functools.partial(make_agent, "constant"))
