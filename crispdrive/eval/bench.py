"""crisp-bench: a fixed, named, versioned route set — every scenario type x 5 evaluation seeds (Bench2Drive uses
44 scenario types x 5 routes). Evaluation seeds live in a range data collection never uses."""

from __future__ import annotations

from dataclasses import dataclass

from ..sim.scenarios import SCENARIO_NAMES
from ..sim.seeds import EVAL_SEEDS, is_eval_seed

BENCH_SEEDS_PER_TYPE = 5


@dataclass(frozen=True)
class RouteSpec:
    route_id: str
    scenario: str
    seed: int


@dataclass(frozen=True)
class Bench:
    name: str
    version: int
    routes: tuple[RouteSpec, ...]

    @property
    def uses_eval_seeds_only(self) -> bool:
        return all(is_eval_seed(r.seed) for r in self.routes)

    def with_seeds(self, seeds: list[int]) -> "Bench":
        """The same scenario types, each driven on every seed given (replaces the bench's own seeds)."""
        if not seeds:
            raise ValueError("--seeds needs at least one seed")
        scenarios = list(dict.fromkeys(r.scenario for r in self.routes))
        return Bench(self.name, self.version, _routes(self.name, self.version, scenarios, [int(s) for s in seeds]))


    def with_scenarios(self, scenarios: list[str]) -> "Bench":
        """The bench's routes of these scenario types only (a subset, in the bench's order); an unknown or absent
        type is refused by name."""
        unknown = [s for s in scenarios if s not in SCENARIO_NAMES]
        if unknown:
            raise ValueError(f"unknown scenario type(s) {', '.join(unknown)}; known: {', '.join(SCENARIO_NAMES)}")
        routes = tuple(r for r in self.routes if r.scenario in scenarios)
        if not routes:
            raise ValueError(f"the bench {self.name} has no route of scenario type(s) {', '.join(scenarios)}")
        return Bench(self.name, self.version, routes)


def _routes(name: str, version: int, scenarios: list[str], seeds: list[int]) -> tuple[RouteSpec, ...]:
    return tuple(RouteSpec(f"{name}-v{version}/{sc}/{seed}", sc, seed) for sc in scenarios for seed in seeds)


def crisp_bench_v1() -> Bench:
    # v1 is frozen: these 15 scenario types in this order, seeds 1_000_000 .. 1_000_004.
    seeds = [EVAL_SEEDS.start + k for k in range(BENCH_SEEDS_PER_TYPE)]
    return Bench("crisp-bench", 1, _routes("crisp-bench", 1, list(SCENARIO_NAMES), seeds))


BENCHES = {"crisp-bench": crisp_bench_v1, "crisp-bench-v1": crisp_bench_v1}


def get_bench(name: str) -> Bench:
    try:
        return BENCHES[name]()
    except KeyError:
        raise ValueError(f"unknown bench {name!r}; known benches: {', '.join(BENCHES)}") from None


def parse_seeds(spec: str | None, flag: str = "--seeds", allow_training: bool = False,
                override_flag: str | None = "--training-seeds") -> list[int] | None:
    """Comma-separated route seeds; evaluation seeds only (crispdrive.sim.seeds) unless `allow_training` — a
    training seed's routes are the ones the data was collected on, so a score on them is not an evaluation."""
    if spec is None:
        return None
    try:
        seeds = [int(s) for s in spec.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"{flag} {spec!r}: expected comma-separated integers like 1000000,1000001") from None
    if not seeds or any(s < 0 for s in seeds):
        raise ValueError(f"{flag} {spec!r}: expected one or more non-negative integers")
    train = [s for s in seeds if not is_eval_seed(s)]
    if train and not allow_training:
        what = "is a training seed" if len(train) == 1 else "are training seeds"
        raise ValueError(f"{flag} {spec!r}: {', '.join(map(str, train[:3]))} {what} "
                         f"(evaluation seeds are {EVAL_SEEDS.start}..{EVAL_SEEDS.stop - 1}; the data is collected on "
                         "the others)" + (f"; pass {override_flag} to evaluate on training routes anyway"
                                          if override_flag else ""))
    return seeds
