"""Routes: a dense waypoint polyline with cumulative-distance percentages (as Bench2Drive's route), sparse
checkpoints for the paper's waypoint reward, high-level commands, and progress tracking.

A route is built from lane segments `(lane_index, s_start, s_end)`. Consecutive segments that do not touch are
joined by a smooth lane change over `blend` metres, labelled CHANGELANELEFT/RIGHT; segments on junction
connectors are labelled LEFT/RIGHT/STRAIGHT.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from highway_env.road.road import LaneIndex, RoadNetwork


class Command(IntEnum):
    """CARLA / Bench2Drive road options (the values their agents receive)."""

    LEFT = 1
    RIGHT = 2
    STRAIGHT = 3
    LANEFOLLOW = 4
    CHANGELANELEFT = 5
    CHANGELANERIGHT = 6


NUM_COMMANDS = 6


@dataclass(frozen=True)
class RouteSegment:
    lane_index: LaneIndex
    s_start: float
    s_end: float
    command: Command = Command.LANEFOLLOW


@dataclass
class Route:
    points: np.ndarray  # (P, 2) dense waypoints, `spacing` metres apart
    headings: np.ndarray  # (P,)
    cumdist: np.ndarray  # (P,) metres from the start
    commands: np.ndarray  # (P,) Command of each waypoint
    lanes: list[LaneIndex]  # route lanes (for the outside-route-lanes check)
    checkpoint_spacing: float

    @property
    def length(self) -> float:
        return float(self.cumdist[-1])

    @property
    def percentages(self) -> np.ndarray:
        return 100.0 * self.cumdist / max(self.length, 1e-6)

    @property
    def num_checkpoints(self) -> int:
        return int(self.length // self.checkpoint_spacing)

    def forward(self, k: int | np.ndarray) -> np.ndarray:
        h = self.headings[k]
        return np.stack([np.cos(h), np.sin(h)], axis=-1)

    def index_at(self, distance: float) -> int:
        return int(np.clip(np.searchsorted(self.cumdist, distance), 0, len(self.cumdist) - 1))


def build_route(network: RoadNetwork, segments: list[RouteSegment], spacing: float = 1.0, blend: float = 24.0,
                checkpoint_spacing: float = 5.0) -> Route:
    """Dense route through `segments`. Where a segment does not start where the previous one ended, the route
    changes lane: over `blend` metres centred on the joint, it moves from the old lane's centre line to the new
    one's with a smoothstep weight applied at equal distance along both lanes (an S-curve)."""
    if not segments:
        raise ValueError("a route needs at least one segment")
    lanes = [network.get_lane(seg.lane_index) for seg in segments]
    half = blend / 2
    # A joint is a lane change when the next segment does not start where this one ends.
    change = [False] + [
        float(np.linalg.norm(lanes[k].position(segments[k].s_start, 0) - lanes[k - 1].position(segments[k - 1].s_end, 0)))
        > 1.5 * spacing for k in range(1, len(segments))
    ]
    pts: list[np.ndarray] = []
    cmds: list[np.ndarray] = []

    def add(p: np.ndarray, cmd: int) -> None:
        if pts and len(p) and np.linalg.norm(p[0] - pts[-1][-1]) < 1e-6:
            p = p[1:]
        pts.append(p)
        cmds.append(np.full(len(p), int(cmd), np.int64))

    for k, seg in enumerate(segments):
        lane = lanes[k]
        s0 = seg.s_start + (half if change[k] else 0.0)
        s1 = seg.s_end - (half if k + 1 < len(segments) and change[k + 1] else 0.0)
        if s1 > s0:
            n = max(2, int(np.ceil((s1 - s0) / spacing)) + 1)
            add(np.array([lane.position(s, 0.0) for s in np.linspace(s0, s1, n)]), seg.command)
        if k + 1 < len(segments) and change[k + 1]:
            nxt, nseg = lanes[k + 1], segments[k + 1]
            u = np.linspace(0.0, blend, max(3, int(np.ceil(blend / spacing)) + 1))
            w = (u / blend) ** 2 * (3 - 2 * (u / blend))  # smoothstep
            a = np.array([lane.position(seg.s_end - half + x, 0.0) for x in u])
            b = np.array([nxt.position(nseg.s_start - half + x, 0.0) for x in u])
            p = (1 - w)[:, None] * a + w[:, None] * b
            d = a[-1] - a[0]
            off = b[len(b) // 2] - a[len(a) // 2]
            cmd = Command.CHANGELANERIGHT if d[0] * off[1] - d[1] * off[0] > 0 else Command.CHANGELANELEFT
            add(p, cmd)
            # The change-lane command is announced 10 m before the manoeuvre starts.
            lead = int(round(10.0 / spacing))
            prev = cmds[-2] if len(cmds) >= 2 else None
            if prev is not None and len(prev):
                prev[-lead:] = int(cmd)
    raw = np.concatenate(pts)
    commands = np.concatenate(cmds)
    points = _resample(raw, spacing)
    commands = _resample_labels(raw, commands, points)  # labels follow the resampled points
    d = np.diff(points, axis=0)
    headings = np.arctan2(d[:, 1], d[:, 0])
    headings = np.concatenate([headings, headings[-1:]])
    cumdist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(d, axis=1))])
    route_lanes = []
    for seg in segments:
        if seg.lane_index not in route_lanes:
            route_lanes.append(seg.lane_index)
    return Route(points, headings, cumdist, commands, route_lanes, checkpoint_spacing)


def _resample(points: np.ndarray, spacing: float) -> np.ndarray:
    d = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], d > 1e-6])
    points = points[keep]
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    n = max(2, int(np.floor(cum[-1] / spacing)) + 1)
    s = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(s, cum, points[:, 0]), np.interp(s, cum, points[:, 1])], axis=1)


def _resample_labels(src_pts: np.ndarray, labels: np.ndarray, dst_pts: np.ndarray) -> np.ndarray:
    out = np.empty(len(dst_pts), np.int64)
    j = 0
    for i, p in enumerate(dst_pts):
        # Walk forward monotonically through the source points (routes never go back).
        while j + 1 < len(src_pts) and np.sum((src_pts[j + 1] - p) ** 2) <= np.sum((src_pts[j] - p) ** 2):
            j += 1
        out[i] = labels[j]
    return out


class RouteTracker:
    """Bench2Drive-style progress: waypoint k is passed when (ego - wp_k) . forward_k > 0, checking the next
    `window` waypoints each tick; route completion = percentage of the last passed waypoint, set to 100 when it
    exceeds 99 % and the ego is within 10 m of the last waypoint."""

    def __init__(self, route: Route, window: int = 5):
        self.route = route
        self.window = window
        self.next_index = 0
        self.checkpoints_passed = 0
        self.completion = 0.0
        self.done = False

    def update(self, ego_xy: np.ndarray) -> int:
        """Advance progress; return how many checkpoints were newly passed."""
        r = self.route
        passed = self.next_index
        while True:
            moved = False
            hi = min(self.next_index + self.window, len(r.points))
            for k in range(self.next_index, hi):
                if float(np.dot(ego_xy - r.points[k], r.forward(k))) > 0.0:
                    passed = k + 1
                    moved = True
            if not moved or passed == self.next_index:
                break
            self.next_index = passed
            if self.next_index >= len(r.points):
                break
        self.next_index = passed
        last = min(self.next_index, len(r.points)) - 1
        if last >= 0:
            self.completion = float(r.percentages[last])
        if self.completion > 99.0 and np.linalg.norm(ego_xy - r.points[-1]) < 10.0:
            self.completion = 100.0
            self.done = True
        dist = r.cumdist[last] if last >= 0 else 0.0
        cps = int(dist // r.checkpoint_spacing)
        new = max(cps - self.checkpoints_passed, 0)
        self.checkpoints_passed = max(cps, self.checkpoints_passed)
        return new

    def distance_to_route(self, ego_xy: np.ndarray, back: int = 10, ahead: int = 60) -> float:
        r = self.route
        lo, hi = max(self.next_index - back, 0), min(self.next_index + ahead, len(r.points))
        return float(np.min(np.linalg.norm(r.points[lo:hi] - ego_xy, axis=1)))

    def lookahead(self, distance: float) -> int:
        k = min(self.next_index, len(self.route.points) - 1)
        return self.route.index_at(self.route.cumdist[k] + distance)
