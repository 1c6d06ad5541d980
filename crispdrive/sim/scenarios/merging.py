"""Merging scenarios: on-ramp merge, highway exit, unprotected left turn into a flow, lane change into slow
traffic (Bench2Drive: EnterActorFlow / MergerIntoSlowTraffic / HighwayExit / NonSignalizedJunctionLeftTurn)."""

from __future__ import annotations

import numpy as np

from ..roads import exit_road, four_way_junction, merge_road, straight_road
from ..route import Command, RouteSegment
from ..rules import TrafficRules
from .base import ExpertHints, FlowSource, ScenarioInstance, ScenarioType, YieldPoint, junction_route, spawn_flow


class HighwayMerge(ScenarioType):
    name = "HighwayMerge"
    abilities = ("merging",)
    bench2drive = ("EnterActorFlow", "HighwayCutIn")
    description = "Join a two-lane highway from an on-ramp whose acceleration lane ends; find a gap in lane 1."

    def build(self, rng, seed):
        layout = merge_road(speed_limit=18.0)
        route = [
            RouteSegment(("j", "k", 0), 5.0, layout.lane(("j", "k", 0)).length),
            RouteSegment(("k", "b", 0), 0.0, layout.lane(("k", "b", 0)).length),
            RouteSegment(("b", "c", 2), 0.0, 25.0),
            RouteSegment(("b", "c", 1), 25.0, 80.0),
            RouteSegment(("c", "d", 1), 0.0, 110.0),
        ]
        speed = float(rng.uniform(13.0, 16.0))

        def populate(world, rng):
            for lane_id, gap in ((0, (30.0, 55.0)), (1, (28.0, 50.0))):
                spawn_flow(world, ("a", "b", lane_id), 0.0, 105.0, speed, rng, gap=gap)
            world.hooks.append(FlowSource(("a", "b", 1), 2.0, speed, rng, gap_time=(2.2, 3.5)))

        return ScenarioInstance(self.name, seed, self.abilities, layout, TrafficRules(), ("j", "k", 0), 5.0, 12.0,
                                route, populate, hints=ExpertHints(cruise_speed=16.0),
                                scenario_distance=200.0, scenario_timeout=60.0, description=self.description)


class HighwayExit(ScenarioType):
    name = "HighwayExit"
    abilities = ("merging",)
    bench2drive = ("HighwayExit",)
    description = "Cross two lanes of a three-lane highway to take the exit lane on the right."

    def build(self, rng, seed):
        layout = exit_road(speed_limit=18.0)
        arc_len = layout.lane(("c", "x", 0)).length
        route = [
            RouteSegment(("a", "b", 0), 10.0, 35.0),
            RouteSegment(("a", "b", 1), 35.0, 75.0),
            RouteSegment(("a", "b", 2), 75.0, 100.0),
            RouteSegment(("b", "c", 2), 0.0, 30.0),
            RouteSegment(("b", "c", 3), 30.0, 80.0),
            RouteSegment(("c", "x", 0), 0.0, arc_len, Command.RIGHT),
            RouteSegment(("x", "y", 0), 0.0, 50.0),
        ]
        speed = float(rng.uniform(12.0, 15.0))

        def populate(world, rng):
            for lane_id in (0, 1, 2):
                spawn_flow(world, ("a", "b", lane_id), 0.0, 160.0, speed * (1.0 - 0.12 * lane_id), rng,
                           gap=(18.0, 40.0), keep_clear=(0.0, 22.0),
                           route_fn=lambda i=lane_id: [("a", "b", i), ("b", "c", i), ("c", "d", i)])

        return ScenarioInstance(self.name, seed, self.abilities, layout, TrafficRules(), ("a", "b", 0), 10.0, 13.0,
                                route, populate, hints=ExpertHints(cruise_speed=15.0),
                                scenario_distance=180.0, scenario_timeout=60.0, description=self.description)


class UnprotectedLeftTurn(ScenarioType):
    name = "UnprotectedLeftTurn"
    abilities = ("merging", "traffic_sign")
    bench2drive = ("NonSignalizedJunctionLeftTurn",)
    description = "Turn left at an uncontrolled junction across a flow of oncoming traffic that has priority."

    def build(self, rng, seed):
        layout = four_way_junction(speed_limit=11.0)
        j = layout.junctions[0]
        ego_in, ego_out = 2, 3  # from -x heading +x, turn left towards -y
        assert j.turn(ego_in, ego_out) == "left"
        lin = layout.lane(j.incoming[ego_in])
        route = junction_route(layout, ego_in, ego_out, 40.0, 60.0)
        onc_in, onc_out = 0, 2
        onc_route = [j.incoming[onc_in], j.connector(onc_in, onc_out), j.outgoing[onc_out]]
        speed = float(rng.uniform(9.0, 11.0))
        conflict = j.center + np.array([2.0, -2.0])
        yp = YieldPoint(j.incoming[ego_in], lin.length - 1.0,
                        [j.incoming[onc_in], j.connector(onc_in, onc_out)], conflict)

        def populate(world, rng):
            # The oncoming flow has priority and takes it: it does not brake for a car turning across it.
            for v in spawn_flow(world, j.incoming[onc_in], 5.0, 95.0, speed, rng, gap=(16.0, 70.0),
                                route_fn=lambda: list(onc_route)):
                v.ignores_crossing = True
            world.hooks.append(FlowSource(j.incoming[onc_in], 2.0, speed, rng, gap_time=(1.8, 7.0), until=40.0,
                                          route=onc_route, ignores_crossing=True))

        return ScenarioInstance(self.name, seed, self.abilities, layout, TrafficRules(), j.incoming[ego_in], 40.0,
                                8.0, route, populate, hints=ExpertHints(yield_points=[yp], cruise_speed=10.0),
                                scenario_distance=90.0, scenario_timeout=60.0, description=self.description)


class LaneChangeSlowTraffic(ScenarioType):
    name = "LaneChangeSlowTraffic"
    abilities = ("merging",)
    bench2drive = ("MergerIntoSlowTraffic", "SequentialLaneChange")
    description = "Move from the fast left lane into a dense, slow right lane before the route needs it."

    def build(self, rng, seed):
        layout = straight_road(3, 300.0, 15.0, segments=3)
        route = [
            RouteSegment(("s0", "s1", 0), 10.0, 45.0),
            RouteSegment(("s0", "s1", 1), 45.0, 100.0),
            RouteSegment(("s1", "s2", 1), 0.0, 20.0),
            RouteSegment(("s1", "s2", 2), 20.0, 100.0),
            RouteSegment(("s2", "s3", 2), 0.0, 90.0),
        ]
        slow = float(rng.uniform(6.0, 8.0))

        def populate(world, rng):
            spawn_flow(world, ("s0", "s1", 2), 0.0, 100.0, slow, rng, gap=(16.0, 26.0),
                       route_fn=lambda: [("s0", "s1", 2), ("s1", "s2", 2), ("s2", "s3", 2)])
            spawn_flow(world, ("s0", "s1", 1), 0.0, 100.0, 10.0, rng, gap=(30.0, 50.0), keep_clear=(0.0, 25.0))
            spawn_flow(world, ("s0", "s1", 0), 40.0, 100.0, 14.0, rng, gap=(45.0, 70.0))

        return ScenarioInstance(self.name, seed, self.abilities, layout, TrafficRules(), ("s0", "s1", 0), 10.0, 11.0,
                                route, populate, hints=ExpertHints(cruise_speed=12.0),
                                scenario_distance=200.0, scenario_timeout=70.0, description=self.description)
