"""Atomic, versioned training checkpoints shared by the stages:

    DIR/step-XXXXXXX.safetensors   module weights (safetensors)
    DIR/step-XXXXXXX.opt.pt        optimiser state(s)
    DIR/step-XXXXXXX.json          metadata: resolved config, code version, step, a unique `ckpt_id`, anything the
                                   stage adds (a later stage records the `ckpt_id` it was trained from)
    DIR/latest.json                pointer to the newest complete checkpoint, written last

Every file goes through `atomic_write_bytes`, and `latest.json` is replaced only after the checkpoint's files are
complete, so a kill at any moment leaves the previous checkpoint loadable.
"""

from __future__ import annotations

import io
import json
import uuid
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load, save
from torch import nn

from .atomic import atomic_write_bytes


def save_checkpoint(ckpt_dir: Path | str, module: nn.Module, optimisers: dict[str, Any], step: int, meta: dict,
                    code_version: str) -> Path:
    ckpt_dir = Path(ckpt_dir)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    stem = ckpt_dir / f"step-{step:07d}"
    weights = {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}
    atomic_write_bytes(stem.with_suffix(".safetensors"),
                       save(weights, metadata={"step": str(step), "code_version": code_version}))
    buf = io.BytesIO()
    torch.save({k: o.state_dict() for k, o in optimisers.items()}, buf)
    atomic_write_bytes(stem.with_suffix(".opt.pt"), buf.getvalue())
    ckpt_id = uuid.uuid4().hex  # tells two checkpoints of the same step apart (a stage trained again from scratch)
    atomic_write_bytes(stem.with_suffix(".json"), json.dumps(
        {**meta, "step": step, "code_version": code_version, "ckpt_id": ckpt_id}, indent=1).encode())
    atomic_write_bytes(ckpt_dir / "latest.json",
                       json.dumps({"step": step, "stem": stem.name, "ckpt_id": ckpt_id}).encode())
    return stem


def checkpoint_identity(ckpt_dir: Path | str) -> dict | None:
    """{"step", "stem", "ckpt_id"} of the newest checkpoint in DIR (ckpt_id None when written before ids existed);
    None when DIR has none. What a later stage records to know what it was trained from."""
    latest = Path(ckpt_dir) / "latest.json"
    if not latest.exists():
        return None
    d = json.loads(latest.read_text())
    return {"step": int(d["step"]), "stem": d["stem"], "ckpt_id": d.get("ckpt_id")}


def same_checkpoint(recorded: dict | None, now: dict | None) -> bool:
    """Whether a recorded identity names the checkpoint `now`; ids are compared when both have one, else the step and
    file name (identities written before ids existed). A missing record (older runs) is not a mismatch."""
    if recorded is None:
        return True
    if now is None:
        return False
    if recorded.get("ckpt_id") and now.get("ckpt_id"):
        return recorded["ckpt_id"] == now["ckpt_id"]
    return int(recorded["step"]) == int(now["step"]) and recorded.get("stem", now["stem"]) == now["stem"]


def latest_meta(ckpt_dir: Path | str, code_version: str) -> tuple[Path, dict] | None:
    """(stem, metadata) of the newest checkpoint, None when there is none; a clear error for another version."""
    latest = Path(ckpt_dir) / "latest.json"
    if not latest.exists():
        return None
    stem = Path(ckpt_dir) / json.loads(latest.read_text())["stem"]
    meta = json.loads(stem.with_suffix(".json").read_text())
    if meta.get("code_version") != code_version:
        raise ValueError(f"checkpoint {stem} is from model version {meta.get('code_version')!r}; this code reads "
                         f"{code_version!r} (retrain, or use the code version that wrote it)")
    return stem, meta


def load_checkpoint(ckpt_dir: Path | str, module: nn.Module, code_version: str,
                    optimisers: dict[str, Any] | None = None) -> tuple[int, dict]:
    """Load the newest checkpoint into `module` (and `optimisers`); (step, metadata), (0, {}) when there is none."""
    found = latest_meta(ckpt_dir, code_version)
    if found is None:
        return 0, {}
    stem, meta = found
    module.load_state_dict(load(stem.with_suffix(".safetensors").read_bytes()))
    if optimisers:
        states = torch.load(stem.with_suffix(".opt.pt"), weights_only=False)
        for k, o in optimisers.items():
            o.load_state_dict(states[k])
    return int(meta["step"]), meta
