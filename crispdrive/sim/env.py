"""`CrispDriveEnv`: a gymnasium environment of one scenario type seen through surround-view cameras.

Observation (what a camera-only agent may see): `images` (N_cam, H, W, 3) uint8, ego `speed` (1,), the route
`command` (Bench2Drive road option minus 1, Discrete(6)) and the next `target_point` (2,) in the ego frame
(x forward, y right). Action: (steer, throttle/brake) in [-1, 1]. Everything else — reward terms and their raw
quantities, infraction and route events, ego kinematics, all agents, relevance labels — is in `info`.
The privileged `World` (for the expert only) is `env.unwrapped.world`.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .actors import ActorClass, EgoVehicle, Pedestrian, StaticObstacle, TrafficVehicle
from .config import SimConfig
from .labels import rasterize, relevance_labels, to_ego_frame
from ..core.reward import RAW_NAMES, reward_terms
from .roads import build_static_scene
from .route import NUM_COMMANDS, RouteTracker, build_route
from .rules import RED
from .scenarios import get_scenario
from .scene import Boxes, EgoPose, Semantic
from .world import CrispRoad, World

AGENT_FEATURES = ("id", "class", "x", "y", "yaw", "speed", "vx", "vy", "length", "width")
EGO_FEATURES = ("x", "y", "yaw", "speed", "vx", "vy", "ax", "ay", "yaw_rate", "steer", "throttle_brake", "d_perp")

LIGHT_RGB = {"green": (0.1, 0.9, 0.2), "yellow": (1.0, 0.8, 0.0), "red": (1.0, 0.1, 0.1)}


def _wrap(a: float) -> float:
    return (a + np.pi) % (2 * np.pi) - np.pi


class CrispDriveEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, scenario: str = "HardBrake", config: SimConfig | dict | None = None,
                 render_mode: str | None = None, **overrides: Any):
        super().__init__()
        self.scenario_type = get_scenario(scenario)
        if isinstance(config, dict):
            config = SimConfig.from_dict(config)
        cfg = config or SimConfig()
        if overrides:
            cfg = SimConfig.from_dict({**cfg.to_dict(), **overrides})
        self.config = cfg
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}; allowed: {self.metadata['render_modes']} or None")
        self.render_mode = render_mode
        from .cameras import CameraRig  # local: keeps `import crispdrive.sim` light

        if cfg.rig is not None:
            self.rig = CameraRig.from_dict(cfg.rig)  # validated: <= 8 cameras, mount radius <= 3 m, even sizes
            h, w = self.rig.resolution
            cfg = SimConfig.from_dict({**cfg.to_dict(), "num_cameras": self.rig.num_cameras, "image_width": w,
                                       "image_height": h})
            self.config = cfg
        else:
            self.rig = (CameraRig.bench2drive(cfg.image_width, cfg.image_height) if cfg.num_cameras == 6
                        else CameraRig.from_count(cfg.num_cameras, cfg.image_width, cfg.image_height))
        n, h, w = cfg.num_cameras, cfg.image_height, cfg.image_width
        obs = {
            "images": spaces.Box(0, 255, (n, h, w, 3), np.uint8),
            "speed": spaces.Box(0.0, 100.0, (1,), np.float32),
            "command": spaces.Discrete(NUM_COMMANDS),
            "target_point": spaces.Box(-1e4, 1e4, (2,), np.float32),
        }
        if cfg.render_semantic:
            obs["semantic"] = spaces.Box(0, len(Semantic) - 1, (n, h, w), np.uint8)
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._renderer = None
        self.world: World | None = None
        self.route_seed: int | None = None

    # ------------------------------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
            raise ValueError(f"reset(seed={seed!r}): the seed must be None or an integer >= 0")
        seed = None if seed is None else int(seed)  # numpy integers too (gymnasium takes Python ints only)
        super().reset(seed=seed)
        route_seed = seed if seed is not None else int(self.np_random.integers(0, 2**31 - 1))
        if options and "route_seed" in options:
            route_seed = int(options["route_seed"])
        self.route_seed = int(route_seed)
        rng = np.random.default_rng(self.route_seed)
        inst = self.scenario_type.build(rng, self.route_seed)
        cfg = self.config
        road = CrispRoad(inst.layout.network, inst.rules, cfg.sim_hz, np_random=np.random.RandomState(self.route_seed),
                         decision_every=cfg.decision_every)
        lane = road.network.get_lane(inst.ego_lane)
        ego = EgoVehicle(road, lane.position(inst.ego_s, 0.0), lane.heading_at(inst.ego_s), inst.ego_speed,
                         max_steer=cfg.max_steer, max_accel=cfg.max_accel, max_brake=cfg.max_brake)
        road.vehicles.append(ego)
        road.ego = ego
        route = build_route(road.network, inst.route)
        self.world = World(road, inst, ego, route, RouteTracker(route))
        inst.populate(self.world, rng)
        self.world.hooks.extend(inst.hooks)
        self._route_lanes = set(route.lanes) | set(inst.extra_route_lanes)
        self._route_edges = {(l[0], l[1]) for l in self._route_lanes}
        self._static = build_static_scene(inst.layout)
        if self._renderer is not None:
            self._renderer.set_static(self._static)
        self._prev_vel = ego.velocity.copy()
        self._prev_yaw = float(ego.heading)
        self._tick = 0
        self._ended = False
        self._stopped_time = 0.0
        self._ev_blocked_time = 0.0
        self._ev_event_sent = False
        self._stop_min_speed: dict[int, float] = {}
        self._light_side: dict[int, float] = {}
        self._scenario_timeout_sent = False
        self.world.tracker.update(ego.position)
        self._update_rule_trackers(init=True)
        self._last_accel = np.zeros(2)
        self._last_yaw_rate = 0.0
        obs = self._observe()
        info = self._info(self._raw_zero(), [], init=True)
        return obs, info

    def step(self, action):
        if self.world is None:
            raise RuntimeError("call reset() before step()")
        if self._ended:
            raise RuntimeError("the episode has ended (a step returned terminated or truncated); call reset() "
                               "before step()")
        if np.iscomplexobj(action):
            raise ValueError(f"action {action!r} is complex; steer and throttle_brake must be real numbers in [-1, 1]")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (2,):
            raise ValueError(f"action must have 2 values (steer, throttle_brake), got shape {np.shape(action)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action {a.tolist()} contains NaN or infinity; steer and throttle_brake must be in [-1, 1]")
        if np.any(np.abs(a) > 1.0 + 1e-6):
            raise ValueError(f"action {a.tolist()} is outside [-1, 1]; steer and throttle_brake must be in [-1, 1]")
        a = np.clip(a, -1.0, 1.0)
        w, cfg = self.world, self.config
        ego = w.ego
        events: list[dict] = []
        contacts = []
        ego.apply_control(float(a[0]), float(a[1]))
        dt = 1.0 / cfg.sim_hz
        for _ in range(cfg.substeps):
            for hook in w.hooks:
                hook(w, w.time)
            w.road.act()
            w.road.step(dt)
            contacts.extend(w.road.new_contacts)
            self._tick += 1
            self._despawn()
        control_dt = 1.0 / cfg.control_hz
        vel = ego.velocity.copy()
        self._last_accel = (vel - self._prev_vel) / control_dt
        self._last_yaw_rate = _wrap(ego.heading - self._prev_yaw) / control_dt
        self._prev_vel, self._prev_yaw = vel, float(ego.heading)

        n_pass = w.tracker.update(ego.position)
        dest = w.tracker.done
        for c in contacts:
            events.append({"type": "collision", "actor_id": int(c.actor_id), "actor_class": c.actor_class.name.lower(),
                           "ego_speed": c.ego_speed, "x": float(c.position[0]), "y": float(c.position[1]),
                           "time": w.time})
        events.extend(self._update_rule_trackers())
        lane = ego.lane
        s, lat = lane.local_coordinates(ego.position)
        h = lane.heading_at(s)
        v_par = float(vel @ np.array([np.cos(h), np.sin(h)]))
        v_perp = float(vel @ np.array([-np.sin(h), np.cos(h)]))
        col_speed = max((c.ego_speed for c in contacts), default=0.0)
        raw = {"n_pass": float(n_pass), "dest_reached": float(dest), "v_parallel": v_par, "v_perp": v_perp,
               "d_perp": float(abs(lat)), "collision": float(bool(contacts)), "collision_speed": float(col_speed)}
        terms = reward_terms(raw, cfg.rewards)
        reward = float(sum(terms.values()))

        terminated = truncated = False
        if dest:
            events.append({"type": "route_completed", "time": w.time})
            terminated = True
        if contacts and cfg.collision_ends_episode:
            terminated = True
        if w.tracker.distance_to_route(ego.position) > cfg.route_deviation_m:
            events.append({"type": "route_deviation", "time": w.time})
            terminated = True
        self._stopped_time = self._stopped_time + control_dt if ego.speed < 0.1 else 0.0
        if self._stopped_time >= cfg.blocked_seconds:
            events.append({"type": "agent_blocked", "time": w.time})
            truncated = True
        if w.time >= self.route_time_limit:
            events.append({"type": "route_timeout", "time": w.time})
            truncated = True
        if self._tick >= cfg.max_ticks:
            events.append({"type": "tick_cap", "time": w.time})
            truncated = True
        truncated = truncated and not terminated
        self._ended = terminated or truncated
        obs = self._observe()
        info = self._info(raw, events, terms=terms)
        return obs, reward, terminated, truncated, info

    @property
    def route_time_limit(self) -> float:
        """Route timeout: the route at 3 m/s plus 20 s, capped by the tick cap."""
        return min(self.world.route.length / 3.0 + 20.0, self.config.max_ticks / self.config.sim_hz)

    def render(self):
        if self.render_mode != "rgb_array" or self.world is None:
            return None
        from .render_bev import render_bev

        obs = self._observe()
        cams = obs["images"]
        n, hh, ww, _ = cams.shape
        cols = 3 if n > 3 else n
        rows = int(np.ceil(n / cols))
        atlas = np.zeros((rows * hh, cols * ww, 3), np.uint8)
        for k in range(n):
            r, c = divmod(k, cols)
            atlas[r * hh:(r + 1) * hh, c * ww:(c + 1) * ww] = cams[k]
        bev = render_bev(self._static, self._boxes(include_ego=False), self._ego_pose(), extent_m=40.0,
                         pixels=atlas.shape[0], route=self.world.route.points)
        return np.concatenate([atlas, bev], axis=1)

    def close(self):
        if self._renderer is not None:
            self._renderer.release()
            self._renderer = None

    # ------------------------------------------------------------------------------------------ internals
    def _despawn(self) -> None:
        """Remove background vehicles that drove off the end of the network (they would leave the map)."""
        road = self.world.road
        keep = []
        for v in road.vehicles:
            if isinstance(v, TrafficVehicle):
                lane = road.network.get_lane(v.lane_index)
                s = lane.local_coordinates(v.position)[0]
                if s > lane.length + 5.0 and not road.network.graph.get(v.lane_index[1]):
                    continue
            keep.append(v)
        road.vehicles = keep

    def _ego_pose(self) -> EgoPose:
        e = self.world.ego
        return EgoPose(float(e.position[0]), float(e.position[1]), float(e.heading))

    def _boxes(self, include_ego: bool = False) -> Boxes:
        w = self.world
        centers, sizes, yaws, colors, sems = [], [], [], [], []
        owners: list[int] = []  # actor id of each box (-1 for lights and signs); see `box_owners`
        owner = [-1]

        def add(xy, z, size, yaw, rgb, sem):
            owners.append(owner[0])
            centers.append((xy[0], xy[1], z))
            sizes.append(size)
            yaws.append(yaw)
            colors.append(rgb)
            sems.append(int(sem))

        for v in w.road.vehicles:
            if v is w.ego and not include_ego:
                continue
            owner[0] = v.actor_id
            add(v.position, v.height / 2, (v.LENGTH, v.WIDTH, v.height), v.heading, v.color, Semantic.VEHICLE)
            if getattr(v, "actor_class", None) == ActorClass.EMERGENCY:
                flash = (1.0, 0.1, 0.1) if int(w.time * 4) % 2 else (0.1, 0.3, 1.0)
                add(v.position, v.height + 0.15, (0.6, 1.4, 0.3), v.heading, flash, Semantic.VEHICLE)
        for o in w.road.objects:
            owner[0] = o.actor_id
            if isinstance(o, Pedestrian):
                add(o.position, o.height / 2, (o.LENGTH, o.WIDTH, o.height), o.heading, o.color, Semantic.PEDESTRIAN)
            elif isinstance(o, StaticObstacle):
                sem = o.semantic if o.semantic is not None else Semantic.OBSTACLE
                add(o.position, o.height / 2, (o.LENGTH, o.WIDTH, o.height), o.heading, o.color, sem)
        owner[0] = -1
        for light in w.road.rules.lights:
            st = light.state(w.time)
            lane = w.road.network.get_lane(light.lane_index)
            yaw = lane.heading_at(light.s_stop)
            add(light.head_xy, 1.5, (0.15, 0.15, 3.0), yaw, (0.25, 0.25, 0.25), Semantic.TRAFFIC_LIGHT)
            add(light.head_xy, 3.2, (0.35, 0.35, 0.9), yaw, LIGHT_RGB[st], Semantic.TRAFFIC_LIGHT)
        for sign in w.road.rules.signs:
            lane = w.road.network.get_lane(sign.lane_index)
            yaw = lane.heading_at(sign.s_stop)
            add(sign.head_xy, 1.0, (0.1, 0.1, 2.0), yaw, (0.5, 0.5, 0.5), Semantic.TRAFFIC_SIGN)
            add(sign.head_xy, 2.2, (0.1, 0.8, 0.8), yaw, (0.85, 0.05, 0.05), Semantic.TRAFFIC_SIGN)
        self.box_owners = owners
        if not centers:
            return Boxes.empty()
        f = np.float32
        return Boxes(np.asarray(centers, f), np.asarray(sizes, f), np.asarray(yaws, f), np.asarray(colors, f),
                     np.asarray(sems, np.uint8))

    def _render_cameras(self):
        cfg = self.config
        n, h, w = cfg.num_cameras, cfg.image_height, cfg.image_width
        if not cfg.render_cameras:
            return np.zeros((n, h, w, 3), np.uint8), (np.zeros((n, h, w), np.uint8) if cfg.render_semantic else None)
        if self._renderer is None:
            from .render_gl import MultiCameraRenderer

            self._renderer = MultiCameraRenderer(self.rig)
            self._renderer.set_static(self._static)
        out = self._renderer.render(self._ego_pose(), self._boxes(), semantic=cfg.render_semantic)
        return out.rgb, out.semantic

    def _observe(self) -> dict:
        w, cfg = self.world, self.config
        rgb, sem = self._render_cameras()
        k = w.tracker.lookahead(cfg.target_point_distance)
        tp = to_ego_frame(w.route.points[k][None], w.ego.position, w.ego.heading)[0]
        obs = {
            "images": rgb,
            "speed": np.array([w.ego.speed], np.float32),
            "command": int(w.route.commands[k]) - 1,
            "target_point": tp.astype(np.float32),
        }
        if cfg.render_semantic:
            obs["semantic"] = sem
        return obs

    def _raw_zero(self) -> dict:
        return {k: 0.0 for k in RAW_NAMES}

    def _update_rule_trackers(self, init: bool = False) -> list[dict]:
        """Red-light and stop-sign infractions of the ego, emergency-vehicle blocking and scenario timeout."""
        w = self.world
        ego = w.ego
        events = []
        for light in w.road.rules.lights:
            lane = w.road.network.get_lane(light.lane_index)
            s, lat = lane.local_coordinates(ego.position)
            side = s - light.s_stop
            prev = self._light_side.get(light.light_id)
            if (not init and prev is not None and prev < 0 <= side and abs(lat) < lane.width_at(s) / 2 + 0.5
                    and light.state(w.time) == RED):
                events.append({"type": "red_light", "light_id": light.light_id, "time": w.time,
                               "x": float(ego.position[0]), "y": float(ego.position[1])})
            self._light_side[light.light_id] = side
        for sign in w.road.rules.signs:
            lane = w.road.network.get_lane(sign.lane_index)
            s, lat = lane.local_coordinates(ego.position)
            on_lane = abs(lat) < lane.width_at(s) / 2 + 0.5
            gap = sign.s_stop - s
            if on_lane and 0.0 <= gap <= 6.0 + ego.LENGTH / 2:
                self._stop_min_speed[sign.sign_id] = min(self._stop_min_speed.get(sign.sign_id, np.inf), ego.speed)
            key = -sign.sign_id
            prev = self._light_side.get(key)
            side = s - sign.s_stop
            if not init and prev is not None and prev < 0 <= side and on_lane:
                if self._stop_min_speed.get(sign.sign_id, np.inf) > 0.5:
                    events.append({"type": "stop_sign", "sign_id": sign.sign_id, "time": w.time,
                                   "x": float(ego.position[0]), "y": float(ego.position[1])})
            self._light_side[key] = side
        ev_id = w.scenario.emergency_vehicle_id
        if ev_id is not None and not init:
            ev = next((v for v in w.road.vehicles if getattr(v, "actor_id", None) == ev_id), None)
            if ev is not None:
                rel = to_ego_frame(ev.position[None], ego.position, ego.heading)[0]
                if -40.0 < rel[0] < 0.0 and abs(rel[1]) < 2.0:  # within a following distance, same lane
                    self._ev_blocked_time += 1.0 / self.config.control_hz
                if self._ev_blocked_time > 6.0 and not self._ev_event_sent:
                    self._ev_event_sent = True
                    events.append({"type": "yield_emergency_vehicle", "actor_id": ev_id, "time": w.time})
        sc = w.scenario
        if (not init and sc.scenario_distance is not None and not self._scenario_timeout_sent
                and w.time > sc.scenario_timeout):
            k = min(w.tracker.next_index, len(w.route.cumdist) - 1)
            if w.route.cumdist[k] < sc.scenario_distance:
                self._scenario_timeout_sent = True
                events.append({"type": "scenario_timeout", "time": w.time})
        return events

    def agents_state(self) -> tuple[np.ndarray, list]:
        """(A, len(AGENT_FEATURES)) float32 array of every actor but the ego, and the actor objects."""
        actors = self.world.actors()
        if not actors:
            return np.zeros((0, len(AGENT_FEATURES)), np.float32), []
        rows = []
        for a in actors:
            vel = a.velocity if hasattr(a, "velocity") else np.zeros(2)
            cls = getattr(a, "actor_class", ActorClass.STATIC)
            rows.append((a.actor_id, int(cls), a.position[0], a.position[1], a.heading, a.speed, vel[0], vel[1],
                         a.LENGTH, a.WIDTH))
        return np.asarray(rows, np.float32), actors

    def _nearest_agents(self) -> tuple[np.ndarray, np.ndarray]:
        """The `max_agents` actors nearest the ego, (max_agents, len(AGENT_FEATURES)) zero-padded, and their mask.
        Fixed shapes keep `info` stackable by gymnasium's vector environments and datasets."""
        a_max = self.config.relevance.max_agents
        agents, _ = self.agents_state()
        out = np.zeros((a_max, len(AGENT_FEATURES)), np.float32)
        mask = np.zeros(a_max, bool)
        if len(agents):
            ego = self.world.ego
            d = np.hypot(agents[:, 2] - ego.position[0], agents[:, 3] - ego.position[1])
            keep = np.argsort(d, kind="stable")[:a_max]
            out[:len(keep)] = agents[keep]
            mask[:len(keep)] = True
        return out, mask

    def _info(self, raw: dict, events: list, terms: dict | None = None, init: bool = False) -> dict:
        w, cfg = self.world, self.config
        ego = w.ego
        terms = terms if terms is not None else reward_terms(raw, cfg.rewards)
        agents, mask = self._nearest_agents()
        h = float(ego.heading)
        fwd = np.array([np.cos(h), np.sin(h), 0.0])
        right = np.array([-np.sin(h), np.cos(h), 0.0])
        acc = np.array([self._last_accel[0], self._last_accel[1], 0.0])
        dist_lbl, ttc_lbl = relevance_labels(ego.position, ego.velocity, agents[:, 2:4], agents[:, 6:8],
                                             cfg.relevance)
        dist_lbl &= mask
        ttc_lbl &= mask
        grid_args = (agents[:, 2:4], agents[:, 4], agents[:, 8:10], ego.position, h, cfg.relevance)
        lane_s, lane_lat = ego.lane.local_coordinates(ego.position)
        # Lane membership by position alone (a car pulling into the oncoming lane is in that lane whatever its
        # heading); outside the route lanes = off every lane, or on a lane of a road the route does not use.
        in_junction = any(j.contains(ego.position) for j in w.scenario.layout.junctions)
        pos_lane_index = w.road.closest_lane_index(ego.position, None)
        pos_lane = w.road.network.get_lane(pos_lane_index)
        on_road = in_junction or pos_lane.on_lane(ego.position, margin=0.5)
        outside = (not on_road) or ((pos_lane_index[0], pos_lane_index[1]) not in self._route_edges and not in_junction)
        return {
            "scenario": w.scenario.name,
            "route_seed": self.route_seed,
            "abilities": list(w.scenario.abilities),
            "time": w.time,
            "tick": self._tick,
            "reward_terms": {**terms, **raw},
            "events": events,
            "ego": {
                "x": float(ego.position[0]), "y": float(ego.position[1]), "yaw": h, "speed": float(ego.speed),
                "velocity": np.array([ego.velocity[0], ego.velocity[1], 0.0]),
                "acceleration": acc, "angular_velocity": np.array([0.0, 0.0, self._last_yaw_rate]),
                "forward": fwd, "right": right, "control": ego.control.copy(),
                "lane_index": list(ego.lane_index), "lane_offset": float(lane_lat),
            },
            "agents": agents,
            "agents_mask": mask,
            "relevance": {"distance": dist_lbl, "ttc": ttc_lbl,
                          "grid_distance": rasterize(dist_lbl, *grid_args),
                          "grid_ttc": rasterize(ttc_lbl, *grid_args)},
            "route": {"completion": w.tracker.completion, "next_index": w.tracker.next_index,
                      "length": w.route.length, "distance_to_route": w.tracker.distance_to_route(ego.position)},
            "flags": {"outside_route_lanes": bool(outside), "off_road": bool(not on_road),
                      "in_junction": bool(in_junction)},
        }

    def ego_vector(self, info: dict) -> np.ndarray:
        """The per-step `ego` row recorded in datasets (columns: EGO_FEATURES)."""
        e = info["ego"]
        return np.array([e["x"], e["y"], e["yaw"], e["speed"], e["velocity"][0], e["velocity"][1],
                         e["acceleration"][0], e["acceleration"][1], e["angular_velocity"][2], e["control"][0],
                         e["control"][1], e["lane_offset"]], np.float32)
