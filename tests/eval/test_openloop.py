"""Open-loop rollout metrics on tiny debug world models (latent and pixel paths), TorchScript extractors, clear
errors at the boundary, and the CLI subcommands (registered on a test parser)."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from crispdrive.cli.openloop import parse_horizons, register
from crispdrive.eval.openloop import TorchScriptFeatures, clip_embedding, format_table, openloop_metrics
from crispdrive.eval.segmentation import EXTRACTOR_LABEL, SegmenterConfig, SegmenterFileError, SegNet, save_segmenter
from crispdrive.world_model.config import get_preset
from crispdrive.world_model.train import train_world_model

from .test_segmentation import make_semantic_dataset

N_CAM, S, T = 4, 32, 20  # >= 4: rollout_strip draws cameras 0 and 3
KW = dict(horizons_s=(0.5, 1.0), context=3, windows_per_episode=2, progress=False)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    root = tmp_path_factory.mktemp("openloop")
    train = make_semantic_dataset(root / "train", episodes=2, T=T, n_cam=N_CAM, size=S, seed=0)
    held = make_semantic_dataset(root / "held", episodes=3, T=T, n_cam=N_CAM, size=S, seed=1)
    runs = {}
    for tgt in ("latent", "pixels"):
        # world models at the control rate (model_hz = 10: one model step per recorded step), so these short
        # episodes hold long horizons; the 2-Hz reading is tested below (test_horizons_in_model_steps_at_2_hz)
        cfg = get_preset("debug").override(steps=2, vae_steps=2, seq_len=8, batch_size=2, recon_target=tgt,
                                            num_cameras=N_CAM, model_hz=10.0)
        train_world_model(train, root / f"run_{tgt}", cfg, torch.device("cpu"), progress=False)
        runs[tgt] = root / f"run_{tgt}"
    # a world model trained with the road-user map (crispdrive.world_model.agent_map): its decoder draws the map
    cfg = get_preset("debug").override(steps=2, vae_steps=2, seq_len=8, batch_size=2, num_cameras=N_CAM,
                                        model_hz=10.0, alpha_agent_map=1.0, agent_recon_weight=1.0)
    train_world_model(train, root / "run_map", cfg, torch.device("cpu"), progress=False)
    runs["map"] = root / "run_map"
    torch.manual_seed(0)
    seg_path = root / "seg.safetensors"
    save_segmenter(SegNet(SegmenterConfig(image_size=S, width=8)), seg_path)
    return {"root": root, "train": train, "held": held, "runs": runs, "seg": seg_path}


class _Frames(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.input_size = 20
        self.lin = torch.nn.Linear(12, 6)

    def forward(self, x):
        assert x.shape[-1] == self.input_size and x.shape[-2] == self.input_size
        return self.lin(F.adaptive_avg_pool2d(x, 2).flatten(1))


class _Clips(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.input_size = 16
        self.lin = torch.nn.Linear(3, 4)

    def forward(self, x):
        assert x.dim() == 5 and x.shape[-1] == self.input_size
        return self.lin(x.mean(dim=(2, 3, 4)))


class _Scalar(torch.nn.Module):
    def forward(self, x):
        return x.mean()


@pytest.mark.parametrize("tgt", ["latent", "pixels"])
def test_metrics_on_both_paths(env, tgt):
    res = openloop_metrics(env["runs"][tgt] / "world_model", env["held"], env["seg"], **KW)
    assert res["recon_target"] == tgt and res["hz"] == 10.0
    assert res["extractor"] == EXTRACTOR_LABEL and "not Inception" in res["extractor"]
    assert res["episodes"]["used"] == 3 and res["episodes"]["windows"] == 6
    assert res["episodes"]["in_training_cache"] in (0, None)
    assert list(res["horizons"]) == ["0.5s", "1s"]
    for name, steps in (("0.5s", 5), ("1s", 10)):
        h = res["horizons"][name]
        band = min(8, steps)
        assert h["steps"] == steps and h["band_steps"] == [steps - band + 1, steps]
        assert h["fid"]["n_real"] == h["fid"]["n_fake"] == 6 * N_CAM * band
        assert h["fvd"]["n_real"] == h["fvd"]["n_fake"] == 6 * N_CAM and h["fvd"]["dim"] == 3 * h["fid"]["dim"]
        assert h["fid"]["extractor"] == EXTRACTOR_LABEL and EXTRACTOR_LABEL in h["fvd"]["extractor"]
        for k in ("fid", "fvd"):
            assert math.isfinite(h[k]["value"]) and h[k]["value"] >= 0
        assert 0 <= h["nta_iou"] <= 1 and 0 <= h["ntl_iou"] <= 100 and h["mse"] > 0
        assert h["gt_agent_pixels"] > 0 and h["gt_lane_pixels"] > 0
        rec, real = h["reference"]["vae_recon"], h["reference"]["real_frames"]
        assert rec["fid"]["n_fake"] == h["fid"]["n_fake"] and rec["fid"]["extractor"] == EXTRACTOR_LABEL
        assert 0 <= rec["nta_iou"] <= 1 and 0 <= real["ntl_iou"] <= 100 and rec["mse"] > 0
    json.dumps(res)  # JSON-able
    assert "FID" in format_table(res)


@pytest.mark.parametrize("run", ["latent", "map"])
def test_posterior_reference_and_road_user_map(env, run):
    kw = {**KW, "episodes": 2}
    plain = openloop_metrics(env["runs"][run], env["held"], env["seg"], **kw)
    res = openloop_metrics(env["runs"][run], env["held"], env["seg"], **kw, posterior_recon=True)
    for name, h in res["horizons"].items():
        # the reference only adds numbers: the imagined frames' figures are those of a run without it
        p = plain["horizons"][name]
        assert (h["mse"], h["nta_iou"], h["fid"]["value"]) == (p["mse"], p["nta_iou"], p["fid"]["value"])
        assert h["reference"]["vae_recon"]["mse"] == p["reference"]["vae_recon"]["mse"]
        post = h["reference"]["posterior_recon"]
        assert "posterior_recon" not in p["reference"]
        assert 0 <= post["nta_iou"] <= 1 and 0 <= post["ntl_iou"] <= 100 and post["mse"] > 0
        assert post["mse"] != h["mse"]  # a decoding of other states than the imagined ones
        if run == "map":
            m = h["agent_map"]
            assert 0 <= m["iou"] <= 1 and 0 <= m["posterior_iou"] <= 1 and m["positive_cells"] > 0
            assert p["agent_map"]["iou"] == m["iou"] and "posterior_iou" not in p["agent_map"]
        else:
            assert "agent_map" not in h
    table = format_table(res)
    assert "NTA-post" in table and ("road-user map IoU" in table) == (run == "map")


def test_deterministic_and_seed_matters(env):
    kw = {**KW, "episodes": 2}
    a = openloop_metrics(env["runs"]["latent"], env["held"], env["seg"], **kw)
    b = openloop_metrics(env["runs"]["latent"], env["held"], env["seg"], **kw)
    c = openloop_metrics(env["runs"]["latent"], env["held"], env["seg"], **{**kw, "seed": 1})
    strip = [(h["fid"]["value"], h["fvd"]["value"], h["mse"]) for h in a["horizons"].values()]
    assert strip == [(h["fid"]["value"], h["fvd"]["value"], h["mse"]) for h in b["horizons"].values()]
    assert strip != [(h["fid"]["value"], h["fvd"]["value"], h["mse"]) for h in c["horizons"].values()]


@pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:DeprecationWarning")
def test_torchscript_extractors(env):
    fr, cl = env["root"] / "inception.pt", env["root"] / "i3d.pt"
    torch.jit.script(_Frames()).save(str(fr))
    torch.jit.script(_Clips()).save(str(cl))
    res = openloop_metrics(env["runs"]["latent"], env["held"], env["seg"], inception=fr, i3d=cl, **KW)
    assert res["extractor"] == f"inception: {fr}" and res["fvd_extractor"] == f"i3d: {cl}"
    h = res["horizons"]["1s"]
    assert h["fid"]["dim"] == 6 and h["fvd"]["dim"] == 4 and h["fid"]["extractor"].startswith("inception: ")
    assert h["nta_iou"] is not None  # masks still come from the segmenter
    only = openloop_metrics(env["runs"]["latent"], env["held"], env["seg"], inception=fr, **KW)
    assert only["fvd_extractor"].startswith("clip stats") and f"inception: {fr}" in only["fvd_extractor"]
    bad = env["root"] / "scalar.pt"
    torch.jit.script(_Scalar()).save(str(bad))
    with pytest.raises(ValueError, match=r"inception=.*expected features \(B, D\)"):
        TorchScriptFeatures(bad, "frames", "inception")(torch.rand(2, 3, 8, 8))


def test_bad_arguments_give_clear_errors(env, tmp_path):
    run, held, seg = env["runs"]["latent"], env["held"], env["seg"]
    nosem = make_semantic_dataset(tmp_path / "nosem", episodes=1, T=T, n_cam=N_CAM, size=S, semantic=False)
    with pytest.raises(ValueError, match="--semantic"):
        openloop_metrics(run, nosem, seg, **KW)
    with pytest.raises(ValueError, match=r"horizons_s: .*need >= 503 control steps"):
        openloop_metrics(run, held, seg, **{**KW, "horizons_s": (50,)})
    with pytest.raises(ValueError, match="horizons_s"):
        openloop_metrics(run, held, seg, **{**KW, "horizons_s": ()})
    with pytest.raises(ValueError, match=">= 2 steps"):
        openloop_metrics(run, held, seg, **{**KW, "horizons_s": (0.1,)})
    with pytest.raises(ValueError, match="wm_dir"):
        openloop_metrics(tmp_path / "nope", held, seg, **KW)
    with pytest.raises(ValueError, match="wm_dir.*no world-model checkpoint"):
        openloop_metrics(tmp_path, held, seg, **KW)
    with pytest.raises(ValueError, match="data_dir"):
        openloop_metrics(run, tmp_path / "nope", seg, **KW)
    with pytest.raises(SegmenterFileError, match="does not exist"):
        openloop_metrics(run, held, tmp_path / "none.safetensors", **KW)
    with pytest.raises(ValueError, match="inception=.*no such file"):
        openloop_metrics(run, held, seg, inception=tmp_path / "none.pt", **KW)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"junk")
    with pytest.raises(ValueError, match="i3d=.*not a loadable TorchScript"):
        openloop_metrics(run, held, seg, i3d=junk, **KW)
    for name, value in (("context", 0), ("episodes", 0), ("windows_per_episode", 0), ("clip_len", 1)):
        with pytest.raises(ValueError, match=name):
            openloop_metrics(run, held, seg, **{**KW, name: value})
    with pytest.warns(RuntimeWarning, match="training latent cache"):
        r = openloop_metrics(run, env["train"], seg, **{**KW, "episodes": 1})
    assert r["episodes"]["in_training_cache"] == 1 and r["episodes"]["used"] == 1
    with pytest.raises(ValueError, match="clip_embedding"):
        clip_embedding(np.zeros((2, 1, 3)))


def test_horizons_in_model_steps_at_2_hz(env, tmp_path):
    """At the paper's 2 Hz a horizon of h seconds is 2 h model steps, each 5 recorded steps apart."""
    cfg = get_preset("debug").override(steps=2, vae_steps=2, seq_len=8, batch_size=2, num_cameras=N_CAM)
    assert cfg.model_hz == 2.0
    train_world_model(env["train"], tmp_path / "run2", cfg, torch.device("cpu"), progress=False)
    held = make_semantic_dataset(tmp_path / "held", episodes=2, T=40, n_cam=N_CAM, size=S, seed=11)
    res = openloop_metrics(tmp_path / "run2", held, env["seg"], horizons_s=(1.0, 2.0), context=3,
                           windows_per_episode=1, progress=False)
    assert (res["hz"], res["model_hz"], res["stride"]) == (10.0, 2.0, 5)
    assert [h["steps"] for h in res["horizons"].values()] == [2, 4]
    # context 3 + 4 imagined model steps span (7 - 1) * 5 + 1 = 31 recorded steps
    assert res["episodes"]["min_length"] == 31 and res["episodes"]["used"] == 2
    with pytest.raises(ValueError, match="need >= 46 control steps"):
        openloop_metrics(tmp_path / "run2", held, env["seg"], horizons_s=(3.0,), context=4, progress=False)


def test_skipped_episodes_are_counted(env, tmp_path):
    mixed = tmp_path / "mixed"
    make_semantic_dataset(mixed, episodes=2, T=T, n_cam=N_CAM, size=S, seed=5)
    make_semantic_dataset(mixed, episodes=1, T=T, n_cam=N_CAM, size=S, seed=6, semantic=False)
    make_semantic_dataset(mixed, episodes=1, T=8, n_cam=N_CAM, size=S, seed=7)  # shorter than 3 + 10 steps
    res = openloop_metrics(env["runs"]["latent"], mixed, env["seg"], **{**KW, "windows_per_episode": 1})
    ep = res["episodes"]
    assert (ep["found"], ep["without_semantic"], ep["too_short"], ep["used"]) == (4, 1, 1, 2)
    assert ep["min_length"] == 13 and "1 shorter than 13 steps" in format_table(res)
    with pytest.raises(ValueError, match="device"):
        openloop_metrics(env["runs"]["latent"], mixed, env["seg"], **{**KW, "device": "tpu"})


def _parser():
    p = argparse.ArgumentParser(prog="crispdrive-test")
    register(p.add_subparsers(dest="command", required=True))
    return p


def test_cli_subcommands(env, tmp_path, capsys):
    p = _parser()
    seg = tmp_path / "cli_seg.safetensors"
    args = p.parse_args(["train-segmenter", "--data", str(env["held"]), "--out", str(seg), "--steps", "3",
                         "--batch", "4", "--width", "4", "--device", "cpu", "--quiet"])
    assert args.fn(args) == 0 and seg.is_file() and seg.with_suffix(".json").is_file()
    out = tmp_path / "ol.json"
    args = p.parse_args(["openloop", "--run", str(env["runs"]["pixels"]), "--data", str(env["held"]), "--segmenter",
                         str(seg), "--horizons", "0.5,1", "--context", "3", "--episodes", "2", "--device", "cpu",
                         "--out", str(out), "--quiet"])
    assert args.fn(args) == 0
    res = json.loads(out.read_text())
    assert res["episodes"]["used"] == 2 and set(res["horizons"]) == {"0.5s", "1s"}
    text = capsys.readouterr().out
    assert "NTA-IoU" in text and "not Inception" in text and str(out) in text
    assert parse_horizons("1,3,5,10") == (1.0, 3.0, 5.0, 10.0)
    with pytest.raises(ValueError, match="--horizons"):
        parse_horizons("1,x")
    args = p.parse_args(["openloop", "--run", str(tmp_path / "none"), "--data", str(env["held"]), "--segmenter",
                         str(seg)])
    with pytest.raises(FileNotFoundError, match="--run"):
        args.fn(args)
    args = p.parse_args(["train-segmenter", "--data", str(env["held"]), "--out", str(tmp_path / "x.bin")])
    with pytest.raises(ValueError, match="--out"):
        args.fn(args)
