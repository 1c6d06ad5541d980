"""The rig check on a model trained on imported Bench2Drive clips (no carla needed)."""

from __future__ import annotations

import pytest

from crispdrive.data.bench2drive import import_bench2drive
from crispdrive.data.format import scan_episodes
from crispdrive.integrations.bench2drive.rig import camera_size, check_geometry, geometry_of_episode, sensor_suite
from tests.data.b2d_synthetic import write_clip


def test_an_imported_model_asks_for_bench2drives_own_frames(tmp_path):
    """A model trained on imported clips gets Bench2Drive's 16:9 frames (the rig check passes on them)."""
    clip = write_clip(tmp_path, frames=3, size=(160, 90))
    ep_dir = tmp_path / "geom"
    import_bench2drive(clip, ep_dir, image_size=16, progress=False)
    geom = geometry_of_episode(scan_episodes(ep_dir)[0].path)
    assert camera_size(geom) == (1600, 900)
    check_geometry(geom, sensor_suite(1600, 900))
    with pytest.raises(ValueError, match="fy/H"):
        check_geometry(geom, sensor_suite(1600, 1600))
