"""Stage configs with nested sections: one frozen dataclass per stage whose parts (the VAE, the RSSM, PPO, ...) are
frozen dataclasses of their own, and the flat key names the configs had before the sections.

A sectioned config class declares ``FLAT_KEYS``: every flat name it had -> ``(section, field)`` (``(None, name)``
for a field that stayed at the top), in the order of the old flat config. That one table gives

- ``to_dict()`` the nested record (what ``config.json`` and checkpoints hold) and ``flat()`` the old flat one (run
  keys that must not change, diffs);
- ``from_record(d)`` a config from a nested record, a flat one (runs stored before the sections) or a mix;
  an unknown key is refused by name with the valid ones;
- ``override(**kw)`` with top-level names, ``"section.field"`` keys, flat names, or a section name with a dict of its
  fields (merged) or a section instance (replaced);
- read-only attributes under the flat names (``cfg.vae_steps`` is ``cfg.vae.steps``), so scripts and stored
  ``--set`` lines from before the sections keep working. A flat name equal to a section's name (``temporal``, the
  variant's kind) is not an attribute — ``cfg.temporal`` is the section — but still a key of ``override`` and
  ``from_record`` (``temporal="gru"`` sets ``temporal.kind``).

Value ranges stay with each config's ``__post_init__``.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any

__all__ = ["section_types", "unknown_keys", "nested_kwargs", "flat_dict", "dotted_keys", "install_flat_aliases", "SectionedConfig"]


def section_types(cls: type) -> dict[str, type]:
    """{field name: its dataclass type} of the fields of `cls` that are sections."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if dataclasses.is_dataclass(hints.get(f.name))}


def _path(cls: type, key: str) -> tuple[str | None, str]:
    """(section or None, field) of a flat, dotted or top-level key of `cls`; KeyError when it names nothing."""
    sections = section_types(cls)
    if "." in key:
        sec, _, name = key.partition(".")
        if sec in sections and name in {f.name for f in dataclasses.fields(sections[sec])}:
            return sec, name
        raise KeyError(key)
    flat = getattr(cls, "FLAT_KEYS", {})
    if key in flat:
        return flat[key]
    if key in {f.name for f in dataclasses.fields(cls)} and key not in sections:
        return None, key
    raise KeyError(key)


def dotted_keys(cls: type) -> list[str]:
    """Every key of `cls` in the ``--set`` syntax: top-level fields and ``section.field``."""
    sections = section_types(cls)
    out = []
    for f in dataclasses.fields(cls):
        if f.name in sections:
            out += [f"{f.name}.{g.name}" for g in dataclasses.fields(sections[f.name])]
        else:
            out.append(f.name)
    return out


def unknown_keys(cls: type, record: dict[str, Any]) -> list[str]:
    """The keys of `record` (nested, flat, dotted or mixed) that name no option of `cls`."""
    sections = section_types(cls)
    bad = []
    for key, value in record.items():
        if key in sections and isinstance(value, dict):
            known = {f.name for f in dataclasses.fields(sections[key])}
            bad += [f"{key}.{u}" for u in sorted(set(value) - known)]
            continue
        if key in sections and dataclasses.is_dataclass(value):
            continue
        try:
            _path(cls, key)
        except KeyError:
            bad.append(key)
    return bad


def nested_kwargs(cls: type, record: dict[str, Any], base: Any = None, what: str | None = None) -> dict[str, Any]:
    """Keyword arguments of `cls` (sections as instances) from `record` (nested, flat, dotted or mixed), over `base`
    (an instance; default the class defaults). ValueError naming each unknown key and listing the valid ones
    ("unknown `what` options [...]")."""
    what = what or cls.__name__
    bad = unknown_keys(cls, record)
    if bad:
        raise ValueError(f"unknown {what} options {bad}; known: {', '.join(dotted_keys(cls))}")
    sections = section_types(cls)
    top: dict[str, Any] = {}
    parts: dict[str, dict[str, Any]] = {s: {} for s in sections}
    for key, value in record.items():
        if key in sections and dataclasses.is_dataclass(value):  # a whole section
            if not isinstance(value, sections[key]):
                raise ValueError(f"{what} option {key} must be a {sections[key].__name__}, got "
                                 f"{type(value).__name__}")
            parts[key] = {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
        elif key in sections and isinstance(value, dict):  # some of a section's fields
            parts[key].update(value)
        else:
            sec, name = _path(cls, key)
            (top if sec is None else parts[sec])[name] = value
    out = dict(top)
    for sec, fields in parts.items():
        if fields or base is not None:
            start = getattr(base, sec) if base is not None else sections[sec]()
            out[sec] = dataclasses.replace(start, **fields) if fields else start
    return out


def flat_dict(cfg: Any) -> dict[str, Any]:
    """The config as the flat record of its flat names (FLAT_KEYS order), sections' fields included."""
    out = {}
    for flat, (sec, name) in type(cfg).FLAT_KEYS.items():
        value = getattr(getattr(cfg, sec), name) if sec else getattr(cfg, name)
        out[flat] = dataclasses.asdict(value) if dataclasses.is_dataclass(value) else value
    return out


def install_flat_aliases(cls: type) -> type:
    """Read-only properties on `cls` for its flat names that are neither a field nor a section (class decorator)."""
    taken = {f.name for f in dataclasses.fields(cls)}
    for flat, (sec, name) in cls.FLAT_KEYS.items():
        if sec is None or flat in taken:
            continue
        setattr(cls, flat, property(lambda self, s=sec, n=name: getattr(getattr(self, s), n),
                                    doc=f"{sec}.{name} (the flat name of before the sections)"))
    return cls


class SectionedConfig:
    """Mixin of a frozen dataclass config with sections and ``FLAT_KEYS`` (module docstring)."""

    FLAT_KEYS: typing.ClassVar[dict[str, tuple[str | None, str]]] = {}

    def _coerce_sections(self) -> None:
        """Sections given as dicts (a nested record: `Config(**cfg.to_dict())`) become their dataclasses; an unknown
        field of one is refused by name. Called first by the config's __post_init__."""
        for name, t in section_types(type(self)).items():
            value = getattr(self, name)
            if isinstance(value, dict):
                bad = sorted(set(value) - {f.name for f in dataclasses.fields(t)})
                if bad:
                    raise ValueError(f"{type(self).__name__}.{name}: unknown options {bad}; known: "
                                     f"{', '.join(f.name for f in dataclasses.fields(t))}")
                object.__setattr__(self, name, t(**value))
            elif not isinstance(value, t):
                raise ValueError(f"{type(self).__name__}.{name} must be a {t.__name__} (or a dict of its fields), got "
                                 f"{type(value).__name__}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def flat(self) -> dict[str, Any]:
        return flat_dict(self)

    @classmethod
    def from_record(cls, record: dict[str, Any], what: str | None = None):
        return cls(**nested_kwargs(cls, dict(record), what=what))

    def override(self, **kw: Any):
        if not kw:
            return self
        return dataclasses.replace(self, **nested_kwargs(type(self), kw, base=self))
