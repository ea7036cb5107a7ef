"""Config typing as a rule over every field of every config dataclass (the fields are walked, not listed).

For each leaf field, from its annotation alone: values of the right type (each differing from the default) round-trip
through a JSON and a YAML config file and through ``--set``; values of a wrong type (a float or a boolean for an
integer, a string for a number, a number for a string, a wrong tuple length or element, null where null is not
allowed) are refused with a ``ValueError`` that names the key, from a file and from ``validate()`` of a config set
in code; a boolean spelt as a string (``yes`` / ``off``) is read from a file, refused in code.
"""
import dataclasses
import json
import types
import typing

import pytest
import yaml

from dgbev_warp.config import ExperimentConfig, apply_override, load_config, to_dict
from config_leaves import config_leaves

UNION = (typing.Union, types.UnionType)


LEAVES = list(config_leaves(ExperimentConfig))
DEFAULTS = to_dict(ExperimentConfig())


def _get(d, key):
    for p in key.split("."):
        d = d[p]
    return d


def _nested(key, value) -> dict:
    out = value
    for p in reversed(key.split(".")):
        out = {p: out}
    return out


def _split(typ):
    """(inner type, optional?)"""
    if typing.get_origin(typ) in UNION:
        args = typing.get_args(typ)
        return [a for a in args if a is not type(None)][0], type(None) in args
    return typ, False


def _right(typ, default):
    """Values of type ``typ`` (each != ``default``) and what the field holds after loading."""
    inner, optional = _split(typ)
    origin, args = typing.get_origin(inner), typing.get_args(inner)
    out = []
    if optional:
        out.append((None, None))
    if origin is typing.Literal:  # a choice: every other choice the annotation lists
        out += [(a, a) for a in args]
    elif inner is bool:
        out.append((not default, not default))
    elif inner is int:
        v = (default or 0) + 3
        out.append((v, v))
    elif inner is float:
        v = (default or 0.0) + 0.375
        out += [(v, v), (int(round(v)) + 1, float(int(round(v)) + 1))]  # an integer is a number
    elif inner is str:
        out.append(((default or "") + "-other", (default or "") + "-other"))
    elif origin is tuple:
        if args[-1] is Ellipsis:
            out.append(([0.25, 1.5, 3.0], (0.25, 1.5, 3.0)))
        else:
            vals = [a(7) if a is int else 7.25 + i for i, a in enumerate(args)]
            out.append((vals, tuple(vals)))
    else:
        raise AssertionError(f"no rule for {typ}")
    return [(v, h) for v, h in out if h != default]


def _wrong(typ):
    inner, optional = _split(typ)
    origin, args = typing.get_origin(inner), typing.get_args(inner)
    bad = [] if optional else [None]
    if origin is typing.Literal:  # a string that is not one of the choices, a choice's case changed, a number
        bad += [args[0] + "-other", args[0].upper(), 3, [args[0]]]
    elif inner is bool:
        bad += [1, 0.0, "maybe", [True]]
    elif inner is int:
        bad += [2.5, 2.0, True, "2", [2]]
    elif inner is float:
        bad += [True, "x", "1.0 m", [1.0]]
    elif inner is str:
        bad += [3, True, ["a"], 1.5]
    elif origin is tuple:
        elem, n = args[0], (2 if args[-1] is Ellipsis else len(args))
        ok = 7 if elem is int else 7.5
        bad += [ok, "1,2", [True] * n, ["a"] * n]  # a scalar, a string, booleans, strings
        if args[-1] is not Ellipsis:
            bad += [[ok] * (n + 1), [ok] * (n - 1)]  # wrong lengths
        if elem is int:
            bad += [[2.5] * n]
    else:
        raise AssertionError(f"no rule for {typ}")
    return bad


def test_the_walk_covers_every_kind_of_annotation():
    kinds = {typing.get_origin(_split(t)[0]) or _split(t)[0] for _, t in LEAVES}
    assert {bool, int, float, str, tuple, typing.Literal} <= kinds
    assert any(_split(t)[1] for _, t in LEAVES)  # optionals
    assert len(LEAVES) > 60


@pytest.mark.parametrize("key,typ", LEAVES, ids=[k for k, _ in LEAVES])
def test_right_types_round_trip_through_json_yaml_and_set(key, typ, tmp_path):
    default = _get(DEFAULTS, key)
    cases = _right(typ, default)
    assert cases, key
    for value, held in cases:
        if key == "method":  # a method switches components; its own values are tested in test_config.py
            continue
        for suffix, dump in ((".json", json.dumps), (".yaml", yaml.safe_dump)):
            path = tmp_path / f"c{suffix}"
            path.write_text(dump(_nested(key, value)))
            cfg = load_config(path)
            got = _get(to_dict(cfg), key)
            assert got == (list(held) if isinstance(held, tuple) else held) or got == held, (key, suffix, value, got)
            assert type(_get(dataclasses.asdict(cfg), key)) is type(held) or held is None, (key, suffix)
        if value is not None:  # --set takes the command-line spelling
            cfg = ExperimentConfig()
            text = ",".join(map(str, value)) if isinstance(value, list) else str(value)
            apply_override(cfg, f"{key}={text}")
            got = _get(dataclasses.asdict(cfg), key)
            assert got == held, (key, text, got)


@pytest.mark.parametrize("key,typ", LEAVES, ids=[k for k, _ in LEAVES])
def test_wrong_types_are_refused_naming_the_key(key, typ, tmp_path):
    for value in _wrong(typ):
        for suffix, dump in ((".json", json.dumps), (".yaml", yaml.safe_dump)):
            path = tmp_path / f"c{suffix}"
            path.write_text(dump(_nested(key, value)))
            with pytest.raises(ValueError) as err:
                load_config(path)
            assert key in str(err.value) and str(path) in str(err.value), (key, value, str(err.value))
        cfg = ExperimentConfig()  # set in code, caught by validate()
        obj = cfg
        *path_, last = key.split(".")
        for p in path_:
            obj = getattr(obj, p)
        setattr(obj, last, tuple(value) if isinstance(value, list) else value)
        with pytest.raises(ValueError) as err:
            cfg.validate()
        assert key in str(err.value), (key, value, str(err.value))
    if _split(typ)[0] is bool:  # a file may spell a boolean "yes" / "off"; a config set in code must hold a bool
        for text, want in (("yes", True), ("off", False)):
            path = tmp_path / "c.yaml"
            path.write_text(f"{key.split('.')[0]}:\n  {key.split('.')[1]}: '{text}'\n" if "." in key else
                            f"{key}: '{text}'\n")
            assert _get(dataclasses.asdict(load_config(path)), key) is want, (key, text)
            cfg = ExperimentConfig()
            setattr(getattr(cfg, key.split(".")[0]), key.split(".")[1], text)
            with pytest.raises(ValueError, match=key.replace(".", r"\.")):
                cfg.validate()
