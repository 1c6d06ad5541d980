"""What a policy checkpoint was trained from, and the checks that refuse a stale one.

A PPO checkpoint records the world-model checkpoint it imagined in (`world_model`: step, file stem and the
checkpoint's unique `ckpt_id`); a GRPO checkpoint records that and the PPO checkpoint it fine-tunes (`ppo`). When an
earlier stage is trained again or further after a later one ran, the later stage's checkpoint is stale: resuming it,
or driving with it as "the newest policy", would pair a policy with a model it was not trained on. These checks say
which checkpoint changed and what to run. Records written before a field existed are not refused (older runs).
"""

from __future__ import annotations

from pathlib import Path

from ..utils.checkpoint import checkpoint_identity, same_checkpoint
from .config import NETWORK_FIELDS, PolicyConfig


def world_model_identity(run_dir: str | Path) -> dict | None:
    """The identity of RUN's newest world-model checkpoint (None when it has none)."""
    return checkpoint_identity(Path(run_dir) / "world_model" / "ckpt")


def ppo_identity(run_dir: str | Path) -> dict | None:
    """The identity of RUN's newest PPO checkpoint (None when it has none)."""
    return checkpoint_identity(Path(run_dir) / "policy" / "ckpt")


def _name(identity: dict | None) -> str:
    if identity is None:
        return "none"
    cid = identity.get("ckpt_id")
    return f"{identity['stem']} (step {identity['step']}" + (f", id {cid[:8]})" if cid else ")")


def _recorded_ppo(meta: dict) -> dict | None:
    if "ppo" in meta:
        return meta["ppo"]
    if "ppo_step" in meta:  # GRPO checkpoints written before `ppo` was recorded
        step = int(meta["ppo_step"])
        return {"step": step, "stem": f"step-{step:07d}", "ckpt_id": None}
    return None


def check_world_model_lineage(meta: dict, run_dir: str | Path, what: str) -> None:
    """Refuse a policy checkpoint (`meta`, described by `what`) whose world model has been trained since."""
    recorded, now = meta.get("world_model"), world_model_identity(run_dir)
    if not same_checkpoint(recorded, now):
        raise ValueError(f"{what} was trained on the world-model checkpoint {_name(recorded)}, but "
                         f"{run_dir}/world_model now holds {_name(now)} (trained again or further since); train the "
                         "policy again: "
                         f"crispdrive train-policy --run {run_dir} --no-resume, then crispdrive finetune --no-resume")


def check_ppo_lineage(meta: dict, run_dir: str | Path, what: str) -> None:
    """Refuse a GRPO checkpoint (`meta`) whose PPO initialisation has been trained since."""
    recorded, now = _recorded_ppo(meta), ppo_identity(run_dir)
    if not same_checkpoint(recorded, now):
        raise ValueError(f"{what} was fine-tuned from the PPO checkpoint {_name(recorded)}, but {run_dir}/policy now "
                         f"holds {_name(now)} (PPO trained again or further since); fine-tune again: crispdrive "
                         f"finetune --run {run_dir} --no-resume (or use the PPO policy: --agent {run_dir}#ppo)")


def check_same_network(stored: dict, cfg: PolicyConfig, what: str) -> None:
    """Refuse to resume a checkpoint (its stored config `stored`) with another network or policy input."""
    diff = [f"{k}={stored[k]!r} there, {getattr(cfg, k)!r} now" for k in NETWORK_FIELDS
            if k in stored and stored[k] != getattr(cfg, k)]
    if diff:
        raise ValueError(f"{what} has another network or policy input ({'; '.join(diff)}); resume with its settings, "
                         "or pass --no-resume to start this stage over")


# what a resumed PPO / GRPO run may change without a word: how long it trains, how often it saves, how many workers
RUN_LENGTH_FIELDS = frozenset({"ppo.updates", "grpo.updates", "checkpoint_every", "workers"})


class ResumedWithOtherSettings(UserWarning):
    """A policy stage resumed its checkpoint under settings other than those it was trained with."""


def warn_other_settings(stored: dict, cfg: PolicyConfig, what: str) -> list[str]:
    """Warn (ResumedWithOtherSettings) naming every setting other than the run length in which the checkpoint's
    stored config differs from `cfg`; returns the differing names. A resume under a changed objective is allowed —
    continuing a trained policy without the expert term is an experiment of its own (BENCHMARKS.md) — but never
    silent. The network's fields are refused before this (check_same_network)."""
    import warnings

    from ..utils.settings import differences

    diffs = [(k, a, b) for k, a, b in differences(PolicyConfig.from_dict(stored).to_dict(), cfg.to_dict())
             if k not in RUN_LENGTH_FIELDS]
    if diffs:
        told = "; ".join(f"{k} {a!r} there, {b!r} now" for k, a, b in diffs)
        warnings.warn(f"{what} was trained with other settings ({told}); it continues under the new ones "
                      "(--no-resume starts the stage over)", ResumedWithOtherSettings, stacklevel=3)
    return [k for k, _, _ in diffs]


__all__ = ["world_model_identity", "ppo_identity", "check_world_model_lineage", "check_ppo_lineage",
           "check_same_network", "warn_other_settings", "ResumedWithOtherSettings", "RUN_LENGTH_FIELDS"]
