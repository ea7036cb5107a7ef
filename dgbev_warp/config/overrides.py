"""Command-line overrides: ``section.field=value`` applied to a config, the value typed by the field's annotation."""
from __future__ import annotations

import typing
from dataclasses import fields, is_dataclass

from ..typed_fields import coerce as _coerce
from .presets import apply_method
from .schema import ExperimentConfig

def apply_override(cfg: ExperimentConfig, assignment: str) -> None:
    """Apply one ``section.field=value`` (or ``field=value`` for top-level fields) override in place. Whitespace
    around the key and the value is not part of them."""
    if not isinstance(assignment, str):
        raise TypeError(f"config override must be a string section.key=value, got {type(assignment).__name__} "
                        f"{assignment!r}")
    if "=" not in assignment:
        raise ValueError(f"config override must look like section.key=value, got {assignment!r}")
    key, value = assignment.split("=", 1)
    value = value.strip()
    obj = cfg
    parts = key.strip().split(".")
    for p in parts[:-1]:
        if not is_dataclass(obj) or p not in {f.name for f in fields(obj)}:
            raise ValueError(f"unknown config key {key!r} (no section {p!r}); sections: "
                             f"{[f.name for f in fields(ExperimentConfig) if is_dataclass(getattr(cfg, f.name))]}")
        obj = getattr(obj, p)
    if not is_dataclass(obj):
        raise ValueError(f"unknown config key {key!r}: {'.'.join(parts[:-1])} is a field, not a section")
    hints = typing.get_type_hints(type(obj))
    name = parts[-1]
    if name not in hints or name not in {f.name for f in fields(obj)}:
        raise ValueError(f"unknown config key {key!r}; {type(obj).__name__} has {[f.name for f in fields(obj)]}")
    if is_dataclass(hints[name]):
        raise ValueError(f"config key {key!r} is a section; set its fields ({key}.<field>=value)")
    coerced = _coerce(value, hints[name], key)
    if obj is cfg and name == "method":  # `method=` switches the DG-BEV components like --method does
        apply_method(cfg, coerced)
        return
    setattr(obj, name, coerced)
