"""Tests of the shared camera VAE: shapes, image conversion, pretraining, resume, NaN guard, checkpoints."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from crispdrive.data.collect import CollectConfig, collect
from crispdrive.sim.config import SimConfig
from crispdrive.world_model import vae_train as vae_mod
from crispdrive.world_model.state import Gaussian
from crispdrive.world_model.vae import (
    STD_MIN,
    ImageVAE,
    VAELoss,
    images_to_tensor,
    prepare_images,
    road_user_pixels,
    salient_mask,
    salient_mse,
    tensor_to_images,
    vae_loss,
)
from crispdrive.world_model.vae_checkpoint import VAECheckpointError, checkpoint_paths, load_vae, read_vae_info, vae_digest
from crispdrive.world_model.vae_train import FrameSampler, pretrain_vae

TINY = dict(image_size=32, base_ch=8, latent_ch=4, progress=False, strip_frames=0)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("vae-data")
    collect(root, CollectConfig(episodes=2, scenarios=("HardBrake", "CutIn"),
                                sim=SimConfig(image_width=32, image_height=32), max_steps=40), progress=False)
    return root


def test_shapes_and_loss_terms():
    torch.manual_seed(0)
    m = ImageVAE(image_size=32, base_ch=8, latent_ch=4, n_down=3)
    x = torch.rand(5, 3, 32, 32)
    post = m.encode(x)
    assert isinstance(post, Gaussian)
    assert post.mean.shape == post.std.shape == (5, 4, 4, 4) and m.latent_shape == (4, 4, 4)
    assert bool((post.std >= STD_MIN).all())
    y = m.decode(post.mean).detach()
    assert y.shape == (5, 3, 32, 32) and float(y.min()) >= 0.0 and float(y.max()) <= 1.0
    out = m(x, generator=torch.Generator().manual_seed(1))
    assert out.recon.shape == x.shape and out.z.shape == (5, 4, 4, 4)
    assert out.recon_mse.shape == out.kl.shape == (5,)
    loss = vae_loss(x, out, beta=0.5)
    assert isinstance(loss, VAELoss)
    torch.testing.assert_close(loss.total, out.recon_mse.mean() + 0.5 * out.kl.mean())
    torch.testing.assert_close(loss.recon_mse, ((out.recon - x) ** 2).mean())
    # deterministic mode decodes the mean; the KL of the closed form matches Gaussian.kl against N(0, I)
    det = m(x, sample=False)
    torch.testing.assert_close(det.z, post.mean)
    ref = post.kl(Gaussian(torch.zeros_like(post.mean), torch.ones_like(post.std))).flatten(1).sum(1) / 64
    torch.testing.assert_close(det.kl, ref)
    # default architecture: 64x64 -> (8, 8, 8) = H/8
    big = ImageVAE()
    assert big.encode(torch.rand(1, 3, 64, 64)).mean.shape == (1, 8, 8, 8)
    # the encoding of a frame does not depend on the rest of its batch (GroupNorm, no batch statistics)
    torch.testing.assert_close(m.encode(x[:2]).mean, post.mean[:2], rtol=1e-5, atol=1e-6)


def _road_frame() -> torch.Tensor:
    """(1, 3, 32, 32): a sky half and a ground half (each row one colour), a 3x4 dark box on the ground."""
    x = torch.empty(1, 3, 32, 32)
    x[:, :, :16] = torch.tensor([0.45, 0.65, 0.9])[:, None, None]
    x[:, :, 16:] = torch.tensor([0.35, 0.4, 0.3])[:, None, None]
    x[:, :, 20:23, 10:14] = torch.tensor([0.1, 0.1, 0.4])[:, None, None]
    return x


def test_salient_mask_marks_what_stands_out_of_its_row():
    x = _road_frame()
    m = salient_mask(x)
    assert m.shape == (1, 32, 32)
    expect = torch.zeros(1, 32, 32)
    expect[:, 20:23, 10:14] = 1.0
    torch.testing.assert_close(m, expect)  # the box, not the sky/ground edge (every row is one surface)
    # a difference below the threshold is not salient
    faint = x.clone()
    faint[:, :, 5, 3] += 0.05
    assert float(salient_mask(faint)[0, 5, 3]) == 0.0
    assert float(salient_mask(faint, threshold=0.03)[0, 5, 3]) == 1.0
    with pytest.raises(ValueError, match="salient_mask"):
        salient_mask(x[0])


def test_salient_mse_and_the_weighted_loss():
    x = _road_frame()
    recon = x.clone()
    recon[:, :, 20:23, 10:14] = torch.tensor([0.35, 0.4, 0.3])[:, None, None]  # the box erased
    # the MSE over the 12 box pixels equals their error; the plain MSE dilutes it by the 1024 pixels
    box_err = ((torch.tensor([0.1, 0.1, 0.4]) - torch.tensor([0.35, 0.4, 0.3])) ** 2).mean()
    torch.testing.assert_close(salient_mse(x, recon), box_err)
    torch.testing.assert_close(((recon - x) ** 2).mean(), box_err * 12 / 1024)
    # an image with nothing salient contributes 0 (not NaN)
    flat = torch.full((2, 3, 8, 8), 0.5)
    assert float(salient_mse(flat, flat * 0.0)) == 0.0
    m = ImageVAE(image_size=32, base_ch=8, latent_ch=4, n_down=3)
    out = m(x, sample=False)
    plain, weighted = vae_loss(x, out, beta=1e-4), vae_loss(x, out, beta=1e-4, salient_weight=2.0)
    assert plain.salient_mse is None and "salient_mse" not in plain.floats()
    torch.testing.assert_close(weighted.total, plain.total + 2.0 * salient_mse(x, out.recon))
    assert weighted.floats()["salient_mse"] > 0
    # the term's gradient reaches the decoder only through the salient pixels
    recon_leaf = out.recon.detach().requires_grad_(True)
    salient_mse(x, recon_leaf).backward()
    g = recon_leaf.grad.abs().sum(1)[0]
    outside = g.clone()
    outside[20:23, 10:14] = 0.0
    assert float(g[20:23, 10:14].min()) > 0 and float(outside.abs().max()) == 0.0
    with pytest.raises(ValueError, match="salient_weight"):
        vae_loss(x, out, beta=1e-4, salient_weight=-1.0)


def test_pretrain_with_the_salient_term_records_it_and_resumes(dataset, tmp_path):
    kw = dict(batch_size=8, lr=1e-3, seed=1, checkpoint_every=2, **TINY)
    out = tmp_path / "vae.safetensors"
    plain = pretrain_vae(dataset, tmp_path / "p" / "vae.safetensors", steps=4, resume=False, **kw)
    sal = pretrain_vae(dataset, out, steps=4, resume=False, salient_weight=1.0, **kw)
    assert sal["losses"] != plain["losses"] and all(math.isfinite(v) for v in sal["losses"])
    side = json.loads(checkpoint_paths(out).sidecar.read_text())
    assert side["train"]["salient_weight"] == 1.0 and side["train"]["salient_threshold"] == 0.08
    with pytest.raises(VAECheckpointError, match="cannot resume"):  # another weight changes the updates
        pretrain_vae(dataset, out, steps=6, resume=True, salient_weight=0.5, **kw)
    with pytest.raises(ValueError, match="salient_weight"):
        pretrain_vae(dataset, tmp_path / "bad" / "vae.safetensors", steps=1, salient_weight=float("nan"), **kw)
    with pytest.raises(ValueError, match="salient_threshold"):
        pretrain_vae(dataset, tmp_path / "bad" / "vae.safetensors", steps=1, salient_threshold=0.0, **kw)


def test_a_vae_from_before_the_salient_term_resumes(dataset, tmp_path):
    """Training states written before `salient_weight` existed have no such key: they mean weight 0."""
    kw = dict(batch_size=8, lr=1e-3, seed=2, checkpoint_every=2, **TINY)
    out = tmp_path / "vae.safetensors"
    full = pretrain_vae(dataset, tmp_path / "full" / "vae.safetensors", steps=4, resume=False, **kw)
    pretrain_vae(dataset, out, steps=2, resume=False, **kw)
    state_path = checkpoint_paths(out).train_state
    state = torch.load(state_path, weights_only=False)
    del state["train"]["salient_weight"], state["train"]["salient_threshold"]
    del state["state_digest"]  # nor the digest of the whole state, which came later still
    torch.save(state, state_path)
    rest = pretrain_vae(dataset, out, steps=4, resume=True, **kw)
    assert rest["start_step"] == 2 and rest["losses"] == full["losses"][2:]


def test_images_to_tensor_round_trip():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, size=(2, 6, 8, 10, 3), dtype=np.uint8)
    x = images_to_tensor(a)
    assert x.shape == (2, 6, 3, 8, 10) and x.dtype == torch.float32
    assert float(x.min()) >= 0.0 and float(x.max()) <= 1.0
    assert float(x[1, 2, 0, 3, 4]) == pytest.approx(a[1, 2, 3, 4, 0] / 255.0)
    back = tensor_to_images(x)
    assert back.dtype == np.uint8 and np.array_equal(back, a)
    assert np.array_equal(tensor_to_images(images_to_tensor(torch.from_numpy(a))), a)
    # out-of-range floats are clamped, not wrapped
    assert tensor_to_images(torch.full((3, 1, 1), 1.7))[0, 0].tolist() == [255, 255, 255]


def test_prepare_images_area_downsamples():
    a = np.zeros((1, 4, 4, 3), np.uint8)
    a[0, :2, :2] = 255
    x = prepare_images(a, 2)
    assert x.shape == (1, 3, 2, 2)
    assert x[0, 0].tolist() == [[1.0, 0.0], [0.0, 0.0]]
    with pytest.raises(ValueError, match="frames"):
        prepare_images(np.zeros((1, 6, 6, 3), np.uint8), 4, name="frames")


def test_bad_inputs_name_the_tensor():
    with pytest.raises(ValueError, match="cams.*uint8"):
        images_to_tensor(np.zeros((2, 4, 4, 3), np.float32), name="cams")
    with pytest.raises(ValueError, match="cams.*shape"):
        images_to_tensor(np.zeros((2, 4, 4, 4), np.uint8), name="cams")
    with pytest.raises(ValueError, match="cams"):
        images_to_tensor([[1, 2, 3]], name="cams")
    with pytest.raises(ValueError, match="recon.*NaN"):
        tensor_to_images(torch.full((3, 2, 2), float("nan")), name="recon")
    with pytest.raises(ValueError, match="recon.*float"):
        tensor_to_images(torch.zeros((3, 2, 2), dtype=torch.uint8), name="recon")
    with pytest.raises(ValueError, match="recon.*shape"):
        tensor_to_images(torch.zeros((2, 2, 2)), name="recon")
    m = ImageVAE(image_size=32, base_ch=8, latent_ch=4)
    bad = torch.rand(2, 3, 32, 32)
    bad[1, 0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match=r"^x contains NaN or Inf"):
        m.encode(bad)
    with pytest.raises(ValueError, match=r"^x must have shape \(B, 3, 32, 32\)"):
        m.encode(torch.rand(2, 3, 64, 64))
    with pytest.raises(ValueError, match=r"^x must be float"):
        m.encode(torch.zeros(2, 3, 32, 32, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"^z must have shape"):
        m.decode(torch.zeros(2, 4, 8, 8))


def test_pretrain_reduces_loss_and_writes_checkpoint(dataset, tmp_path):
    out = tmp_path / "vae.safetensors"
    m = pretrain_vae(dataset, out, steps=30, batch_size=16, lr=2e-3, seed=0, device="cpu", resume=False,
                     checkpoint_every=10, **{**TINY, "strip_frames": 4})
    losses = m["losses"]
    assert len(losses) == 30 and m["steps_run"] == 30 and m["step"] == 30 and m["skipped_steps"] == 0
    assert all(math.isfinite(v) for v in losses)
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5]), losses
    paths = checkpoint_paths(out)
    for p in (paths.weights, paths.sidecar, paths.train_state, paths.strip):
        assert p.is_file(), p
    assert not list(tmp_path.glob(".tmp-*"))
    side = json.loads(paths.sidecar.read_text())
    assert side["step"] == 30 and side["digest"] == m["digest"] and side["config"]["image_size"] == 32
    assert side["train"]["seed"] == 0 and side["rng"]["next_step"] == 30
    model = load_vae(out)
    assert not model.training and vae_digest(model) == m["digest"] == read_vae_info(out).digest
    import imageio.v3 as iio

    strip = iio.imread(paths.strip)
    assert strip.shape[0] == 2 * strip.shape[1] // 4 and strip.shape[2] == 3  # 2 rows x 4 frames, square frames
    assert math.isfinite(m["eval_mse"])
    # rerunning a finished run does nothing
    again = pretrain_vae(dataset, out, steps=30, batch_size=16, lr=2e-3, seed=0, resume=True, checkpoint_every=10,
                         **TINY)
    assert again["steps_run"] == 0 and again["digest"] == m["digest"]


def test_resume_gives_same_next_step_loss(dataset, tmp_path):
    kw = dict(batch_size=8, lr=1e-3, seed=3, checkpoint_every=3, **TINY)
    full = pretrain_vae(dataset, tmp_path / "a" / "vae.safetensors", steps=8, resume=False, **kw)
    first = pretrain_vae(dataset, tmp_path / "b" / "vae.safetensors", steps=6, resume=False, **kw)
    assert first["losses"] == full["losses"][:6]  # deterministic given the seed
    rest = pretrain_vae(dataset, tmp_path / "b" / "vae.safetensors", steps=8, resume=True, **kw)
    assert rest["start_step"] == 6 and rest["steps_run"] == 2
    assert rest["losses"] == full["losses"][6:]
    assert rest["digest"] == full["digest"]
    # settings that change the updates cannot be resumed
    with pytest.raises(VAECheckpointError, match="cannot resume"):
        pretrain_vae(dataset, tmp_path / "b" / "vae.safetensors", steps=9, resume=True, **{**kw, "lr": 5e-4})
    # resume=False starts over
    fresh = pretrain_vae(dataset, tmp_path / "b" / "vae.safetensors", steps=2, resume=False, **kw)
    assert fresh["start_step"] == 0 and fresh["losses"] == full["losses"][:2]


def test_resume_after_a_kill_between_checkpoints(dataset, tmp_path, monkeypatch):
    kw = dict(batch_size=8, lr=1e-3, seed=5, checkpoint_every=3, **TINY)
    full = pretrain_vae(dataset, tmp_path / "a" / "vae.safetensors", steps=8, resume=False, **kw)
    real = vae_mod.vae_loss
    calls = {"n": 0}

    def killed_at_step_7(x, out, beta, *rest):
        calls["n"] += 1
        if calls["n"] == 8:
            raise KeyboardInterrupt
        return real(x, out, beta, *rest)

    monkeypatch.setattr(vae_mod, "vae_loss", killed_at_step_7)
    with pytest.raises(KeyboardInterrupt):
        pretrain_vae(dataset, tmp_path / "b" / "vae.safetensors", steps=8, resume=False, **kw)
    monkeypatch.setattr(vae_mod, "vae_loss", real)
    assert read_vae_info(tmp_path / "b" / "vae.safetensors").step == 6  # the last checkpoint before the kill
    rest = pretrain_vae(dataset, tmp_path / "b" / "vae.safetensors", steps=8, resume=True, **kw)
    assert rest["start_step"] == 6 and rest["losses"] == full["losses"][6:] and rest["digest"] == full["digest"]


def test_a_damaged_vae_or_training_state_is_refused_by_name(dataset, tmp_path):
    from crispdrive.utils.checkpoint import CorruptCheckpointError

    from ..utils.corrupt import flip_bytes, flip_tensor_bytes, truncate

    kw = dict(batch_size=8, lr=1e-3, seed=3, checkpoint_every=2, **TINY)
    out = tmp_path / "vae.safetensors"
    pretrain_vae(dataset, out, steps=2, resume=False, **kw)
    paths = checkpoint_paths(out)
    weights, state = out.read_bytes(), paths.train_state.read_bytes()
    flip_tensor_bytes(out)
    with pytest.raises(CorruptCheckpointError, match=f"VAE weights {out} do not match their recorded digest"):
        load_vae(out)
    truncate(out)
    with pytest.raises(CorruptCheckpointError, match=f"VAE weights {out} are unreadable"):
        read_vae_info(out)
    out.write_bytes(weights)
    # 64 bytes inside a tensor of the training state (torch.load itself does not notice them).
    t = torch.load(paths.train_state, weights_only=True)["model"]["encoder.0.weight"]
    at = state.find(t.numpy().tobytes()[:32])
    assert at > 0
    flip_bytes(paths.train_state, at)
    with pytest.raises(CorruptCheckpointError, match=f"training state {paths.train_state} does not match its "
                                                     "recorded digest"):
        pretrain_vae(dataset, out, steps=4, resume=True, **kw)
    truncate(paths.train_state)
    with pytest.raises(CorruptCheckpointError, match=f"training state {paths.train_state} is unreadable"):
        pretrain_vae(dataset, out, steps=4, resume=True, **kw)
    paths.train_state.write_bytes(state)
    assert pretrain_vae(dataset, out, steps=4, resume=True, **kw)["start_step"] == 2


def test_frame_sampler_draws_distinct_cameras(dataset):
    s = FrameSampler(dataset)
    assert s.n_cam == 6 and (s.height, s.width) == (32, 32)
    a, steps, cams = s.sample(np.random.default_rng(0), 14, cameras_per_step=6, return_index=True)
    b = s.sample(np.random.default_rng(0), 14, cameras_per_step=6)
    assert a.shape == (14, 32, 32, 3) and a.dtype == np.uint8 and np.array_equal(a, b)
    assert len(set(steps[:6].tolist())) == 1 and sorted(cams[:6].tolist()) == list(range(6))  # one step, all views
    assert len(set(steps[6:12].tolist())) == 1 and sorted(cams[6:12].tolist()) == list(range(6))
    for i in (0, 7, 13):
        assert np.array_equal(a[i], s.dataset[int(steps[i])]["images"][0, int(cams[i])].numpy())
    one, _, c1 = s.sample(np.random.default_rng(1), 5, return_index=True)
    assert one.shape == (5, 32, 32, 3) and c1.shape == (5,)
    s.close()


def test_nan_guard_skips_poisoned_step(dataset, tmp_path, monkeypatch):
    kw = dict(batch_size=8, lr=1e-3, seed=0, resume=False, **TINY)
    ref = pretrain_vae(dataset, tmp_path / "ref" / "vae.safetensors", steps=1, **kw)
    real = vae_mod.vae_loss
    calls = {"n": 0}

    def poisoned(x, out, beta, *rest):
        loss = real(x, out, beta, *rest)
        calls["n"] += 1
        if calls["n"] == 2:  # the second step's loss is NaN
            loss = VAELoss(total=loss.total * float("nan"), recon_mse=loss.recon_mse, kl=loss.kl, beta=loss.beta)
        return loss

    monkeypatch.setattr(vae_mod, "vae_loss", poisoned)
    with pytest.warns(RuntimeWarning, match="step 1: non-finite"):
        m = pretrain_vae(dataset, tmp_path / "nan" / "vae.safetensors", steps=2, **kw)
    assert m["skipped_steps"] == 1 and m["skipped_this_run"] == 1 and m["step"] == 2
    assert math.isfinite(m["losses"][0]) and math.isnan(m["losses"][1])
    assert m["losses"][0] == ref["losses"][0]
    assert m["digest"] == ref["digest"]  # the poisoned step changed nothing
    model = load_vae(tmp_path / "nan" / "vae.safetensors")
    assert all(bool(torch.isfinite(p).all()) for p in model.parameters())
    assert json.loads(checkpoint_paths(tmp_path / "nan" / "vae.safetensors").sidecar.read_text())["skipped_steps"] == 1

    # a run that keeps diverging stops
    def always_nan(x, out, beta, *rest):
        loss = real(x, out, beta, *rest)
        return VAELoss(total=loss.total * float("nan"), recon_mse=loss.recon_mse, kl=loss.kl, beta=loss.beta)

    monkeypatch.setattr(vae_mod, "vae_loss", always_nan)
    with pytest.warns(RuntimeWarning), pytest.raises(RuntimeError, match="diverged"):
        pretrain_vae(dataset, tmp_path / "div" / "vae.safetensors", steps=10, max_consecutive_skips=2, **kw)


def test_load_vae_rejects_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_vae(tmp_path / "missing.safetensors")
    with pytest.raises(FileNotFoundError, match="directory: pass its weights file"):
        load_vae(tmp_path)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a safetensors file")
    with pytest.raises(VAECheckpointError, match="unreadable"):
        load_vae(junk)
    from safetensors.torch import save_file

    other = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(2)}, other)
    with pytest.raises(VAECheckpointError, match="not a crispdrive image-VAE"):
        load_vae(other)
    with pytest.raises(ValueError, match=".safetensors"):
        checkpoint_paths(tmp_path / "vae.pt")


@pytest.fixture(scope="module")
def semantic_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("vae-sem")
    collect(root, CollectConfig(episodes=2, scenarios=("HardBrake", "CutIn"), record_semantic=True,
                                sim=SimConfig(image_width=32, image_height=32), max_steps=30), progress=False)
    return root


def test_road_user_pixels_at_the_vae_size():
    from crispdrive.sim.scene import Semantic

    sem = np.full((1, 8, 8), int(Semantic.ROAD), np.uint8)
    sem[0, 1, 1] = Semantic.VEHICLE
    sem[0, 6, 7] = Semantic.PEDESTRIAN
    sem[0, 4, 4] = Semantic.TRAFFIC_SIGN
    full = road_user_pixels(sem, 8)
    assert full.shape == (1, 8, 8) and int(full.sum()) == 2 and full[0, 1, 1] == 1 and full[0, 4, 4] == 0
    half = road_user_pixels(sem, 4)  # a downsampled pixel is a road user's when any pixel it covers is
    assert half.shape == (1, 4, 4) and half[0, 0, 0] == 1 and half[0, 3, 3] == 1 and int(half.sum()) == 2
    with pytest.raises(ValueError, match="do not downsample"):
        road_user_pixels(sem, 3)
    with pytest.raises(ValueError, match="uint8"):
        road_user_pixels(sem.astype(np.int32), 8)


def test_the_sampler_draws_the_same_frames_with_their_masks(semantic_dataset):
    s = FrameSampler(semantic_dataset, semantic=True)
    try:
        plain = s.sample(np.random.default_rng(3), 10, 3)
        frames, masks = s.sample_with_masks(np.random.default_rng(3), 10, 3)
        assert np.array_equal(plain, frames) and masks.shape == frames.shape[:3] and masks.dtype == np.uint8
    finally:
        s.close()
    s = FrameSampler(semantic_dataset)
    try:
        with pytest.raises(ValueError, match="semantic=False"):
            s.sample_with_masks(np.random.default_rng(0), 2)
    finally:
        s.close()


@pytest.mark.filterwarnings("ignore:.*lack the keys:UserWarning")
def test_pretrain_with_the_road_user_term_records_it_and_needs_masks(semantic_dataset, dataset, tmp_path):
    kw = dict(batch_size=8, lr=1e-3, seed=1, checkpoint_every=2, **TINY)
    plain = pretrain_vae(semantic_dataset, tmp_path / "p" / "vae.safetensors", steps=4, resume=False, **kw)
    out = tmp_path / "a" / "vae.safetensors"
    agent = pretrain_vae(semantic_dataset, out, steps=4, resume=False, agent_weight=5.0, **kw)
    assert agent["losses"] != plain["losses"] and all(math.isfinite(v) for v in agent["losses"])
    assert json.loads(checkpoint_paths(out).sidecar.read_text())["train"]["agent_weight"] == 5.0
    with pytest.raises(VAECheckpointError, match="cannot resume"):
        pretrain_vae(semantic_dataset, out, steps=6, resume=True, **kw)  # weight 0 now: other updates
    with pytest.raises(ValueError, match="semantic masks"):
        pretrain_vae(dataset, tmp_path / "n" / "vae.safetensors", steps=1, agent_weight=1.0, **kw)
    with pytest.raises(ValueError, match="agent_weight"):
        pretrain_vae(semantic_dataset, tmp_path / "b" / "vae.safetensors", steps=1, agent_weight=-1.0, **kw)
    x = torch.rand(2, 3, 32, 32)
    m = ImageVAE(image_size=32, base_ch=8, latent_ch=4, n_down=3)
    o = m(x, sample=False)
    mask = torch.zeros(2, 32, 32)
    mask[:, 3:5, 3:5] = 1
    got = vae_loss(x, o, beta=1e-4, agent_weight=2.0, agent_mask=mask)
    torch.testing.assert_close(got.total - vae_loss(x, o, beta=1e-4).total,
                               2.0 * ((o.recon - x) ** 2).mean(1)[:, 3:5, 3:5].mean())
    with pytest.raises(ValueError, match="agent_mask"):
        vae_loss(x, o, beta=1e-4, agent_weight=1.0)


def test_pretrain_vae_for_takes_every_vae_setting_from_the_world_model_config(dataset, tmp_path):
    from crispdrive.world_model.config import get_preset
    from crispdrive.world_model.vae_train import pretrain_vae_for

    cfg = get_preset("debug").override(vae_steps=2, vae_batch=4, vae_n_down=2, vae_lr=3e-4, vae_beta=2e-3)
    out = tmp_path / "v" / "vae.safetensors"
    pretrain_vae_for(cfg, dataset, out, progress=False)
    info = read_vae_info(out)
    assert info.config.n_down == 2 and info.config.latent_size == cfg.image_size // 4
    assert info.config.base_ch == cfg.vae_base_ch and info.config.latent_ch == cfg.vae_latent_ch
    train = json.loads(checkpoint_paths(out).sidecar.read_text())["train"]
    assert train["lr"] == 3e-4 and train["beta"] == 2e-3 and train["salient_weight"] == cfg.vae_salient_weight
    for bad in (dict(vae_n_down=0), dict(vae_n_down=6), dict(vae_lr=0.0), dict(vae_beta=float("nan"))):
        with pytest.raises(ValueError, match=next(iter(bad)).replace("vae_", "vae.", 1)):
            cfg.override(**bad)
