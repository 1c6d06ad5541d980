"""Road layouts on highway-env's `RoadNetwork`: straight multi-lane roads, two-way roads, on-ramps, exits and
four-way junctions, plus the flat geometry (road surface, markings, stop lines, crosswalks) the cameras draw.

Frame: highway-env's (x forward, y right, z up); traffic drives on the right. Lane width 4 m.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType, SineLane, StraightLane
from highway_env.road.road import LaneIndex, RoadNetwork

from .scene import Semantic, StaticScene

LANE_WIDTH = 4.0
N, S, C = LineType.NONE, LineType.STRIPED, LineType.CONTINUOUS_LINE

ROAD_RGB = (0.33, 0.33, 0.35)
WHITE_RGB = (0.92, 0.92, 0.92)
YELLOW_RGB = (0.95, 0.80, 0.15)


@dataclass
class Junction:
    """A four-way junction: centre, half-size of its box, and its arms' lane indices."""

    center: np.ndarray
    half_size: float
    incoming: dict[int, LaneIndex]  # arm -> lane entering the junction
    outgoing: dict[int, LaneIndex]  # arm -> lane leaving the junction
    arm_dirs: dict[int, np.ndarray]  # arm -> unit vector pointing from the centre out along the arm

    def connector(self, arm_in: int, arm_out: int) -> LaneIndex:
        return (f"ir{arm_in}", f"il{arm_out}", 0)

    def turn(self, arm_in: int, arm_out: int) -> str:
        """'straight', 'left' or 'right' for a movement (right-hand traffic, y-right frame)."""
        d_in = -self.arm_dirs[arm_in]
        d_out = self.arm_dirs[arm_out]
        cross = d_in[0] * d_out[1] - d_in[1] * d_out[0]
        if abs(cross) < 0.5:
            return "straight"
        return "right" if cross > 0 else "left"

    def contains(self, xy: np.ndarray, margin: float = 0.0) -> bool:
        d = np.abs(np.asarray(xy) - self.center)
        return bool(d[0] <= self.half_size + margin and d[1] <= self.half_size + margin)


@dataclass
class RoadLayout:
    network: RoadNetwork
    speed_limit: float
    junctions: list[Junction] = field(default_factory=list)
    yellow_lines: list[tuple[LaneIndex, int]] = field(default_factory=list)  # (lane, side) drawn yellow
    extra_surface: list[np.ndarray] = field(default_factory=list)  # (4, 2) quads of paved area (shoulders)
    stop_lines: list[tuple[LaneIndex, float]] = field(default_factory=list)
    crosswalks: list[tuple[np.ndarray, np.ndarray, float]] = field(default_factory=list)  # (start, end, width)

    def lane(self, index: LaneIndex) -> AbstractLane:
        return self.network.get_lane(index)


# ----------------------------------------------------------------------------------------------------- builders
def straight_road(n_lanes: int, length: float, speed_limit: float, segments: int = 1) -> RoadLayout:
    """One-way road of `n_lanes` lanes along +x, lane 0 leftmost (y = 0), split into `segments` edges
    named "s0" -> "s1" -> ... so routes and lane changes can be planned per segment."""
    net = RoadNetwork()
    seg_len = length / segments
    for k in range(segments):
        for i in range(n_lanes):
            lt = (C if i == 0 else S, C if i == n_lanes - 1 else N)
            net.add_lane(
                f"s{k}",
                f"s{k + 1}",
                StraightLane([k * seg_len, i * LANE_WIDTH], [(k + 1) * seg_len, i * LANE_WIDTH],
                             line_types=lt, speed_limit=speed_limit),
            )
    return RoadLayout(net, speed_limit)


def two_way_road(length: float, speed_limit: float, shoulder: float = 1.5) -> RoadLayout:
    """A two-lane two-way road along x: the forward lane ("f0"->"f1", +x) at y = 0 and the opposite lane
    ("b1"->"b0", -x) at y = -4, separated by a dashed yellow centre line; a paved shoulder on the right."""
    net = RoadNetwork()
    net.add_lane("f0", "f1", StraightLane([0, 0], [length, 0], line_types=(S, C), speed_limit=speed_limit))
    net.add_lane("b1", "b0", StraightLane([length, -LANE_WIDTH], [0, -LANE_WIDTH], line_types=(N, C),
                                          speed_limit=speed_limit))
    y0 = LANE_WIDTH / 2
    shoulder_quad = np.array([[0, y0], [length, y0], [length, y0 + shoulder], [0, y0 + shoulder]], float)
    return RoadLayout(net, speed_limit, yellow_lines=[(("f0", "f1", 0), 0)], extra_surface=[shoulder_quad])


def merge_road(speed_limit: float, length: float = 320.0) -> RoadLayout:
    """A two-lane highway ("a"->"b"->"c"->"d") with an on-ramp on the right that becomes an acceleration lane
    ("b"->"c", lane 2) ending at "c". Ramp: "j"->"k" straight, "k"->"b" sine-shaped convergence."""
    net = RoadNetwork()
    xa, xb, xc = 0.0, 110.0, 190.0
    for i in range(2):
        y = i * LANE_WIDTH
        net.add_lane("a", "b", StraightLane([xa, y], [xb, y], line_types=(C if i == 0 else S, C if i == 1 else N),
                                            speed_limit=speed_limit))
        net.add_lane("b", "c", StraightLane([xb, y], [xc, y], line_types=(C if i == 0 else S, N),
                                            speed_limit=speed_limit))
        net.add_lane("c", "d", StraightLane([xc, y], [length, y], line_types=(C if i == 0 else S, C if i == 1 else N),
                                            speed_limit=speed_limit))
    y_ramp_end = 2 * LANE_WIDTH
    amplitude = 3.25
    net.add_lane("j", "k", StraightLane([xa + 20, y_ramp_end + 2 * amplitude], [xb - 50, y_ramp_end + 2 * amplitude],
                                        line_types=(C, C), speed_limit=speed_limit * 0.8))
    net.add_lane("k", "b", SineLane([xb - 50, y_ramp_end + amplitude], [xb, y_ramp_end + amplitude], amplitude,
                                    2 * np.pi / (2 * 50), np.pi / 2, line_types=(C, C), speed_limit=speed_limit * 0.8))
    net.add_lane("b", "c", StraightLane([xb, y_ramp_end], [xc, y_ramp_end], line_types=(S, C),
                                        speed_limit=speed_limit))
    return RoadLayout(net, speed_limit)


def exit_road(speed_limit: float, length: float = 320.0) -> RoadLayout:
    """A three-lane highway with an exit lane opening on the right ("b"->"c", lane 3) that leaves along a
    right-curving arc ("c"->"x") and a straight ramp ("x"->"y")."""
    net = RoadNetwork()
    xb, xc = 100.0, 180.0
    for i in range(3):
        y = i * LANE_WIDTH
        lt = (C if i == 0 else S, C if i == 2 else N)
        net.add_lane("a", "b", StraightLane([0, y], [xb, y], line_types=lt, speed_limit=speed_limit))
        net.add_lane("b", "c", StraightLane([xb, y], [xc, y], line_types=(lt[0], N), speed_limit=speed_limit))
        net.add_lane("c", "d", StraightLane([xc, y], [length, y], line_types=lt, speed_limit=speed_limit))
    y3 = 3 * LANE_WIDTH
    net.add_lane("b", "c", StraightLane([xb, y3], [xc, y3], line_types=(S, C), speed_limit=speed_limit))
    radius = 60.0
    center = np.array([xc, y3 + radius])
    # Heading 0 at the start, turning right (towards +y): phase -pi/2 going to -pi/2 + 0.6 rad.
    arc = CircularLane(center, radius, -np.pi / 2, -np.pi / 2 + 0.6, clockwise=True, line_types=(C, C),
                       speed_limit=speed_limit * 0.7)
    net.add_lane("c", "x", arc)
    end = arc.position(arc.length, 0)
    heading = arc.heading_at(arc.length)
    far = end + 80.0 * np.array([np.cos(heading), np.sin(heading)])
    net.add_lane("x", "y", StraightLane(end, far, line_types=(C, C), speed_limit=speed_limit * 0.7))
    return RoadLayout(net, speed_limit)


def four_way_junction(speed_limit: float, arm_length: float = 110.0, half_size: float = 10.0,
                      center: tuple[float, float] = (0.0, 0.0)) -> RoadLayout:
    """A four-way junction of two-way single-lane roads. Arm k points from the centre along angle k*90 deg
    (arm 0: +x, arm 1: +y, arm 2: -x, arm 3: -y). Lanes: "o{k}"->"ir{k}" entering, "ir{k}"->"il{m}" connectors
    (straight lines and quarter circles), "il{m}"->"o{m}" leaving. Yellow centre lines on every arm."""
    net = RoadNetwork()
    c = np.asarray(center, float)
    off = LANE_WIDTH / 2
    dirs = {k: np.array([np.cos(k * np.pi / 2), np.sin(k * np.pi / 2)]) for k in range(4)}
    incoming: dict[int, LaneIndex] = {}
    outgoing: dict[int, LaneIndex] = {}
    yellow: list[tuple[LaneIndex, int]] = []
    for k, u in dirs.items():
        right_in = _right_of(-u)
        a = c + u * arm_length + right_in * off
        b = c + u * half_size + right_in * off
        net.add_lane(f"o{k}", f"ir{k}", StraightLane(a, b, line_types=(N, C), speed_limit=speed_limit))
        incoming[k] = (f"o{k}", f"ir{k}", 0)
        right_out = _right_of(u)
        a2 = c + u * half_size + right_out * off
        b2 = c + u * arm_length + right_out * off
        net.add_lane(f"il{k}", f"o{k}", StraightLane(a2, b2, line_types=(S, C), speed_limit=speed_limit))
        outgoing[k] = (f"il{k}", f"o{k}", 0)
        yellow.append((outgoing[k], 0))
    for i in range(4):
        lin = net.get_lane(incoming[i])
        p0 = lin.position(lin.length, 0)
        h0 = lin.heading_at(lin.length)
        for j in range(4):
            if j == i:
                continue
            lout = net.get_lane(outgoing[j])
            p1 = lout.position(0, 0)
            h1 = lout.heading_at(0)
            if abs(np.sin(h1 - h0)) < 0.5:
                lane: AbstractLane = StraightLane(p0, p1, line_types=(N, N), speed_limit=speed_limit)
            else:
                lane = _quarter_arc(p0, h0, p1, h1, speed_limit * 0.6)
            net.add_lane(f"ir{i}", f"il{j}", lane)
    junction = Junction(c, half_size, incoming, outgoing, dirs)
    return RoadLayout(net, speed_limit, junctions=[junction], yellow_lines=yellow)


def _right_of(u: np.ndarray) -> np.ndarray:
    """Unit vector to the right of direction u in the y-right frame (rotate by +90 degrees)."""
    return np.array([-u[1], u[0]])


def _quarter_arc(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float, speed_limit: float) -> CircularLane:
    d0 = np.array([np.cos(h0), np.sin(h0)])
    turn_right = (d0[0] * np.sin(h1) - d0[1] * np.cos(h1)) > 0
    normal = _right_of(d0) if turn_right else -_right_of(d0)
    radius = float(abs(np.dot(p1 - p0, normal)))
    centre = p0 + normal * radius
    phase0 = float(np.arctan2(*(p0 - centre)[::-1]))
    direction = 1.0 if turn_right else -1.0
    return CircularLane(centre, radius, phase0, phase0 + direction * np.pi / 2, clockwise=bool(turn_right),
                        line_types=(N, N), speed_limit=speed_limit)


# ----------------------------------------------------------------------------------------------------- geometry
def _strip(lane: AbstractLane, lat0: float, lat1: float, s0: float, s1: float, step: float) -> np.ndarray:
    """Triangles (M, 3, 2) covering the band [lat0, lat1] x [s0, s1] of a lane."""
    n = max(1, int(np.ceil((s1 - s0) / step)))
    ss = np.linspace(s0, s1, n + 1)
    left = np.array([lane.position(s, lat0) for s in ss])
    right = np.array([lane.position(s, lat1) for s in ss])
    tris = []
    for k in range(n):
        a, b, c_, d = left[k], left[k + 1], right[k + 1], right[k]
        tris.append([a, b, c_])
        tris.append([a, c_, d])
    return np.asarray(tris, float)


def _to_scene(tris2d: list[np.ndarray], rgb: tuple[float, float, float], sem: Semantic, z: float) -> StaticScene:
    tris2d = [t for t in tris2d if len(t)]
    if not tris2d:
        return StaticScene.empty()
    t = np.concatenate(tris2d)
    tris = np.concatenate([t, np.full(t.shape[:2] + (1,), z)], axis=-1).astype(np.float32)
    m = tris.shape[0]
    return StaticScene(tris, np.tile(np.asarray(rgb, np.float32), (m, 1)), np.full((m,), int(sem), np.uint8))


def _quad_tris(q: np.ndarray) -> np.ndarray:
    return np.array([[q[0], q[1], q[2]], [q[0], q[2], q[3]]], float)


def build_static_scene(layout: RoadLayout) -> StaticScene:
    """Road surface, lane markings (dashed/continuous, white or yellow), stop lines and crosswalks."""
    road, white, yellow = [], [], []
    yellow_set = set(layout.yellow_lines)
    mark_w = 0.15
    for _from, to_dict in layout.network.graph.items():
        for _to, lanes in to_dict.items():
            for idx, lane in enumerate(lanes):
                step = 4.0 if isinstance(lane, StraightLane) and not isinstance(lane, SineLane) else 2.0
                if isinstance(lane, StraightLane) and not isinstance(lane, SineLane):
                    step = lane.length
                w = lane.width_at(0)
                road.append(_strip(lane, -w / 2, w / 2, 0, lane.length, step))
                for side, lt in enumerate(lane.line_types or (N, N)):
                    if lt == N:
                        continue
                    lat = (-w / 2 if side == 0 else w / 2)
                    target = yellow if (( _from, _to, idx), side) in yellow_set else white
                    if lt == S:
                        dash, period = 3.0, 9.0
                        s = 0.0
                        while s < lane.length:
                            target.append(_strip(lane, lat - mark_w / 2, lat + mark_w / 2, s,
                                                 min(s + dash, lane.length), dash))
                            s += period
                    else:
                        target.append(_strip(lane, lat - mark_w / 2, lat + mark_w / 2, 0, lane.length, step))
    for q in layout.extra_surface:
        road.append(_quad_tris(q))
    for j in layout.junctions:
        h = j.half_size + 0.5
        q = j.center + np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
        road.append(_quad_tris(q))
    for lane_index, s in layout.stop_lines:
        lane = layout.lane(lane_index)
        w = lane.width_at(s)
        white.append(_strip(lane, -w / 2, w / 2, s - 0.4, s, 0.4))
    for start, end, width in layout.crosswalks:
        d = end - start
        length = float(np.linalg.norm(d))
        u = d / length
        r = _right_of(u)
        k = 0.0
        while k < length:
            a = start + u * k
            b = start + u * min(k + 0.5, length)
            q = np.array([a - r * width / 2, b - r * width / 2, b + r * width / 2, a + r * width / 2])
            white.append(_quad_tris(q))
            k += 1.0
    return StaticScene.concat([
        _to_scene(road, ROAD_RGB, Semantic.ROAD, 0.01),
        _to_scene(white, WHITE_RGB, Semantic.LANE_MARKING, 0.02),
        _to_scene(yellow, YELLOW_RGB, Semantic.LANE_MARKING, 0.02),
    ])
