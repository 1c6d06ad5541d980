"""Deployment: a trained run's camera-only agent exported as one ONNX graph and run with onnxruntime (docs/deploy.md).

- `graph.AgentStep`: one control step (world-model filter step + policy step) as a pure function of tensors;
- `export.export_onnx`: writes it with `torch.onnx.export` (`crispdrive export RUN --format onnx --out agent.onnx`);
- `runtime.OnnxPolicy` (one validated step on onnxruntime) and `runtime.OnnxAgent` (the thin driver that keeps the
  interleaved phase filters, behind the agent interface evaluation uses: `crispdrive evaluate --agent onnx:PATH`).

This module imports nothing heavy; `onnx` (export) and `onnxruntime` (running) come with the `onnx` extra.
"""

ONNX_INSTALL_HINT = "install the onnx extra: .venv/bin/pip install -e '.[onnx]'"


def require(module: str) -> None:
    """Raise a clear error (a ValueError, so the CLI prints it without a traceback) when `module` (onnx or
    onnxruntime) is missing."""
    try:
        __import__(module)
    except ImportError:
        raise ValueError(f"{module} is not installed; {ONNX_INSTALL_HINT}") from None


__all__ = ["ONNX_INSTALL_HINT", "require"]
