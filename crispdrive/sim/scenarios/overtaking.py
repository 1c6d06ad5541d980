"""Overtaking scenarios: a parked obstacle, a construction zone on a two-way road with oncoming traffic, an
accident (Bench2Drive: ParkedObstacle / ConstructionObstacleTwoWays / Accident)."""

from __future__ import annotations


from ..roads import LANE_WIDTH, two_way_road, straight_road
from ..route import RouteSegment
from ..rules import TrafficRules
from ..scene import Semantic
from .base import ExpertHints, FlowSource, ScenarioInstance, ScenarioType, spawn_flow, spawn_obstacle

CONE_RGB = (1.0, 0.45, 0.0)
BARRIER_RGB = (0.95, 0.95, 0.2)


class ParkedObstacle(ScenarioType):
    name = "ParkedObstacle"
    abilities = ("overtaking",)
    bench2drive = ("ParkedObstacle",)
    description = "A car parked half in the ego's lane; pass it using the free left lane."

    def build(self, rng, seed):
        layout = straight_road(2, 260.0, 12.0)
        lane = ("s0", "s1", 1)
        route = [RouteSegment(lane, 10.0, 240.0)]
        s_obs = float(rng.uniform(90.0, 120.0))

        def populate(world, rng):
            ln = layout.lane(lane)
            spawn_obstacle(world, ln.position(s_obs, 0.6), 0.0, length=4.6, width=1.9, height=1.5,
                           color=(0.2, 0.3, 0.6), kind="parked_car", semantic=Semantic.VEHICLE)
            spawn_flow(world, ("s0", "s1", 0), 0.0, 220.0, 11.0, rng, gap=(35.0, 70.0), keep_clear=(0.0, 30.0))

        return ScenarioInstance(self.name, seed, self.abilities, layout, TrafficRules(), lane, 10.0, 9.0, route,
                                populate, hints=ExpertHints(overtake_lane_offset=-LANE_WIDTH, cruise_speed=11.0),
                                scenario_distance=s_obs + 20.0, scenario_timeout=60.0, description=self.description)


class ConstructionZoneTwoWays(ScenarioType):
    name = "ConstructionZoneTwoWays"
    abilities = ("overtaking",)
    bench2drive = ("ConstructionObstacleTwoWays",)
    description = "Cones and a barrier close the ego's lane of a two-way road; pass in the oncoming lane in a gap."

    def build(self, rng, seed):
        layout = two_way_road(280.0, 11.0)
        lane = ("f0", "f1", 0)
        route = [RouteSegment(lane, 10.0, 260.0)]
        s0 = float(rng.uniform(100.0, 125.0))

        def populate(world, rng):
            ln = layout.lane(lane)
            spawn_obstacle(world, ln.position(s0, 0.0), 0.0, length=0.4, width=2.8, height=1.0, color=BARRIER_RGB,
                           kind="barrier")
            for k in range(5):
                spawn_obstacle(world, ln.position(s0 + 2.0 + 3.0 * k, -1.2 + 0.1 * k), 0.0, length=0.4, width=0.4,
                               height=0.7, color=CONE_RGB, kind="cone")
                spawn_obstacle(world, ln.position(s0 + 2.0 + 3.0 * k, 1.2), 0.0, length=0.4, width=0.4,
                               height=0.7, color=CONE_RGB, kind="cone")
            onc = ("b1", "b0", 0)
            spawn_flow(world, onc, 0.0, 200.0, 9.0, rng, gap=(80.0, 160.0))
            world.hooks.append(FlowSource(onc, 2.0, 9.0, rng, gap_time=(10.0, 18.0), until=60.0))

        return ScenarioInstance(self.name, seed, self.abilities, layout, TrafficRules(), lane, 10.0, 8.0, route,
                                populate, extra_route_lanes=[("b1", "b0", 0)],
                                hints=ExpertHints(overtake_lane_offset=-LANE_WIDTH, overtake_opposite=True,
                                                  cruise_speed=10.0),
                                scenario_distance=s0 + 35.0, scenario_timeout=80.0, description=self.description)


class Accident(ScenarioType):
    name = "Accident"
    abilities = ("overtaking",)
    bench2drive = ("Accident",)
    description = "Two crashed cars and a warning triangle block the ego's lane; change to the left lane to pass."

    def build(self, rng, seed):
        layout = straight_road(2, 260.0, 13.0)
        lane = ("s0", "s1", 1)
        route = [RouteSegment(lane, 10.0, 240.0)]
        s_acc = float(rng.uniform(100.0, 130.0))

        def populate(world, rng):
            ln = layout.lane(lane)
            spawn_obstacle(world, ln.position(s_acc - 9.0, 0.0), 0.0, length=0.5, width=0.5, height=0.5,
                           color=(1.0, 0.1, 0.1), kind="warning_triangle")
            spawn_obstacle(world, ln.position(s_acc, 0.2), 0.35, length=4.6, width=1.9, height=1.5,
                           color=(0.7, 0.7, 0.7), kind="crashed_car", semantic=Semantic.VEHICLE)
            spawn_obstacle(world, ln.position(s_acc + 4.5, -0.2), -0.5, length=4.6, width=1.9, height=1.5,
                           color=(0.5, 0.1, 0.1), kind="crashed_car", semantic=Semantic.VEHICLE)
            spawn_flow(world, ("s0", "s1", 0), 0.0, 220.0, 12.0, rng, gap=(35.0, 70.0), keep_clear=(0.0, 30.0))

        return ScenarioInstance(self.name, seed, self.abilities, layout, TrafficRules(), lane, 10.0, 9.0, route,
                                populate, hints=ExpertHints(overtake_lane_offset=-LANE_WIDTH, cruise_speed=12.0),
                                scenario_distance=s_acc + 25.0, scenario_timeout=60.0, description=self.description)
