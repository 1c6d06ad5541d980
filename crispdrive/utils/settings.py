"""Run-setting fingerprints: a directory that a rerun resumes (a collection, an evaluation) records the settings that
define its content, and a rerun with other settings is refused before any work — naming each differing setting with
the recorded and the requested value — instead of mixing two kinds of content in one directory."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np


def _default(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serialisable")


def normalise(obj: Any) -> Any:
    """`obj` as it reads back from JSON (tuples become lists, dataclasses dicts), so recorded and current compare."""
    return json.loads(json.dumps(obj, default=_default))


def with_defaults(recorded: Mapping, defaults: Mapping) -> dict:
    """`recorded` with the keys it lacks (settings an older crispdrive did not record) taken from `defaults`."""
    out = dict(recorded)
    for k, v in defaults.items():
        if k not in out:
            out[k] = v
        elif isinstance(v, Mapping) and isinstance(out[k], Mapping):
            out[k] = with_defaults(out[k], v)
    return out


def flatten(d: Mapping, prefix: str = "") -> dict[str, Any]:
    """Nested dicts -> {"a.b": value}."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and v:
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


_MISSING = object()


def differences(recorded: Mapping, current: Mapping) -> list[tuple[str, Any, Any]]:
    """(setting, recorded value, current value) for every setting that differs, in the current settings' order."""
    a, b = flatten(normalise(recorded)), flatten(normalise(current))
    keys = list(b) + [k for k in a if k not in b]
    return [(k, a.get(k, _MISSING), b.get(k, _MISSING)) for k in keys if a.get(k, _MISSING) != b.get(k, _MISSING)]


def _show(v: Any) -> str:
    if v is _MISSING:
        return "(not recorded)"
    if v is None:
        return "none"
    if isinstance(v, list) and all(isinstance(x, (int, float, str)) for x in v):
        return ",".join(str(x) for x in v) or "(empty)"
    return json.dumps(v) if isinstance(v, (dict, list, bool)) else str(v)


def describe(key: str, flags: Mapping[str, str]) -> str:
    """A setting's name as the user knows it: its command-line flag, with the stored name when that differs."""
    flag = flags.get(key)
    if flag is None:
        return key
    return flag if flag.lstrip("-").replace("-", "_") == key else f"{flag} ({key})"


def check_same_settings(recorded: Mapping, current: Mapping, what: str, flags: Mapping[str, str] | None = None,
                        hint: str = "rerun with the recorded settings to resume it, or choose another --out",
                        ignore: frozenset[str] = frozenset()) -> None:
    """Raise ValueError naming every setting (except `ignore`d keys) that differs between `recorded` and `current`:
    "<what> was made with other settings: --seeds 1000000 there, 1000001 now; <hint>"."""
    diffs = [d for d in differences(recorded, current) if d[0] not in ignore]
    if diffs:
        told = "; ".join(f"{describe(k, flags or {})} {_show(old)} there, {_show(new)} now" for k, old, new in diffs)
        raise ValueError(f"{what} was made with other settings: {told}; {hint}")
