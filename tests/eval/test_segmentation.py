"""The segmenter: class grouping of the simulator's ids, IoU counting, deterministic training, atomic save/load with
clear errors, and the pooled features used as the offline FID extractor."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from crispdrive.data.format import Episode, write_episode
from crispdrive.eval.segmentation import (
    AGENT,
    CLASS_NAMES,
    EXTRACTOR_LABEL,
    LANE_MARKING,
    SegmenterConfig,
    SegmenterFileError,
    SegNet,
    group_semantic,
    iou_counts,
    iou_from_counts,
    load_segmenter,
    save_segmenter,
    train_segmenter,
)
from crispdrive.core.reward import RAW_NAMES
from crispdrive.sim.scene import SEMANTIC_PALETTE, Semantic

from ..utils.corrupt import flip_header_byte, flip_tensor_bytes, truncate
from ..world_model.synthetic import road_records


def make_semantic_dataset(root, episodes=2, T=24, n_cam=6, size=32, seed=0, semantic=True):
    """Episodes with every key the world model trains on and images that are the palette colours of consistent
    semantic masks (sky, road, a lane line, a car moving across) plus noise."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size]
    for e in range(episodes):
        sem = np.zeros((T, n_cam, size, size), np.uint8)
        for c in range(n_cam):
            x0, v = int(rng.integers(0, size - 8)), int(rng.choice([-1, 1]))
            lane_x = int(rng.integers(4, size - 4))
            for t in range(T):
                m = np.full((size, size), Semantic.BACKGROUND, np.uint8)
                m[yy >= size // 2] = Semantic.ROAD
                m[(yy >= size // 2) & (np.abs(xx - lane_x) <= 0)] = Semantic.LANE_MARKING
                x = (x0 + v * t) % (size - 8)
                m[size // 2 - 3:size // 2 + 4, x:x + 8] = Semantic.VEHICLE
                sem[t, c] = m
        images = SEMANTIC_PALETTE[sem].astype(np.int16) + rng.integers(-12, 13, (*sem.shape, 3))
        images = np.clip(images, 0, 255).astype(np.uint8)
        steps = {
            "images": images,
            "action": rng.uniform(-1, 1, (T, 2)).astype(np.float32),
            "reward": np.zeros(T, np.float32),
            "is_first": np.arange(T) == 0, "is_last": np.arange(T) == T - 1, "is_terminal": np.zeros(T, bool),
            "rel_grid_dist": (rng.random((T, 8, 8)) < 0.2).astype(np.uint8),
            "rel_grid_ttc": (rng.random((T, 8, 8)) < 0.1).astype(np.uint8),
            "speed": rng.uniform(0, 12, T).astype(np.float32), "command": rng.integers(0, 6, T),
            "target_point": rng.normal(0, 10, (T, 2)).astype(np.float32),
            **road_records(rng, T),
        }
        if semantic:
            steps["semantic"] = sem
        steps["prev_action"] = np.concatenate([np.zeros((1, 2), np.float32), steps["action"][:-1]])
        for k in RAW_NAMES:
            steps[f"rt_{k}"] = rng.random(T).astype(np.float32)
        ep = Episode(steps=steps, static={"extrinsics": rng.normal(size=(n_cam, 3, 4)).astype(np.float32)},
                     # one (scenario, seed) per episode, also across calls into one directory (one file each)
                     meta={"scenario": f"Synthetic{e % 2}", "seed": seed * 1000 + e,
                           "sim_config": {"control_hz": 10.0}})
        write_episode(root, ep)
    return root


def test_class_grouping_covers_every_simulator_id():
    ids = np.array([int(s) for s in Semantic], np.uint8)
    cls = group_semantic(ids)
    names = {s.name: CLASS_NAMES[c] for s, c in zip(Semantic, cls)}
    assert names["VEHICLE"] == names["PEDESTRIAN"] == "agent"
    assert names["LANE_MARKING"] == "lane_marking" and names["ROAD"] == "road"
    assert names["BACKGROUND"] == "background"
    assert {names["TRAFFIC_LIGHT"], names["OBSTACLE"], names["TRAFFIC_SIGN"]} == {"static_object"}
    assert group_semantic(np.array([200], np.uint8))[0] == 0  # unknown ids -> background
    with pytest.raises(ValueError, match="uint8"):
        group_semantic(np.zeros(3, np.int32))


def test_iou_perfect_prediction_is_one_and_counts_pool():
    rng = np.random.default_rng(0)
    gt = rng.integers(0, len(CLASS_NAMES), (4, 16, 16))
    inter, union = iou_counts(gt, gt)
    iou = iou_from_counts(inter, union)
    np.testing.assert_allclose(iou, 1.0)
    pred = gt.copy()
    pred[gt == AGENT] = 0  # miss every agent pixel
    iou = iou_from_counts(*iou_counts(pred, gt))
    assert iou[AGENT] == 0.0 and iou[LANE_MARKING] == 1.0
    absent = iou_from_counts(*iou_counts(np.zeros((2, 2)), np.zeros((2, 2))))
    assert absent[0] == 1.0 and np.isnan(absent[AGENT])
    with pytest.raises(ValueError, match="pixels"):
        iou_counts(np.zeros((2, 2)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="outside"):
        iou_counts(np.full((2, 2), 9), np.zeros((2, 2)))


def test_segnet_shapes_resize_and_bad_input():
    torch.manual_seed(0)
    net = SegNet(SegmenterConfig(image_size=16, width=8)).eval()
    x = torch.rand(3, 3, 32, 32)  # another size: resized to 16 first
    assert net(x).shape == (3, len(CLASS_NAMES), 16, 16)
    assert net.predict(x).shape == (3, 32, 32)
    assert net.features(x).shape == (3, 32) == (3, net.feature_dim)
    one = net.features(x[:1])
    torch.testing.assert_close(one, net.features(x)[:1])  # GroupNorm: no batch dependence
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        net(torch.zeros(2, 32, 32, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match="NaN"):
        net(torch.full((1, 3, 16, 16), float("nan")))
    with pytest.raises(ValueError, match="multiple of 4"):
        SegmenterConfig(image_size=18)


def test_train_is_deterministic_saves_atomically_and_learns(tmp_path):
    data = make_semantic_dataset(tmp_path / "ds", episodes=3, T=12, n_cam=2, size=16)
    a = tmp_path / "a.safetensors"
    m = train_segmenter(data, a, steps=60, batch_size=16, seed=3, width=8, progress=False)
    assert m["val_episodes"] == 1 and m["val"]["frames"] > 0 and m["loss_last50"] < m["loss_first"]
    assert m["val"]["iou"]["road"] > 0.8  # palette colours are easy
    net = load_segmenter(a)
    assert net.label == EXTRACTOR_LABEL and "not Inception" in net.label
    meta = json.loads(a.with_suffix(".json").read_text())
    assert meta["class_names"] == list(CLASS_NAMES) and meta["config"]["image_size"] == 16
    assert meta["format_version"] == 1 and meta["training"]["seed"] == 3
    assert not list(tmp_path.glob(".tmp-*"))
    b = tmp_path / "b.safetensors"
    train_segmenter(data, b, steps=60, batch_size=16, seed=3, width=8, progress=False)
    for k, v in load_segmenter(b).state_dict().items():
        torch.testing.assert_close(v, net.state_dict()[k], rtol=0, atol=0)


def test_train_and_load_errors(tmp_path):
    nosem = make_semantic_dataset(tmp_path / "nosem", episodes=1, T=4, n_cam=1, size=16, semantic=False)
    with pytest.raises(ValueError, match="--semantic"):
        train_segmenter(nosem, tmp_path / "x.safetensors", steps=1, progress=False)
    with pytest.raises(ValueError, match="no such dataset"):
        train_segmenter(tmp_path / "missing", tmp_path / "x.safetensors", steps=1, progress=False)
    with pytest.raises(ValueError, match=".safetensors"):
        train_segmenter(nosem, tmp_path / "x.pt", steps=1, progress=False)
    with pytest.raises(ValueError, match="steps"):
        train_segmenter(nosem, tmp_path / "x.safetensors", steps=0, progress=False)
    with pytest.raises(SegmenterFileError, match="does not exist"):
        load_segmenter(tmp_path / "none.safetensors")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a safetensors file")
    with pytest.raises(SegmenterFileError, match="unreadable"):
        load_segmenter(junk)
    from safetensors.torch import save_file

    other = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(1)}, str(other), metadata={"format": "something-else"})
    with pytest.raises(SegmenterFileError, match="not a crispdrive segmenter"):
        load_segmenter(other)
    good = tmp_path / "good.safetensors"
    save_segmenter(SegNet(SegmenterConfig(image_size=16, width=4)), good)
    assert load_segmenter(good).config.width == 4


@pytest.mark.parametrize("damage, match", [(flip_tensor_bytes, "do not match their recorded digest"),
                                           (truncate, "unreadable"), (flip_header_byte, "unreadable")])
def test_a_damaged_segmenter_file_is_refused_by_name(tmp_path, damage, match):
    from crispdrive.utils.checkpoint import CorruptCheckpointError

    path = tmp_path / "seg.safetensors"
    save_segmenter(SegNet(SegmenterConfig(image_size=16, width=4)), path)
    damage(path)
    with pytest.raises(CorruptCheckpointError, match=f"{path}.*{match}|{match}.*{path}"):
        load_segmenter(path)
