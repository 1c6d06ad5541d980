"""Routes (dense waypoints, commands, lane-change blends) and Bench2Drive-style progress tracking."""

from __future__ import annotations

import numpy as np
import pytest

from crispdrive.sim.roads import four_way_junction, straight_road
from crispdrive.sim.route import Command, Route, RouteSegment, RouteTracker, build_route

LF, CL, CR = int(Command.LANEFOLLOW), int(Command.CHANGELANELEFT), int(Command.CHANGELANERIGHT)


@pytest.fixture(scope="module")
def road2():
    return straight_road(2, 200.0, 10.0)


@pytest.fixture(scope="module")
def junction():
    return four_way_junction(10.0)


def polyline_length(p: np.ndarray) -> float:
    return float(sum(np.hypot(*(b - a)) for a, b in zip(p[:-1], p[1:])))


def straight_route(layout, s0=0.0, s1=200.0, lane=0, **kw) -> Route:
    return build_route(layout.network, [RouteSegment(("s0", "s1", lane), s0, s1)], **kw)


def lane_change_route(layout, from_lane: int, to_lane: int, at: float = 80.0) -> Route:
    return build_route(layout.network, [RouteSegment(("s0", "s1", from_lane), 0.0, at),
                                        RouteSegment(("s0", "s1", to_lane), at, 200.0)])


# ------------------------------------------------------------------------------------------------- geometry
def test_single_lane_route(road2):
    r = straight_route(road2, lane=1)
    assert r.points.shape == (201, 2)
    np.testing.assert_allclose(r.points[:, 0], np.arange(201.0), atol=1e-9)
    np.testing.assert_allclose(r.points[:, 1], 4.0)  # lane 1 is at y = 4
    np.testing.assert_allclose(r.headings, 0.0, atol=1e-12)
    assert r.length == pytest.approx(200.0)
    assert r.num_checkpoints == 40
    assert r.percentages[0] == 0.0 and r.percentages[-1] == pytest.approx(100.0)
    assert r.percentages[50] == pytest.approx(25.0)
    assert set(r.commands.tolist()) == {LF}
    assert r.lanes == [("s0", "s1", 1)]
    np.testing.assert_allclose(r.forward(10), [1.0, 0.0], atol=1e-12)
    assert r.forward(np.array([0, 5])).shape == (2, 2)


def test_partial_lane_and_other_spacing(road2):
    r = straight_route(road2, 10.0, 70.0, spacing=2.0, checkpoint_spacing=7.0)
    assert len(r.points) == 31
    np.testing.assert_allclose(np.diff(r.points[:, 0]), 2.0, atol=1e-9)
    assert r.points[0] == pytest.approx([10.0, 0.0]) and r.points[-1] == pytest.approx([70.0, 0.0])
    assert r.length == pytest.approx(60.0)
    assert r.num_checkpoints == 8  # 60 // 7


def test_index_at(road2):
    r = straight_route(road2)
    assert r.index_at(-5.0) == 0
    assert r.index_at(0.0) == 0
    assert r.index_at(37.4) == 38  # first waypoint at or beyond 37.4 m
    assert r.index_at(1e6) == len(r.points) - 1


def test_empty_route_is_rejected(road2):
    with pytest.raises(ValueError):
        build_route(road2.network, [])


def spacing_ok(r: Route, spacing: float = 1.0, tol: float = 0.02) -> None:
    d = np.linalg.norm(np.diff(r.points, axis=0), axis=1)
    assert d.min() > spacing - tol and d.max() < spacing + tol, (d.min(), d.max())


def test_cumdist_is_polyline_length(road2, junction):
    j = junction.junctions[0]
    net = junction.network
    lin = net.get_lane(j.incoming[2])
    conn = net.get_lane(j.connector(2, 3))
    routes = [
        straight_route(road2),
        lane_change_route(road2, 0, 1),
        build_route(net, [RouteSegment(j.incoming[2], 40.0, lin.length),
                          RouteSegment(j.connector(2, 3), 0.0, conn.length, Command.LEFT),
                          RouteSegment(j.outgoing[3], 0.0, 30.0)]),
    ]
    for r in routes:
        spacing_ok(r)
        assert r.cumdist[0] == 0.0
        assert np.all(np.diff(r.cumdist) > 0)
        assert r.length == pytest.approx(polyline_length(r.points), rel=1e-9)
        np.testing.assert_allclose(r.cumdist[1:], np.cumsum(np.linalg.norm(np.diff(r.points, axis=0), axis=1)))
    # The junction route follows the lanes: its length is the sum of the lane pieces (chords cut the arc a little).
    assert routes[2].length == pytest.approx((lin.length - 40.0) + conn.length + 30.0, abs=0.05)
    # The lane change cuts diagonally across 4 m over the blend: a little longer than 200 m.
    assert 200.0 < routes[1].length < 201.0


def test_headings_follow_the_polyline(junction):
    j = junction.junctions[0]
    net = junction.network
    conn = net.get_lane(j.connector(2, 1))
    r = build_route(net, [RouteSegment(j.incoming[2], 50.0, net.get_lane(j.incoming[2]).length),
                          RouteSegment(j.connector(2, 1), 0.0, conn.length, Command.RIGHT),
                          RouteSegment(j.outgoing[1], 0.0, 30.0)])
    d = np.diff(r.points, axis=0)
    np.testing.assert_allclose(r.headings[:-1], np.arctan2(d[:, 1], d[:, 0]))
    assert r.headings[-1] == r.headings[-2]
    # Arm 2 enters heading +x; the right turn leaves along arm 1 (+y): heading +pi/2 in the y-right frame.
    assert r.headings[0] == pytest.approx(0.0, abs=1e-9)
    assert r.headings[-1] == pytest.approx(np.pi / 2, abs=1e-9)


# ---------------------------------------------------------------------------------------------- lane change
@pytest.mark.parametrize("from_lane, to_lane, cmd", [(0, 1, CR), (1, 0, CL)])
def test_lane_change_is_labelled_with_the_right_side(road2, from_lane, to_lane, cmd):
    r = lane_change_route(road2, from_lane, to_lane)
    x = r.points[:, 0]
    # Moving from lane 0 (y = 0) to lane 1 (y = 4) is moving right in the y-right frame, and vice versa.
    assert set(r.commands[(x > 60.0) & (x < 90.0)].tolist()) == {cmd}
    assert set(r.commands[(x < 50.0) | (x > 100.0)].tolist()) == {LF}
    assert set(r.commands.tolist()) == {LF, cmd}
    # One contiguous block of the lane-change command.
    k = np.flatnonzero(r.commands == cmd)
    assert np.all(np.diff(k) == 1)
    assert r.lanes == [("s0", "s1", from_lane), ("s0", "s1", to_lane)]


@pytest.mark.parametrize("from_lane, to_lane", [(0, 1), (1, 0)])
def test_lane_change_moves_laterally_and_continuously(road2, from_lane, to_lane):
    r = lane_change_route(road2, from_lane, to_lane)
    y0, y1 = 4.0 * from_lane, 4.0 * to_lane
    x, y = r.points[:, 0], r.points[:, 1]
    np.testing.assert_allclose(y[x < 67.0], y0, atol=1e-9)  # on the old lane until the blend starts ...
    np.testing.assert_allclose(y[x > 93.0], y1, atol=1e-9)  # ... and on the new lane once it ends
    assert np.all(np.diff(y) * np.sign(y1 - y0) >= -1e-9)  # monotone lateral motion, no step
    assert np.all(np.diff(x) > 0.9)  # always moving forward
    spacing_ok(r)
    # The transition is spread over the 24 m blend: never steeper than a quarter of the distance travelled.
    assert np.max(np.abs(r.headings)) < 0.3
    mid = np.argmin(np.abs(x - 80.0))
    assert y[mid] == pytest.approx(0.5 * (y0 + y1), abs=0.3)


def test_lane_change_is_smooth(road2):
    r = lane_change_route(road2, 0, 1)
    # A smoothstep lateral profile of 4 m over 24 m has max curvature 6 * 4 / 24**2 = 0.042 rad/m.
    dh = np.abs(np.diff(r.headings)) / np.linalg.norm(np.diff(r.points, axis=0), axis=1)
    assert dh.max() < 0.06
    # ... and a quarter of the way through the blend (x = 74) it has moved smoothstep(1/4) * 4 = 0.625 m, not 1 m.
    k = np.argmin(np.abs(r.points[:, 0] - 74.0))
    assert r.points[k, 1] == pytest.approx(0.625, abs=0.1)


def test_two_lane_changes_on_a_segmented_road():
    lay = straight_road(3, 300.0, 15.0, segments=3)
    segs = [RouteSegment(("s0", "s1", 0), 10.0, 45.0), RouteSegment(("s0", "s1", 1), 45.0, 100.0),
            RouteSegment(("s1", "s2", 1), 0.0, 20.0), RouteSegment(("s1", "s2", 2), 20.0, 100.0),
            RouteSegment(("s2", "s3", 2), 0.0, 90.0)]
    r = build_route(lay.network, segs)
    spacing_ok(r)
    x, y = r.points[:, 0], r.points[:, 1]
    assert r.points[0] == pytest.approx([10.0, 0.0]) and r.points[-1] == pytest.approx([290.0, 8.0], abs=1e-6)
    # Two right lane changes (lane 0 -> 1 around x = 45, lane 1 -> 2 around x = 120), lane follow elsewhere.
    assert set(r.commands[np.abs(x - 45.0) < 8.0].tolist()) == {CR}
    assert set(r.commands[np.abs(x - 120.0) < 8.0].tolist()) == {CR}
    assert set(r.commands[(x > 145.0)].tolist()) == {LF}
    assert set(r.commands[(x > 62.0) & (x < 95.0)].tolist()) == {LF}  # between the two blends (+10 m lead-in)
    np.testing.assert_allclose(y[(x > 60.0) & (x < 105.0)], 4.0, atol=1e-9)
    np.testing.assert_allclose(y[x > 135.0], 8.0, atol=1e-9)
    # The segment boundary at x = 100 on the same lane is no lane change.
    assert r.lanes == [s.lane_index for s in segs]


# ------------------------------------------------------------------------------------------------ junctions
@pytest.mark.parametrize("arm_in, arm_out, cmd", [(2, 3, Command.LEFT), (2, 1, Command.RIGHT), (2, 0, Command.STRAIGHT),
                                                  (0, 1, Command.LEFT), (1, 3, Command.STRAIGHT)])
def test_junction_connector_commands(junction, arm_in, arm_out, cmd):
    j = junction.junctions[0]
    assert j.turn(arm_in, arm_out) == cmd.name.lower()
    net = junction.network
    lin = net.get_lane(j.incoming[arm_in])
    conn = net.get_lane(j.connector(arm_in, arm_out))
    r = build_route(net, [RouteSegment(j.incoming[arm_in], 60.0, lin.length),
                          RouteSegment(j.connector(arm_in, arm_out), 0.0, conn.length, cmd),
                          RouteSegment(j.outgoing[arm_out], 0.0, 40.0)])
    spacing_ok(r)
    inside = np.array([j.contains(p, margin=-0.6) for p in r.points])
    far = np.array([not j.contains(p, margin=1.5) for p in r.points])
    assert inside.sum() >= 10
    assert set(r.commands[inside].tolist()) == {int(cmd)}
    assert set(r.commands[far].tolist()) == {LF}
    assert set(r.commands.tolist()) == {LF, int(cmd)}
    # No lane-change blend at the touching connector joins: the route stays on the lanes.
    for p in r.points:
        d = min(net.get_lane(li).distance(p) for li in (j.incoming[arm_in], j.connector(arm_in, arm_out),
                                                         j.outgoing[arm_out]))
        assert d < 0.05
    # Heading at the end is the outgoing arm's direction.
    u = j.arm_dirs[arm_out]
    assert r.headings[-1] == pytest.approx(np.arctan2(u[1], u[0]), abs=1e-6)


# ------------------------------------------------------------------------------------------------- tracker
@pytest.fixture
def tracker(road2) -> RouteTracker:
    return RouteTracker(straight_route(road2))  # waypoints at x = 0, 1, ..., 200 on y = 0


def test_tracker_starts_empty(tracker):
    assert tracker.next_index == 0 and tracker.checkpoints_passed == 0
    assert tracker.completion == 0.0 and not tracker.done


def test_waypoint_passed_only_strictly_beyond(tracker):
    assert tracker.update(np.array([-0.5, 0.0])) == 0
    assert tracker.next_index == 0
    tracker.update(np.array([3.0, 0.0]))  # exactly on waypoint 3: (ego - wp) . forward = 0 is not passed
    assert tracker.next_index == 3
    assert tracker.completion == pytest.approx(1.0)  # waypoint 2: 2 m of 200
    tracker.update(np.array([3.0 + 1e-6, 0.0]))
    assert tracker.next_index == 4


def test_passing_uses_the_forward_projection_only(tracker):
    # 12 m to the side but 2.5 m along the route: waypoints 0..2 passed.
    tracker.update(np.array([2.5, 12.0]))
    assert tracker.next_index == 3


def test_checkpoints_every_5m_never_twice(tracker):
    assert tracker.update(np.array([4.5, 0.0])) == 0  # last passed waypoint at 4 m
    assert tracker.update(np.array([5.5, 0.0])) == 1  # 5 m
    assert tracker.update(np.array([5.9, 0.0])) == 0
    assert tracker.update(np.array([12.5, 0.0])) == 1  # 12 m: checkpoint 2 (10 m)
    assert tracker.next_index == 13  # the search window slides forward within one update
    assert tracker.update(np.array([12.5, 0.0])) == 0
    assert tracker.update(np.array([50.5, 0.0])) == 8  # 50 m: checkpoints 3..10
    assert tracker.checkpoints_passed == 10
    # Going back never un-passes nor re-counts.
    assert tracker.update(np.array([20.0, 0.0])) == 0
    assert tracker.next_index == 51 and tracker.completion == pytest.approx(25.0)
    assert tracker.update(np.array([50.5, 0.0])) == 0
    assert tracker.update(np.array([55.5, 0.0])) == 1
    assert tracker.checkpoints_passed == 11


def test_checkpoint_total_over_a_drive(tracker):
    total = sum(tracker.update(np.array([x, 0.3])) for x in np.arange(0.0, 205.0, 0.7))
    assert total == 40 == tracker.route.num_checkpoints
    assert tracker.done and tracker.completion == 100.0


def test_completion_is_percentage_of_last_passed_waypoint(tracker):
    tracker.update(np.array([99.5, 0.0]))
    assert tracker.completion == pytest.approx(49.5)
    tracker.update(np.array([196.5, 0.0]))  # 98 %, 3.5 m from the end: not done
    assert tracker.completion == pytest.approx(98.0)
    assert not tracker.done


def test_completion_100_needs_99_percent(tracker):
    tracker.update(np.array([199.5, 0.0]))  # last passed waypoint at 199 m: 99.5 %
    assert tracker.done
    assert tracker.completion == 100.0


def test_completion_100_needs_10m_of_the_last_waypoint(tracker):
    tracker.update(np.array([199.5, 12.0]))  # 99.5 % but 12 m from (200, 0)
    assert not tracker.done
    assert tracker.completion == pytest.approx(99.5)
    tracker.update(np.array([199.5, 9.0]))  # now within 10 m
    assert tracker.done and tracker.completion == 100.0


def test_distance_to_route(tracker):
    tracker.update(np.array([50.5, 0.0]))
    # Nearest waypoint to (50.5, 3) is at x = 50 or 51: sqrt(0.25 + 9).
    assert tracker.distance_to_route(np.array([50.5, 3.0])) == pytest.approx(np.hypot(0.5, 3.0))
    assert tracker.distance_to_route(np.array([52.0, -7.0])) == pytest.approx(7.0)
    # Only waypoints near the progress are searched: 10 behind to 60 ahead of waypoint 51 (x in [41, 110]).
    assert tracker.distance_to_route(np.array([20.0, 0.0])) == pytest.approx(21.0)
    assert tracker.distance_to_route(np.array([150.0, 0.0])) == pytest.approx(40.0)


def test_lookahead(tracker):
    tracker.update(np.array([30.5, 0.0]))  # next waypoint 31
    k = tracker.lookahead(15.0)
    assert tracker.route.points[k][0] == pytest.approx(46.0, abs=1.0)
    assert tracker.route.cumdist[k] >= tracker.route.cumdist[31] + 15.0 - 1e-9
    assert tracker.lookahead(0.0) == 31
    assert tracker.lookahead(1e4) == len(tracker.route.points) - 1
    tracker.update(np.array([300.0, 0.0]))  # all passed: next_index is past the end, lookahead stays valid
    assert tracker.lookahead(5.0) == len(tracker.route.points) - 1


def test_tracker_on_a_turn(junction):
    j = junction.junctions[0]
    net = junction.network
    lin = net.get_lane(j.incoming[2])
    conn = net.get_lane(j.connector(2, 1))
    r = build_route(net, [RouteSegment(j.incoming[2], 60.0, lin.length),
                          RouteSegment(j.connector(2, 1), 0.0, conn.length, Command.RIGHT),
                          RouteSegment(j.outgoing[1], 0.0, 40.0)])
    t = RouteTracker(r)
    # Drive the route itself (slightly past each waypoint): every waypoint is passed in order.
    for k in range(len(r.points)):
        t.update(r.points[k] + 0.01 * r.forward(k))
        assert t.next_index == k + 1
    assert t.done and t.completion == 100.0
    assert t.checkpoints_passed == r.num_checkpoints
