"""The agents evaluation drives, made from a spec string (`make_agent`): the built-in ones (the privileged expert
and three fixed agents) and the kinds the packages above register (`register_agent_kind`) — a policy run
(crispdrive.policy), a model-free baseline `sb3:PATH` (crispdrive.baselines), an exported agent `onnx:FILE`
(crispdrive.deploy). The registering is done in one place, crispdrive/agents.py, which `import crispdrive` runs:
this package imports none of them. The interface itself (`Agent`, `CameraObservation`, `PrivilegedAgent`) lives in
crispdrive.core.agent.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core.agent import Agent, CameraObservation, PrivilegedAgent


class ExpertAgent(PrivilegedAgent):
    """The privileged expert; `--style s` makes it drive in that style (`crispdrive.sim.expert.driving_style`)."""

    name = "expert"
    needs_images = False

    def __init__(self):
        from ..sim.expert import Expert

        self.expert = Expert()
        self._world = None
        self._seed = 0

    def setup(self, style: float | None = None) -> None:
        from ..sim.expert import Expert, ExpertConfig

        super().setup(style)
        self.expert = Expert(ExpertConfig(style=style))

    def reset(self, route_id: str, seed: int) -> None:
        self._world = None
        self._seed = seed

    def act_privileged(self, obs: CameraObservation, world) -> np.ndarray:
        if world is not self._world:
            self.expert.reset(world, self._seed)
            self._world = world
        return self.expert.act(world)


class RandomAgent(Agent):
    name = "random"
    needs_images = False

    def reset(self, route_id: str, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, obs: CameraObservation) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, 2).astype(np.float32)


class ConstantAgent(Agent):
    """Straight ahead at a constant throttle."""

    name = "constant"
    needs_images = False

    def __init__(self, throttle: float = 0.3):
        self.throttle = throttle

    def act(self, obs: CameraObservation) -> np.ndarray:
        return np.array([0.0, self.throttle], np.float32)


class LaneKeepAgent(Agent):
    """Follows the route's target point (pure pursuit) at 8 m/s; blind to other road users."""

    name = "lane-keep"
    needs_images = False

    def __init__(self, speed: float = 8.0, max_steer: float = 0.5, wheelbase_half: float = 2.3):
        self.v_ref, self.max_steer, self.l2 = speed, max_steer, wheelbase_half

    def act(self, obs: CameraObservation) -> np.ndarray:
        x, y = float(obs.target_point[0]), float(obs.target_point[1])
        d2 = max(x * x + y * y, 1e-3)
        beta = np.arcsin(np.clip(2.0 * y / d2 * self.l2, -1, 1))
        steer = np.arctan(2 * np.tan(beta)) / self.max_steer
        accel = 0.5 * (self.v_ref - obs.speed)
        tb = accel / 4.0 if accel >= 0 else accel / 8.0
        return np.clip(np.array([steer, tb]), -1, 1).astype(np.float32)


BUILTIN_AGENTS = {"expert": ExpertAgent, "random": RandomAgent, "constant": ConstantAgent, "lane-keep": LaneKeepAgent}


@dataclass(frozen=True)
class AgentKind:
    """A kind of agent spec the packages above evaluation provide. `prefix` "sb3:" matches the specs that start with
    it and `factory` gets the rest; the prefix "" is the path kind (a run directory, `RUN#stage`): its factory gets
    the whole spec and returns None when the spec is not one of its paths. `usage` is how the kind is written, for
    the error on an unknown spec. Evaluation's spawned workers get the same kinds: `import crispdrive` registers them
    (crispdrive/agents.py)."""

    prefix: str
    factory: Callable[[str], Agent | None]
    usage: str


_KINDS: dict[str, AgentKind] = {}


def register_agent_kind(prefix: str, factory: Callable[[str], Agent | None], usage: str) -> None:
    """Let `make_agent` make the agents of `prefix` (see `AgentKind`); registering a prefix again replaces it."""
    if not isinstance(prefix, str) or (prefix and not prefix.endswith(":")) or prefix in BUILTIN_AGENTS:
        raise ValueError(f"agent kind prefix {prefix!r} must be '' (the path kind) or a name ending in ':' other "
                         f"than the built-in agents {', '.join(BUILTIN_AGENTS)}")
    if not callable(factory):
        raise ValueError(f"agent kind {prefix!r}: factory {factory!r} is not callable")
    _KINDS[prefix] = AgentKind(prefix, factory, usage)


def agent_kinds() -> tuple[AgentKind, ...]:
    """The registered kinds, in the order they were registered."""
    return tuple(_KINDS.values())


def make_agent(spec: str, kinds: tuple[AgentKind, ...] | None = None) -> Agent:
    """`expert`, `random`, `constant`, `lane-keep`, or a spec of a registered kind (`kinds`: these instead of the
    registered ones). crispdrive/agents.py registers a run directory with a policy checkpoint (its newest policy:
    GRPO when fine-tuned, else PPO; `RUN#ppo` / `RUN#grpo` picks one stage), `sb3:PATH` — the model-free PPO
    baseline (crispdrive.baselines.model_free) of a train-model-free run directory or one of its .zip files, and
    `onnx:FILE` — an agent exported by `crispdrive export` run on onnxruntime (crispdrive.deploy.runtime)."""
    if spec in BUILTIN_AGENTS:
        return BUILTIN_AGENTS[spec]()
    kinds = agent_kinds() if kinds is None else tuple(kinds)
    for kind in kinds:
        if kind.prefix and spec.startswith(kind.prefix):
            return kind.factory(spec[len(kind.prefix):])
    for kind in kinds:
        if not kind.prefix:
            agent = kind.factory(spec)
            if agent is not None:
                return agent
    forms = [", ".join(BUILTIN_AGENTS)] + [k.usage for k in kinds]
    listed = forms[0] if len(forms) == 1 else ", ".join(forms[:-1]) + " or " + forms[-1]
    raise ValueError(f"unknown agent {spec!r}: use one of {listed}")


__all__ = ["Agent", "CameraObservation", "PrivilegedAgent", "ExpertAgent", "RandomAgent", "ConstantAgent",
           "LaneKeepAgent", "BUILTIN_AGENTS", "AgentKind", "register_agent_kind", "agent_kinds", "make_agent"]
