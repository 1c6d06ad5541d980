"""The world model at its own rate: 2-Hz model steps over 10-Hz episodes, padded short episodes, summed rewards."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crispdrive.data.dataset import WindowDataset
from crispdrive.data.format import read_window
from crispdrive.data.timescale import STEP_VALID, SUBSTEP_VALID
from crispdrive.policy.config import PRESETS as POLICY_PRESETS
from crispdrive.core.reward import reward_from_raw
from crispdrive.core.style import StyleSpace
from crispdrive.core.reward import RAW_NAMES
from crispdrive.world_model.config import PRESETS, config_from_record, get_preset
from crispdrive.world_model.losses import reward_targets, world_model_loss
from crispdrive.world_model.checkpoint import frame_stride, load_world_model, make_world_model
from crispdrive.world_model.train import data_stride, step_keys, train_dynamics

from .test_train import make_cache


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_imagines_three_seconds_at_two_hertz(name):
    wm, pol = PRESETS[name], POLICY_PRESETS[name]
    assert wm.model_hz == 2.0
    assert pol.horizon * wm.model_dt == pytest.approx(3.0)  # tau = 6 model steps = 3 s of simulated time
    assert wm.history * wm.model_dt == pytest.approx(2.5)  # m = 5 = 2.5 s


def test_old_checkpoints_ran_at_the_control_rate():
    rec = get_preset("debug").to_dict()
    rec.pop("model_hz")
    assert config_from_record(rec).model_hz == 10.0
    with pytest.raises(ValueError, match="model_hz"):
        get_preset("debug").override(model_hz=0.0)


def test_imagination_horizon_is_tau_model_steps_of_half_a_second(tmp_path):
    """Open-loop imagination with the logged actions: imagined step k stands for the real step k * 0.5 s later."""
    cache = make_cache(tmp_path / "lat", episodes=1, T=60)
    cfg = get_preset("debug").override(vae_latent_ch=4, seq_len=8, batch_size=2, steps=2)
    stride, hz = data_stride(cache, cfg)
    assert (stride, hz) == (5, 10.0)
    ds = WindowDataset(cache, seq_len=10, keys=["speed", "command", "target_point", "prev_action", "is_first", "lat_mean"],
                       static_keys=["extrinsics"], frame_stride=stride)
    item = ds[0]
    assert ds.window_phase(0) == 0
    raw = read_window(ds.episode_path(0), 0, 60, ["lat_mean", "prev_action"])
    np.testing.assert_array_equal(item["lat_mean"].numpy(), raw["lat_mean"][0:50:5])  # 0.5 s apart
    np.testing.assert_allclose(item["prev_action"][2].numpy(), raw["prev_action"][6:11].mean(0), rtol=1e-6)
    model = make_world_model(cfg, latent_hw=4, control_hz=hz).eval()
    assert frame_stride(model) == 5
    batch = {k: v[None] for k, v in item.items()}
    traj = model.observe_batch(batch)
    tau = POLICY_PRESETS["debug"].horizon
    start = 3
    with torch.no_grad():
        imag = model.imagine(traj, start, tau, actions=batch["prev_action"][0, start + 1:start + 1 + tau, None].float())
    assert imag.features.shape[0] == tau
    # imagined step k stands for model step start + k, i.e. control step (start + k) * 5: tau steps are 3 s
    assert tau * stride / hz == pytest.approx(tau * cfg.model_dt) == pytest.approx(3.0)


def _batch(cache, seq_len, cfg):
    ds = WindowDataset(cache, seq_len=seq_len, keys=step_keys(cfg), static_keys=["extrinsics"], frame_stride=5,
                       pad_short=True)
    items = [ds[i] for i in range(2)]
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def test_padded_steps_do_not_change_the_loss(tmp_path):
    cache = make_cache(tmp_path / "lat", episodes=2, T=22)  # 5 model steps of phase 0, windows of 8: padded
    cfg = get_preset("debug").override(vae_latent_ch=4, seq_len=8, batch_size=2, steps=2)
    batch = _batch(cache, 8, cfg)
    valid = batch[STEP_VALID]
    assert bool(valid.any()) and not bool(valid.all())
    torch.manual_seed(0)
    model = make_world_model(cfg, latent_hw=4)
    style = StyleSpace()
    torch.manual_seed(0)  # the same prior / posterior samples in both calls
    out = world_model_loss(model, batch, style, torch.Generator().manual_seed(1))
    garbage = {k: v.clone() for k, v in batch.items()}
    pad = ~valid
    garbage["lat_mean"][pad] = 50.0
    garbage["rt_collision"][pad] = 1.0
    garbage["rt_collision_speed"][pad] = 9.0
    garbage["speed"][pad] = 99.0
    torch.manual_seed(0)
    out2 = world_model_loss(model, garbage, style, torch.Generator().manual_seed(1))
    assert out2.terms["total"] == pytest.approx(out.terms["total"], rel=1e-5)
    for k in out.terms:
        assert out2.terms[k] == pytest.approx(out.terms[k], rel=1e-5, abs=1e-6), k


def test_reward_target_is_the_sum_of_the_control_step_rewards(tmp_path):
    cache = make_cache(tmp_path / "lat", episodes=1, T=40)
    cfg = get_preset("debug").override(vae_latent_ch=4, seq_len=4)
    ds = WindowDataset(cache, seq_len=4, keys=[f"rt_{k}" for k in RAW_NAMES] + ["is_terminal"], frame_stride=5)
    item = ds[1]
    batch = {k: v[None] for k, v in item.items()}
    style = StyleSpace()
    alpha_norm, r, cont = reward_targets(batch, style, 1, torch.device("cpu"), torch.Generator().manual_seed(3))
    s = torch.rand(1, generator=torch.Generator().manual_seed(3))
    alpha = torch.as_tensor(style.alpha(s.numpy()), dtype=torch.float32)
    sub = item[SUBSTEP_VALID]
    for t in range(4):
        per_step = [reward_from_raw({k: item[f"rt_{k}"][t, j].reshape(1, 1) for k in RAW_NAMES}, alpha,
                                    style.shared) for j in range(5) if bool(sub[t, j])]
        assert float(r[t, 0]) == pytest.approx(float(sum(per_step)), rel=1e-5)
    del cfg, alpha_norm, cont


def test_training_keeps_short_episodes_and_records_the_rate(tmp_path):
    cache = make_cache(tmp_path / "lat", episodes=2, T=12)  # 3 model steps each: every window padded
    cfg = get_preset("debug").override(vae_latent_ch=4, seq_len=8, batch_size=2, steps=2)
    metrics = train_dynamics(cache, tmp_path / "wm", cfg, torch.device("cpu"), progress=False)
    assert metrics["steps"] == 2 and metrics["skipped_steps"] == 0
    model = load_world_model(tmp_path / "wm")
    assert model.cfg.model_hz == 2.0 and frame_stride(model) == 5
    np.testing.assert_equal(np.isfinite(metrics["last"]["total"]), True)
