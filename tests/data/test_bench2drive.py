"""Bench2Drive-base clips -> crispdrive episodes, on synthetic clips in the dataset's layout (b2d_synthetic.py)."""

from __future__ import annotations

import gzip
import json
import math
import shutil

import numpy as np
import pytest

from crispdrive.data.bench2drive import (Bench2DriveFormatError, action_to_carla, carla_to_action, convert_clip,
                                         import_bench2drive)
from crispdrive.data.format import read_episode, scan_episodes
from crispdrive.sim.cameras import CameraRig

from .b2d_synthetic import COLLIDE_AT, NAN_AT, write_clip


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    return write_clip(tmp_path_factory.mktemp("b2d"))


def test_a_clip_becomes_an_episode_with_labels_and_reward_terms(clip):
    ep = convert_clip(clip, image_size=32)
    s, T = ep.steps, ep.length
    assert T == 20 and s["images"].shape == (T, 6, 32, 32, 3)
    assert ep.meta["scenario"] == "ParkedObstacle" and ep.meta["seed"] == 101 * 100 + 23
    assert ep.meta["sim_config"]["control_hz"] == 10.0 and ep.meta["camera_names"][3] == "CAM_BACK"
    # the cameras: cam2ego (CARLA axes) turned into crispdrive's extrinsics, the same as the simulator's B2D rig
    rig = CameraRig.bench2drive(320, 180)
    assert np.allclose(ep.static["extrinsics"], rig.extrinsics(), atol=1e-5)
    k = ep.static["intrinsics"] / np.array([[32], [32], [1.0]])
    assert np.allclose(k, rig.intrinsics() / np.array([[320], [180], [1.0]]), rtol=1e-5)
    # ego: heading east (theta = compass pi/2), the NaN frame filled in; CARLA's frame used as it is
    ego = s["ego"]
    assert np.allclose(ego[:, 2], 0.0, atol=1e-6) and np.isfinite(ego[NAN_AT]).all()
    assert np.allclose(ego[:, 4], 5.0) and np.allclose(s["speed"], 5.0)
    end = ep.static["route_points"][-1, 0]  # the route ends at the last near waypoint: the target stops there
    expect = np.minimum(15.0, end - ego[:, 0])
    assert np.allclose(s["target_point"][:, 0], expect, atol=1.01) and np.allclose(s["target_point"][:, 1], 0.0)
    assert (s["command"] == 3).all()  # LANEFOLLOW (4) - 1
    assert np.allclose(s["action"], carla_to_action(0.05, 0.5, 0.0)) and (s["prev_action"][0] == 0).all()
    # reward raw quantities from the route
    assert s["rt_n_pass"].sum() == pytest.approx((0.5 * (T - 1)) // 5, abs=1)
    assert np.allclose(s["rt_v_parallel"], 5.0, atol=1e-4) and np.allclose(s["rt_d_perp"], 0.0, atol=1e-4)
    assert np.flatnonzero(s["rt_collision"]).tolist() == [COLLIDE_AT]  # the onset of the overlap only
    assert s["rt_collision_speed"][COLLIDE_AT] == pytest.approx(5.0)
    assert s["reward"][0] == 0 and np.isclose(s["reward"][1], sum(s[f"rt_{t}"][1] for t in (
        "r_wpt", "r_dest", "r_time", "r_smooth", "r_col", "r_dev")))
    assert s["rt_r_col"][COLLIDE_AT] < 0
    # road users and relevance: the lead car (12 m ahead, closing) labelled by distance and time to collision
    ids = s["agents"][0, s["agents_mask"][0], 0].tolist()
    assert set(ids) == {7.0, 8.0, 9.0, 10.0}  # vehicles and the walker; no ego, no traffic light
    lead = ids.index(7.0)
    assert s["rel_dist"][0, lead] and s["rel_ttc"][0, lead]
    lead1 = (s["agents"][1, :, 0] == 7.0) & s["agents_mask"][1]
    assert s["agents"][1, lead1, 6] == pytest.approx(2.0, abs=1e-3)  # velocity from its motion between frames
    walker = ids.index(9.0)
    assert not s["rel_dist"][0, walker]  # 40 m away
    g = s["rel_grid_dist"][0]
    assert g[:4].any() and not g[4:].any()  # the labelled road users are all ahead of the ego (rows 0-3)
    # the parked car at (110, 56) is 6 m to the RIGHT of the eastbound ego: right half of the BEV grid
    right = (s["agents"][0, :, 0] == 8.0) & s["agents_mask"][0]
    assert right.any()
    from crispdrive.sim.config import RelevanceConfig
    from crispdrive.sim.labels import rasterize

    a = s["agents"][0]
    grid = rasterize(right, a[:, 2:4], a[:, 4], a[:, 8:10], ego[0, :2], float(ego[0, 2]), RelevanceConfig())
    assert grid[:, 4:].sum() > 0 and grid[:, :4].sum() == 0


def test_a_nan_theta_everywhere_falls_back_to_the_motion(tmp_path):
    c = write_clip(tmp_path, frames=4, size=(64, 36))
    for f in sorted((c / "anno").glob("*.json.gz")):
        d = json.loads(gzip.open(f, "rt").read())
        d["theta"] = float("nan")
        with gzip.open(f, "wt") as fh:
            json.dump(d, fh)
    ep = convert_clip(c, image_size=16)
    assert np.allclose(ep.steps["ego"][:, 2], 0.0, atol=1e-6)


def test_import_writes_a_dataset_and_a_rerun_skips_the_clip(clip, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    shutil.copytree(clip, src / clip.name)
    out = tmp_path / "out"
    res = import_bench2drive(src, out, image_size=16, progress=False)
    assert [r["skipped"] for r in res] == [False] and res[0]["collisions"] == 1
    (rec,) = scan_episodes(out)
    assert read_episode(rec.path).steps["images"].shape[2:4] == (16, 16)
    assert [r["skipped"] for r in import_bench2drive(src, out, image_size=16, progress=False)] == [True]
    with pytest.raises(ValueError, match="image_size 16 there, 32 now"):
        import_bench2drive(src, out, image_size=32, progress=False)


def test_bad_layouts_are_refused_naming_the_file(clip, tmp_path):
    with pytest.raises(FileNotFoundError, match="no such directory"):
        import_bench2drive(tmp_path / "nope", tmp_path / "o", progress=False)
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "Accident_Town03_Route1_Weather0.tar.gz").write_bytes(b"")
    with pytest.raises(Bench2DriveFormatError, match="extract them first"):
        import_bench2drive(tmp_path / "empty", tmp_path / "o", progress=False)

    def copy(name):
        dst = tmp_path / name
        shutil.copytree(clip, dst)
        return dst

    bad = copy("NotAClip")
    with pytest.raises(Bench2DriveFormatError, match="NotAClip: clip directories are named"):
        convert_clip(bad)
    c = copy("Accident_Town03_Route1_Weather0")
    (c / "camera" / "rgb_back_left" / "00003.jpg").unlink()
    with pytest.raises(Bench2DriveFormatError, match=r"rgb_back_left/00003.jpg: missing camera frame"):
        convert_clip(c)
    c = copy("Accident_Town03_Route2_Weather0")
    (c / "anno" / "00004.json.gz").unlink()
    with pytest.raises(Bench2DriveFormatError, match=r"anno/00004.json.gz: missing frame"):
        convert_clip(c)
    c = copy("Accident_Town03_Route3_Weather0")
    f = c / "anno" / "00002.json.gz"
    d = json.loads(gzip.open(f, "rt").read())
    del d["speed"]
    with gzip.open(f, "wt") as fh:
        json.dump(d, fh)
    with pytest.raises(Bench2DriveFormatError, match=r"00002.json.gz: missing key\(s\) \['speed'\]"):
        convert_clip(c)
    f.write_bytes(b"not gzip")
    with pytest.raises(Bench2DriveFormatError, match="00002.json.gz: not a gzip-compressed JSON"):
        convert_clip(c)
    c = copy("Accident_Town03_Route4_Weather0")
    from PIL import Image

    Image.new("RGB", (100, 100)).save(c / "camera" / "rgb_front" / "00001.jpg")
    with pytest.raises(Bench2DriveFormatError, match=r"rgb_front/00001.jpg: image is 100x100 but"):
        convert_clip(c)


def test_the_agents_fast_resize_gives_the_importers_pixels():
    from crispdrive.data.bench2drive import bgra_resized_to_rgb, resize_rgb

    bgra = np.random.default_rng(1).integers(0, 256, (90, 160, 4), dtype=np.uint8)  # any alpha
    out = bgra_resized_to_rgb(bgra, (16, 16))
    assert out.shape == (16, 16, 3) and np.array_equal(out, resize_rgb(bgra[:, :, 2::-1], (16, 16)))
    assert np.array_equal(bgra_resized_to_rgb(bgra, (90, 160)), bgra[:, :, 2::-1])


def test_the_action_mapping_round_trips():
    for steer, throttle, brake in ((0.1, 0.4, 0.0), (-0.15, 0.0, 0.7), (0.0, 0.0, 0.0)):
        a = carla_to_action(steer, throttle, brake)
        assert np.allclose(action_to_carla(a), (steer, throttle, brake), atol=1e-6)
    assert carla_to_action(1.0, 1.0, 0.0)[0] == 1.0  # clipped to crispdrive's max steer
    assert math.isclose(action_to_carla([1.0, 0.0])[0], 0.5 / math.radians(70.0), rel_tol=1e-6)
    with pytest.raises(ValueError, match="not finite"):
        action_to_carla([np.nan, 0.0])


def test_semantic_masks_map_carla_tags_onto_crispdrives_classes(tmp_path):
    from PIL import Image

    from crispdrive.sim.scene import Semantic

    c = write_clip(tmp_path, frames=2, size=(64, 36))
    tags = np.zeros((36, 64), np.uint8)
    tags[:, :16], tags[:, 16:32], tags[:, 32:48], tags[:, 48:] = 1, 24, 14, 12  # road, road line, car, pedestrian
    for cam in ("front", "front_left", "front_right", "back", "back_left", "back_right"):
        d = c / "camera" / f"semantic_{cam}"
        d.mkdir()
        for t in range(2):
            Image.fromarray(tags).save(d / f"{t:05d}.png")
    ep = convert_clip(c, image_size=16, semantic=True)
    sem = ep.steps["semantic"]
    assert sem.shape == (2, 6, 16, 16)
    assert sem[0, 0, 5].tolist() == [Semantic.ROAD] * 4 + [Semantic.LANE_MARKING] * 4 + [Semantic.VEHICLE] * 4 + \
        [Semantic.PEDESTRIAN] * 4
    (c / "camera" / "semantic_back" / "00001.png").unlink()
    with pytest.raises(Bench2DriveFormatError, match="semantic_back/00001.png: missing semantic frame"):
        convert_clip(c, image_size=16, semantic=True)
