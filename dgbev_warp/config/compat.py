"""Which config keys may differ where, read from the schema's field metadata (``resume``, ``eval``, ``cell``,
``architecture``, ``stored``: :mod:`.schema`): the checks of ``--resume``, ``--eval-only`` and the Table 1 cells
and the stored-config defaults all come from there."""
from __future__ import annotations

import typing
from dataclasses import fields, is_dataclass

from .schema import ExperimentConfig


def _walk(cls=ExperimentConfig, prefix: str = ""):
    """``(dotted key, metadata, is a section)`` of every field, sections before their fields."""
    hints = typing.get_type_hints(cls)
    for f in fields(cls):
        key = prefix + f.name
        section = is_dataclass(hints[f.name])
        yield key, f.metadata, section
        if section:
            yield from _walk(hints[f.name], key + ".")


def keys_with(flag: str) -> tuple[str, ...]:
    """The keys whose field carries ``flag``; a section is named with a trailing dot (``model.``: all its keys)."""
    return tuple(key + "." if section else key for key, meta, section in _walk() if meta.get(flag))


def resume_may_differ() -> dict[str, str]:
    """``{key: why}`` of the keys a run may be continued with other values of (``--resume``)."""
    return {key: meta["resume"] for key, meta, _ in _walk() if "resume" in meta}


def stored_defaults() -> dict[tuple[str, str], object]:
    """``{(section, key): value}``: what a key absent from a stored config stands for (the behaviour before it)."""
    return {tuple(key.split(".", 1)): meta["stored"] for key, meta, _ in _walk() if "stored" in meta}
