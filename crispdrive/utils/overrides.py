"""One `--set KEY=VALUE` syntax for every stage's typed config, checked when the command line is read.

``parse_overrides(items, ConfigClass)`` turns the repeatable ``--set`` pairs into keyword arguments for the config's
``override``: each value is cast to the type of the field it names (``int``, ``float``, ``bool``, ``str``,
``X | None``, ``tuple[X, ...]`` from comma-separated values, ``dict`` fields by ``a.b=value``), and a pair that names
no field or does not fit its type fails here, naming the pair, the field's type and the known fields — not later,
deep inside a model. Value ranges stay with the config's own ``__post_init__``.

A config with sections (``crispdrive.utils.sections``: ``WorldModelConfig.vae``, ``PolicyConfig.ppo``, ...) takes
``section.field=value``, cast by the section field's type, and the flat names of before the sections
(``vae_steps=2400`` is ``vae.steps=2400``).

    --set steps=500 --set vae.steps=2400 --set encoder.measurements=false --set seeds=0,1,2 --set wm.steps=50
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any

from .sections import dotted_keys, section_types

__all__ = ["parse_overrides", "cast_value"]

_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


def _type_name(t: Any) -> str:
    return getattr(t, "__name__", None) if isinstance(t, type) else str(t).replace("typing.", "")


def _a(t: Any) -> str:
    name = _type_name(t)
    return ("an " if name[:1] in "aeiou" else "a ") + name


def cast_value(text: str, t: Any) -> Any:
    """`text` as a value of type `t` (a field's type hint); ValueError when it is none."""
    origin, args = typing.get_origin(t), typing.get_args(t)
    if origin in (typing.Union, types.UnionType):
        if text.lower() in ("none", "null") and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return cast_value(text, a)
            except ValueError:
                continue
        raise ValueError(f"expected {_type_name(t)}")
    if origin is tuple:
        parts = [p.strip() for p in text.split(",") if p.strip()] if text.strip() else []
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(cast_value(p, args[0]) for p in parts)
        if args and len(parts) != len(args):
            raise ValueError(f"expected {len(args)} comma-separated values")
        return tuple(cast_value(p, a) for p, a in zip(parts, args)) if args else tuple(parts)
    if t is bool:
        low = text.strip().lower()
        if low in _TRUE:
            return True
        if low in _FALSE:
            return False
        raise ValueError("expected true or false")
    if t is int:
        try:
            return int(text.replace("_", ""))  # exact, however large
        except ValueError:
            pass
        try:
            f = float(text.replace("_", ""))  # 2e3
        except ValueError:
            raise ValueError("expected an integer") from None
        if not (math.isfinite(f) and f.is_integer()):
            raise ValueError("expected an integer")
        return int(f)
    if t is float:
        try:
            return float(text.replace("_", ""))
        except ValueError:
            raise ValueError("expected a number") from None
    if t is str:
        return text
    return _untyped(text)


def _untyped(text: str) -> Any:
    """A value for a field without a usable type (a dict's entries): int, float, bool or the string itself."""
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            continue
    return {"true": True, "false": False}.get(text.lower(), text)


def parse_overrides(items: list[str] | None, config: Any, *, flag: str = "--set",
                    sections: dict[str, type] | None = None) -> dict[str, Any]:
    """`flag` KEY=VALUE pairs -> typed keyword arguments for `config`'s ``override`` (a dataclass or its class).

    ``a.b=value`` sets entry b of the dict field a (merged over the config's current dict when `config` is an
    instance); with ``sections[a]`` a dataclass, b must be one of its fields and the value is cast to its type. A
    dict field is set by its entries only. A later pair of the same key wins."""
    cls = config if isinstance(config, type) else type(config)
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"parse_overrides: {cls!r} is not a dataclass config")
    hints = typing.get_type_hints(cls)
    known = [f.name for f in dataclasses.fields(cls)]
    out: dict[str, Any] = {}
    parts = section_types(cls)  # fields that are sections of their own (crispdrive.utils.sections)
    flat = getattr(cls, "FLAT_KEYS", {})
    for item in items or []:
        if not isinstance(item, str) or "=" not in item:
            raise ValueError(f"{flag} {item!r}: expected KEY=VALUE, e.g. {flag} {known[0]}=...")
        key, text = (s.strip() for s in item.split("=", 1))
        name, _, sub = key.partition(".")
        if name in parts or (not sub and flat.get(name, (None,))[0] is not None):
            if not sub and name in flat:  # a flat name of before the sections: vae_steps -> vae.steps
                name, sub = flat[name]
            if not sub:
                raise ValueError(f"{flag} {item!r}: {name} is a section; set its fields as {name}.FIELD=VALUE "
                                 f"({', '.join(f.name for f in dataclasses.fields(parts[name]))})")
            sec_hints = typing.get_type_hints(parts[name])
            if sub not in sec_hints or sub not in {f.name for f in dataclasses.fields(parts[name])}:
                raise ValueError(f"{flag} {item!r}: unknown option {name}.{sub}; the {name} section has: "
                                 f"{', '.join(f'{name}.{f.name}' for f in dataclasses.fields(parts[name]))}")
            try:
                out[f"{name}.{sub}"] = cast_value(text, sec_hints[sub])
            except ValueError as e:
                raise ValueError(f"{flag} {item!r}: {name}.{sub} takes {_a(sec_hints[sub])} ({e}), got "
                                 f"{text!r}") from None
            continue
        if name not in hints or name not in known:
            names = dotted_keys(cls) if parts else sorted(known)
            raise ValueError(f"{flag} {item!r}: unknown option {name!r}; known: {', '.join(names)}")
        t = hints[name]
        if sub:
            if t is not dict and typing.get_origin(t) is not dict:
                raise ValueError(f"{flag} {item!r}: {name} is {_a(t)}, not a section (a.b=value sets an "
                                 "entry of a dict field)")
            base = out.get(name)
            if base is None:
                base = dict(getattr(config, name)) if not isinstance(config, type) else {}
            section = (sections or {}).get(name)
            if section is None:
                value = _untyped(text)
            else:
                try:  # the one value it sets, kept under the key as written (the config's override takes both)
                    ((_, value),) = parse_overrides([f"{sub}={text}"], section, flag="").items()
                except ValueError as e:  # "'sub=text': why" -> named by the whole pair
                    why = str(e).split(": ", 1)[1]
                    raise ValueError(f"{flag} {item!r}: in section {name}: {why}") from None
            out[name] = {**base, sub: value}
            continue
        if t is dict or typing.get_origin(t) is dict:
            raise ValueError(f"{flag} {item!r}: {name} is a section; set its entries as {name}.KEY=VALUE")
        try:
            out[name] = cast_value(text, t)
        except ValueError as e:
            raise ValueError(f"{flag} {item!r}: {name} takes {_a(t)} ({e}), got {text!r}") from None
    return out
