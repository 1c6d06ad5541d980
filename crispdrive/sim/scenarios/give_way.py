"""Give-way scenarios: let an emergency vehicle pass from behind, and make room for an oncoming vehicle that
invades the ego's lane (Bench2Drive: YieldToEmergencyVehicle / InvadingTurn)."""

from __future__ import annotations

from ..actors import ActorClass
from ..roads import straight_road, two_way_road
from ..route import RouteSegment
from ..rules import TrafficRules
from .base import ExpertHints, ScenarioInstance, ScenarioType, spawn_flow, spawn_vehicle


class YieldToEmergencyVehicle(ScenarioType):
    name = "YieldToEmergencyVehicle"
    abilities = ("give_way",)
    bench2drive = ("YieldToEmergencyVehicle",)
    description = "An ambulance approaches fast from behind in the ego's lane; move over and let it pass."

    def build(self, rng, seed):
        layout = straight_road(2, 380.0, 12.0)
        lane = ("s0", "s1", 0)
        route = [RouteSegment(lane, 60.0, 360.0)]
        gap_behind = float(rng.uniform(50.0, 60.0))
        ev_speed = float(rng.uniform(25.0, 28.0))
        inst = ScenarioInstance(self.name, seed, self.abilities, layout, TrafficRules(), lane, 60.0, 9.0, route,
                                lambda w, r: None, hints=ExpertHints(cruise_speed=10.0), scenario_distance=250.0,
                                scenario_timeout=80.0, description=self.description)

        def populate(world, rng):
            ev = spawn_vehicle(world, lane, 60.0 - gap_behind, ev_speed, rng=rng, ignore_lights=True,
                               color=(0.95, 0.95, 0.95), length=5.6, width=2.1, height=2.3)
            ev.actor_class = ActorClass.EMERGENCY
            ev.ACC_MAX = 8.0  # an ambulance brakes hard rather than run into a car that does not make way
            ev.ignore_speed_limit = True
            inst.emergency_vehicle_id = ev.actor_id
            spawn_flow(world, ("s0", "s1", 1), 90.0, 360.0, 8.0, rng, gap=(45.0, 80.0))

        inst.populate = populate
        return inst


class InvadingOncoming(ScenarioType):
    name = "InvadingOncoming"
    abilities = ("give_way",)
    bench2drive = ("InvadingTurn",)
    description = "An oncoming car cuts across the centre line into the ego's lane; move right and slow down."

    def build(self, rng, seed):
        layout = two_way_road(260.0, 11.0, shoulder=2.0)
        lane = ("f0", "f1", 0)
        route = [RouteSegment(lane, 10.0, 240.0)]
        intrusion = float(rng.uniform(1.9, 2.5))
        s_start = float(rng.uniform(150.0, 190.0))

        def populate(world, rng):
            onc = ("b1", "b0", 0)
            ln = layout.lane(onc)
            s0 = ln.length - s_start
            spawn_vehicle(world, onc, s0, 9.0, rng=rng, lateral=-intrusion, color=(0.2, 0.2, 0.6))
            world.road.vehicles[-1].lateral_offset = -intrusion
            spawn_flow(world, onc, s0 + 35.0, 250.0, 9.0, rng, gap=(40.0, 70.0))

        return ScenarioInstance(self.name, seed, self.abilities, layout, TrafficRules(), lane, 10.0, 9.0, route,
                                populate, hints=ExpertHints(cruise_speed=10.0), scenario_distance=200.0,
                                scenario_timeout=60.0, description=self.description)
