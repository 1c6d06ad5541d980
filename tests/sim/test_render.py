"""Renderers: moderngl multi-camera (skipped without EGL) and the NumPy BEV."""

from __future__ import annotations

import math
import os
import pickle
import time

import numpy as np
import pytest

from crispdrive.sim.cameras import CameraRig, CameraSpec
from crispdrive.sim.render_bev import render_bev, semantic_to_rgb, tile_images
from crispdrive.sim.scene import SEMANTIC_PALETTE, Boxes, EgoPose, Semantic, StaticScene

V = int(Semantic.VEHICLE)


def make_boxes(centers, sizes=None, yaws=None, colors=None, semantic=None) -> Boxes:
    c = np.asarray(centers, np.float32).reshape(-1, 3)
    k = len(c)
    s = np.tile([[4.5, 2.0, 1.5]], (k, 1)) if sizes is None else np.asarray(sizes).reshape(-1, 3)
    y = np.zeros(k) if yaws is None else np.asarray(yaws).reshape(k)
    col = np.tile([[0.8, 0.2, 0.2]], (k, 1)) if colors is None else np.asarray(colors).reshape(-1, 3)
    sem = np.full(k, V) if semantic is None else np.asarray(semantic).reshape(k)
    return Boxes(c, s.astype(np.float32), y.astype(np.float32), col.astype(np.float32), sem.astype(np.uint8))


def ego_to_world(ego: EgoPose, p_ego) -> np.ndarray:
    p = np.asarray(p_ego, np.float64)
    c, s = math.cos(ego.yaw), math.sin(ego.yaw)
    return np.array([ego.x + c * p[0] - s * p[1], ego.y + s * p[0] + c * p[1], p[2]])


def road_scene(x0=-50.0, x1=150.0, y0=-6.0, y1=6.0, z=0.01) -> StaticScene:
    tri = np.array([[[x0, y0, z], [x1, y0, z], [x1, y1, z]], [[x0, y0, z], [x1, y1, z], [x0, y1, z]]], np.float32)
    return StaticScene(tri, np.full((2, 3), 0.4, np.float32), np.full(2, Semantic.ROAD, np.uint8))


# ----------------------------------------------------------------------------------------------------------------
# GL fixtures: skip (not fail) when no EGL context can be created


@pytest.fixture(scope="module")
def gl():
    from crispdrive.sim.render_gl import create_context

    try:
        ctx = create_context()
    except RuntimeError as e:
        pytest.skip(f"OpenGL/EGL unavailable, GL renderer tests skipped: {e}")
    ctx.release()
    import crispdrive.sim.render_gl as render_gl

    return render_gl


@pytest.fixture(scope="module")
def b2d(gl):
    r = gl.MultiCameraRenderer(CameraRig.bench2drive(64, 64))
    yield r
    r.release()


def test_create_context_failure_message(monkeypatch):
    import moderngl

    import crispdrive.sim.render_gl as render_gl

    def boom(**kw):
        raise Exception("eglGetDisplay failed")

    monkeypatch.setattr(moderngl, "create_standalone_context", boom)
    with pytest.raises(RuntimeError) as ei:
        render_gl.create_context()
    msg = str(ei.value)
    assert "eglGetDisplay failed" in msg and "libegl1 libgl1-mesa-dri libegl-mesa0" in msg
    assert "NVIDIA" in msg and "render_bev" in msg


def _child_create_context(q):
    from crispdrive.sim.render_gl import create_context

    try:
        create_context()
        q.put("created")
    except RuntimeError as e:
        q.put(str(e))


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_forked_child_gets_error_not_hang(gl, b2d):
    import multiprocessing as mp

    b2d.render(EgoPose(0, 0, 0), Boxes.empty())  # this process has a live context
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_child_create_context, args=(q,))
    p.start()
    try:
        msg = q.get(timeout=30)
    finally:
        p.join(timeout=10)
        if p.is_alive():
            p.kill()
    assert "forked from process" in msg and "spawn" in msg


def test_no_context_until_used(gl):
    r = gl.MultiCameraRenderer(CameraRig.bench2drive())
    assert r._ctx is None
    r.set_static(road_scene())
    assert r._ctx is None
    r2 = pickle.loads(pickle.dumps(r))  # env constructors holding a renderer must pickle
    assert r2._ctx is None and r2._static.triangles.shape == (2, 3, 3)
    r.release()


def test_shapes_dtypes_and_semantic_flag(b2d):
    b2d.set_static(road_scene())
    out = b2d.render(EgoPose(0, 0, 0), make_boxes([[10, 0, 0.75]]))
    assert out.rgb.shape == (6, 64, 64, 3) and out.rgb.dtype == np.uint8
    assert out.semantic is None
    out = b2d.render(EgoPose(0, 0, 0), make_boxes([[10, 0, 0.75]]), semantic=True)
    assert out.semantic.shape == (6, 64, 64) and out.semantic.dtype == np.uint8
    assert set(np.unique(out.semantic)) <= {int(s) for s in Semantic}


def test_empty_scene_is_sky_over_ground(gl, b2d):
    b2d.set_static(StaticScene.empty())
    out = b2d.render(EgoPose(3.0, -2.0, 0.4), Boxes.empty(), semantic=True)
    ground = np.round(np.array(gl.GROUND_RGB) * 255)
    for i in range(6):
        top, bottom = out.rgb[i, :4].reshape(-1, 3).astype(int), out.rgb[i, -4:].reshape(-1, 3).astype(int)
        assert np.all(top[:, 2] > top[:, 0] + 40), "top rows must be sky blue"
        assert np.all(np.abs(bottom - ground).max(axis=1) <= 1), "bottom rows must be ground"
        # the horizon of a level camera is the middle row (camera height is tiny against the far field)
        assert out.rgb[i, 31, :, 2].mean() > out.rgb[i, 31, :, 0].mean() + 40
        assert np.all(np.abs(out.rgb[i, 32].astype(int) - ground).max(axis=1) <= 1)
    assert np.all(out.semantic == Semantic.BACKGROUND)


def test_box_ahead_visible_in_front_not_back(b2d):
    b2d.set_static(StaticScene.empty())
    out = b2d.render(EgoPose(0, 0, 0), make_boxes([[12, 0, 0.75]]), semantic=True)
    front, back = out.semantic[0], out.semantic[3]
    assert (front == V).sum() > 20
    cols = np.nonzero((front == V).any(axis=0))[0]
    assert abs((cols.min() + cols.max() + 1) / 2 - 32) <= 1  # centred horizontally
    assert (back == V).sum() == 0
    # RGB agrees: box pixels are shaded box colour, not sky/ground
    px = out.rgb[0][front == V].astype(int)
    assert np.all(px[:, 0] > px[:, 2])


def test_box_on_right_appears_in_right_half(b2d):
    b2d.set_static(StaticScene.empty())
    out = b2d.render(EgoPose(0, 0, 0), make_boxes([[12, 3, 0.75]], sizes=[[2, 1.5, 1.5]]), semantic=True)
    m = out.semantic[0] == V
    cols = np.nonzero(m.any(axis=0))[0]
    assert cols.min() >= 32 and m.sum() > 10


def test_road_under_ego_in_front_lower_rows(b2d):
    b2d.set_static(road_scene())
    out = b2d.render(EgoPose(0, 0, 0), Boxes.empty(), semantic=True)
    assert np.all(out.semantic[0, -10:, 16:48] == Semantic.ROAD)
    assert np.all(out.semantic[0, :30] == Semantic.BACKGROUND)  # sky
    # markings above the road win the depth test
    mark = np.array([[[2, -0.5, 0.02], [40, -0.5, 0.02], [40, 0.5, 0.02]],
                     [[2, -0.5, 0.02], [40, 0.5, 0.02], [2, 0.5, 0.02]]], np.float32)
    scene = StaticScene.concat([road_scene(), StaticScene(mark, np.ones((2, 3), np.float32),
                                                          np.full(2, Semantic.LANE_MARKING, np.uint8))])
    b2d.set_static(scene)
    out = b2d.render(EgoPose(0, 0, 0), Boxes.empty(), semantic=True)
    assert np.all(out.semantic[0, -3:, 31:33] == Semantic.LANE_MARKING)
    assert np.all(out.rgb[0][out.semantic[0] == Semantic.LANE_MARKING] == 255)
    assert np.all(out.semantic[0, -3:, :10] == Semantic.ROAD)


def test_deterministic(gl, b2d):
    b2d.set_static(road_scene())
    boxes = make_boxes([[12, 0, 0.75], [-9, 3, 0.75], [4, -5, 0.9]], yaws=[0.1, -0.3, 1.2],
                       semantic=[V, V, Semantic.PEDESTRIAN])
    ego = EgoPose(1.5, 0.2, 0.05)
    a = b2d.render(ego, boxes, semantic=True)
    b = b2d.render(ego, boxes, semantic=True)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.semantic, b.semantic)
    # the rgb-only pass draws the same pixels
    np.testing.assert_array_equal(b2d.render(ego, boxes).rgb, a.rgb)
    # returned arrays are not overwritten by later renders
    keep = a.rgb.copy()
    b2d.render(EgoPose(0, 0, 2.0), Boxes.empty())
    np.testing.assert_array_equal(a.rgb, keep)


def test_instance_buffer_grows(gl):
    with gl.MultiCameraRenderer(CameraRig.bench2drive(32, 32), initial_capacity=2) as r:
        xs = np.arange(100) * 0.0 + 15
        ys = np.linspace(-40, 40, 100)
        boxes = make_boxes(np.stack([xs, ys, np.full(100, 0.5)], 1), sizes=np.tile([[0.5, 0.5, 1.0]], (100, 1)))
        out = r.render(EgoPose(0, 0, 0), boxes, semantic=True)
        assert r._inst_cap >= 100
        assert (out.semantic[0] == V).sum() > 0
        out2 = r.render(EgoPose(0, 0, 0), make_boxes([[10, 0, 0.75]]), semantic=True)  # fewer again
        assert (out2.semantic[0] == V).sum() > 0


def test_semantic_classes_exact(b2d):
    b2d.set_static(StaticScene.empty())
    classes = list(Semantic)[1:]
    centers = [[12.0, -4.5 + 1.5 * i, 0.5] for i in range(len(classes))]
    out = b2d.render(EgoPose(0, 0, 0), make_boxes(centers, sizes=np.tile([[1, 1, 1]], (len(classes), 1)),
                                                   semantic=[int(c) for c in classes]), semantic=True)
    seen = set(np.unique(out.semantic[0]).tolist())
    assert seen == {int(c) for c in Semantic}  # every id survives the float -> R8 round trip exactly


def test_two_renderers_in_one_process(gl):
    boxes = make_boxes([[10, 0, 0.75]])
    a = gl.MultiCameraRenderer(CameraRig.bench2drive(32, 32))
    ref = a.render(EgoPose(0, 0, 0), boxes, semantic=True)
    b = gl.MultiCameraRenderer(CameraRig.from_count(2, 16, 16))
    b.render(EgoPose(0, 0, 0), boxes)
    again = a.render(EgoPose(0, 0, 0), boxes, semantic=True)  # b's context was current
    b.release()
    after = a.render(EgoPose(0, 0, 0), boxes, semantic=True)  # b's context is gone
    for out in (again, after):
        np.testing.assert_array_equal(out.rgb, ref.rgb)
        np.testing.assert_array_equal(out.semantic, ref.semantic)
    a.release()


def test_reuse_after_release_and_process_guard(gl):
    r = gl.MultiCameraRenderer(CameraRig.from_count(1, 32, 32))
    a = r.render(EgoPose(0, 0, 0), make_boxes([[10, 0, 0.75]])).rgb
    r.release()
    b = r.render(EgoPose(0, 0, 0), make_boxes([[10, 0, 0.75]])).rgb  # re-initialises
    np.testing.assert_array_equal(a, b)
    r._pid = os.getpid() + 1  # pretend the context was inherited through fork
    with pytest.raises(RuntimeError, match="cannot be shared across processes"):
        r.render(EgoPose(0, 0, 0), Boxes.empty())
    r._pid = os.getpid()
    r.release()


# ----------------------------------------------------------------------------------------------------------------
# projection agreement: the GL image matches the pinhole model of CameraRig.extrinsics()/intrinsics()


def _box_corners_ego(center, size, yaw) -> np.ndarray:
    l, w, h = size
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    for dx in (-l / 2, l / 2):
        for dy in (-w / 2, w / 2):
            for dz in (-h / 2, h / 2):
                out.append([center[0] + c * dx - s * dy, center[1] + s * dx + c * dy, center[2] + dz])
    return np.array(out)


def _hull_mask(pts: np.ndarray, h: int, w: int) -> np.ndarray:
    from scipy.spatial import ConvexHull

    hull = ConvexHull(pts)
    cc, rr = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    q = np.stack([cc.ravel(), rr.ravel()], 1)
    inside = np.all(q @ hull.equations[:, :2].T + hull.equations[:, 2] <= 0, axis=1)
    return inside.reshape(h, w)


RIG_ODD = CameraRig(
    (
        CameraSpec("FRONT", 0.8, 0.0, 1.6, 0.0, 70.0, 96, 64),
        CameraSpec("RIGHT_DOWN", 0.3, 0.6, 1.5, 70.0, 80.0, 96, 64, pitch_deg=-12.0),
        CameraSpec("BACK", -2.0, 0.0, 1.6, 180.0, 110.0, 96, 64),
        CameraSpec("BACK_LEFT", -0.3, -0.5, 1.7, -115.0, 60.0, 96, 64, pitch_deg=5.0),
    )
)


@pytest.mark.parametrize(
    "rig_name,cam,center,yaw_rel",
    [
        ("b2d", "CAM_FRONT", (8.0, 1.5, 0.9), 0.3),
        ("b2d", "CAM_FRONT_RIGHT", (5.0, 7.0, 0.6), -0.5),
        ("b2d", "CAM_BACK", (-6.0, -1.0, 0.8), 0.0),
        ("b2d", "CAM_BACK_LEFT", (-3.0, -6.0, 1.2), 1.0),
        ("odd", "FRONT", (9.0, -2.0, 1.9), 0.2),
        ("odd", "RIGHT_DOWN", (3.0, 6.0, 0.5), 0.7),
        ("odd", "BACK", (-7.0, 2.5, 0.5), -0.4),
        ("odd", "BACK_LEFT", (-5.0, -7.0, 2.5), 0.0),
    ],
)
def test_projection_matches_pinhole(gl, rig_name, cam, center, yaw_rel):
    rig = CameraRig.bench2drive(64, 64) if rig_name == "b2d" else RIG_ODD
    i = rig.index(cam)
    h, w = rig.resolution
    ego = EgoPose(120.0, -35.0, 0.7)  # non-trivial pose: also checks world -> ego
    size = (2.0, 1.2, 1.0)
    world_c = ego_to_world(ego, center)
    boxes = make_boxes([world_c], sizes=[size], yaws=[ego.yaw + yaw_rel])
    with gl.MultiCameraRenderer(rig) as r:
        out = r.render(ego, boxes, semantic=True)
    got = out.semantic[i] == V
    uv, depth = rig.project(_box_corners_ego(center, size, yaw_rel))
    assert np.all(depth[i] > 0.5)
    want = _hull_mask(uv[i], h, w)
    assert want.sum() > 20, "test box should cover a decent area"
    rows_g, cols_g = np.nonzero(got)
    rows_w, cols_w = np.nonzero(want)
    for a, b in ((rows_g.min(), rows_w.min()), (rows_g.max(), rows_w.max()),
                 (cols_g.min(), cols_w.min()), (cols_g.max(), cols_w.max())):
        assert abs(int(a) - int(b)) <= 1
    iou = (got & want).sum() / (got | want).sum()
    assert iou > 0.9
    # no other camera of the odd rig sees it where its projection says it is out of view
    for j in range(rig.num_cameras):
        uvj, dj = uv[j], depth[j]
        if np.all(dj < 0) or np.all(uvj[:, 0] < 0) or np.all(uvj[:, 0] > w) or np.all(uvj[:, 1] > h) \
                or np.all(uvj[:, 1] < 0):
            assert not (out.semantic[j] == V).any(), f"camera {rig.names[j]} should not see the box"


# ----------------------------------------------------------------------------------------------------------------
# BEV (pure NumPy, always runs)


def test_bev_shapes_and_ego():
    from crispdrive.sim.render_bev import BACKGROUND_RGB, EGO_RGB

    img = render_bev(StaticScene.empty(), Boxes.empty(), EgoPose(0, 0, 0), pixels=128)
    assert img.shape == (128, 128, 3) and img.dtype == np.uint8
    img = render_bev(StaticScene.empty(), Boxes.empty(), EgoPose(0, 0, 0), pixels=256, extent_m=10.0)
    # 12.8 px/m: the 4.6 x 2 m ego spans rows 98.6..157.4 and cols 115.2..140.8
    assert tuple(img[0, 0]) == BACKGROUND_RGB
    assert tuple(img[110, 128]) == (255, 255, 255)  # heading tick in the front half (up = ahead)
    assert tuple(img[140, 128]) == EGO_RGB
    assert tuple(img[128, 118]) == EGO_RGB and tuple(img[128, 138]) == EGO_RGB
    assert tuple(img[128, 112]) == BACKGROUND_RGB and tuple(img[95, 128]) == BACKGROUND_RGB


@pytest.mark.parametrize("ego_up", [True, False])
def test_bev_right_is_right_and_ahead_is_up(ego_up):
    ego = EgoPose(50.0, 20.0, 0.0)
    boxes = make_boxes([[60.0, 26.0, 0.75], [35.0, 20.0, 0.75]], colors=[[0, 0, 1], [1, 1, 0]])
    img = render_bev(StaticScene.empty(), boxes, ego, pixels=200, extent_m=40.0, ego_up=ego_up)
    blue = np.all(img == (0, 0, 255), axis=-1)
    rr, cc = np.nonzero(blue)
    assert cc.min() > 100 and rr.max() < 100  # right half, upper half
    # 10 m ahead, 6 m right at 2.5 px/m -> centre (col 115, row 75)
    assert abs(cc.mean() - 115) < 1 and abs(rr.mean() - 75) < 1
    yellow = np.all(img == (255, 255, 0), axis=-1)
    assert abs(np.nonzero(yellow)[0].mean() - 137.5) < 1  # 15 m behind -> lower half


def test_bev_rotates_with_ego():
    ego = EgoPose(0.0, 0.0, math.pi / 2)  # facing world +y
    boxes = make_boxes([[-8.0, 10.0, 0.75]], colors=[[0, 0, 1]])  # world -x is the ego's right
    img = render_bev(StaticScene.empty(), boxes, ego, pixels=160)
    rr, cc = np.nonzero(np.all(img == (0, 0, 255), axis=-1))
    assert abs(cc.mean() - (80 + 8 * 2)) < 1 and abs(rr.mean() - (80 - 10 * 2)) < 1
    img2 = render_bev(StaticScene.empty(), boxes, ego, pixels=160, ego_up=False)
    rr, cc = np.nonzero(np.all(img2 == (0, 0, 255), axis=-1))
    assert abs(cc.mean() - (80 + 10 * 2)) < 1 and abs(rr.mean() - (80 + 8 * 2)) < 1


def test_bev_road_markings_pedestrians_route_highlight():
    mark = np.array([[[-50, 1.9, 0.02], [50, 1.9, 0.02], [50, 2.1, 0.02]],
                     [[-50, 1.9, 0.02], [50, 2.1, 0.02], [-50, 2.1, 0.02]]], np.float32)
    scene = StaticScene.concat([road_scene(), StaticScene(mark, np.ones((2, 3), np.float32),
                                                          np.full(2, Semantic.LANE_MARKING, np.uint8))])
    boxes = make_boxes([[10, -3, 0.9], [-10, -3.5, 0.75]], sizes=[[0.6, 0.6, 1.8], [4.5, 2, 1.5]],
                       colors=[[0, 1, 0], [0, 0, 1]], semantic=[Semantic.PEDESTRIAN, V])
    route = np.array([[0.0, 0.0], [30.0, -4.0]])
    img = render_bev(scene, boxes, EgoPose(0, 0, 0), pixels=256, extent_m=40, route=route,
                     highlight={1: (255, 128, 0)})
    s = 256 / 80
    assert tuple(img[128 + int(20 * s), 128 + int(-4 * s)]) == (102, 102, 102)  # road (0.4 grey)
    assert tuple(img[128 + int(20 * s), 128 + int(8 * s)]) != (102, 102, 102)  # off-road
    # a 0.2 m marking is < 1 px wide at 3.2 px/m yet still drawn in every row
    assert np.all(np.any(np.all(img[:, 128 + 4: 128 + 9] == 255, axis=-1), axis=1))
    ped = np.all(img == (255, 40, 40), axis=-1)
    assert ped.any() and np.nonzero(ped)[1].mean() < 128 and np.nonzero(ped)[0].mean() < 128
    assert np.all(img == (255, 128, 0), axis=-1).sum() > 20  # highlight outline
    assert np.all(img == (0, 0, 255), axis=-1).sum() > 20  # the highlighted box itself still shows
    cyan = np.all(img == (0, 230, 255), axis=-1)
    rr, cc = np.nonzero(cyan)
    assert rr.min() < 60 and cc.min() < 128  # route goes ahead and to the left
    with pytest.raises(IndexError):
        render_bev(scene, boxes, EgoPose(0, 0, 0), highlight={5: (1, 0, 0)})


def test_bev_speed():
    rng = np.random.default_rng(0)
    xs = np.arange(-200, 300, 5.0)
    tris = []
    for y0 in (-6.0, -2.0, 2.0):
        for x in xs:
            tris += [[[x, y0, 0.01], [x + 5, y0, 0.01], [x + 5, y0 + 4, 0.01]],
                     [[x, y0, 0.01], [x + 5, y0 + 4, 0.01], [x, y0 + 4, 0.01]]]
    tris = np.array(tris, np.float32)
    scene = StaticScene(tris, np.full((len(tris), 3), 0.4, np.float32), np.full(len(tris), 1, np.uint8))
    boxes = make_boxes(np.stack([rng.uniform(-40, 40, 15), rng.uniform(-6, 6, 15), np.full(15, 0.75)], 1))
    render_bev(scene, boxes, EgoPose(0, 0, 0))
    t0 = time.perf_counter()
    for _ in range(5):
        render_bev(scene, boxes, EgoPose(0, 0, 0.1), route=np.array([[0, 0], [50, 0]]), highlight={0: (1, 0, 0)})
    assert (time.perf_counter() - t0) / 5 < 0.1  # generous on slow CI; typically ~5 ms


def test_semantic_to_rgb_and_tiles():
    m = np.array([[0, 1], [3, 200]], np.uint8)
    rgb = semantic_to_rgb(m)
    assert rgb.shape == (2, 2, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb[1, 0], SEMANTIC_PALETTE[Semantic.VEHICLE])
    np.testing.assert_array_equal(rgb[1, 1], SEMANTIC_PALETTE[-1])
    assert semantic_to_rgb(np.zeros((6, 8, 8), np.uint8)).shape == (6, 8, 8, 3)
    with pytest.raises(TypeError):
        semantic_to_rgb(np.zeros((2, 2), np.float32))
    t = tile_images(np.zeros((5, 8, 10, 3), np.uint8), cols=3, pad=2)
    assert t.shape == (8 * 2 + 2, 10 * 3 + 2 * 2, 3)



class _FakeProgram:
    def __init__(self, members):
        self.members, self.released = set(members), False

    def __contains__(self, name):
        return name in self.members

    def release(self):
        self.released = True


class _FakeContext:
    """Links programs whose uniforms are the given sets, one per call; then the last again."""

    info = {"GL_RENDERER": "fake"}

    def __init__(self, *member_sets):
        self.sets, self.made = list(member_sets), []

    def program(self, vertex_shader, fragment_shader):
        self.made.append(_FakeProgram(self.sets.pop(0) if len(self.sets) > 1 else self.sets[0]))
        return self.made[-1]


def test_a_program_linked_without_a_uniform_is_compiled_again_then_named():
    from crispdrive.sim.render_gl import PROGRAM_TRIES, _program

    ctx = _FakeContext({"u_a"}, {"u_a", "u_b"})
    with pytest.warns(RuntimeWarning, match="u_b"):
        prog = _program(ctx, "vs", "fs", ("u_a", "u_b"))
    assert prog is ctx.made[1] and ctx.made[0].released and not prog.released
    never = _FakeContext({"u_a"})
    with pytest.warns(RuntimeWarning), pytest.raises(RuntimeError, match=r"u_b after \d+ tries.*MESA_SHADER_CACHE"):
        _program(never, "vs", "fs", ("u_a", "u_b"))
    assert len(never.made) == PROGRAM_TRIES and all(p.released for p in never.made)
