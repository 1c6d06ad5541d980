"""Camera rig: validation, extrinsic/intrinsic math, serialisation."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crispdrive.sim.cameras import CameraRig, CameraSpec


def spec(**kw) -> CameraSpec:
    base = dict(name="CAM_X", x=0.5, y=0.0, z=1.6, yaw_deg=0.0, fov_deg=70.0, width=64, height=64)
    base.update(kw)
    return CameraSpec(**base)


def project(rig: CameraRig, i: int, p_ego) -> tuple[np.ndarray, float]:
    """Reference projection written out long-hand: inv(extrinsic) then K."""
    e = np.eye(4)
    e[:3, :] = rig.extrinsics()[i].astype(np.float64)
    pc = np.linalg.inv(e) @ np.append(np.asarray(p_ego, float), 1.0)
    uvw = rig.intrinsics()[i].astype(np.float64) @ pc[:3]
    return uvw[:2] / uvw[2], float(pc[2])


# ----------------------------------------------------------------------------------------------------------------
# Bench2Drive rig


def test_bench2drive_layout():
    rig = CameraRig.bench2drive()
    assert rig.names == (
        "CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT",
    )
    assert rig.num_cameras == 6 and len(rig) == 6
    assert rig.resolution == (64, 64)
    back = rig.cameras[rig.index("CAM_BACK")]
    assert (back.x, back.y, back.z, back.yaw_deg, back.fov_deg) == (-2.0, 0.0, 1.6, 180.0, 110.0)
    fl = rig.cameras[rig.index("CAM_FRONT_LEFT")]
    assert (fl.x, fl.y, fl.yaw_deg, fl.fov_deg) == (0.27, -0.55, -55.0, 70.0)
    assert all(c.z == 1.6 for c in rig.cameras)
    assert CameraRig.bench2drive(128, 96).resolution == (96, 128)
    with pytest.raises(KeyError, match="CAM_NOPE"):
        rig.index("CAM_NOPE")


def test_matrix_shapes_and_dtypes():
    rig = CameraRig.bench2drive(96, 64)
    ext, k = rig.extrinsics(), rig.intrinsics()
    assert ext.shape == (6, 3, 4) and ext.dtype == np.float32
    assert k.shape == (6, 3, 3) and k.dtype == np.float32
    f = 48 / math.tan(math.radians(35))
    np.testing.assert_allclose(k[0], [[f, 0, 48], [0, f, 32], [0, 0, 1]], rtol=1e-6)
    for r in ext[:, :, :3]:
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-6)
        assert np.linalg.det(r) == pytest.approx(-1.0, abs=1e-5)  # right-handed camera, left-handed ego frame
    np.testing.assert_allclose(ext[:, :, 3], [[c.x, c.y, c.z] for c in rig.cameras], atol=1e-7)


def test_front_camera_axes():
    r = CameraRig.bench2drive().extrinsics()[0, :, :3]
    np.testing.assert_allclose(r[:, 0], [0, 1, 0], atol=1e-7)  # image right = ego right (+y)
    np.testing.assert_allclose(r[:, 1], [0, 0, -1], atol=1e-7)  # image down = ego down
    np.testing.assert_allclose(r[:, 2], [1, 0, 0], atol=1e-7)  # optical axis = ego forward


def test_point_ahead_lands_at_front_centre():
    rig = CameraRig.bench2drive(64, 48)
    uv, depth = project(rig, 0, [20.8, 0.0, 1.6])
    np.testing.assert_allclose(uv, [32, 24], atol=1e-4)
    assert depth == pytest.approx(20.0, abs=1e-5)
    # and the vectorised helper agrees with the long-hand projection
    uv2, d2 = rig.project(np.array([[20.8, 0.0, 1.6]]))
    np.testing.assert_allclose(uv2[0, 0], uv, atol=1e-4)
    assert d2[0, 0] == pytest.approx(20.0, abs=1e-5)


def test_image_directions():
    rig = CameraRig.bench2drive()
    # right of the ego, ahead of the front camera: right half of CAM_FRONT
    uv, d = project(rig, 0, [10.0, 3.0, 1.6])
    assert d > 0 and uv[0] > 32 and uv[1] == pytest.approx(32, abs=1e-4)
    # below the camera: lower half; above: upper half
    assert project(rig, 0, [10.0, 0.0, 0.0])[0][1] > 32
    assert project(rig, 0, [10.0, 0.0, 3.0])[0][1] < 32
    # left of the ego, ahead: left half
    assert project(rig, 0, [10.0, -3.0, 1.6])[0][0] < 32


@pytest.mark.parametrize(
    "name,yaw",
    [("CAM_FRONT_RIGHT", 55), ("CAM_FRONT_LEFT", -55), ("CAM_BACK", 180), ("CAM_BACK_LEFT", -110),
     ("CAM_BACK_RIGHT", 110)],
)
def test_point_along_each_camera_axis_is_centred_and_seen_only_by_neighbours(name, yaw):
    rig = CameraRig.bench2drive()
    i = rig.index(name)
    cam = rig.cameras[i]
    a = math.radians(yaw)
    p = [cam.x + 15 * math.cos(a), cam.y + 15 * math.sin(a), cam.z]
    uv, d = project(rig, i, p)
    np.testing.assert_allclose(uv, [32, 32], atol=1e-3)
    assert d == pytest.approx(15.0, abs=1e-4)
    # the opposite camera sees it behind itself
    uv_all, d_all = rig.project(np.array([p]))
    opposite = int(np.argmax([abs(((c.yaw_deg - yaw + 180) % 360) - 180) for c in rig.cameras]))
    assert d_all[opposite, 0] < 0


def test_right_point_appears_in_front_right_not_front_left():
    rig = CameraRig.bench2drive()
    uv, d = rig.project(np.array([[6.0, 8.0, 1.0]]))  # ahead and to the right (~53 deg)

    def inside(i):
        return d[i, 0] > 0 and 0 <= uv[i, 0, 0] < 64 and 0 <= uv[i, 0, 1] < 64

    assert inside(rig.index("CAM_FRONT_RIGHT"))
    assert not inside(rig.index("CAM_FRONT_LEFT"))
    assert not inside(rig.index("CAM_BACK_LEFT"))
    uv, d = rig.project(np.array([[-10.0, -0.5, 1.0]]))  # behind
    assert d[rig.index("CAM_BACK"), 0] > 0 and 0 <= uv[rig.index("CAM_BACK"), 0, 0] < 64
    assert d[rig.index("CAM_FRONT"), 0] < 0


def test_pitch_down_moves_horizon_up():
    rig = CameraRig((spec(pitch_deg=-10.0),))
    r = rig.extrinsics()[0, :, :3]
    assert r[2, 2] < 0  # optical axis points down
    # a far point at camera height is above the image centre when the camera looks down
    uv, d = project(rig, 0, [1000.0, 0.0, 1.6])
    assert uv[1] < 32 and d > 0
    # the point where the optical axis hits the ground is at the image centre
    t = 1.6 / math.tan(math.radians(10))
    uv, _ = project(rig, 0, [0.5 + t, 0.0, 0.0])
    np.testing.assert_allclose(uv, [32, 32], atol=1e-3)


@settings(max_examples=60, deadline=None)
@given(
    yaw=st.floats(-180, 180),
    pitch=st.floats(-60, 60),
    fov=st.floats(20, 150),
    u=st.floats(0, 1),
    v=st.floats(0, 1),
    depth=st.floats(0.5, 100),
)
def test_unproject_project_roundtrip(yaw, pitch, fov, u, v, depth):
    rig = CameraRig((spec(x=0.3, y=-0.2, yaw_deg=yaw, pitch_deg=pitch, fov_deg=fov, width=96, height=64),))
    k = rig.intrinsics()[0].astype(np.float64)
    e = rig.extrinsics()[0].astype(np.float64)
    pix = np.array([u * 96, v * 64, 1.0])
    p_cam = np.linalg.inv(k) @ pix * depth
    p_ego = e[:, :3] @ p_cam + e[:, 3]
    uv, d = project(rig, 0, p_ego)
    np.testing.assert_allclose(uv, pix[:2], atol=1e-3)
    assert d == pytest.approx(depth, rel=1e-5)
    # the optical axis follows yaw/pitch (yaw > 0 turns right, pitch > 0 looks up)
    a, b = math.radians(yaw), math.radians(pitch)
    np.testing.assert_allclose(e[:, 2], [math.cos(a) * math.cos(b), math.sin(a) * math.cos(b), math.sin(b)],
                               atol=1e-6)


# ----------------------------------------------------------------------------------------------------------------
# from_count


@pytest.mark.parametrize("n", range(1, 9))
def test_from_count(n):
    rig = CameraRig.from_count(n, 64, 32)
    assert rig.num_cameras == n and rig.resolution == (32, 64)
    assert rig.names[0] == "CAM_FRONT"
    c0 = rig.cameras[0]
    assert c0.yaw_deg == 0 and c0.x == pytest.approx(1.0) and c0.y == 0
    yaws = sorted(c.yaw_deg % 360 for c in rig.cameras)
    np.testing.assert_allclose(np.diff(yaws), 360 / n) if n > 1 else None
    for c in rig.cameras:
        assert math.hypot(c.x, c.y) == pytest.approx(1.0)
        assert 60 <= c.fov_deg <= 120
        if n >= 3:
            assert n * c.fov_deg >= 360  # full coverage
        if n >= 4:
            assert n * c.fov_deg > 360  # with overlap
    if n > 2:
        # the second camera is to the right (clockwise seen from above)
        assert rig.cameras[1].yaw_deg > 0 and rig.cameras[1].y > 0


def test_from_count_rejects_bad_n():
    for n in (0, 9, 2.5):
        with pytest.raises(ValueError, match="between 1 and 8"):
            CameraRig.from_count(n, 64, 64)


# ----------------------------------------------------------------------------------------------------------------
# validation


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(width=63), r"camera 'CAM_X': width=63 must be a positive even integer"),
        (dict(height=0), r"camera 'CAM_X': height=0 must be a positive even integer"),
        (dict(width=-64), r"width=-64 must be a positive even integer"),
        (dict(width=64.0), r"width=64.0 must be a positive even integer"),
        (dict(fov_deg=1.0), r"camera 'CAM_X': fov_deg=1.0 must be strictly between 1 and 179"),
        (dict(fov_deg=179.0), r"fov_deg=179.0 must be strictly between 1 and 179"),
        (dict(fov_deg=200.0), r"fov_deg=200.0"),
        (dict(x=3.0, y=0.5), r"camera 'CAM_X': mount position .* 3.04 m .* at most 3 m"),
        (dict(x=float("nan")), r"camera 'CAM_X': x=nan must be a finite number"),
        (dict(pitch_deg=95.0), r"pitch_deg=95.0 must be within \[-89, 89\]"),
        (dict(name=""), r"camera name must be a non-empty string"),
    ],
)
def test_spec_validation_errors(kw, match):
    with pytest.raises(ValueError, match=match):
        spec(**kw)


def test_rig_validation_errors():
    with pytest.raises(ValueError, match="at least 1 camera"):
        CameraRig(())
    with pytest.raises(ValueError, match="at most 8 cameras, got 9"):
        CameraRig(tuple(spec(name=f"C{i}") for i in range(9)))
    with pytest.raises(ValueError, match="names must be unique: 'CAM_X' is used by cameras 0 and 1"):
        CameraRig((spec(), spec(yaw_deg=90)))
    with pytest.raises(ValueError, match=r"share one resolution: camera 'B' is 128x64 but camera 'A' is 64x64"):
        CameraRig((spec(name="A"), spec(name="B", width=128)))
    with pytest.raises(ValueError, match=r"cameras\[1\] must be a CameraSpec"):
        CameraRig((spec(), "CAM"))
    with pytest.raises(ValueError, match="sequence of CameraSpec"):
        CameraRig(spec())
    # a list is accepted and frozen into a tuple
    rig = CameraRig([spec()])
    assert isinstance(rig.cameras, tuple)


def test_boundary_values_are_allowed():
    CameraRig((spec(x=3.0, y=0.0, fov_deg=178.9, width=2, height=2),))
    CameraRig((spec(x=0.0, y=-3.0, fov_deg=1.1),))
    CameraRig(tuple(spec(name=f"C{i}") for i in range(8)))


def test_frozen():
    rig = CameraRig.bench2drive()
    with pytest.raises(dataclasses.FrozenInstanceError):
        rig.cameras[0].width = 32  # type: ignore[misc]


# ----------------------------------------------------------------------------------------------------------------
# serialisation


def test_dict_roundtrip_is_json():
    for rig in (CameraRig.bench2drive(128, 64), CameraRig.from_count(5, 32, 32),
                CameraRig((spec(pitch_deg=-5.0),))):
        d = json.loads(json.dumps(rig.to_dict()))
        assert CameraRig.from_dict(d) == rig
        np.testing.assert_array_equal(CameraRig.from_dict(d).extrinsics(), rig.extrinsics())


def test_from_dict_errors():
    with pytest.raises(ValueError, match="'cameras' list"):
        CameraRig.from_dict({"cams": []})
    d = CameraRig.bench2drive().to_dict()
    d["cameras"][2]["colour"] = "red"
    with pytest.raises(ValueError, match=r"camera 2 has unknown fields \['colour'\]"):
        CameraRig.from_dict(d)
    d = CameraRig.bench2drive().to_dict()
    d["cameras"][0]["width"] = 65
    with pytest.raises(ValueError, match="width=65 must be a positive even integer"):
        CameraRig.from_dict(d)
