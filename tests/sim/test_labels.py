"""Relevance pseudo-labels: TTC, thresholds, ego frame and BEV rasterisation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crispdrive.sim.config import RelevanceConfig
from crispdrive.sim.labels import rasterize, relevance_labels, time_to_collision, to_ego_frame

CFG = RelevanceConfig()  # 8 x 8 grid, extent 32 m -> 8 m cells


# ------------------------------------------------------------------------------------------------------ TTC
def ttc1(p, v, radius=2.5) -> float:
    out = time_to_collision(np.array([p], float), np.array([v], float), radius)
    assert out.shape == (1,)
    return float(out[0])


def test_ttc_head_on():
    # 20 m apart, closing at 10 m/s, discs touch at 2.5 m: (20 - 2.5) / 10.
    assert ttc1([20.0, 0.0], [-10.0, 0.0]) == pytest.approx(1.75)
    # Same geometry along y, other radius.
    assert ttc1([0.0, -12.0], [0.0, 4.0], radius=2.0) == pytest.approx(2.5)


def test_ttc_offset_approach():
    # Lateral offset 1.5 m: |(20 - 10 t, 1.5)| = 2.5  ->  20 - 10 t = 2  ->  t = 1.8.
    assert ttc1([20.0, 1.5], [-10.0, 0.0]) == pytest.approx(1.8)


def test_ttc_miss_is_inf():
    # Closest approach 5 m > 2.5 m.
    assert ttc1([20.0, 5.0], [-10.0, 0.0]) == math.inf


def test_ttc_diverging_is_inf():
    assert ttc1([20.0, 0.0], [5.0, 0.0]) == math.inf
    assert ttc1([-8.0, 3.0], [-1.0, 0.5]) == math.inf


def test_ttc_overlapping_is_zero():
    assert ttc1([1.0, 0.0], [5.0, 0.0]) == 0.0  # overlapping even while separating
    assert ttc1([0.0, 0.0], [0.0, 0.0]) == 0.0
    assert ttc1([2.5, 0.0], [0.0, 0.0]) == 0.0  # touching


def test_ttc_parallel_same_speed_is_inf():
    assert ttc1([10.0, 3.5], [0.0, 0.0]) == math.inf


def test_ttc_vectorised_and_order_preserving():
    p = np.array([[20.0, 0.0], [20.0, 0.0], [1.0, 0.0], [10.0, 3.5], [20.0, 1.5]])
    v = np.array([[-10.0, 0.0], [5.0, 0.0], [5.0, 0.0], [0.0, 0.0], [-10.0, 0.0]])
    np.testing.assert_allclose(time_to_collision(p, v, 2.5), [1.75, np.inf, 0.0, np.inf, 1.8])


def test_ttc_empty():
    assert time_to_collision(np.zeros((0, 2)), np.zeros((0, 2)), 2.5).shape == (0,)


@settings(max_examples=100, deadline=None)
@given(p=st.tuples(st.floats(-50, 50), st.floats(-50, 50)), v=st.tuples(st.floats(-20, 20), st.floats(-20, 20)),
       r=st.floats(0.5, 5.0))
def test_ttc_is_first_contact(p, v, r):
    t = ttc1(p, v, r)
    p, v = np.array(p), np.array(v)
    assert t >= 0.0
    if math.isfinite(t):
        # At t the discs touch (or already overlap at t = 0) ...
        d = np.linalg.norm(p + v * t)
        assert d <= r + 1e-6 * max(1.0, np.linalg.norm(p))
        # ... and strictly before t they did not.
        if t > 1e-6:
            assert np.linalg.norm(p + v * t * 0.99) > r - 1e-9
    else:
        ts = np.linspace(0.0, 100.0, 2001)
        assert np.all(np.linalg.norm(p[None] + v[None] * ts[:, None], axis=1) > r - 1e-6)


# -------------------------------------------------------------------------------------------------- labels
def test_relevance_distance_threshold_is_strict():
    agents = np.array([[19.9, 0.0], [20.0, 0.0], [0.0, -5.0], [14.0, 14.0]])  # last: 19.8 m
    dist, _ = relevance_labels(np.zeros(2), np.zeros(2), agents, np.zeros((4, 2)), CFG)
    assert dist.tolist() == [True, False, True, True]
    assert dist.dtype == bool


def test_relevance_ttc_threshold():
    ego_xy, ego_v = np.array([100.0, 50.0]), np.array([7.0, 0.0])
    agents = ego_xy + np.array([[30.0, 0.0], [30.0, 0.0], [30.0, 0.0], [-40.0, 0.0]])
    # Relative closing speeds 7, 6 and 0 m/s: TTC (30 - 2.5)/7 = 3.93 s < 4 s, 27.5/6 = 4.58 s, inf;
    # the last one comes from behind at 11 m/s relative: (40 - 2.5)/11 = 3.4 s.
    agent_v = np.array([[0.0, 0.0], [1.0, 0.0], [7.0, 0.0], [18.0, 0.0]])
    dist, ttc = relevance_labels(ego_xy, ego_v, agents, agent_v, CFG)
    assert ttc.tolist() == [True, False, False, True]
    assert dist.tolist() == [False, False, False, False]


def test_relevance_uses_config_thresholds():
    cfg = RelevanceConfig(distance_threshold=40.0, ttc_threshold=5.0, ttc_radius=2.5)
    agents = np.array([[30.0, 0.0]])
    dist, ttc = relevance_labels(np.zeros(2), np.zeros(2), agents, np.array([[-6.0, 0.0]]), cfg)
    assert dist.tolist() == [True] and ttc.tolist() == [True]


def test_relevance_empty():
    dist, ttc = relevance_labels(np.zeros(2), np.zeros(2), np.zeros((0, 2)), np.zeros((0, 2)), CFG)
    assert dist.shape == ttc.shape == (0,)
    assert dist.dtype == ttc.dtype == bool


@pytest.mark.parametrize("kw", [dict(grid_size=0), dict(max_agents=0), dict(distance_threshold=0.0),
                                dict(ttc_threshold=float("nan")), dict(grid_extent=-1.0), dict(ttc_radius=float("inf"))])
def test_relevance_config_validation(kw):
    with pytest.raises(ValueError, match=next(iter(kw))):
        RelevanceConfig(**kw)


# ----------------------------------------------------------------------------------------------- ego frame
def test_ego_frame_yaw_pi_over_2():
    ego = np.array([3.0, -7.0])
    e = to_ego_frame(np.array([[3.0, 3.0]]), ego, math.pi / 2)  # 10 m along the ego's heading (+y)
    np.testing.assert_allclose(e, [[10.0, 0.0]], atol=1e-12)


def test_ego_frame_right_is_positive_y():
    ego = np.array([3.0, -7.0])
    # Heading +y: in the y-right frame the ego's right is -x.
    e = to_ego_frame(np.array([[0.0, -7.0], [6.0, -7.0]]), ego, math.pi / 2)
    np.testing.assert_allclose(e, [[0.0, 3.0], [0.0, -3.0]], atol=1e-12)
    # Heading +x: right is +y.
    e = to_ego_frame(np.array([[8.0, 2.0]]), np.zeros(2), 0.0)
    np.testing.assert_allclose(e, [[8.0, 2.0]])


def test_ego_frame_diagonal_and_shape():
    e = to_ego_frame(np.array([[1.0, 1.0], [-1.0, 1.0]]), np.zeros(2), math.pi / 4)
    np.testing.assert_allclose(e, [[math.sqrt(2), 0.0], [0.0, math.sqrt(2)]], atol=1e-12)
    assert to_ego_frame(np.zeros((0, 2)), np.zeros(2), 0.3).shape == (0, 2)


@settings(max_examples=100, deadline=None)
@given(x=st.floats(-100, 100), y=st.floats(-100, 100), ex=st.floats(-100, 100), ey=st.floats(-100, 100),
       yaw=st.floats(-10, 10))
def test_ego_frame_is_a_rigid_inverse(x, y, ex, ey, yaw):
    e = to_ego_frame(np.array([[x, y]]), np.array([ex, ey]), yaw)[0]
    # Back to the world: ego + e_x * forward + e_y * right, right = (-sin, cos) in the y-right frame.
    fwd = np.array([math.cos(yaw), math.sin(yaw)])
    right = np.array([-math.sin(yaw), math.cos(yaw)])
    np.testing.assert_allclose(np.array([ex, ey]) + e[0] * fwd + e[1] * right, [x, y], atol=1e-9)
    assert np.hypot(*e) == pytest.approx(np.hypot(x - ex, y - ey), abs=1e-9)


# ---------------------------------------------------------------------------------------------- rasterize
def raster(labels, xy, yaw=None, size=None, ego_xy=(0.0, 0.0), ego_yaw=0.0, cfg=CFG):
    xy = np.asarray(xy, float).reshape(-1, 2)
    k = len(xy)
    yaw = np.zeros(k) if yaw is None else np.asarray(yaw, float)
    size = np.tile([[4.6, 1.9]], (k, 1)) if size is None else np.asarray(size, float).reshape(-1, 2)
    return rasterize(np.asarray(labels, bool), xy, yaw, size, np.asarray(ego_xy, float), ego_yaw, cfg)


def cells(grid) -> set[tuple[int, int]]:
    return {(int(r), int(c)) for r, c in zip(*np.nonzero(grid))}


def test_raster_agent_ahead_upper_rows_centre_columns():
    g = raster([True], [[20.0, 0.0]])
    assert g.shape == (8, 8) and g.dtype == np.float32
    # x in [17.7, 22.3] -> row floor((32 - x) / 8) = 1; y in [-0.95, 0.95] -> columns 3 and 4.
    assert cells(g) == {(1, 3), (1, 4)}
    assert set(np.unique(g)) == {0.0, 1.0}


def test_raster_agent_behind_lower_rows():
    assert cells(raster([True], [[-20.0, 0.0]])) == {(6, 3), (6, 4)}


def test_raster_agent_to_the_right_is_in_the_right_half():
    g = raster([True], [[0.0, 10.0]])
    # x in [-2.3, 2.3] -> rows 3 and 4; y in [9.05, 10.95] -> column floor(42/8) = 5.
    assert cells(g) == {(3, 5), (4, 5)}
    g = raster([True], [[0.0, -10.0]])
    assert cells(g) == {(3, 2), (4, 2)}


def test_raster_follows_ego_pose():
    # Ego at (50, 50) heading +y (yaw pi/2): an agent 20 m further along +y is 20 m ahead; one at smaller x is
    # to the ego's right.
    g = raster([True, True], [[50.0, 70.0], [40.0, 50.0]], yaw=[math.pi / 2, math.pi / 2], ego_xy=(50.0, 50.0),
               ego_yaw=math.pi / 2)
    assert cells(g) == {(1, 3), (1, 4), (3, 5), (4, 5)}


def test_raster_rotated_footprint_spans_cells():
    # A long agent across the road just ahead, rotated 90 deg: length 10 along y, centred at x = 4.
    g = raster([True], [[4.0, 0.0]], yaw=[math.pi / 2], size=[[10.0, 2.0]])
    # Samples at x in {3, 4, 5} -> row 3; y in {-5, 0, 5} -> columns 3, 4, 4.
    assert cells(g) == {(3, 3), (3, 4)}
    g = raster([True], [[4.0, 0.0]], yaw=[math.pi / 2], size=[[20.0, 2.0]])
    # y in {-10, 0, 10} at the sampled points: columns 2, 4 and 5. Only the centre, corners and edge midpoints
    # are sampled, so column 3 (y in [-8, 0)) holds no sample and stays empty.
    assert cells(g) == {(3, 2), (3, 4), (3, 5)}


def test_raster_only_labelled_agents():
    assert not raster([False, False], [[20.0, 0.0], [0.0, 10.0]]).any()
    assert cells(raster([False, True], [[20.0, 0.0], [0.0, 10.0]])) == {(3, 5), (4, 5)}
    assert not raster(np.zeros(0, bool), np.zeros((0, 2))).any()


def test_raster_ignores_agents_outside_the_extent():
    assert not raster([True, True, True], [[40.0, 0.0], [0.0, -45.0], [-36.0, 0.0]]).any()
    # Partly inside: only the in-extent footprint points are drawn (x in [30.2, 34.8] -> row 0 only).
    assert cells(raster([True], [[32.5, 0.0]])) == {(0, 3), (0, 4)}


def test_raster_other_grid_size():
    cfg = RelevanceConfig(grid_size=4, grid_extent=16.0)  # 8 m cells
    g = raster([True], [[10.0, 10.0]], size=[[1.0, 1.0]], cfg=cfg)
    # x in [9.5, 10.5] -> row floor((16 - x) / 8) = 0; y in [9.5, 10.5] -> column 3.
    assert g.shape == (4, 4) and cells(g) == {(0, 3)}


def test_raster_row_boundaries_follow_the_documented_half_open_cells():
    point = [[0.0, 0.0]]  # zero-size footprint: every sample is the centre
    # Column boundaries are as documented: y = 0 is the first point of column 4 ([0, 8)).
    assert cells(raster([True], [[20.0, 0.0]], size=point)) == {(1, 4)}
    # Row 0 covers x in [24, 32): x = 24 belongs to row 0, x = 32 to no row.
    assert cells(raster([True], [[24.0, 0.5]], size=point)) == {(0, 4)}
    assert not raster([True], [[32.0, 0.5]], size=point).any()
