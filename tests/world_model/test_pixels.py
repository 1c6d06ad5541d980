"""The pixel reconstruction path (recon_target="pixels"): raw image windows through the jointly trained VAE, the pixel
recon term, checkpoints with the fine-tuned VAE, exact resume, and the whole stage end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from crispdrive.data.dataset import WindowDataset
from crispdrive.data.format import Episode, write_episode
from crispdrive.core.style import StyleSpace
from crispdrive.core.reward import RAW_NAMES
from crispdrive.utils.checkpoint import CheckpointFallbackWarning, CorruptCheckpointError
from crispdrive.world_model.config import get_preset
from crispdrive.world_model.losses import world_model_loss
from crispdrive.world_model.model import WorldModel
from crispdrive.world_model.pixels import PixelRecon
from crispdrive.world_model.checkpoint import load_checkpoint, load_world_model, load_world_model_vae
from crispdrive.world_model.train import step_keys, train_dynamics, train_world_model
from crispdrive.world_model.vae_checkpoint import load_vae
from crispdrive.world_model.vae_train import pretrain_vae

from ..utils.corrupt import flip_tensor_bytes
from .synthetic import road_records

N_CAM, S = 6, 32
CPU = torch.device("cpu")


def make_raw(root, episodes=2, T=20, seed=0):
    """Raw episodes with the recorder's keys: a bright square moving across each camera over a smooth background."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:S, 0:S]
    for e in range(episodes):
        images = np.empty((T, N_CAM, S, S, 3), np.uint8)
        for c in range(N_CAM):
            bg = rng.uniform(40, 120, 3)
            x0, y0, v = rng.integers(0, S - 8), rng.integers(0, S - 8), rng.integers(-1, 2)
            for t in range(T):
                img = np.broadcast_to(bg * (0.6 + 0.4 * yy[..., None] / S), (S, S, 3)).copy()
                x = (x0 + v * t) % (S - 8)
                img[y0:y0 + 8, x:x + 8] = (230, 200, 60)
                images[t, c] = img.astype(np.uint8)
        steps = {
            "images": images,
            "action": rng.uniform(-1, 1, (T, 2)).astype(np.float32),
            "reward": np.zeros(T, np.float32),
            "is_first": np.arange(T) == 0, "is_last": np.arange(T) == T - 1,
            "is_terminal": np.zeros(T, bool),
            "rel_grid_dist": (rng.random((T, 8, 8)) < 0.2).astype(np.uint8),
            "rel_grid_ttc": (rng.random((T, 8, 8)) < 0.1).astype(np.uint8),
            "speed": rng.uniform(0, 12, T).astype(np.float32), "command": rng.integers(0, 6, T),
            "target_point": rng.normal(0, 10, (T, 2)).astype(np.float32),
            **road_records(rng, T),
        }
        steps["prev_action"] = np.concatenate([np.zeros((1, 2), np.float32), steps["action"][:-1]])
        for k in RAW_NAMES:
            steps[f"rt_{k}"] = rng.random(T).astype(np.float32)
        ep = Episode(steps=steps, static={"extrinsics": rng.normal(size=(N_CAM, 3, 4)).astype(np.float32)},
                     meta={"scenario": "Synthetic", "seed": e})
        write_episode(root, ep)
    return root


def cfg(**kw):
    return get_preset("debug").override(**{"recon_target": "pixels", "seq_len": 8, "batch_size": 2, "steps": 4, **kw})


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    root = tmp_path_factory.mktemp("pix")
    data = make_raw(root / "ds")
    c = cfg()
    vae_path = root / "vae" / "vae.safetensors"
    pretrain_vae(data, vae_path, steps=3, batch_size=12, image_size=c.image_size, base_ch=c.vae_base_ch,
                 latent_ch=c.vae_latent_ch, progress=False, strip_frames=0)
    return data, vae_path


def test_paper_preset_is_the_pixel_path(raw):
    paper = get_preset("paper")
    assert paper.recon_target == "pixels"
    # the paper's L_w (plain KL, heads on the refined priors) and its policy input h = [e~; c]
    from crispdrive.policy.config import get_preset as policy_preset

    assert paper.free_nats == 0 and paper.posterior_head_weight == 0 and paper.alpha_lead == 0
    assert policy_preset("paper").policy_input == "e_tilde" and policy_preset("paper").bc_coef == 0
    assert "images" in step_keys(paper) and "lat_mean" not in step_keys(paper)
    assert "lat_mean" in step_keys(get_preset("demo")) and "images" not in step_keys(get_preset("demo"))
    data, _ = raw
    with pytest.raises(ValueError, match="pass vae_path"):  # the paper preset takes the pixel branch
        train_dynamics(data, data.parent / "paper", paper.override(seq_len=8), CPU, progress=False)


def test_pixel_recon_decreases_on_a_fixed_batch(raw):
    data, vae_path = raw
    c = cfg()
    ds = WindowDataset(data, seq_len=c.seq_len, keys=step_keys(c), static_keys=["extrinsics"])
    batch = {k: torch.stack([ds[i][k] for i in (0, 3)]) for k in ds[0]}
    assert batch["images"].dtype == torch.uint8 and batch["images"].shape == (2, 8, N_CAM, S, S, 3)
    vae = load_vae(vae_path).train()
    path = PixelRecon(vae)
    torch.manual_seed(0)
    model = WorldModel(c, latent_hw=vae.config.latent_size)
    params = list(model.parameters()) + list(vae.parameters())
    opt = torch.optim.Adam(params, lr=1e-3)
    recon = []
    for k in range(20):
        out = world_model_loss(model, batch, StyleSpace(), torch.Generator().manual_seed(k), recon=path)
        assert torch.isfinite(out.total)
        opt.zero_grad(set_to_none=True)
        out.total.backward()
        if k == 0:  # the VAE is trained jointly: both its encoder and its decoder get gradients
            assert vae.encoder[0].weight.grad.abs().sum() > 0 and vae.decoder[-1].weight.grad.abs().sum() > 0
        opt.step()
        recon.append(out.terms["post/recon"])
    # summed over 6 cameras x 3 x 32 x 32 pixels in [0, 1]: bounded by 18432
    assert 0 < recon[0] < N_CAM * 3 * S * S
    assert np.mean(recon[-3:]) < 0.8 * recon[0], recon


def test_pixel_train_resume_is_exact(raw, tmp_path):
    data, vae_path = raw
    kw = dict(progress=False, checkpoint_every=2, vae_path=vae_path)
    straight = train_dynamics(data, tmp_path / "a", cfg(), CPU, **kw)
    assert straight["steps"] == 4 and straight["skipped_steps"] == 0
    assert np.isfinite(straight["last"]["total"]) and np.isfinite(straight["last"]["post/recon"])
    part = train_dynamics(data, tmp_path / "b", cfg(), CPU, stop_after=2, **kw)
    assert part["steps"] == 2
    resumed = train_dynamics(data, tmp_path / "b", cfg(), CPU, **kw)
    assert resumed["new_steps"] == 2
    assert resumed["last"]["total"] == pytest.approx(straight["last"]["total"], rel=1e-5)
    ckpt = tmp_path / "b" / "ckpt"
    assert json.loads((ckpt / "latest.json").read_text())["step"] == 4
    assert (ckpt / "step-0000004.vae.safetensors").exists()
    # The checkpoint's VAE is the fine-tuned one, a regular VAE file; load_world_model still gives the WorldModel.
    tuned, init = load_world_model_vae(tmp_path / "b"), load_vae(vae_path)
    assert not torch.equal(tuned.encoder[0].weight, init.encoder[0].weight)
    assert torch.equal(load_vae(ckpt / "step-0000004.vae.safetensors").encoder[0].weight, tuned.encoder[0].weight)
    a, b = load_world_model(tmp_path / "a"), load_world_model(tmp_path / "b")
    assert isinstance(b, WorldModel) and b.cfg.recon_target == "pixels"
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values()):
        torch.testing.assert_close(va, vb, rtol=1e-5, atol=1e-6, msg=k)
    # A latent-path model does not silently load a pixel-path checkpoint.
    with pytest.raises(ValueError, match="recon_target='pixels'"):
        load_checkpoint(ckpt, WorldModel(cfg(recon_target="latent"), tuned.config.latent_size))
    # A corrupt fine-tuned VAE file: refused by name for use; resume falls back to step 2 and recomputes the same.
    flip_tensor_bytes(ckpt / "step-0000004.vae.safetensors")
    with pytest.raises(CorruptCheckpointError, match=r"step-0000004.vae.safetensors does not match its recorded "
                                                     r"sha256.*older intact checkpoint exists: .*step-0000002"):
        load_world_model_vae(tmp_path / "b")
    with pytest.warns(CheckpointFallbackWarning, match="step-0000002: skipped .*step-0000004.vae.safetensors"):
        assert train_dynamics(data, tmp_path / "b", cfg(), CPU, **kw)["new_steps"] == 2
    torch.testing.assert_close(load_world_model_vae(tmp_path / "b").encoder[0].weight,
                               load_world_model_vae(tmp_path / "a").encoder[0].weight, rtol=1e-5, atol=1e-6)


def test_bad_pixel_settings(raw, tmp_path):
    data, vae_path = raw
    with pytest.raises(ValueError, match="latent channels"):
        train_dynamics(data, tmp_path / "x", cfg(vae_latent_ch=8), CPU, progress=False, vae_path=vae_path)
    with pytest.raises(ValueError, match="cameras"):
        train_dynamics(data, tmp_path / "y", cfg(num_cameras=4), CPU, progress=False, vae_path=vae_path)


def test_train_world_model_pixels_end_to_end(raw, tmp_path):
    import imageio.v3 as iio

    data, _ = raw
    c = cfg(steps=3, vae_steps=2)
    m = train_world_model(data, tmp_path / "run", c, CPU, progress=False)
    wm = tmp_path / "run" / "world_model"
    assert m["steps"] == 3 and np.isfinite(m["last"]["post/recon"])
    assert not (wm / "latents").exists()  # no latent cache on the pixel path
    assert (wm / "vae" / "vae.safetensors").exists() and (wm / "ckpt" / "step-0000003.vae.safetensors").exists()
    strip = iio.imread(wm / "images" / "rollout.png")
    assert strip.ndim == 3 and strip.shape[0] > 4 * S
    again = train_world_model(data, tmp_path / "run", c, CPU, progress=False)  # resumes: nothing new to do
    assert again["steps"] == 3 and again["new_steps"] == 0
    # the paper preset's next stage: PPO's start states from the dataset encoded with the fine-tuned VAE
    from crispdrive.policy.config import get_preset as policy_preset
    from crispdrive.policy.ppo import train_policy

    pm = train_policy(tmp_path / "run", policy_preset("debug").override(updates=1), CPU, progress=False)
    assert pm["updates"] == 1
    assert (wm / "latents-step-0000003" / "dataset.json").is_file()


def test_chunked_checkpointed_vae_gives_the_same_loss_and_gradients(raw):
    data, vae_path = raw
    c = cfg()
    ds = WindowDataset(data, seq_len=c.seq_len, keys=step_keys(c), static_keys=["extrinsics"])
    batch = {k: torch.stack([ds[i][k] for i in (0, 1)]) for k in ds[0]}
    res = []
    for chunk in (None, 20):  # 96 frames a call: one pass, or 5 checkpointed chunks
        vae = load_vae(vae_path).train()
        torch.manual_seed(0)
        model = WorldModel(c, latent_hw=vae.config.latent_size)
        torch.manual_seed(1)
        out = world_model_loss(model, batch, StyleSpace(), torch.Generator().manual_seed(0),
                               recon=PixelRecon(vae, chunk_frames=chunk))
        out.total.backward()
        res.append((out.terms, [p.grad for p in list(model.parameters()) + list(vae.parameters())]))
    assert res[0][0] == pytest.approx(res[1][0], rel=1e-5)
    # summation order differs between one pass and checkpointed chunks: each gradient is compared by norm, with a
    # floor at the largest gradient's scale — a conv bias before a GroupNorm has a gradient of 0 in exact arithmetic,
    # so its float gradient is rounding noise of the terms it cancels (the debug preset's alpha_lead = 1000 makes some
    # gradients large)
    big = max(g.norm().item() for g in res[0][1] if g is not None)
    for g0, g1 in zip(res[0][1], res[1][1]):
        if g0 is None:
            assert g1 is None
        else:
            err, scale = (g0 - g1).norm().item(), g0.norm().item()
            assert err <= 1e-4 * scale + 1e-6 * big, f"|difference| {err:.2e} against |gradient| {scale:.2e}"
