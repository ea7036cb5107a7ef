"""The typing engine of the settings dataclasses (the experiment config and the model's and DG-BEV's settings it
is made of): a command-line string or a file's value checked against a field's annotation (booleans, integers,
numbers, strings, ``Literal[...]`` choices, unions such as ``X | None`` or ``float | tuple[float, float]``, fixed
and open tuples), strictly; and :func:`setting`, a dataclass field with the compatibility metadata that
``dgbev_warp.config.compat`` reads. Torch-free, so the settings of every layer use it."""
from __future__ import annotations

import numbers
import types
import typing
from dataclasses import field, fields, is_dataclass

from .doc_files import short_repr as _r

_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")
_UNION = (typing.Union, types.UnionType)


def setting(default=None, *, factory=None, **meta):
    """A dataclass field with ``default`` (or ``factory``) and the compatibility ``meta`` of the config
    (``dgbev_warp.config.schema``: ``resume``, ``eval``, ``cell``, ``architecture``, ``stored``)."""
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


def _union_member(convert, value, members: list, typ, key: str, shown: str):
    """``convert(value, member)`` for the first member of a union that takes ``value``: one member's own error
    when the union has one (``X | None``), else one error naming every member."""
    if len(members) == 1:
        return convert(value, members[0])
    for member in members:
        try:
            return convert(value, member)
        except ValueError:
            continue
    raise ValueError(f"config key {key}: expected {_type_name(typ)}, got {shown}")


def _type_name(typ) -> str:
    """``typ`` as the error messages write it: ``a boolean``, ``an integer``, ``a list of 2 numbers``, ..."""
    origin, args = typing.get_origin(typ), typing.get_args(typ)
    if origin in _UNION:
        non_none = [a for a in args if a is not type(None)]
        return " or ".join(_type_name(a) for a in non_none) + (" or null" if type(None) in args else "")
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0]).split(' ', 1)[1]}s"
        kinds = {_type_name(a).split(" ", 1)[1] for a in args}
        return f"a list of {len(args)} {kinds.pop() if len(kinds) == 1 else 'values'}s"
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}.get(typ, str(typ))


def _tuple_types(typ, n: int, key: str) -> tuple:
    """Element types of a ``tuple[...]`` annotation for a value of ``n`` elements (fixed lengths checked)."""
    args = typing.get_args(typ)
    if len(args) == 2 and args[1] is Ellipsis:
        return (args[0],) * n
    if n != len(args):
        raise ValueError(f"config key {key}: expected {_type_name(typ)}, got {n} value{'s' if n != 1 else ''}")
    return args


def coerce(value: str, typ, key: str):
    """A command-line string as the field type ``typ``: booleans from 1/true/yes/on and 0/false/no/off, numbers as
    Python parses them (``int`` refuses ``2.5``), tuples as ``a,b`` or ``(a,b)`` with the annotation's length."""
    origin = typing.get_origin(typ)
    args = typing.get_args(typ)
    if origin in _UNION:
        if value.lower() in ("none", "null", ""):
            if type(None) in args:
                return None
        return _union_member(lambda v, t: coerce(v, t, key), value, [a for a in args if a is not type(None)],
                             typ, key, repr(value))
    if origin is typing.Literal:
        if value in args:
            return value
        raise ValueError(f"config key {key}: expected {_type_name(typ)}, got {value!r}")
    if typ is bool:
        if value.lower() in _TRUE:
            return True
        if value.lower() in _FALSE:
            return False
        raise ValueError(f"config key {key}: expected a boolean, got {value!r}")
    if typ in (int, float, str):
        try:
            return typ(value)
        except ValueError:
            raise ValueError(f"config key {key}: expected {typ.__name__}, got {value!r}") from None
    if origin is tuple:
        parts = [p.strip() for p in value.strip("()[] ").split(",") if p.strip()]
        return tuple(coerce(p, t, key) for p, t in zip(parts, _tuple_types(typ, len(parts), key)))
    raise ValueError(f"config key {key}: cannot parse {value!r} as {typ}")


def typed(value, typ, key: str, bool_strings: bool = True):
    """A value from a config file (or a config object) checked against the field type ``typ``, strictly:

    * ``bool``: ``true``/``false``, or (``bool_strings``: a file's values) the strings the command line takes
      (1/true/yes/on, 0/false/no/off);
    * ``int``: integers only (``2.5``, ``2.0`` and ``"2"`` are refused; booleans are not integers);
    * ``float``: integers or floats (``"1e-3"`` is refused: YAML reads ``1e-3`` without a dot as a string);
    * ``str``: strings only; ``X | None``: ``null`` or an ``X``; ``X | Y``: the first member that takes the value
      (``float | tuple[float, float]``: a number or a pair);
    * ``tuple[...]``: a list (or tuple) with the annotation's length (``tuple[float, ...]``: any length), each
      element of its type.

    Returns the value as the field holds it (floats as ``float``, lists as tuples); a ``ValueError`` names the key.
    """
    origin, args = typing.get_origin(typ), typing.get_args(typ)
    if origin in _UNION:
        if value is None and type(None) in args:
            return None
        return _union_member(lambda v, t: typed(v, t, key, bool_strings), value,
                             [a for a in args if a is not type(None)], typ, key, _r(value))
    if origin is typing.Literal:  # a choice: one of the annotation's strings
        if isinstance(value, str) and value in args:
            return value
        raise ValueError(f"config key {key}: expected {_type_name(typ)}, got {_r(value)}")
    if typ is bool:
        if isinstance(value, bool):
            return value
        if bool_strings and isinstance(value, str) and value.strip().lower() in _TRUE + _FALSE:
            return value.strip().lower() in _TRUE
        raise ValueError(f"config key {key}: expected a boolean (true/false"
                         + (f", or one of the strings {'/'.join(_TRUE)} and {'/'.join(_FALSE)}" if bool_strings else "")
                         + f"), got {_r(value)}")
    if typ is int:
        if isinstance(value, numbers.Integral) and not isinstance(value, bool):
            if not -2**63 <= int(value) < 2**63:
                raise ValueError(f"config key {key}: expected an integer of at most 64 bits, got {_r(value)}")
            return int(value)
        raise ValueError(f"config key {key}: expected an integer (integers only, no floats or strings), got "
                         f"{_r(value)}")
    if typ is float:
        if isinstance(value, numbers.Real) and not isinstance(value, bool):
            try:
                return float(value)
            except OverflowError:
                raise ValueError(f"config key {key}: expected a finite number, got {_r(value)} (too large for a "
                                 "float)") from None
        hint = ""
        if isinstance(value, str):
            try:
                float(value)
                hint = " (a number in quotes is a string: write it without quotes)"
            except ValueError:
                pass
        raise ValueError(f"config key {key}: expected a number, got {_r(value)}{hint}")
    if typ is str:
        if isinstance(value, str):
            return value
        raise ValueError(f"config key {key}: expected a string, got {_r(value)}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"config key {key}: expected {_type_name(typ)}, got {_r(value)}")
        return tuple(typed(v, t, f"{key}[{i}]", bool_strings)
                     for i, (v, t) in enumerate(zip(value, _tuple_types(typ, len(value), key))))
    raise ValueError(f"config key {key}: unsupported field type {typ}")


def check_types(cfg, prefix: str = "") -> None:
    """Every field of ``cfg`` against its declared type (:func:`typed`; a boolean field must hold a real ``bool``);
    a ``ValueError`` names the key (``prefix`` + the field's dotted name)."""
    def walk(obj, prefix: str) -> None:
        hints = typing.get_type_hints(type(obj))
        for f in fields(obj):
            v, key = getattr(obj, f.name), prefix + f.name
            if is_dataclass(hints[f.name]):
                if not isinstance(v, hints[f.name]):
                    raise ValueError(f"config key {key}: expected a {hints[f.name].__name__}, got {v!r}")
                walk(v, key + ".")
            else:
                typed(v, hints[f.name], key, bool_strings=False)

    walk(cfg, prefix)
