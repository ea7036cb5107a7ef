"""A config as files hold it: nested dicts (``to_dict`` / ``from_dict``), ``config.json`` written atomically, and
JSON or YAML config files read through :func:`dgbev_warp.doc_files.load_document`."""
from __future__ import annotations

import json
import os
import typing
from dataclasses import asdict, fields, is_dataclass
from pathlib import Path

from ..doc_files import short_repr as _r
from ..typed_fields import typed as _typed
from .compat import stored_defaults
from .presets import METHOD_SWITCHES, apply_method
from .schema import ExperimentConfig

def to_dict(cfg: ExperimentConfig) -> dict:
    return asdict(cfg)


# A stored config (a run folder's config.json, a checkpoint's "config") written before a field existed was trained
# with the behaviour it had then: those keys take these values instead of today's defaults when absent (the
# fields' ``stored`` metadata).
STORED_DEFAULTS = stored_defaults()


def stored_config_defaults() -> dict:
    """What a key absent from a stored config stands for (:func:`to_dict`'s layout): today's defaults, except the
    keys of ``STORED_DEFAULTS``, which take the behaviour of the code before they existed. Comparisons of a stored
    config with a requested one (resume, ``--eval-only``) fill the gaps from this."""
    d = to_dict(ExperimentConfig())
    for (section, key), value in STORED_DEFAULTS.items():
        d[section][key] = value
    return d


def from_dict(d: dict, stored: bool = False) -> ExperimentConfig:
    """An :class:`ExperimentConfig` from nested mappings (a parsed config file): every value is checked against its
    field's declared type (:func:`~dgbev_warp.typed_fields.typed`: strict, no silent conversions), unknown keys
    are refused; a ``ValueError`` names the key. Values are checked by :meth:`ExperimentConfig.validate`. Missing keys take the dataclass defaults, or with ``stored=True`` (the config a
    run or checkpoint was trained with) the behaviour of the code before the key existed (``STORED_DEFAULTS``);
    where ``d`` names its ``method``, a missing component switch (``METHOD_SWITCHES``: ``idd.enabled``, ...,
    ``model.cam_convs``) takes that method's value (:func:`~dgbev_warp.config.presets.apply_method`)."""
    if stored and isinstance(d, dict):
        d = dict(d)
        for (section, key), value in STORED_DEFAULTS.items():
            if isinstance(d.get(section), dict) and key not in d[section]:
                d[section] = {**d[section], key: value}
    def build(cls, values, prefix: str):
        if not isinstance(values, dict):
            where = f"config key {prefix[:-1]}" if prefix else "the config"
            raise ValueError(f"{where}: expected a mapping of {cls.__name__} fields, got {_r(values)}")
        unknown = set(values) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown config keys for {cls.__name__}"
                             f"{f' (section {prefix[:-1]})' if prefix else ''}: {_r(sorted(map(str, unknown)))}")
        hints = typing.get_type_hints(cls)
        obj = cls()  # the defaults; each given value replaces one (checked by type here, by value in validate())
        for f in fields(cls):
            if f.name not in values:
                continue
            t = hints[f.name]
            key = prefix + f.name
            setattr(obj, f.name,
                    build(t, values[f.name], key + ".") if is_dataclass(t) else _typed(values[f.name], t, key))
        return obj

    cfg = build(ExperimentConfig, d, "")
    if "method" in d:
        ref = apply_method(ExperimentConfig(), cfg.method)
        for section, key in METHOD_SWITCHES:
            if key not in d.get(section, {}):
                setattr(getattr(cfg, section), key, getattr(getattr(ref, section), key))
    return cfg


def save_config(cfg: ExperimentConfig, path: Path) -> None:
    """Write ``cfg`` as JSON to ``path`` atomically: a temporary file in the same folder, flushed to disk and renamed
    over ``path``, so a failed write (a full disk) leaves the old file whole. An ``OSError`` names ``path``."""
    path = Path(path)
    text = json.dumps(to_dict(cfg), indent=2)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise OSError(exc.errno, f"config file {path} could not be written ({exc.strerror or exc}); an earlier "
                                 "file of that name, if any, is unchanged") from None


def load_config(path: Path) -> ExperimentConfig:
    """Load a config written by :func:`save_config` (JSON) or a YAML file (``yaml.load`` with a safe loader: no code
    runs, a tag that would construct a Python object is refused; numbers as YAML 1.2 reads them, so ``1:30`` is a
    string, not 90), through :mod:`dgbev_warp.doc_files`: a duplicate key, a YAML alias expansion beyond its limits,
    an integer of more than 40 digits is refused. Every error is a ``ValueError`` naming the file (and the key); a missing file is a
    ``FileNotFoundError`` naming it."""
    from ..doc_files import load_document, load_json, read_text

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"config file {path} does not exist")
    if path.suffix in (".yaml", ".yml", ".json"):  # aliases bounded, duplicate keys refused, YAML 1.2 numbers
        data = load_document(path, "config file")
    else:  # a config.json-like file of another name: JSON
        data = load_json(read_text(path, "config file"), path, "config file")
    if not isinstance(data, dict):
        raise ValueError(f"config file {path} must hold a mapping, got {type(data).__name__}")
    try:
        return from_dict(data)
    except ValueError as exc:
        raise ValueError(f"config file {path}: {exc}") from None
