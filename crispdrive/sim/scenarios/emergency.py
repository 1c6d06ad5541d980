"""Emergency-brake scenarios: lead vehicle hard brake, pedestrian crossing, cut-in, a crossing vehicle running a
red light (Bench2Drive: HardBreakRoute / PedestrianCrossing / StaticCutIn, ParkingCutIn / OppositeVehicleRunningRedLight)."""

from __future__ import annotations

import numpy as np

from ..actors import Script
from ..roads import four_way_junction, straight_road, two_way_road
from ..route import RouteSegment
from ..rules import TrafficRules
from .base import (ExpertHints, ScenarioInstance, ScenarioType, junction_route, spawn_flow, spawn_pedestrian,
                   spawn_vehicle)
from .traffic_sign import add_junction_lights


class HardBrake(ScenarioType):
    name = "HardBrake"
    abilities = ("emergency_brake",)
    bench2drive = ("HardBreakRoute",)
    description = "The car ahead brakes to a stop at about 7 m/s², waits, then drives on."

    def build(self, rng, seed):
        layout = straight_road(2, 300.0, 13.0)
        lane = ("s0", "s1", 1)
        route = [RouteSegment(lane, 10.0, 280.0)]
        t_brake = float(rng.uniform(4.0, 8.0))
        decel = float(rng.uniform(6.0, 8.0))

        def populate(world, rng):
            state = {"phase": "cruise", "t_stop": None}

            def update(v, t):
                if state["phase"] == "cruise" and t >= t_brake:
                    state["phase"] = "brake"
                if state["phase"] == "brake":
                    v.forced_accel = -decel
                    if v.speed < 0.05:
                        state["phase"], state["t_stop"] = "hold", t
                if state["phase"] == "hold":
                    v.forced_accel = -decel
                    if t - state["t_stop"] > 3.0:
                        state["phase"] = "go"
                        v.forced_accel = None

            spawn_vehicle(world, lane, 10.0 + float(rng.uniform(22.0, 30.0)), 11.0, rng=rng, script=Script(update),
                          color=(0.6, 0.1, 0.1))
            spawn_flow(world, ("s0", "s1", 0), 0.0, 250.0, 11.5, rng, gap=(14.0, 22.0))

        return ScenarioInstance(self.name, seed, self.abilities, layout, TrafficRules(), lane, 10.0, 10.0, route,
                                populate, hints=ExpertHints(cruise_speed=12.0), scenario_distance=150.0,
                                scenario_timeout=60.0, description=self.description)


class PedestrianCrossing(ScenarioType):
    name = "PedestrianCrossing"
    abilities = ("emergency_brake", "traffic_sign")
    bench2drive = ("PedestrianCrossing", "DynamicObjectCrossing")
    description = "Pedestrians step onto a zebra crossing as the ego approaches; stop and let them cross."

    def build(self, rng, seed):
        layout = two_way_road(240.0, 10.0)
        lane = ("f0", "f1", 0)
        route = [RouteSegment(lane, 10.0, 220.0)]
        s_cross = float(rng.uniform(100.0, 130.0))
        ln = layout.lane(lane)
        layout.crosswalks.append((ln.position(s_cross, 3.5), ln.position(s_cross, -7.5), 3.0))
        # Triggered on the ego's time to the crossing (so speeding does not outrun the pedestrians), and never
        # later than 30 m before it.
        trigger_time = float(rng.uniform(2.6, 3.4))
        n_peds = int(rng.integers(1, 3))

        def populate(world, rng):
            peds = []
            for k in range(n_peds):
                start = ln.position(s_cross + 0.8 * k, 3.6 + 1.0 * k)
                peds.append(spawn_pedestrian(world, start, -np.pi / 2, float(rng.uniform(1.2, 1.7)),
                                             stop_after=14.0 + k))
            spawn_flow(world, ("b1", "b0", 0), 0.0, 120.0, 9.0, rng, gap=(50.0, 90.0))

            def hook(w, t):
                if peds[0].start_time is None:
                    ego_s = ln.local_coordinates(w.ego.position)[0]
                    gap = s_cross - ego_s - 2.3
                    if gap < 30.0 or gap / max(w.ego.speed, 0.5) < trigger_time:
                        for k, p in enumerate(peds):
                            p.start_time = t + 0.6 * k

            world.hooks.append(hook)

        return ScenarioInstance(self.name, seed, self.abilities, layout, TrafficRules(), lane, 10.0, 9.0, route,
                                populate, hints=ExpertHints(cruise_speed=10.0), scenario_distance=s_cross + 10,
                                scenario_timeout=60.0, description=self.description)


class CutIn(ScenarioType):
    name = "CutIn"
    abilities = ("emergency_brake", "merging")
    bench2drive = ("StaticCutIn", "HighwayCutIn", "ParkingCutIn")
    description = "A car in the next lane cuts in close in front of the ego and brakes."

    def build(self, rng, seed):
        layout = straight_road(2, 300.0, 14.0)
        lane, side = ("s0", "s1", 1), ("s0", "s1", 0)
        route = [RouteSegment(lane, 10.0, 280.0)]
        cut_gap = float(rng.uniform(4.0, 8.0))  # bumper gap in front of the ego when the cut starts
        brake = float(rng.uniform(4.5, 6.0))

        def populate(world, rng):
            state = {"phase": "catch_up", "t": None}

            def update(v, t):
                ego = world.ego
                fwd = np.array([np.cos(ego.heading), np.sin(ego.heading)])
                ahead = float(np.dot(v.position - ego.position, fwd)) - (v.LENGTH + ego.LENGTH) / 2
                if state["phase"] == "catch_up":
                    # Match the ego's speed plus a margin so the cut happens whatever the ego's speed.
                    v.target_speed = max(ego.speed + 3.0, 6.0)
                    if ahead > cut_gap and t > 1.0:
                        state["phase"], state["t"] = "cut", t
                        v.target_lane_index = lane
                        v.target_speed = ego.speed
                if state["phase"] == "cut":
                    v.forced_accel = -brake if t - state["t"] < 1.8 else None
                    if t - state["t"] >= 1.8:
                        state["phase"] = "done"
                        v.target_speed = 10.0

            cutter = spawn_vehicle(world, side, 2.0, 12.0, rng=rng, script=Script(update),  # just behind the ego
                                   color=(0.9, 0.6, 0.1))
            cutter.ignore_speed_limit = True
            cutter.COMFORT_ACC_MAX = 3.5
            spawn_flow(world, side, 60.0, 250.0, 10.0, rng, gap=(25.0, 45.0))

        return ScenarioInstance(self.name, seed, self.abilities, layout, TrafficRules(), lane, 10.0, 12.0, route,
                                populate, hints=ExpertHints(cruise_speed=13.0), scenario_distance=150.0,
                                scenario_timeout=60.0, description=self.description)


class OppositeRedLightRunner(ScenarioType):
    name = "OppositeRedLightRunner"
    abilities = ("emergency_brake", "traffic_sign")
    bench2drive = ("OppositeVehicleRunningRedLight",)
    description = "The ego crosses a signalised junction on green; a crossing car runs its red light."

    def build(self, rng, seed):
        layout = four_way_junction(speed_limit=11.0)
        j = layout.junctions[0]
        rules = TrafficRules()
        ego_in, ego_out = 2, 0
        lin = layout.lane(j.incoming[ego_in])
        # Ego starts 60 m before the junction at ~9 m/s: it arrives at ~7 s. Its arm is green from t = 0 to 16 s.
        add_junction_lights(layout, rules, green=16.0, yellow=3.0, all_red=1.0, first_arm=ego_in, offset=0.0)
        route = junction_route(layout, ego_in, ego_out, lin.length - 60.0, 70.0)
        run_arm = int(rng.choice([1, 3]))
        run_out = (run_arm + 2) % 4
        run_speed = float(rng.uniform(10.0, 12.0))
        t_arrive = float(rng.uniform(6.0, 7.5))

        def populate(world, rng):
            lr = layout.lane(j.incoming[run_arm])
            s0 = max(lr.length - run_speed * t_arrive, 0.0)
            conflict = j.center.copy()

            def sync(v, t):
                # Arrive at the conflict point when the ego would, whatever the ego's speed (as Bench2Drive syncs
                # scenario actors to the ego), until the runner is committed (within 12 m of the junction).
                d_run = float(np.linalg.norm(conflict - v.position))
                d_ego = float(np.linalg.norm(conflict - world.ego.position))
                if d_run > j.half_size + 12.0 and d_ego > 1.0:
                    t_ego = d_ego / max(world.ego.speed, 2.0)
                    v.target_speed = float(np.clip(d_run / max(t_ego, 0.5), 4.0, 20.0))

            runner = spawn_vehicle(world, j.incoming[run_arm], s0, run_speed, rng=rng, ignore_lights=True,
                                   route=[j.incoming[run_arm], j.connector(run_arm, run_out), j.outgoing[run_out]],
                                   color=(0.85, 0.1, 0.1), script=Script(sync))
            runner.ignore_speed_limit = True
            runner.ACC_MAX = runner.COMFORT_ACC_MAX = 4.0
            spawn_flow(world, j.incoming[0], 40.0, 100.0, 9.0, rng, gap=(25.0, 40.0),
                       route_fn=lambda: [j.incoming[0], j.connector(0, 2), j.outgoing[2]])

        return ScenarioInstance(self.name, seed, self.abilities, layout, rules, j.incoming[ego_in],
                                lin.length - 60.0, 9.0, route, populate, hints=ExpertHints(cruise_speed=10.0),
                                scenario_distance=90.0, scenario_timeout=60.0, description=self.description)
