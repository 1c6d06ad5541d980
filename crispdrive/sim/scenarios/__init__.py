"""The scenario suite: 15 scenario types, each an analog of Bench2Drive scenarios, mapped to the five abilities."""

from __future__ import annotations

from .base import ABILITIES, ExpertHints, ScenarioInstance, ScenarioType, YieldPoint
from .emergency import CutIn, HardBrake, OppositeRedLightRunner, PedestrianCrossing
from .give_way import InvadingOncoming, YieldToEmergencyVehicle
from .merging import HighwayExit, HighwayMerge, LaneChangeSlowTraffic, UnprotectedLeftTurn
from .overtaking import Accident, ConstructionZoneTwoWays, ParkedObstacle
from .traffic_sign import SignalizedJunction, StopSignJunction

SCENARIO_TYPES: dict[str, ScenarioType] = {
    cls.name: cls()
    for cls in (
        HighwayMerge, HighwayExit, UnprotectedLeftTurn, LaneChangeSlowTraffic,
        ParkedObstacle, ConstructionZoneTwoWays, Accident,
        HardBrake, PedestrianCrossing, CutIn, OppositeRedLightRunner,
        YieldToEmergencyVehicle, InvadingOncoming,
        SignalizedJunction, StopSignJunction,
    )
}
SCENARIO_NAMES = tuple(SCENARIO_TYPES)


def get_scenario(name: str) -> ScenarioType:
    try:
        return SCENARIO_TYPES[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; known scenarios: {', '.join(SCENARIO_NAMES)}") from None


def parse_scenarios(spec: str | None) -> list[str]:
    """'all' / None / 'A,B' -> list of validated names."""
    if spec is None or spec.strip() in ("", "all"):
        return list(SCENARIO_NAMES)
    names = [s.strip() for s in spec.split(",") if s.strip()]
    for n in names:
        get_scenario(n)
    return names


__all__ = ["ABILITIES", "SCENARIO_TYPES", "SCENARIO_NAMES", "ScenarioInstance", "ScenarioType", "ExpertHints",
           "YieldPoint", "get_scenario", "parse_scenarios"]
