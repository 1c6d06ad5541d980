"""`crispdrive config RUN`: the resolved config every stage of a run (or an experiment directory) trained with."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

# the stages of a run directory: (sub-directory, which config class, its presets)
STAGES = ("world_model", "policy", "grpo")


def _presets(stage: str) -> dict:
    if stage == "world_model":
        from ..world_model.config import PRESETS
    else:
        from ..policy.config import PRESETS
    return PRESETS


def _stage_config(path: Path) -> dict:
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable config ({type(e).__name__}: {e})") from None
    if not isinstance(d, dict):
        raise ValueError(f"{path}: not a config (a JSON object expected)")
    return d


def _config_class(stage: str):
    if stage == "world_model":
        from ..world_model.config import WorldModelConfig

        return WorldModelConfig
    from ..policy.config import PolicyConfig

    return PolicyConfig


def _sectioned(stage: str, record: dict) -> dict:
    """A stage's stored config in this version's sections (a run stored flat, before the sections, reads through
    the config's FLAT_KEYS); as stored when this version cannot read it (another version's fields)."""
    try:
        return json.loads(json.dumps(_config_class(stage).from_record(record).to_dict()))
    except (TypeError, ValueError):
        return record


def resolved_configs(run: Path) -> dict[str, dict]:
    """{stage: resolved config} of a run directory's stages (RUN/<stage>/config.json, in sections), or
    {"experiment": ...} of an experiment directory (OUT/experiment.json). ValueError naming the directory when it
    holds neither."""
    if (run / "experiment.json").is_file():
        return {"experiment": _stage_config(run / "experiment.json")}
    out = {s: _sectioned(s, _stage_config(run / s / "config.json")) for s in STAGES
           if (run / s / "config.json").is_file()}
    if not out:
        raise ValueError(f"{run}: no stage config found (RUN/world_model, RUN/policy or RUN/grpo config.json, or an "
                         "experiment directory's experiment.json)")
    return out


def config_lines(configs: dict[str, dict], against: str | None = None) -> list[str]:
    """`stage.key = value` lines (the `--set` syntax, the stage as its section); with `against` (a preset name)
    only the fields that differ from that preset's."""
    lines = []
    for stage, cfg in configs.items():
        base = None
        if against is not None and stage in STAGES:
            presets = _presets(stage)
            if against not in presets:
                raise ValueError(f"--diff {against!r}: not a preset of the {stage} stage ({', '.join(presets)})")
            base = _dotted(json.loads(json.dumps(presets[against].to_dict())))  # as config.json holds it
        for k, v in _dotted(cfg).items():
            if base is not None and k in base and base[k] == v:
                continue
            lines.append(f"{stage}.{k} = {json.dumps(v)}")
    return lines


def _dotted(d: dict, prefix: str = "") -> dict:
    """A nested config record as {"section.field": value} (the `--set` keys); dict-valued fields of a section kept
    whole only where they hold no dict."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v and prefix == "" and all(not isinstance(x, dict) for x in v.values()):
            out.update({f"{k}.{kk}": vv for kk, vv in v.items()})
        else:
            out[f"{prefix}{k}"] = v
    return out


def cmd_config(args) -> int:
    run = Path(args.run)
    if not run.is_dir():
        raise FileNotFoundError(f"{run}: no such run directory")
    configs = resolved_configs(run)
    if args.json:
        print(json.dumps(configs, indent=1))
        return 0
    lines = config_lines(configs, args.diff)
    print(f"# {run}: {', '.join(configs)}" + (f" (fields that differ from the {args.diff!r} preset)" if args.diff else ""))
    print("\n".join(lines) if lines else "# (none)")
    return 0


def register(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("config", help="print the resolved config each stage of a run (or an experiment) trained with")
    p.add_argument("run", help="a run directory (RUN/world_model, policy, grpo) or an experiment directory")
    p.add_argument("--diff", metavar="PRESET", default=None,
                   help="only the fields that differ from this preset (debug | demo | paper): the run's overrides")
    p.add_argument("--json", action="store_true", help="the configs as one JSON object")
    p.set_defaults(fn=cmd_config)
    return p
