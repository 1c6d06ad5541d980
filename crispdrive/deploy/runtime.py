"""Running an exported agent (crispdrive.deploy.export) with onnxruntime, without PyTorch in the loop.

`OnnxPolicy` is one step of the graph with its inputs checked against the model's declared shapes and dtypes (a
ValueError names the input, what it got and what the model takes). `OnnxAgent` is the thin driver around it: the
same `Agent` interface evaluation uses (`crispdrive evaluate --agent onnx:agent.onnx`) and the same bookkeeping as
`crispdrive.policy.agent.PolicyAgent` — `stride` interleaved phase filters, each a fixed-size window of its last
`context` model steps; at control step t the filter of phase t mod stride steps, from the mean of the actions
applied over its last interval (zeros, with an empty window, on that phase's first step).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..core.agent import Agent, CameraObservation
from ..core.style import DEFAULT_STYLE, check_style  # noqa: F401 (DEFAULT_STYLE re-exported: an agent's default)
from . import require

# This module imports neither torch nor the model code: a vehicle computer needs numpy and onnxruntime only.
INPUT_NAMES = ("images", "extrinsics", "speed", "command", "target_point", "prev_action", "style", "state", "valid")
OUTPUT_NAMES = ("action", "new_state", "new_valid")
METADATA_KEY = "crispdrive"
FORMAT_VERSION = 1


_DTYPES = {"tensor(float)": np.float32, "tensor(int64)": np.int64, "tensor(uint8)": np.uint8,
           "tensor(double)": np.float64}


class OnnxPolicy:
    """An exported agent graph on onnxruntime. `threads` = intra-op threads (None: onnxruntime's default)."""

    def __init__(self, path: str | Path, threads: int | None = None):
        require("onnxruntime")
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: no such ONNX file (write one with crispdrive export RUN --format "
                                    "onnx --out FILE)")
        opts = ort.SessionOptions()
        if threads is not None:
            if int(threads) < 1:
                raise ValueError(f"threads={threads}: must be at least 1")
            opts.intra_op_num_threads = int(threads)
            opts.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(str(self.path), opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own error types for unreadable / invalid files
            raise ValueError(f"{self.path}: not a loadable ONNX model ({e})") from None
        raw = self.session.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
        if raw is None:
            raise ValueError(f"{self.path}: not a crispdrive agent export (no '{METADATA_KEY}' metadata); export "
                             "one with crispdrive export RUN --format onnx")
        self.meta = json.loads(raw)
        if self.meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{self.path}: export format version {self.meta.get('format_version')}; this code "
                             f"reads version {FORMAT_VERSION} (export the run again)")
        self.inputs = {i.name: (tuple(i.shape), _DTYPES[i.type]) for i in self.session.get_inputs()}
        if tuple(self.inputs) != INPUT_NAMES or tuple(o.name for o in self.session.get_outputs()) != OUTPUT_NAMES:
            raise ValueError(f"{self.path}: inputs {list(self.inputs)} / outputs "
                             f"{[o.name for o in self.session.get_outputs()]}; expected {list(INPUT_NAMES)} / "
                             f"{list(OUTPUT_NAMES)}")
        self.stride, self.context = int(self.meta["stride"]), int(self.meta["context"])
        self.state_dim = int(self.meta["state_dim"])

    def feed(self, **arrays) -> dict[str, np.ndarray]:
        """The validated input dict: every input present, of the declared shape, converted to its dtype."""
        missing, extra = set(INPUT_NAMES) - set(arrays), set(arrays) - set(INPUT_NAMES)
        if missing or extra:
            raise ValueError(f"inputs {sorted(missing)} missing / {sorted(extra)} unknown; the model takes "
                             f"{', '.join(INPUT_NAMES)}")
        out = {}
        for name in INPUT_NAMES:
            shape, dtype = self.inputs[name]
            a = np.asarray(arrays[name])
            if dtype == np.uint8 and a.dtype != np.uint8:
                raise ValueError(f"input {name!r}: dtype {a.dtype}; the model takes uint8 images of shape {shape}")
            if a.shape != shape:
                if a.size == int(np.prod(shape)) <= 2:  # a scalar for (1,), a pair for (1, 2)
                    a = a.reshape(shape)
                else:
                    raise ValueError(f"input {name!r}: shape {tuple(np.shape(arrays[name]))}; the model takes {shape}"
                                     + (" (cameras, height, width, RGB)" if name == "images" else ""))
            if dtype == np.int64 and not np.issubdtype(a.dtype, np.integer):
                raise ValueError(f"input {name!r}: dtype {a.dtype}; the model takes integers")
            a = np.ascontiguousarray(a, dtype=dtype)
            if dtype != np.uint8 and not np.isfinite(a).all():
                raise ValueError(f"input {name!r} contains NaN or infinity")
            out[name] = a
        cmd = int(out["command"].reshape(-1)[0])
        if not 0 <= cmd <= 5:
            raise ValueError(f"input 'command' = {cmd}: must be in 0..5 (the Bench2Drive road option minus 1)")
        check_style(float(out["style"].reshape(-1)[0]), "input 'style' =")
        return out

    def step(self, **arrays) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(action (1, 2), new_state (context, D), new_valid (context,)) of one step; inputs by name (INPUT_NAMES)."""
        a, s, v = self.session.run(list(OUTPUT_NAMES), self.feed(**arrays))
        return a, s, v

    def empty_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The state of a phase before its first model step: all slots padding."""
        return np.zeros((self.context, self.state_dim), np.float32), np.zeros(self.context, np.float32)


class OnnxAgent(Agent):
    """The exported agent behind the evaluation interface (`make_agent("onnx:PATH")`)."""

    needs_images = True

    def __init__(self, path: str | Path, threads: int | None = None):
        self.policy = OnnxPolicy(path, threads)
        self.stride = self.policy.stride
        self.name = f"onnx:{Path(path).name}"
        src = self.policy.meta.get("source", {})
        self.identity = {"format": "onnx", "stage": src.get("stage"), "step": src.get("step"),
                         "ckpt_id": src.get("ckpt_id")}
        self.setup(None)
        self.reset("", 0)

    def setup(self, style: float | None = None) -> None:
        self.style = check_style(style)

    def reset(self, route_id: str, seed: int) -> None:
        self.t = 0
        self.slots: list[tuple[np.ndarray, np.ndarray] | None] = [None] * self.stride
        self.executed: list[np.ndarray] = []  # the actions of the last `stride` control steps

    def act(self, obs: CameraObservation) -> np.ndarray:
        phase = self.t % self.stride
        slot = self.slots[phase]
        if slot is None:  # this phase's first model step: zero state and zero action
            state, valid = self.policy.empty_state()
            prev = np.zeros((1, 2), np.float32)
        else:  # the mean action applied since this phase's last model step
            state, valid = slot
            prev = np.stack(self.executed[-self.stride:]).mean(0, dtype=np.float32)[None]
        action, new_state, new_valid = self.policy.step(
            images=obs.images, extrinsics=obs.extrinsics, speed=np.float32(obs.speed), command=int(obs.command),
            target_point=np.asarray(obs.target_point, np.float32).reshape(1, -1), prev_action=prev,
            style=np.float32(self.style), state=state, valid=valid)
        self.slots[phase] = (new_state, new_valid)
        a = action.reshape(2).astype(np.float32)
        self.executed = (self.executed + [a])[-self.stride:]
        self.t += 1
        return a.copy()


def onnx_agent_from_path(path: str) -> OnnxAgent:
    """The agent of the spec `onnx:FILE` (registered by crispdrive/agents.py)."""
    if not path:
        raise ValueError(f"agent {'onnx:' + path!r}: give a path after 'onnx:' (a file written by crispdrive export)")
    return OnnxAgent(path)


__all__ = ["INPUT_NAMES", "OUTPUT_NAMES", "METADATA_KEY", "FORMAT_VERSION", "OnnxPolicy", "OnnxAgent", "check_style", "onnx_agent_from_path"]
