"""Dynamics training on a latent cache: runs, checkpoints atomically, resumes exactly, rejects bad settings."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from crispdrive.data.format import Episode, write_episode
from crispdrive.core.reward import RAW_NAMES
from crispdrive.world_model.config import get_preset
from crispdrive.utils.checkpoint import CheckpointFallbackWarning, CorruptCheckpointError
from crispdrive.world_model.checkpoint import load_checkpoint, load_world_model
from crispdrive.utils.device import resolve_device
from crispdrive.world_model.train import train_dynamics

from ..utils.corrupt import flip_header_byte, flip_tensor_bytes, truncate
from .synthetic import road_records

N_CAM, C, HW = 6, 4, 4
# one camera rig for every episode, as a collection records it (the decoder reads the batch's first rig)
RIG = np.random.default_rng(123).normal(size=(N_CAM, 3, 4)).astype(np.float32)


def make_cache(root, episodes=2, T=20, seed=0, first=0, terminal=()):
    rng = np.random.default_rng(seed)
    for e in range(episodes):
        steps = {
            "images": np.zeros((T, N_CAM, 2, 2, 3), np.uint8),
            "lat_mean": rng.normal(size=(T, N_CAM, C, HW, HW)).astype(np.float16),
            "action": rng.uniform(-1, 1, (T, 2)).astype(np.float32),
            "reward": np.zeros(T, np.float32),
            "is_first": np.arange(T) == 0, "is_last": np.arange(T) == T - 1,
            "is_terminal": (np.arange(T) == T - 1) & (e in terminal),
            "rel_grid_dist": (rng.random((T, 8, 8)) < 0.2).astype(np.uint8),
            "rel_grid_ttc": (rng.random((T, 8, 8)) < 0.1).astype(np.uint8),
            "speed": rng.uniform(0, 12, T).astype(np.float32), "command": rng.integers(0, 6, T),
            "target_point": rng.normal(0, 10, (T, 2)).astype(np.float32),
            **road_records(rng, T),
        }
        steps["prev_action"] = np.concatenate([np.zeros((1, 2), np.float32), steps["action"][:-1]])
        for k in RAW_NAMES:
            steps[f"rt_{k}"] = rng.random(T).astype(np.float32)
        ep = Episode(steps=steps, static={"extrinsics": RIG},
                     meta={"scenario": "Synthetic", "seed": first + e})
        write_episode(root, ep)
    return root


def cfg(**kw):
    return get_preset("debug").override(**{"vae_latent_ch": C, "seq_len": 8, "batch_size": 2, "steps": 4, **kw})


def test_train_resume_is_exact(tmp_path):
    cache = make_cache(tmp_path / "lat")
    straight = train_dynamics(cache, tmp_path / "a", cfg(), torch.device("cpu"), progress=False, checkpoint_every=2)
    assert straight["steps"] == 4 and straight["skipped_steps"] == 0
    part = train_dynamics(cache, tmp_path / "b", cfg(), torch.device("cpu"), progress=False, checkpoint_every=2,
                          stop_after=2)
    assert part["steps"] == 2
    resumed = train_dynamics(cache, tmp_path / "b", cfg(), torch.device("cpu"), progress=False, checkpoint_every=2)
    assert resumed["new_steps"] == 2
    assert resumed["last"]["total"] == pytest.approx(straight["last"]["total"], rel=1e-5)
    latest = json.loads((tmp_path / "b" / "ckpt" / "latest.json").read_text())
    assert latest["step"] == 4
    assert (tmp_path / "b" / "config.json").exists() and (tmp_path / "b" / "metrics.json").exists()
    assert any((tmp_path / "b" / "tb").iterdir())
    # A corrupt newest checkpoint: resume falls back to step 2 and recomputes the uninterrupted run's steps 3-4.
    final = load_world_model(tmp_path / "a").state_dict()
    flip_tensor_bytes(tmp_path / "b" / "ckpt" / "step-0000004.safetensors")
    with pytest.warns(CheckpointFallbackWarning, match="step-0000002: skipped .*step-0000004.safetensors"):
        again = train_dynamics(cache, tmp_path / "b", cfg(), torch.device("cpu"), progress=False, checkpoint_every=2)
    assert again["new_steps"] == 2
    for k, v in load_world_model(tmp_path / "b").state_dict().items():
        assert torch.allclose(v, final[k], atol=1e-6), k


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A world-model run directory with checkpoints at steps 2 and 4."""
    root = tmp_path_factory.mktemp("trained")
    train_dynamics(make_cache(root / "lat"), root / "w", cfg(), torch.device("cpu"), progress=False,
                   checkpoint_every=2)
    return root / "w"


@pytest.mark.parametrize("damage", [flip_tensor_bytes, truncate, flip_header_byte])
def test_a_corrupt_checkpoint_is_refused_by_name(trained, tmp_path, damage):
    """Loading for use never takes the older intact checkpoint silently: it names the damaged file and that step."""
    shutil.copytree(trained, tmp_path / "w")
    damage(tmp_path / "w" / "ckpt" / "step-0000004.safetensors")
    with pytest.raises(CorruptCheckpointError, match=r"step-0000004.safetensors (does not match its recorded "
                                                     r"sha256|is \d+ bytes).*older intact checkpoint exists: "
                                                     r".*step-0000002 \(step 2\)"):
        load_world_model(tmp_path / "w")
    (tmp_path / "w" / "ckpt" / "latest.json").write_text("not json")
    with pytest.raises(CorruptCheckpointError, match="latest.json is not valid JSON"):
        load_world_model(tmp_path / "w")


def test_nan_steps_are_skipped_and_counted(tmp_path, monkeypatch):
    import crispdrive.world_model.train as tr

    cache = make_cache(tmp_path / "lat")
    real = tr.world_model_loss
    calls = {"n": 0}

    def poisoned(*a, **k):
        out = real(*a, **k)
        calls["n"] += 1
        if calls["n"] == 2:
            out.total = out.total * float("nan")
        return out

    monkeypatch.setattr(tr, "world_model_loss", poisoned)
    m = train_dynamics(cache, tmp_path / "n", cfg(), torch.device("cpu"), progress=False)
    assert m["skipped_steps"] == 1 and m["new_steps"] == 3


def test_terminal_fraction_puts_terminal_windows_in_every_batch(tmp_path, monkeypatch):
    import crispdrive.world_model.train as tr

    cache = make_cache(tmp_path / "lat", episodes=3, T=60, terminal=(1,))
    real, seen = tr._batch, []

    def spy(ds, idx, device):
        b = real(ds, idx, device)
        seen.append(int(b["is_terminal"].any(dim=1).sum()))
        return b

    monkeypatch.setattr(tr, "_batch", spy)
    train_dynamics(cache, tmp_path / "t", cfg(terminal_fraction=0.5, batch_size=4, steps=2, model_hz=10.0), torch.device("cpu"),
                   progress=False)
    assert len(seen) == 2 and min(seen) >= 2  # half of each batch holds the terminal step
    seen.clear()
    train_dynamics(cache, tmp_path / "u", cfg(batch_size=4, steps=2, model_hz=10.0), torch.device("cpu"), progress=False)
    assert sum(seen) < 2 * len(seen)  # uniform: the one collision window of ~20 is drawn rarely
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(ValueError, match="terminal_fraction"):
            cfg(terminal_fraction=bad)


def test_bad_settings(tmp_path):
    cache = make_cache(tmp_path / "lat", T=6)  # short episodes are padded now (test_timescale), a bad rate is refused
    with pytest.raises(ValueError, match="model_hz=3"):
        train_dynamics(cache, tmp_path / "x", cfg(model_hz=3.0), torch.device("cpu"), progress=False)
    cache2 = make_cache(tmp_path / "lat2")
    with pytest.raises(ValueError, match="latent channels"):
        train_dynamics(cache2, tmp_path / "y", get_preset("debug").override(vae_latent_ch=8, seq_len=8, steps=1),
                       torch.device("cpu"), progress=False)
    for bad in (-0.5, float("nan")):
        with pytest.raises(ValueError, match="vae.salient_weight"):
            get_preset("debug").override(vae_salient_weight=bad)
    with pytest.raises(ValueError, match="vae.salient_threshold"):
        get_preset("debug").override(vae_salient_threshold=0.0)
    with pytest.raises(ValueError, match="--device 'tpu'"):
        resolve_device("tpu")
    assert resolve_device("auto").type in ("cpu", "cuda")


def test_checkpoint_from_another_version_is_refused(tmp_path):
    cache = make_cache(tmp_path / "lat")
    train_dynamics(cache, tmp_path / "c", cfg(steps=2), torch.device("cpu"), progress=False, checkpoint_every=2)
    meta_path = next((tmp_path / "c" / "ckpt").glob("step-*.json"))
    meta = json.loads(meta_path.read_text())
    meta["code_version"] = "other"
    meta_path.write_text(json.dumps(meta))
    from crispdrive.world_model.model import WorldModel

    with pytest.raises(ValueError, match="model version 'other'"):
        load_checkpoint(tmp_path / "c" / "ckpt", WorldModel(cfg(), HW))


def test_a_resume_with_another_network_names_the_settings(trained, tmp_path):
    shutil.copytree(trained, tmp_path / "w")
    with pytest.raises(ValueError, match=r"does not fit this config \(d_h_env=64 there, 32 now; steps=4 there, 6 now"):
        train_dynamics(trained.parent / "lat", tmp_path / "w", cfg(d_h_env=32, steps=6), torch.device("cpu"),
                       progress=False)


def test_a_resume_on_other_data_or_another_config_is_refused_before_any_work(tmp_path):
    """train_world_model's run-setting fingerprint (check_run_settings, called before the VAE): the same data and
    config resume, more dynamics steps too; other episodes (even as many) or another config value are refused naming
    the setting, recorded and requested; --no-resume (resume=False) starts over and records anew."""
    from crispdrive.world_model.train import SETTINGS_FILE, check_run_settings

    d1, d2, d3 = (make_cache(tmp_path / name, episodes=2, first=first) for name, first in
                  (("d1", 0), ("d2", 10), ("d3", 20)))
    make_cache(d3, episodes=1, first=30)  # d3: 3 episodes
    wm = tmp_path / "run" / "world_model"
    wm.mkdir(parents=True)
    check_run_settings(wm, d1, cfg(), resume=True)
    recorded = json.loads((wm / SETTINGS_FILE).read_text())
    assert recorded["data"]["episodes"] == 2 and recorded["config"]["steps"] == 4
    check_run_settings(wm, d1, cfg(), resume=True)  # the same: resumes
    check_run_settings(wm, d1, cfg(steps=40), resume=True)  # longer: resumes, and records the new length
    recorded = json.loads((wm / SETTINGS_FILE).read_text())
    assert recorded["config"]["steps"] == 40
    with pytest.raises(ValueError, match=r"--data \(data\.episodes_digest\) [0-9a-f]{16} there, [0-9a-f]{16} now"):
        check_run_settings(wm, d2, cfg(), resume=True)
    with pytest.raises(ValueError, match=r"--data \(data\.episodes\) 2 there, 3 now.*--no-resume"):
        check_run_settings(wm, d3, cfg(), resume=True)
    with pytest.raises(ValueError, match=r"config\.lr 0\.0003 there, 0\.001 now"):
        check_run_settings(wm, d1, cfg(lr=1e-3), resume=True)
    with pytest.raises(ValueError, match=r"config\.loss\.alpha_lead"):
        check_run_settings(wm, d1, cfg(alpha_lead=5.0), resume=True)
    assert json.loads((wm / SETTINGS_FILE).read_text()) == recorded  # a refused resume recorded nothing
    check_run_settings(wm, d2, cfg(), resume=False)  # started over on d2
    assert json.loads((wm / SETTINGS_FILE).read_text())["data"] != recorded["data"]
    check_run_settings(wm, d2, cfg(), resume=True)


def _episodes_with_rigs(root, rigs):
    from crispdrive.data.format import synthetic_episode

    for i, rig in enumerate(rigs):
        ep = synthetic_episode(4, seed=i)
        ep.meta["seed"] = i
        if rig is None:
            ep.meta.pop("rig", None)
        else:
            ep.meta["rig"] = rig
        write_episode(root, ep)
    return root


def test_the_run_records_the_rig_its_episodes_were_recorded_with(tmp_path):
    from crispdrive.sim.cameras import CameraRig
    from crispdrive.world_model.checkpoint import RIG_FILE, record_run_rig, run_rig, run_sim_config

    tele = CameraRig.bench2drive(32, 32).to_dict()
    tele["cameras"].append({**tele["cameras"][0], "name": "CAM_FRONT_TELE", "x": 0.0, "z": 2.0, "fov_deg": 30.0})
    run = tmp_path / "run"
    wm = run / "world_model"
    wm.mkdir(parents=True)
    assert run_rig(run) is None  # nothing recorded: the simulator's default rig
    assert run_sim_config(run).rig is None and run_sim_config(run).num_cameras == 6
    assert record_run_rig(wm, _episodes_with_rigs(tmp_path / "one", [tele, tele])) == tele
    assert run_rig(run) == tele
    rig = CameraRig.from_dict(run_sim_config(run).rig)
    assert rig.names[-1] == "CAM_FRONT_TELE" and rig.num_cameras == 7
    # episodes of two rigs, or without one, record nothing, and a stale record goes
    other = CameraRig.bench2drive(32, 32).to_dict()
    assert record_run_rig(wm, _episodes_with_rigs(tmp_path / "two", [tele, other])) is None
    assert not (wm / RIG_FILE).exists() and run_rig(run) is None
    assert record_run_rig(wm, _episodes_with_rigs(tmp_path / "none", [None])) is None
    (wm / RIG_FILE).write_text("{not json")
    with pytest.raises(ValueError, match=RIG_FILE):
        run_rig(run)
