"""Where a stage computes: the `--device` choice, batches moved to it (pinned host memory on CUDA), mixed precision
behind a config switch, and the determinism flags.

Every function here is the same code on `cpu` and `cuda` (the CPU tests run it on cpu: tests/utils/test_device.py):

- `resolve_device("auto" | "cpu" | "cuda" | "cuda:N")`.
- `to_device(tensors, device)`: on CUDA each host tensor is copied into page-locked memory and sent with
  `non_blocking=True`, so the copy overlaps the GPU's work on the previous step; on the CPU it is returned as is.
- `autocast(device, amp)`: `amp="bf16"` runs the block under `torch.autocast(dtype=torch.bfloat16)` (matmuls and
  convolutions in bf16, losses and reductions in fp32 by autocast's own op lists); "off" is plain fp32. fp16 is not
  offered: without loss scaling its 5-bit exponent underflows the KL and reward gradients, and bf16 needs none.
- `set_determinism(seed, strict)`: seeds every generator; `strict=True` also asks cuDNN / cuBLAS for deterministic
  kernels (`torch.use_deterministic_algorithms`, CUBLAS_WORKSPACE_CONFIG) at some cost in speed (docs/scaling.md).
"""

from __future__ import annotations

import contextlib
import os
import random
from collections.abc import Mapping

import numpy as np
import torch

AMP_MODES = ("off", "bf16")


def resolve_device(spec: str) -> torch.device:
    """`--device`: "auto" (CUDA when present, else CPU), "cpu", "cuda" or "cuda:N"; a ValueError naming the flag
    otherwise, or when CUDA is asked for and there is none."""
    if spec == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if spec not in ("cpu", "cuda") and not spec.startswith("cuda:"):
        raise ValueError(f"--device {spec!r}; use auto, cpu, cuda or cuda:N")
    if spec.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {spec!r} but no CUDA GPU is available; use --device cpu or auto")
    return torch.device(spec)


def to_device(tensors: Mapping[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    """`tensors` on `device`: through pinned memory without blocking on CUDA, unchanged on the CPU."""
    if device.type != "cuda":
        return {k: v.to(device) for k, v in tensors.items()}
    return {k: (v.pin_memory() if v.device.type == "cpu" else v).to(device, non_blocking=True)
            for k, v in tensors.items()}


def check_amp(amp: str, what: str = "amp") -> str:
    if amp not in AMP_MODES:
        raise ValueError(f"{what}={amp!r}; allowed: {', '.join(AMP_MODES)} (fp16 is not offered: it needs loss "
                         "scaling; bf16 keeps fp32's range)")
    return amp


def autocast(device: torch.device, amp: str = "off"):
    """The block under bf16 autocast on `device` when `amp == "bf16"`, a no-op context for "off"."""
    check_amp(amp)
    if amp == "off":
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


def set_determinism(seed: int, strict: bool = False) -> None:
    """Seed Python, NumPy and torch (every device); with `strict`, deterministic kernels only (an error where an op
    has none) and cuDNN's autotuner off."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    if strict:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True)
        torch.backends.cudnn.benchmark = False
        torch.backends.cudnn.deterministic = True


__all__ = ["AMP_MODES", "resolve_device", "to_device", "check_amp", "autocast", "set_determinism"]
