"""`crispdrive export RUN --format onnx --out agent.onnx`: a trained run's camera-only agent as one ONNX graph.

The graph is `graph.AgentStep` (one world-model filter step + one policy step, the style s an input), written by
`torch.onnx.export(..., dynamo=False)` — the TorchScript-tracing exporter, which needs only the `onnx` package. The
step has fixed shapes (one agent, one step, a fixed-size window), so the dynamo exporter's strength, dynamic shapes,
is not needed; and the model code validates its inputs with Python `if`s on tensor values (e.g. the command range in
`measurement_vector`), which tracing evaluates once on the example and leaves out of the graph, where torch.export
would need them rewritten. The export then runs the graph on onnxruntime beside the PyTorch agent for a few
consecutive control steps on synthetic observations and records the largest action difference (the tests check
parity on recorded episodes).

What the file holds besides the graph (ONNX metadata `crispdrive`, JSON): the format version, `stride` (control
steps per model step) and `context` (window length) the driver needs, the state layout, the camera size, and the
checkpoint it came from (run, stage, step, ckpt_id).
"""

from __future__ import annotations

import io
import json
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from ..core.agent import CameraObservation
from ..utils.atomic import atomic_write_bytes
from . import require
from .graph import AgentStep
from .runtime import FORMAT_VERSION, INPUT_NAMES, METADATA_KEY, OUTPUT_NAMES

EXPORT_FORMATS = ("onnx",)
OPSET = 17


def check_format(fmt: str) -> str:
    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"--format {fmt!r}: allowed: {', '.join(EXPORT_FORMATS)}")
    return fmt


def export_onnx(agent, out: str | Path, camera_size: int | None = None, source: dict | None = None,
                opset: int = OPSET) -> dict:
    """Write `agent`'s (a `PolicyAgent`) control step to `out` (atomically). Returns the metadata written."""
    require("onnx")
    import onnx

    step = AgentStep.from_agent(agent, camera_size)
    meta = {"format_version": FORMAT_VERSION, "stride": int(agent.stride), "context": step.context,
            "state_dim": step.state_dim, "state_fields": step.state_fields, "num_cameras": step.num_cameras,
            "camera_size": step.camera_size, "vae_image_size": step.image_size,
            "world_model": "two_branch" if step.two_branch else "single_branch",
            "policy_input": step.policy_input, "obs_measurements": step.obs_measurements,
            "inputs": list(INPUT_NAMES), "outputs": list(OUTPUT_NAMES), "opset": opset,
            "torch": torch.__version__, "source": source or {}}
    buf = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad(), _no_validation():
        # tracing evaluates the model's value checks (Python ifs) once on the example: expected, and silenced
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        torch.onnx.export(step, step.example_inputs(), buf, dynamo=False, input_names=list(INPUT_NAMES),
                          output_names=list(OUTPUT_NAMES), opset_version=opset, do_constant_folding=True)
    proto = onnx.load_from_string(buf.getvalue())
    entry = proto.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(meta)
    proto.producer_name = "crispdrive"
    onnx.checker.check_model(proto, full_check=True)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, proto.SerializeToString())
    return meta


class _no_validation:
    """torch.distributions' argument validation off while tracing (its checks are Python ifs on values)."""

    def __enter__(self):
        self.prev = torch.distributions.Distribution._validate_args
        torch.distributions.Distribution.set_default_validate_args(False)

    def __exit__(self, *exc):
        torch.distributions.Distribution.set_default_validate_args(self.prev)


def synthetic_observations(n: int, num_cameras: int, size: int, seed: int = 0) -> list[CameraObservation]:
    """`n` consecutive observations of random frames and measurements on the Bench2Drive rig (6 cameras) or random
    extrinsics (other camera counts)."""
    from ..sim.cameras import CameraRig

    rng = np.random.default_rng(seed)
    if num_cameras == 6:
        rig = CameraRig.bench2drive(size, size)
        ext, intr = rig.extrinsics().astype(np.float32), rig.intrinsics().astype(np.float32)
    else:
        ext = rng.normal(size=(num_cameras, 3, 4)).astype(np.float32)
        intr = np.tile(np.eye(3, dtype=np.float32), (num_cameras, 1, 1))
    return [CameraObservation(rng.integers(0, 256, (num_cameras, size, size, 3), dtype=np.uint8), ext, intr,
                              float(rng.uniform(0, 12)), int(rng.integers(0, 6)),
                              (rng.normal(size=2) * [10, 3]).astype(np.float32), 0.1 * k)
            for k in range(n)]


def compare_agents(torch_agent, onnx_agent, observations, style: float) -> dict:
    """Both agents drive the same observations from a fresh episode in style `style`; the actions of every step
    and the largest absolute difference."""
    actions = {"torch": [], "onnx": []}
    for name, ag in (("torch", torch_agent), ("onnx", onnx_agent)):
        ag.setup(style)
        ag.reset("parity", 0)
        for obs in observations:
            actions[name].append(np.asarray(ag.act(obs), np.float32))
    a, b = np.stack(actions["torch"]), np.stack(actions["onnx"])
    return {"steps": len(observations), "max_abs_diff": float(np.abs(a - b).max()), "torch": a, "onnx": b}


def untrained_agent(wm_preset: str = "demo", policy_preset: str = "demo", architecture: str = "two_branch",
                    seed: int = 0, **policy_overrides):
    """A `PolicyAgent` of a preset's model sizes with random weights (benchmarks and tests; no run needed)."""
    from ..policy.agent import PolicyAgent
    from ..policy.config import get_preset as get_policy_preset
    from ..policy.ppo import build_actor_critic
    from ..world_model.config import get_preset as get_wm_preset
    from ..world_model.checkpoint import make_world_model
    from ..world_model.vae import ImageVAE

    cfg = get_wm_preset(wm_preset).override(architecture=architecture)
    torch.manual_seed(seed)
    vae = ImageVAE(cfg.image_size, base_ch=cfg.vae_base_ch, latent_ch=cfg.vae_latent_ch).eval()
    model = make_world_model(cfg, vae.latent_shape[-1]).eval()
    pcfg = get_policy_preset(policy_preset).override(**policy_overrides)
    ac = build_actor_critic(model, pcfg).eval()
    return PolicyAgent(f"untrained-{wm_preset}", ac=ac, cfg=pcfg, parts=(model, vae), stage="untrained")


def export_run(run: str | Path, fmt: str, out: str | Path, stage: str = "newest", camera_size: int | None = None,
               check_steps: int = 12) -> dict:
    """Export RUN's policy (`stage`: newest | ppo | grpo, as evaluation picks it) and check it on onnxruntime against
    PyTorch over `check_steps` consecutive control steps (0: no check). Returns the metadata and the check."""
    check_format(fmt)
    run = Path(run)
    if not run.is_dir():
        raise FileNotFoundError(f"RUN {run}: no such run directory")
    if not (run / "world_model" / "ckpt" / "latest.json").exists():
        raise FileNotFoundError(f"RUN {run}: no trained world model there (crispdrive train-world-model --run {run}, "
                                "then train-policy)")
    if stage not in ("newest", "ppo", "grpo"):
        raise ValueError(f"--stage {stage!r}: allowed: newest, ppo, grpo")
    require("onnx")
    require("onnxruntime")
    from ..policy.agent import PolicyAgent
    from .runtime import OnnxAgent

    agent = PolicyAgent(run, stage)
    source = {"run": str(run.resolve()), **agent.identity}
    t0 = time.perf_counter()
    meta = export_onnx(agent, out, camera_size, source)
    meta["export_s"] = time.perf_counter() - t0
    if check_steps > 0:
        obs = synthetic_observations(check_steps, meta["num_cameras"], meta["camera_size"])
        res = compare_agents(agent, OnnxAgent(out), obs, 0.5)
        meta["check"] = {"steps": res["steps"], "max_abs_diff": res["max_abs_diff"]}
    return meta


__all__ = ["EXPORT_FORMATS", "check_format", "export_onnx", "export_run", "compare_agents", "synthetic_observations",
           "untrained_agent"]
