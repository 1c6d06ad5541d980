"""Traffic-sign scenarios: a signalised junction (straight, left or right by seed) and a stop sign
(Bench2Drive: SignalizedJunctionLeftTurn / RightTurn / straight junction routes, T_Junction stop signs)."""

from __future__ import annotations


from ..roads import RoadLayout, four_way_junction
from ..rules import TrafficLight, TrafficRules
from .base import (ExpertHints, FlowSource, ScenarioInstance, ScenarioType, YieldPoint, junction_route,
                   spawn_flow, stop_sign_at)

def add_junction_lights(layout: RoadLayout, rules: TrafficRules, green: float, yellow: float, all_red: float,
                        first_arm: int, offset: float) -> list[TrafficLight]:
    """One light per incoming arm, protected phases in round-robin order starting with `first_arm` at `offset`
    (each arm has all its movements alone: no conflicting greens)."""
    j = layout.junctions[0]
    phase = green + yellow + all_red
    cycle = 4 * phase
    lights = []
    for k in range(4):
        arm = (first_arm + k) % 4
        lane_index = j.incoming[arm]
        lane = layout.lane(lane_index)
        s_stop = lane.length - 1.0
        head = lane.position(s_stop, lane.width_at(s_stop) / 2 + 1.0)
        light = TrafficLight(len(rules.lights) + 1, lane_index, s_stop, green, yellow, cycle, offset + k * phase, head)
        rules.lights.append(light)
        layout.stop_lines.append((lane_index, s_stop))
        lights.append(light)
    return lights


class SignalizedJunction(ScenarioType):
    name = "SignalizedJunction"
    abilities = ("traffic_sign",)
    bench2drive = ("SignalizedJunctionLeftTurn", "SignalizedJunctionRightTurn", "VanillaSignalizedTurn")
    description = "Cross a four-way junction with protected-phase traffic lights: straight, left or right by seed."

    def build(self, rng, seed):
        layout = four_way_junction(speed_limit=11.0)
        j = layout.junctions[0]
        rules = TrafficRules()
        ego_in = 2
        ego_out = int(rng.choice([0, 1, 3]))
        turn = j.turn(ego_in, ego_out)
        # Phase timing by seed: the ego meets a red light on some seeds, a green on others.
        offset = float(rng.uniform(-30.0, 6.0))
        add_junction_lights(layout, rules, green=10.0, yellow=3.0, all_red=2.0, first_arm=ego_in, offset=offset)
        lin = layout.lane(j.incoming[ego_in])
        route = junction_route(layout, ego_in, ego_out, lin.length - 70.0, 60.0)
        abilities = ("traffic_sign",) + (("merging",) if turn != "straight" else ())

        def populate(world, rng):
            for arm in (0, 1, 3):
                out = (arm + 2) % 4 if rng.random() < 0.7 else (arm + 3) % 4
                rt = [j.incoming[arm], j.connector(arm, out), j.outgoing[out]]
                spawn_flow(world, j.incoming[arm], 20.0, 100.0, 9.0, rng, gap=(25.0, 45.0),
                           route_fn=lambda rt=rt: list(rt))
                world.hooks.append(FlowSource(j.incoming[arm], 2.0, 9.0, rng, gap_time=(4.0, 8.0), until=60.0,
                                              route=rt))

        return ScenarioInstance(self.name, seed, abilities, layout, rules, j.incoming[ego_in], lin.length - 70.0,
                                8.0, route, populate, hints=ExpertHints(cruise_speed=10.0), scenario_distance=100.0,
                                scenario_timeout=90.0, description=f"{self.description} This route: {turn}.")


class StopSignJunction(ScenarioType):
    name = "StopSign"
    abilities = ("traffic_sign",)
    bench2drive = ("T_Junction", "NonSignalizedJunctionRightTurn", "VanillaNonSignalizedTurn")
    description = "Stop at a stop sign on the minor road, then cross or turn when the main road is clear."

    def build(self, rng, seed):
        layout = four_way_junction(speed_limit=11.0)
        j = layout.junctions[0]
        rules = TrafficRules()
        ego_in = 2
        ego_out = int(rng.choice([0, 1, 3]))
        turn = j.turn(ego_in, ego_out)
        main_arms = (1, 3)
        priority = [j.incoming[a] for a in main_arms] + [j.connector(a, (a + 2) % 4) for a in main_arms]
        sign = stop_sign_at(rules, 1, layout, j.incoming[ego_in], priority, j.center)
        stop_sign_at(rules, 2, layout, j.incoming[0], priority, j.center)
        lin = layout.lane(j.incoming[ego_in])
        route = junction_route(layout, ego_in, ego_out, lin.length - 60.0, 60.0)
        yp = YieldPoint(j.incoming[ego_in], sign.s_stop, priority, j.center, must_stop=True, sign_id=sign.sign_id)
        abilities = ("traffic_sign",) + (("merging",) if turn != "straight" else ())

        def populate(world, rng):
            for arm in main_arms:
                out = (arm + 2) % 4
                rt = [j.incoming[arm], j.connector(arm, out), j.outgoing[out]]
                spawn_flow(world, j.incoming[arm], 10.0, 100.0, 10.0, rng, gap=(45.0, 100.0),
                           route_fn=lambda rt=rt: list(rt))
                world.hooks.append(FlowSource(j.incoming[arm], 2.0, 10.0, rng, gap_time=(7.0, 14.0), until=40.0,
                                              route=rt))

        return ScenarioInstance(self.name, seed, abilities, layout, rules, j.incoming[ego_in], lin.length - 60.0,
                                8.0, route, populate, hints=ExpertHints(yield_points=[yp], cruise_speed=10.0),
                                scenario_distance=90.0, scenario_timeout=60.0,
                                description=f"{self.description} This route: {turn}.")
