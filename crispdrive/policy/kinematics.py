"""The ego's own motion carried through imagination by its kinematics (NOT in the paper; docs/design.md "Kinematic ego
in imagination").

The imagined world all but ignores the steering (BENCHMARKS.md "The imagined world does not answer the steering":
±0.3 held for 3 s moves the imagined target point 0.1 m where the simulator moves it ±21.7 m), and a policy reading
the observed measurements m_t (`PolicyConfig.obs_measurements`) has them held at the start step's values over the
τ = 6 imagined steps (3 s) — so nothing PPO imagines tells it where its steering takes it, nor how its pedal changes
its speed. The ego's motion, unlike the other road users', is known physics: the simulator's ego is highway-env's
kinematic bicycle (`crispdrive.sim.actors.EgoVehicle`). This module integrates that model from the start step's
observed speed under the policy's imagined actions (each held for a model step, as imagination holds them), with the
same sub-step, steering range, acceleration limits and length as the simulator:

    beta = atan(tan(steer * max_steer) / 2),     p += v (cos(psi + beta), sin(psi + beta)) dt,
    psi += v sin(beta) / (L / 2) dt,             v = clip(v + accel dt, 0, v_max),
    accel = pedal * (max_accel if pedal >= 0 else max_brake)

and carries the route with it. The route is the one the agent is given (Bench2Drive hands every agent its route):
the recorded target points of the start step's sequence — each the route point `target_point_distance` = 15 m
ahead of the ego then — mapped into the start frame by the recorded poses (`route_polylines`, computed once with
the start states), a polyline from around the ego to ~75 m ahead (`PolylineRoute`). At each imagined step:

- the imagined m_t: the kinematic speed, the route point 15 m ahead of the ego's projection on the route (in the ego's
  frame, as the simulator's target point: `route_target_point`), the start step's command;
- the lateral offset from the nearest lane centre parallel to the route (the route's lane and one more each side,
  `LANE_WIDTH` apart, as the simulator's d_perp is measured from the lane the ego is in), whose (|d| - 0.5)+ summed
  over the model step's control steps is r_dev at alpha_dev = 1 (`step_ego`; `PPOSection.route_penalty` charges it).

Pure tensor functions over a batch (B,); nothing here reads a world model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..core.reward import DEV_FREE
from ..sim.actors import EGO_LENGTH, EgoVehicle
from ..sim.config import SimConfig
from ..sim.roads import LANE_WIDTH

_MIN_SEGMENT = 1e-3  # m: a route segment shorter than this (a waiting ego's repeated point) is skipped


@dataclass(frozen=True)
class EgoKinematics:
    """The simulator's ego bicycle over one model step: `substeps` integration steps of `dt` seconds each, the action
    held (a model step of `model_dt` seconds at the simulator's `sim_hz`)."""

    dt: float
    substeps: int
    control_every: int  # integration steps per control step (the sim's substeps): r_dev is charged per control step
    max_steer: float
    max_accel: float
    max_brake: float
    length: float = EGO_LENGTH
    max_speed: float = EgoVehicle.MAX_SPEED

    def __post_init__(self) -> None:
        for name in ("dt", "max_steer", "max_accel", "max_brake", "length", "max_speed"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"EgoKinematics.{name}={v!r} must be a finite number > 0")
        if self.substeps < 1 or self.control_every < 1 or self.substeps % self.control_every:
            raise ValueError(f"EgoKinematics: substeps={self.substeps} must be a whole number >= 1 of control steps "
                             f"of control_every={self.control_every} integration steps")

    @classmethod
    def from_sim(cls, model_dt: float, sim: SimConfig | None = None) -> "EgoKinematics":
        """The simulator's ego (its default config unless `sim` is given) over a model step of `model_dt` s."""
        sim = sim or SimConfig()
        n = model_dt * sim.sim_hz
        if not (math.isfinite(n) and n >= 1 and abs(n - round(n)) < 1e-6):
            raise ValueError(f"EgoKinematics: a model step of {model_dt} s is not a whole number of the simulator's "
                             f"{sim.sim_hz} Hz steps")
        return cls(dt=1.0 / sim.sim_hz, substeps=int(round(n)), control_every=sim.substeps, max_steer=sim.max_steer,
                   max_accel=sim.max_accel, max_brake=sim.max_brake)


@dataclass(frozen=True)
class EgoPose:
    """The imagined ego in the start step's ego frame (x forward): position (m), heading (rad), speed (m/s); (B,)."""

    x: Tensor
    y: Tensor
    psi: Tensor
    v: Tensor

    @classmethod
    def start(cls, speed: Tensor) -> "EgoPose":
        z = torch.zeros_like(speed, dtype=torch.float32)
        return cls(z, z.clone(), z.clone(), speed.float().clamp(min=0.0))


SIDE_LANES = 1  # lanes beside the route's on either side that r_dev measures from (`lane_offset`)
ROUTE_BACK, ROUTE_AHEAD = 4, 12  # model steps of recorded target points before / after a start (`route_polylines`)


def route_polylines(target_point: np.ndarray, ego: np.ndarray, back: int = ROUTE_BACK,
                    ahead: int = ROUTE_AHEAD) -> np.ndarray:
    """The route around each step of one recorded sequence, in that step's ego frame: (n, 2 + back + ahead, 2).

    Each step's target point is the route point `target_point_distance` ahead of the ego along the route (the route
    tracker's, whatever the driver did); mapped to the world with the step's recorded pose (`ego` (n, >= 3): x, y,
    yaw) they trace the route. Step i's polyline is the target points of steps i - back .. i + ahead in step i's
    frame — at 2 Hz and 10 m/s from ~5 m behind the ego to ~75 m ahead. Where they do not reach back past the ego
    (a slow or waiting ego: the route behind the first of them is unknown), the ego's own position comes first —
    the route runs by it, and the chord stands for the rest. Before the sequence's start the first point repeats
    (skipped as a segment of no length); past its end the route is continued straight along its last metres
    (along the ego's heading where the recorded route has no length)."""
    tp, ego = np.asarray(target_point, np.float64), np.asarray(ego, np.float64)
    n = len(tp)
    if tp.shape != (n, 2) or ego.ndim != 2 or len(ego) != n or ego.shape[1] < 3:
        raise ValueError(f"route_polylines: target_point {tp.shape} and ego {ego.shape} must be (n, 2) and "
                         "(n, >= 3) of one sequence")
    width = 2 + back + ahead
    if n == 0:
        return np.zeros((0, width, 2), np.float32)
    c, s = np.cos(ego[:, 2]), np.sin(ego[:, 2])
    world = ego[:, :2] + np.stack([c * tp[:, 0] - s * tp[:, 1], s * tp[:, 0] + c * tp[:, 1]], -1)
    rev = world[::-1] - world[-1]  # the route's last metres, walking backwards
    far = np.flatnonzero(np.hypot(rev[:, 0], rev[:, 1]) > 1.0)
    d_end = -rev[far[0]] if len(far) else np.array([np.cos(ego[-1, 2]), np.sin(ego[-1, 2])])
    d_end = d_end / np.hypot(*d_end)
    spacing = max(float(np.median(np.hypot(*np.diff(world, axis=0).T))) if n > 1 else 0.0, 1.0)
    ext = np.concatenate([np.repeat(world[:1], back, 0), world,
                          world[-1] + np.outer(np.arange(1, ahead + 1), d_end) * spacing])  # (back + n + ahead, 2)
    win = np.lib.stride_tricks.sliding_window_view(ext, back + 1 + ahead, axis=0).transpose(0, 2, 1)
    rel = win - ego[:, None, :2]
    out = np.stack([c[:, None] * rel[..., 0] + s[:, None] * rel[..., 1],
                    -s[:, None] * rel[..., 0] + c[:, None] * rel[..., 1]], -1)  # (n, back + 1 + ahead, 2)
    head = np.where((out[:, :1, 0] > 0)[..., None], 0.0, out[:, :1])  # the ego's position, or the first point again
    return np.concatenate([head, out], 1).astype(np.float32)


@dataclass(frozen=True)
class PolylineRoute:
    """The route ahead of each imagined rollout in its start frame: `points` (B, P, 2), in route order. Before its
    first and after its last segment of length the route continues straight (rays); shorter segments (a waiting
    ego's repeated points) are skipped."""

    points: Tensor

    def __post_init__(self) -> None:
        p = self.points
        if p.dim() != 3 or p.shape[-1] != 2 or p.shape[1] < 2:
            raise ValueError(f"PolylineRoute: points must be (B, P >= 2, 2), got {tuple(p.shape)}")
        if not torch.isfinite(p).all():
            raise ValueError("PolylineRoute: points contain NaN or infinity")
        a, b = p[:, :-1].float(), p[:, 1:].float()
        seg = b - a
        length = torch.hypot(seg[..., 0], seg[..., 1])
        valid = length > _MIN_SEGMENT
        none = ~valid.any(1)  # no segment of length: a straight route along the start heading
        a = torch.where(none[:, None, None], torch.zeros_like(a), a)
        unit = torch.where(valid[..., None], seg / length.clamp(min=_MIN_SEGMENT)[..., None], torch.zeros_like(seg))
        unit[none, 0] = torch.tensor([1.0, 0.0], dtype=unit.dtype)
        valid = valid.clone()
        valid[none, 0] = True
        length = torch.where(valid, length, torch.zeros_like(length))
        k = torch.arange(valid.shape[1], device=p.device).expand_as(valid)
        first = torch.where(valid, k, valid.shape[1]).amin(1, keepdim=True)
        last = torch.where(valid, k, -1).amax(1, keepdim=True)
        inf = torch.full_like(length, math.inf)
        # the ends are rays: the first valid segment open backwards, the last forwards
        object.__setattr__(self, "_a", a)
        object.__setattr__(self, "_unit", unit)
        object.__setattr__(self, "_valid", valid)
        object.__setattr__(self, "_cum", torch.cumsum(length, 1) - length)  # route distance at each segment start
        object.__setattr__(self, "_lo", torch.where(k == first, -inf, torch.zeros_like(length)))
        object.__setattr__(self, "_hi", torch.where(k == last, inf, length))

    def coordinates(self, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
        """A point's route coordinates (B,): distance along the route s and lateral offset d (positive on the side of
        positive y from the direction of travel: the right, in the simulator's left-handed frames)."""
        rx, ry = x[:, None] - self._a[..., 0], y[:, None] - self._a[..., 1]
        ux, uy = self._unit[..., 0], self._unit[..., 1]
        t = torch.minimum(torch.maximum(rx * ux + ry * uy, self._lo), self._hi)
        dist = torch.hypot(rx - t * ux, ry - t * uy)
        k = torch.where(self._valid, dist, math.inf).argmin(1, keepdim=True)
        pick = lambda v: v.gather(1, k).squeeze(1)  # noqa: E731
        return pick(self._cum + t), pick(ux * ry - uy * rx)

    def point(self, s: Tensor) -> tuple[Tensor, Tensor]:
        """The route point `s` metres along it (B,) -> x, y."""
        t = s[:, None] - self._cum
        # the last segment of length that starts at or before s (the first one when s lies before the route)
        k = torch.where(self._valid & (t >= 0), torch.arange(t.shape[1], device=t.device), -1).amax(1, keepdim=True)
        k = torch.where(k < 0, torch.where(self._valid, torch.arange(t.shape[1], device=t.device),
                                           t.shape[1]).amin(1, keepdim=True), k)
        pick = lambda v: v.gather(1, k).squeeze(1)  # noqa: E731
        tk = torch.minimum(torch.maximum(pick(t), pick(self._lo)), pick(self._hi))
        return (pick(self._a[..., 0]) + tk * pick(self._unit[..., 0]),
                pick(self._a[..., 1]) + tk * pick(self._unit[..., 1]))


def lane_offset(d: Tensor, lane_width: float = LANE_WIDTH, lanes: int = SIDE_LANES) -> Tensor:
    """The lateral offset from the nearest lane centre parallel to the route — the route's lane (centred at 0) or one
    of `lanes` lanes `lane_width` apart on either side: what the simulator's d_perp measures from the lane the ego is
    in, on a road of that many lanes beside the route's (further out the offset grows, as off the road)."""
    k = torch.round(d / lane_width).clamp(-lanes, lanes)
    return d - lane_width * k


def _check(name: str, t: Tensor, shape: torch.Size | None = None) -> None:
    if not torch.isfinite(t).all():
        raise ValueError(f"ego kinematics: {name} contains NaN or infinity")
    if shape is not None and t.shape != shape:
        raise ValueError(f"ego kinematics: {name} has shape {tuple(t.shape)}, expected {tuple(shape)}")


def step_ego(pose: EgoPose, action: Tensor, kin: EgoKinematics, route: PolylineRoute | None = None,
             lane_width: float = LANE_WIDTH) -> tuple[EgoPose, Tensor]:
    """One model step of the ego under `action` (B, 2) = (steer, pedal) in [-1, 1], held: the pose after it, and the
    lateral deviation beyond r_dev's free band summed over the step's control steps, sum_j (|d_lane_j| - 0.5)+ (m;
    zeros without a `route`) — the model step's r_dev at alpha_dev = 1."""
    a = action.float()
    _check("action", a, torch.Size([pose.v.shape[0], 2]))
    a = a.clamp(-1.0, 1.0)
    delta = a[:, 0] * kin.max_steer
    accel = torch.where(a[:, 1] >= 0, a[:, 1] * kin.max_accel, a[:, 1] * kin.max_brake)
    beta = torch.atan(0.5 * torch.tan(delta))
    x, y, psi, v = pose.x, pose.y, pose.psi, pose.v
    dev = torch.zeros_like(v)
    for j in range(kin.substeps):
        x = x + v * torch.cos(psi + beta) * kin.dt
        y = y + v * torch.sin(psi + beta) * kin.dt
        psi = psi + v * torch.sin(beta) / (kin.length / 2) * kin.dt
        v = (v + accel * kin.dt).clamp(0.0, kin.max_speed)  # the simulator stops a braking ego at 0 (clip_actions)
        if route is not None and (j + 1) % kin.control_every == 0:  # the reward is charged once per control step
            d = lane_offset(route.coordinates(x, y)[1], lane_width)
            dev = dev + (d.abs() - DEV_FREE).clamp(min=0.0)
    return EgoPose(x, y, psi, v), dev


def route_target_point(pose: EgoPose, route: PolylineRoute, lookahead: float) -> Tensor:
    """(B, 2) the route point `lookahead` metres beyond the ego's projection on the route, in the ego's frame
    (x forward; the simulator's `target_point`)."""
    s, _ = route.coordinates(pose.x, pose.y)
    px, py = route.point(s.clamp(min=0.0) + lookahead)
    dx, dy = px - pose.x, py - pose.y
    c, sn = torch.cos(pose.psi), torch.sin(pose.psi)
    return torch.stack([c * dx + sn * dy, -sn * dx + c * dy], -1)


__all__ = ["SIDE_LANES", "EgoKinematics", "EgoPose", "PolylineRoute", "route_polylines", "ROUTE_BACK", "ROUTE_AHEAD",
           "lane_offset", "step_ego", "route_target_point"]
