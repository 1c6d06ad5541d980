"""The one place the learned agent kinds are registered with evaluation (crispdrive.eval.agents.make_agent), so
that evaluation imports none of the packages above it. `import crispdrive` runs this module (crispdrive/__init__.py),
so every process — the CLI, the experiments, the tests, evaluation's spawned workers — has the same kinds.

Each factory imports its package only when a spec of its kind is made: importing this module stays cheap (no torch).
The order of registration is the order of the forms in the error on an unknown spec.
"""

from __future__ import annotations

from .eval.agents import make_agent, register_agent_kind  # noqa: F401 (make_agent: re-exported for callers)


def policy_agent(spec: str):
    """`RUN` or `RUN#ppo` / `RUN#grpo`: the learned agent of a run directory (None when `RUN` does not exist)."""
    from .policy.agent import policy_agent_from_spec

    return policy_agent_from_spec(spec)


def sb3_agent(path: str):
    """`sb3:PATH`: the model-free PPO baseline of a train-model-free run directory or one of its .zip files."""
    from .baselines import sb3_agent_from_path

    return sb3_agent_from_path(path)


def onnx_agent(path: str):
    """`onnx:FILE`: an agent exported by `crispdrive export`, run on onnxruntime."""
    from .deploy.runtime import onnx_agent_from_path

    return onnx_agent_from_path(path)


register_agent_kind("", policy_agent, "a path to a run directory holding a policy checkpoint")
register_agent_kind("sb3:", sb3_agent, "sb3:PATH (a model-free baseline run)")
register_agent_kind("onnx:", onnx_agent, "onnx:FILE (an exported agent)")
