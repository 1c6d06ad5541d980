"""The privileged expert: drives from ground truth (the `World`), never from pixels.

Lateral: pure pursuit on the route polyline shifted sideways by a planned offset (for overtaking, making way for
an emergency vehicle, or nudging away from an invading car). Longitudinal: IDM towards a cruise speed limited by
path curvature, behind the nearest actor in the driving corridor — now or predicted over the next 3 s at constant
velocity (cut-ins, pedestrians, red-light runners) — and before stop lines (red lights, stop signs, yield points).
For data collection it adds configurable action noise and recovery perturbations: short steering bursts, brake
bursts that slow the car, often to a standstill, so the data shows the expert pulling away again, and inattention
bursts — for a few seconds the executed action keeps the lane and the speed and ignores what is ahead — so the
data holds the collisions (and late recoveries) an expert never has; the label stays the attentive decision.

`ExpertConfig.style` makes it drive in a style s in [0, 1] (`driving_style`): slower, with longer gaps, gentler
acceleration and wider lateral margins towards 0; faster and closer towards 1; s = 0.5 (or None) is the expert
unchanged. Collected with styles, the demonstrations of the policy's expert-action term carry the style the policy
is asked to drive in (docs/design.md, "Style-conditioned demonstrations").

Why one module of this length: the lateral and the longitudinal planner read the same driving corridor and the same
planned offset every step, and the noise and inattention bursts act on both; split, each would reach into the
other's state.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from ..core.style import check_style
from .actors import ActorClass, Pedestrian, StaticObstacle, TrafficVehicle, idm_acceleration
from .rules import RED, YELLOW

PRED_TIMES = np.array([0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0])
# m: inattention bursts start only while the expert follows a road user this close, or approaches a static blocker
# of its lane this close (before it would pull out to pass it, at 35 m)
INATTENTIVE_RANGE, INATTENTIVE_BLOCK_RANGE = 20.0, 40.0


@dataclass
class ExpertConfig:
    noise_std: float = 0.0  # Gaussian noise on both action channels
    perturb_prob: float = 0.0  # chance per step of starting a steering perturbation burst
    perturb_steps: tuple[int, int] = (4, 9)
    perturb_steer: float = 0.35
    brake_prob: float = 0.0  # chance per step of starting a brake burst (the executed pedal held at -brake_level)
    brake_steps: tuple[int, int] = (6, 20)
    brake_level: float = 0.8
    # chance per step, while a road user is within INATTENTIVE_RANGE m ahead (a static blocker of the lane within
    # INATTENTIVE_BLOCK_RANGE), of starting an inattention burst: the executed action holds the current lateral
    # offset and speed (blind to the leader, stop lines, obstacles) for inattentive_steps; the label stays the
    # expert's decision
    inattentive_prob: float = 0.0
    inattentive_steps: tuple[int, int] = (15, 40)
    # chance per step, while a road user is within INATTENTIVE_RANGE m ahead, of starting a surge burst: the executed
    # pedal held at +surge_level for surge_steps, so the car closes on the road user ahead — the data's only examples
    # of throttle *towards* a lead (the expert accelerates when the road ahead is clear, and a world model learns that
    # correlation as "throttle opens the gap": benchmarks/action_response.py); the label stays the expert's decision
    surge_prob: float = 0.0
    surge_steps: tuple[int, int] = (8, 25)
    surge_level: float = 0.8
    lane_shift_rate: float = 0.22  # metres of planned lateral offset per control step
    margin: float = 0.35  # lateral clearance added to the corridor half-width
    style: float | None = None  # driving style s in [0, 1] (`driving_style`); None = 0.5, the expert unchanged

    def __post_init__(self) -> None:
        if self.style is not None:
            check_expert_style(self.style)
        # `not (lo <= v <= hi)` also refuses NaN, which every comparison answers False (a NaN noise turned it off)
        for name in ("perturb_prob", "brake_prob", "brake_level", "inattentive_prob", "surge_prob", "surge_level"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"ExpertConfig.{name}={getattr(self, name)!r} must be in [0, 1]")
        if not 0.0 <= self.noise_std < float("inf"):
            raise ValueError(f"ExpertConfig.noise_std={self.noise_std!r} must be a finite number >= 0")
        for name in ("perturb_steer", "margin", "lane_shift_rate"):
            v = getattr(self, name, 0.0)
            if not -float("inf") < v < float("inf"):
                raise ValueError(f"ExpertConfig.{name}={v!r} must be a finite number")
        for name in ("perturb_steps", "brake_steps", "inattentive_steps", "surge_steps"):
            lo, hi = getattr(self, name)
            if not 1 <= lo < hi:
                raise ValueError(f"ExpertConfig.{name}={getattr(self, name)!r}: need 1 <= low < high (steps)")


@dataclass(frozen=True)
class DrivingStyle:
    """The expert's knobs that a driving style moves. The defaults are the expert at s = 0.5."""

    speed_factor: float = 1.0  # times the route's cruise speed
    lat_accel: float = 2.0  # m/s^2 allowed in curves: v <= sqrt(lat_accel / curvature)
    accel: float = 2.5  # m/s^2, the IDM maximum acceleration (free road and following)
    time_gap: float = 1.2  # s, the IDM time headway behind a leader
    min_gap: float = 2.5  # m, the IDM standstill gap behind a leader
    margin_extra: float = 0.0  # m added to ExpertConfig.margin: who counts as in the driving corridor


CONSERVATIVE_DRIVING = DrivingStyle(speed_factor=0.8, lat_accel=1.5, accel=1.6, time_gap=1.8, min_gap=3.5,
                                    margin_extra=0.2)
MODERATE_DRIVING = DrivingStyle()
AGGRESSIVE_DRIVING = DrivingStyle(speed_factor=1.2, lat_accel=2.6, accel=3.2, time_gap=0.8, min_gap=2.0,
                                  margin_extra=-0.1)


def check_expert_style(s) -> float:
    """The expert's style s (not None: None is the unchanged expert, handled by the callers)."""
    return check_style(s, "expert style")


def driving_style(s: float | None) -> DrivingStyle:
    """Piecewise-linear between the three anchors: s = 0 conservative, 0.5 moderate (the unchanged expert),
    1 aggressive. None = moderate."""
    if s is None:
        return MODERATE_DRIVING
    s = check_expert_style(s)
    lo, hi, w = (CONSERVATIVE_DRIVING, MODERATE_DRIVING, s / 0.5) if s <= 0.5 else \
        (MODERATE_DRIVING, AGGRESSIVE_DRIVING, (s - 0.5) / 0.5)
    return DrivingStyle(**{f.name: (1 - w) * getattr(lo, f.name) + w * getattr(hi, f.name) for f in fields(lo)})


class Expert:
    """`act(world) -> np.ndarray([steer, throttle_brake])`; call `reset(world, seed)` at each episode start."""

    def __init__(self, config: ExpertConfig | None = None):
        self.cfg = config or ExpertConfig()
        self.style = driving_style(self.cfg.style)
        self.margin = self.cfg.margin + self.style.margin_extra
        self.rng = np.random.default_rng(0)

    def reset(self, world, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed + 7919)
        self.shift = 0.0
        self.shift_target = 0.0
        self.mode = "follow"
        self.pass_end = 0.0
        self.committed: set[int] = set()
        self.stop_served: dict[int, float] = {}
        self.burst_left = 0
        self.burst_steer = 0.0
        self.brake_left = 0
        self.inattentive_left = 0
        self.surge_left = 0
        self.inattentive_hold = (0.0, 0.0)  # (lateral offset, speed) held while inattentive
        self.lead_gap = None  # the gap to the road user the expert follows (None: nothing ahead), set by act()
        self.block_gap = None  # the distance to a static blocker in the un-shifted lane (overtaking scenarios)
        self.stop_ahead = False  # a binding stop line ahead (no brake burst starts then: the wait logic needs the line)
        self.clean_action = np.zeros(2, np.float32)  # the last decision before the collection noise
        self.hold_lane = None  # lane index to keep while a route lane change waits for a gap
        self.hold_blocker = None  # (vehicle) the target-lane vehicle we are waiting for
        self.dt = 1.0 / world.road.sim_hz * round(world.road.sim_hz / 10.0)

    # ------------------------------------------------------------------------------------------ main
    def act(self, world) -> np.ndarray:
        ego = world.ego
        hints = world.scenario.hints
        cruise = (hints.cruise_speed or ego.lane.speed_limit or 10.0) * self.style.speed_factor
        path, s_ego_idx = self._path(world)
        plan = self._plan_state() if self.inattentive_left > 0 else None
        self._plan_lateral(world, path, cruise)
        # Move the realised offset towards its target.
        d = np.clip(self.shift_target - self.shift, -self.cfg.lane_shift_rate, self.cfg.lane_shift_rate)
        self.shift += d
        steer = self._pursuit_lane(world) if self.hold_lane else self._pursuit(world, path, self.shift)
        accel = self._longitudinal(world, path, cruise)
        a = np.array([steer, accel / (ego.max_accel if accel >= 0 else ego.max_brake)])
        # The expert's own decision, before the collection noise: the label an imitation term should learn (the
        # executed, perturbed action is what the world model's dynamics see; docs/design.md, "Expert").
        self.clean_action = np.clip(a, -1.0, 1.0).astype(np.float32)
        if plan is not None:  # inattentive: the label was planned from here, but the plan did not move (unseen)
            self._restore_plan(plan)
        a = self._inattentive(world, path, a)
        a = self._perturb(a)
        a = self._surge(a)
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    # ------------------------------------------------------------------------------------------ geometry
    def _path(self, world):
        r, k = world.route, max(world.tracker.next_index - 3, 0)
        hi = min(k + 90, len(r.points))
        pts, hd = r.points[k:hi], r.headings[k:hi]
        if len(pts) < 2:
            pts, hd = r.points[-2:], r.headings[-2:]
        return (pts, hd, r.cumdist[k:hi] if hi - k >= 2 else r.cumdist[-2:]), k

    @staticmethod
    def _project(path, shift: float, xy: np.ndarray):
        """(s along the route, lateral offset from the shifted path) for points xy (K, 2)."""
        pts, hd, cum = path
        normal = np.stack([-np.sin(hd), np.cos(hd)], 1)
        shifted = pts + shift * normal
        d = xy[:, None, :] - shifted[None, :, :]
        j = np.argmin(np.sum(d * d, axis=-1), axis=1)
        fwd = np.stack([np.cos(hd[j]), np.sin(hd[j])], 1)
        rel = xy - shifted[j]
        s = cum[j] + np.sum(rel * fwd, 1)
        lat = np.sum(rel * normal[j], 1)
        return s, lat, hd[j]

    def _steer_to(self, ego, tgt: np.ndarray) -> float:
        dx, dy = tgt - ego.position
        c, s = np.cos(ego.heading), np.sin(ego.heading)
        x, y = dx * c + dy * s, -dx * s + dy * c
        dist = max(np.hypot(x, y), 1e-3)
        kappa = 2.0 * y / dist**2
        beta = np.arcsin(np.clip(kappa * ego.LENGTH / 2, -1, 1))
        delta = np.arctan(2 * np.tan(beta))
        return float(np.clip(delta / ego.max_steer, -1, 1))

    def _pursuit_lane(self, world) -> float:
        """Pure pursuit on the centre of the ego's current lane (used while a route lane change must wait)."""
        ego = world.ego
        lane = world.road.network.get_lane(self.hold_lane)
        s_l = lane.local_coordinates(ego.position)[0]
        ld = float(np.clip(0.9 * ego.speed + 4.0, 5.0, 18.0))
        return self._steer_to(ego, lane.position(s_l + ld, 0.0))

    def _pursuit(self, world, path, shift: float) -> float:
        ego = world.ego
        pts, hd, cum = path
        s_e, _, _ = self._project(path, shift, ego.position[None])
        ld = float(np.clip(0.9 * ego.speed + 4.0, 5.0, 18.0))
        j = int(np.clip(np.searchsorted(cum, s_e[0] + ld), 0, len(pts) - 1))
        tgt = pts[j] + shift * np.array([-np.sin(hd[j]), np.cos(hd[j])])
        return self._steer_to(ego, tgt)

    # ------------------------------------------------------------------------------------------ lateral plan
    def _actors(self, world):
        out = []
        for a in world.actors():
            vel = a.velocity if isinstance(a, (TrafficVehicle, Pedestrian)) else np.zeros(2)
            out.append((a, np.asarray(a.position, float), np.asarray(vel, float)))
        return out

    def _lane_clear(self, world, path, shift, s_lo, s_hi, oncoming_time: float = 0.0) -> bool:
        ego = world.ego
        for a, pos, vel in self._actors(world):
            s, lat, h = self._project(path, shift, pos[None])
            if abs(lat[0]) > (ego.WIDTH + a.WIDTH) / 2 + 0.6:
                continue
            v_along = float(vel @ np.array([np.cos(h[0]), np.sin(h[0])]))
            lo = s_lo - (max(v_along - ego.speed, 0.0) * 4.0 if v_along > 0 else 0.0)
            hi = s_hi + (max(-v_along, 0.0) * oncoming_time)
            if lo <= s[0] <= hi:
                return False
        return True

    def _plan_lateral(self, world, path, cruise: float) -> None:
        ego = world.ego
        hints = world.scenario.hints
        s_e = float(self._project(path, 0.0, ego.position[None])[0][0])
        self._guard_route_lane_change(world, path, s_e)
        # 1) Emergency vehicle from behind: move aside while it is behind, come back once it has passed.
        ev_id = world.scenario.emergency_vehicle_id
        if ev_id is not None:
            ev = next((v for v in world.road.vehicles if getattr(v, "actor_id", None) == ev_id), None)
            if ev is not None:
                s_ev, lat_ev, _ = self._project(path, 0.0, ev.position[None])
                behind = -80.0 < s_ev[0] - s_e < 5.0
                if behind and abs(lat_ev[0]) < 2.5 and self.mode == "follow":
                    for side in (4.0, -4.0):
                        if self._side_exists(world, side) and self._lane_clear(world, path, side, s_e - 10, s_e + 20):
                            self.mode, self.shift_target = "yield_ev", side
                            break
                elif self.mode == "yield_ev" and s_ev[0] - s_e > 15.0:
                    if self._lane_clear(world, path, 0.0, s_e - 10, s_e + 25):
                        self.mode, self.shift_target = "follow", 0.0
        # 2) Overtake static blockers where the scenario allows it.
        if hints.overtake_lane_offset is not None:
            blk = self._blocker(world, path, s_e)
            self.block_gap = None if blk is None else blk[0] - s_e
            off = hints.overtake_lane_offset
            if self.mode == "follow" and blk is not None and blk[0] - s_e < 35.0:
                s_end = blk[1]
                onc_t = self._time_to_cover(ego.speed, cruise, s_end + 10.0 - s_e) + 3.0 if hints.overtake_opposite else 0.0
                if self._lane_clear(world, path, off, s_e - 5.0, s_end + 8.0, oncoming_time=onc_t):
                    self.mode, self.shift_target, self.pass_end = "overtake", off, s_end + 8.0
            elif self.mode == "overtake" and s_e > self.pass_end:
                if self._lane_clear(world, path, 0.0, s_e - 8.0, s_e + 20.0):
                    self.mode, self.shift_target = "follow", 0.0
        # 3) Nudge away from an oncoming vehicle that intrudes into the lane.
        if self.mode == "follow":
            nudge = 0.0
            for a, pos, vel in self._actors(world):
                if not isinstance(a, TrafficVehicle) or a.speed < 1.0:
                    continue
                s, lat, h = self._project(path, 0.0, pos[None])
                heading_gap = abs(((a.heading - h[0]) + np.pi) % (2 * np.pi) - np.pi)
                if heading_gap < 2.4 or not (0.0 < s[0] - s_e < 45.0):
                    continue
                overlap = (ego.WIDTH + a.WIDTH) / 2 + 0.4 - abs(lat[0])
                if overlap > 0 and lat[0] < 0:
                    nudge = max(nudge, min(overlap, 1.6))
            self.shift_target = nudge

    def _guard_route_lane_change(self, world, path, s_e: float) -> None:
        """When the route moves to a neighbouring lane ahead, wait in the current lane until the gap is safe."""
        ego, road = world.ego, world.road
        pts, hd, cum = path
        cur = ego.lane_index
        j = int(np.clip(np.searchsorted(cum, s_e + 10.0), 0, len(pts) - 1))
        target = road.closest_lane_index(pts[j], hd[j])
        self.hold_blocker = None
        if target == cur or not self._parallel(road, cur, target):
            self.hold_lane = None
            return
        t_lane = road.network.get_lane(target)
        s_t = t_lane.local_coordinates(ego.position)[0]
        for v in road.vehicles:
            if v is ego:
                continue
            sv, latv = t_lane.local_coordinates(v.position)
            if abs(latv) > t_lane.width_at(sv) / 2 + 0.5:
                continue
            ds = sv - s_t
            dv = v.speed - ego.speed
            behind_need = 7.0 + max(dv, 0.0) * 2.5
            ahead_need = 6.0 + max(-dv, 0.0) * 1.5
            if -behind_need < ds < ahead_need:
                self.hold_lane, self.hold_blocker = cur, v
                return
        self.hold_lane = None

    @staticmethod
    def _parallel(road, a, b) -> bool:
        la, lb = road.network.get_lane(a), road.network.get_lane(b)
        return (a[0], a[1]) == (b[0], b[1]) or abs(((la.heading_at(la.length) - lb.heading_at(0)) + np.pi)
                                                   % (2 * np.pi) - np.pi) < 0.3

    @staticmethod
    def _time_to_cover(v0: float, v_max: float, dist: float, accel: float = 2.0) -> float:
        """Seconds to drive `dist` metres from speed v0, accelerating at `accel` up to v_max."""
        v0 = max(v0, 0.0)
        t_acc = max(v_max - v0, 0.0) / accel
        d_acc = v0 * t_acc + 0.5 * accel * t_acc**2
        if d_acc >= dist:
            return float((-v0 + np.sqrt(v0**2 + 2 * accel * dist)) / accel)
        return float(t_acc + (dist - d_acc) / max(v_max, 0.1))

    def _side_exists(self, world, side: float) -> bool:
        lane_index = world.ego.lane_index
        net = world.road.network
        _f, _t, i = lane_index
        n = len(net.graph[_f][_t])
        j = i + (1 if side > 0 else -1)
        return 0 <= j < n

    def _blocker(self, world, path, s_e):
        """(s_start, s_end) along the route of static or stopped actors in the un-shifted corridor, merged."""
        ego = world.ego
        spans = []
        for a, pos, vel in self._actors(world):
            static = isinstance(a, StaticObstacle) or (isinstance(a, TrafficVehicle) and a.crashed)
            if not static:
                continue
            s, lat, _ = self._project(path, 0.0, pos[None])
            if abs(lat[0]) < (ego.WIDTH + a.WIDTH) / 2 + self.margin and s[0] > s_e:
                spans.append((s[0] - a.LENGTH / 2, s[0] + a.LENGTH / 2))
        if not spans:
            return None
        spans.sort()
        lo, hi = spans[0]
        for a, b in spans[1:]:
            if a - hi < 12.0:
                hi = max(hi, b)
        return lo, hi

    # ------------------------------------------------------------------------------------------ longitudinal
    def _longitudinal(self, world, path, cruise: float) -> float:
        ego = world.ego
        pts, hd, cum = path
        shift = self.shift_target if self.mode in ("overtake", "yield_ev") else self.shift
        s_e = float(self._project(path, shift, ego.position[None])[0][0])
        # Curvature limit over the next 25 m.
        j0 = int(np.searchsorted(cum, s_e))
        j1 = int(np.searchsorted(cum, s_e + 25.0))
        v_des = cruise
        if j1 - j0 >= 3:
            dh = np.abs(((np.diff(hd[j0:j1]) + np.pi) % (2 * np.pi)) - np.pi)
            ds = np.maximum(np.diff(cum[j0:j1]), 1e-3)
            kappa = float(np.max(dh / ds))
            if kappa > 1e-3:
                v_des = min(v_des, np.sqrt(self.style.lat_accel / kappa))
        if self.mode == "yield_ev":
            v_des *= 0.8
        if self.shift_target > 0.3 and self.mode == "follow":
            v_des = min(v_des, 5.0)
        accel = idm_acceleration(ego.speed, v_des, None, a_max=self.style.accel)
        if self.hold_lane is not None:
            lane = world.road.network.get_lane(self.hold_lane)
            b = self.hold_blocker
            if b is not None:
                ds = float(np.dot(b.position - ego.position, [np.cos(ego.heading), np.sin(ego.heading)]))
                if ds > -3.0:  # alongside or ahead: let it go by
                    accel = min(accel, idm_acceleration(ego.speed, max(b.speed - 3.0, 2.0), None, a_max=2.0))
            if not world.road.network.graph.get(self.hold_lane[1], {}) or not self._lane_continues(world, self.hold_lane):
                end_gap = lane.length - lane.local_coordinates(ego.position)[0] - ego.LENGTH / 2 - 1.0
                accel = min(accel, idm_acceleration(ego.speed, v_des, max(end_gap, 0.1), 0.0, a_max=2.5, b_comf=3.0,
                                                    s0=0.5, time_gap=0.5))
            shift = 0.0
        gap, lead_v = self._leader(world, path, shift, s_e) if self.hold_lane is None else self._lane_leader(world)
        self.lead_gap = gap
        if self.mode != "follow" or abs(self.shift) > 0.3:
            # While moving sideways, also keep clear of what is in front of where the car actually is.
            actual = float(self._project(path, 0.0, ego.position[None])[1][0])
            g2, v2 = self._leader(world, path, actual, s_e, max_range=12.0, pull_out_room=0.0, margin=0.1)
            if g2 is not None:
                accel_near = idm_acceleration(ego.speed, 3.0, max(g2, 0.1), v2, a_max=1.5, b_comf=4.0, s0=0.8,
                                              time_gap=0.3)
                near_limit = accel_near
            else:
                near_limit = None
        else:
            near_limit = None
        if gap is not None:
            st = self.style
            accel = min(accel, idm_acceleration(ego.speed, v_des, gap, lead_v, a_max=st.accel, b_comf=3.0,
                                                s0=st.min_gap, time_gap=st.time_gap))
        if near_limit is not None:
            accel = min(accel, near_limit)
        stop = self._stop_gap(world)
        self.stop_ahead = stop is not None
        if stop is not None:
            accel = min(accel, idm_acceleration(ego.speed, v_des, stop, 0.0, a_max=2.5, b_comf=3.0, s0=0.5,
                                                time_gap=0.5))
        if ego.speed < 0.3 and accel < 0.3 and (gap is not None and gap < 6.0 or stop is not None and stop < 1.5):
            accel = -1.0 * ego.max_brake  # hold the car still
        return float(np.clip(accel, -ego.max_brake, ego.max_accel))

    def _leader(self, world, path, shift: float, s_e: float, max_range: float = 80.0, pull_out_room: float = 8.0,
                margin: float | None = None):
        """Nearest actor in the corridor ahead, now or predicted (constant velocity) when the ego would be there."""
        ego = world.ego
        best_gap, best_v = None, 0.0
        # Inside a junction the ego has committed: it clears the conflict zone rather than stopping in it for
        # traffic predicted to cross (only what is in front now, and pedestrians, still make it brake).
        in_junction = any(j.contains(ego.position) for j in world.scenario.layout.junctions)
        for a, pos, vel in self._actors(world):
            if np.linalg.norm(pos - ego.position) > 90.0:
                continue
            moving = np.linalg.norm(vel) > 0.2
            times = PRED_TIMES if moving and not (in_junction and not isinstance(a, Pedestrian)) else PRED_TIMES[:1]
            if isinstance(a, TrafficVehicle) and moving:
                rule_gap = world.road.rules.stop_gap(a)
                if rule_gap is not None:
                    times = times[times * a.speed <= rule_gap + 1.0]
                    if len(times) == 0:
                        times = PRED_TIMES[:1]
            future = pos[None] + times[:, None] * vel[None]
            s, lat, h = self._project(path, shift, future)
            if s[0] < s_e:
                continue  # behind the ego now: its business to avoid us (the emergency vehicle has its own logic)
            if (self.mode == "overtake" and world.scenario.hints.overtake_opposite and s[0] > self.pass_end + 5.0
                    and abs(((a.heading - h[0]) + np.pi) % (2 * np.pi) - np.pi) > 2.4):
                continue  # committed to passing: oncoming traffic beyond the pass zone was judged to leave room
            half = (ego.WIDTH + a.WIDTH) / 2 + (self.margin if margin is None else margin)
            for k, t in enumerate(times):
                if abs(lat[k]) > half:
                    continue
                rel = s[k] - s_e
                if rel <= 0.0 or rel > max_range:
                    continue
                g = rel - (ego.LENGTH + a.LENGTH) / 2
                if t > 0.0:
                    # Only a conflict if the ego, keeping its speed, would be there by then (with 1.5 s slack).
                    if ego.speed * (t + 1.5) + ego.LENGTH < rel - a.LENGTH / 2:
                        continue
                    v_lead = 0.0
                else:
                    v_lead = float(vel @ np.array([np.cos(h[k]), np.sin(h[k])]))
                    if isinstance(a, StaticObstacle) and world.scenario.hints.overtake_lane_offset is not None:
                        g -= pull_out_room  # stop further back from blockers we may pass: room to pull out
                if best_gap is None or g < best_gap:
                    best_gap, best_v = g, v_lead
                break
        return best_gap, best_v

    @staticmethod
    def _lane_continues(world, lane_index) -> bool:
        _f, _t, i = lane_index
        nxt = world.road.network.graph.get(_t, {})
        return any(i < len(lanes) for lanes in nxt.values())

    def _lane_leader(self, world):
        ego = world.ego
        front, _ = world.road.neighbour_vehicles(ego, self.hold_lane)
        if front is None:
            return None, 0.0
        gap = float(np.linalg.norm(front.position - ego.position)) - (ego.LENGTH + front.LENGTH) / 2
        return gap, float(front.speed)

    def _stop_gap(self, world):
        ego = world.ego
        rules = world.road.rules
        best = None
        lane = ego.lane
        s = lane.local_coordinates(ego.position)[0]
        front = s + ego.LENGTH / 2
        for light in rules.on_lane(ego.lane_index):
            if not hasattr(light, "green"):
                continue
            gap = light.s_stop - front
            if gap < -0.5:
                continue
            st = light.state(world.time)
            if st == RED or (st == YELLOW and gap > ego.speed**2 / (2 * 4.0)):
                best = gap if best is None else min(best, gap)
        for yp in world.scenario.hints.yield_points:
            if ego.lane_index != yp.lane_index or id(yp) in self.committed:
                continue
            gap = yp.s_line - front
            if gap < -0.5:
                self.committed.add(id(yp))
                continue
            hold = False
            if yp.must_stop:
                served = self.stop_served.get(id(yp))
                if served is None:
                    if gap < 2.0 and ego.speed < 0.1:
                        self.stop_served[id(yp)] = world.time
                    hold = True
                elif world.time - served < 0.8:
                    hold = True
            if not hold and gap < 8.0:
                hold = not self._priority_clear(world, yp)
                if not hold and gap < 1.0:
                    self.committed.add(id(yp))
            if hold:
                best = max(gap, 0.0) if best is None else min(best, max(gap, 0.0))
        return best

    @staticmethod
    def _priority_clear(world, yp, gap_time: float = 5.5) -> bool:
        for v in world.road.vehicles:
            if v is world.ego or v.lane_index not in yp.priority_lanes:
                continue
            to_c = yp.conflict_xy - v.position
            dist = float(np.linalg.norm(to_c))
            closing = float(np.dot(v.velocity, to_c) / max(dist, 1e-3))
            if dist < 10.0 or (closing > 0.5 and dist / closing < gap_time):
                return False
        return True

    # ------------------------------------------------------------------------------------------ noise
    _PLAN_FIELDS = ("shift", "shift_target", "mode", "pass_end", "hold_lane", "hold_blocker")

    def _plan_state(self) -> tuple:
        return tuple(getattr(self, k) for k in self._PLAN_FIELDS) + (set(self.committed),)

    def _restore_plan(self, plan: tuple) -> None:
        for k, v in zip(self._PLAN_FIELDS, plan):
            setattr(self, k, v)
        self.committed = plan[-1]

    def _inattentive(self, world, path, a: np.ndarray) -> np.ndarray:
        """An inattention burst replaces the decision by "keep the offset and the speed" (pure pursuit at the held
        offset, a proportional pedal towards the held speed). One may start only while a road user is within
        INATTENTIVE_RANGE ahead or a static blocker of the lane within INATTENTIVE_BLOCK_RANGE — the moments whose
        outcome the data lacks; no number is drawn otherwise, nor with inattentive_prob = 0 (older collections
        replay bit for bit)."""
        c, ego = self.cfg, world.ego
        hazard = ((self.lead_gap is not None and self.lead_gap < INATTENTIVE_RANGE)
                  or (self.block_gap is not None and 0.0 < self.block_gap < INATTENTIVE_BLOCK_RANGE))
        if (self.inattentive_left == 0 and c.inattentive_prob > 0 and hazard
                and self.rng.random() < c.inattentive_prob):
            self.inattentive_left = int(self.rng.integers(*c.inattentive_steps))
            self.inattentive_hold = (self.shift, float(ego.speed))
        if self.inattentive_left == 0:
            return a
        self.inattentive_left -= 1
        shift, speed = self.inattentive_hold
        accel = float(np.clip(1.5 * (speed - ego.speed), -2.0, 2.0))
        return np.array([self._pursuit(world, path, shift), accel / (ego.max_accel if accel >= 0 else ego.max_brake)])

    def _surge(self, a: np.ndarray) -> np.ndarray:
        """A surge burst holds the executed pedal at +surge_level (steering unchanged). One may start only while a
        road user is within INATTENTIVE_RANGE ahead and no brake burst runs; no number is drawn with surge_prob = 0
        (older collections replay bit for bit)."""
        c = self.cfg
        if self.surge_left == 0 and c.surge_prob > 0 and self.brake_left == 0 and self.lead_gap is not None \
                and self.lead_gap < INATTENTIVE_RANGE and self.rng.random() < c.surge_prob:
            self.surge_left = int(self.rng.integers(*c.surge_steps))
        if self.surge_left == 0:
            return a
        self.surge_left -= 1
        a = a.copy()
        a[1] = c.surge_level
        return a

    def _perturb(self, a: np.ndarray) -> np.ndarray:
        c = self.cfg
        if c.noise_std > 0:
            a = a + self.rng.normal(0.0, c.noise_std, 2)
        if self.burst_left > 0:
            a[0] += self.burst_steer
            self.burst_left -= 1
        elif c.perturb_prob > 0 and self.rng.random() < c.perturb_prob:
            self.burst_left = int(self.rng.integers(*c.perturb_steps))
            self.burst_steer = float(self.rng.choice([-1, 1]) * c.perturb_steer)
        if self.brake_left > 0:
            a[1] = -c.brake_level
            self.brake_left -= 1
        elif c.brake_prob > 0 and not self.stop_ahead and self.rng.random() < c.brake_prob:  # none drawn at 0
            self.brake_left = int(self.rng.integers(*c.brake_steps))
        return a


__all__ = ["Expert", "ExpertConfig", "ActorClass"]
