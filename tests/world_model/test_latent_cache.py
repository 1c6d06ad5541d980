"""Tests of the latent cache: shapes/dtypes, coverage, copied keys, resumability, staleness checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crispdrive.data.collect import CollectConfig, collect
from crispdrive.data.dataset import WindowDataset
from crispdrive.data.format import read_episode, scan_episodes
from crispdrive.sim.config import SimConfig
from crispdrive.world_model.latent_cache import (
    LATENT_KEYS,
    StaleCacheError,
    build_latent_cache,
    cache_info,
    check_cache,
    decode_latents,
    encode_frames,
)
from crispdrive.world_model.vae_checkpoint import load_vae
from crispdrive.world_model.vae_train import pretrain_vae

TINY = dict(batch_size=8, image_size=32, base_ch=8, latent_ch=4, progress=False, strip_frames=0, resume=False)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("cache")
    data = root / "data"
    collect(data, CollectConfig(episodes=2, scenarios=("HardBrake", "CutIn"),
                                sim=SimConfig(image_width=32, image_height=32), max_steps=40), progress=False)
    vae_a = root / "a" / "vae.safetensors"
    vae_b = root / "b" / "vae.safetensors"
    pretrain_vae(data, vae_a, steps=2, seed=0, **TINY)
    pretrain_vae(data, vae_b, steps=2, seed=1, **TINY)
    return data, vae_a, vae_b


def test_cache_shapes_dtypes_and_coverage(setup, tmp_path):
    data, vae_a, _ = setup
    out = build_latent_cache(data, vae_a, tmp_path / "lat", device="cpu", batch_size=50, progress=False)
    src = scan_episodes(data)
    cached = scan_episodes(out)
    assert [r.name for r in cached] == [r.name for r in src] and len(cached) == 2
    vae = load_vae(vae_a)
    for s, c in zip(src, cached):
        assert "images" not in c.steps
        assert set(c.steps) == (set(s.steps) - {"images"}) | set(LATENT_KEYS)
        assert set(c.static) == set(s.static)
        ep_s, ep_c = read_episode(s.path), read_episode(c.path)
        T, n_cam = ep_s.steps["images"].shape[:2]
        for k in LATENT_KEYS:
            assert ep_c.steps[k].dtype == np.float16 and ep_c.steps[k].shape == (T, n_cam, 4, 4, 4)
        assert np.all(ep_c.steps["lat_std"] > 0) and np.all(np.isfinite(ep_c.steps["lat_mean"]))
        for k, v in ep_s.steps.items():
            if k != "images":
                assert np.array_equal(ep_c.steps[k], v) and ep_c.steps[k].dtype == v.dtype, k
        for k, v in ep_s.static.items():
            assert np.array_equal(ep_c.static[k], v), k
        assert ep_c.meta["scenario"] == ep_s.meta["scenario"] and ep_c.meta["seed"] == ep_s.meta["seed"]
        assert ep_c.meta["latent_cache"]["source_episode"] == s.name
        # the stored latents are the VAE's posterior for those frames
        mean, std = encode_frames(vae, ep_s.steps["images"][:3])
        np.testing.assert_allclose(ep_c.steps["lat_mean"][:3].astype(np.float32), mean, rtol=2e-3, atol=2e-3)
        np.testing.assert_allclose(ep_c.steps["lat_std"][:3].astype(np.float32), std, rtol=2e-3, atol=1e-6)
        with torch.no_grad():
            post = vae.encode(torch.from_numpy(ep_s.steps["images"][5, 2]).permute(2, 0, 1)[None].float() / 255)
        np.testing.assert_allclose(ep_c.steps["lat_mean"][5, 2].astype(np.float32), post.mean[0].numpy(),
                                   rtol=2e-3, atol=2e-3)
    # a regular dataset: windows with statics, float16 latents
    ds = WindowDataset(out, seq_len=8, static_keys=("extrinsics",))
    item = ds[0]
    assert item["lat_mean"].shape == (8, 6, 4, 4, 4) and item["lat_mean"].dtype == torch.float16
    assert item["extrinsics"].shape == (6, 3, 4) and item["action"].shape == (8, 2)
    ds.close()
    info = cache_info(out)
    assert info["vae_step"] == 2 and info["vae_config"]["latent_ch"] == 4
    summary = check_cache(out, vae_a, dataset_dir=data)
    assert summary["episodes"] == 2 and summary["latent_shape"] == (4, 4, 4)
    assert summary["steps"] == sum(r.length for r in src)
    # decoding for inspection
    pics = decode_latents(vae, read_episode(cached[0].path).steps["lat_mean"][:2])
    assert pics.shape == (2, 6, 32, 32, 3) and pics.dtype == np.uint8


def test_rerun_skips_cached_episodes(setup, tmp_path):
    data, vae_a, _ = setup
    out = build_latent_cache(data, vae_a, tmp_path / "lat", progress=False)
    files = sorted(out.glob("ep-*.zip"))
    stamps = {p.name: p.stat().st_mtime_ns for p in files}
    build_latent_cache(data, vae_a, out, progress=False)
    assert {p.name: p.stat().st_mtime_ns for p in sorted(out.glob("ep-*.zip"))} == stamps
    # a missing episode is detected and the rerun adds only it
    files[0].unlink()
    with pytest.raises(StaleCacheError, match="lacks 1 episode"):
        check_cache(out, vae_a, dataset_dir=data)
    build_latent_cache(data, vae_a, out, progress=False)
    now = {p.name: p.stat().st_mtime_ns for p in sorted(out.glob("ep-*.zip"))}
    assert set(now) == set(stamps) and now[files[1].name] == stamps[files[1].name]
    check_cache(out, vae_a, dataset_dir=data)


def test_check_cache_rejects_other_vae(setup, tmp_path):
    data, vae_a, vae_b = setup
    out = build_latent_cache(data, vae_a, tmp_path / "lat", progress=False)
    check_cache(out, vae_a)
    with pytest.raises(StaleCacheError, match="another VAE"):
        check_cache(out, vae_b)
    with pytest.raises(StaleCacheError, match="another VAE"):
        build_latent_cache(data, vae_b, out, progress=False)
    # a VAE trained further (same file, new weights) is a different VAE too
    pretrain_vae(data, vae_a.parent.parent / "a2" / "vae.safetensors", steps=3, seed=0, **TINY)
    with pytest.raises(StaleCacheError, match="another VAE"):
        check_cache(out, vae_a.parent.parent / "a2" / "vae.safetensors")


def test_cache_refuses_odd_directories(setup, tmp_path):
    data, vae_a, _ = setup
    with pytest.raises(ValueError, match="must differ"):
        build_latent_cache(data, vae_a, data, progress=False)
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="not a dataset"):
        build_latent_cache(data, vae_a, junk, progress=False)
    with pytest.raises(StaleCacheError, match="not a latent cache"):
        check_cache(data, vae_a)
