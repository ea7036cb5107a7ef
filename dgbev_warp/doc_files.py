"""Reading the small YAML / JSON documents a user writes (rig files, config files) with bounded memory and time.

* :func:`read_text`: the file as UTF-8 text; a directory, a FIFO, a file over :data:`MAX_FILE_BYTES` or bytes that are
  not UTF-8 are a ``ValueError`` naming the file.
* :func:`load_yaml`: a YAML document through a ``yaml.SafeLoader`` subclass, checked on the composed node graph
  before anything is constructed: at most :data:`MAX_ALIASES` aliases and :data:`MAX_NODES` values once every alias
  is expanded (a 400-byte file of nested aliases expands to billions of values), no recursive alias, no duplicate
  key in a mapping, every key a plain scalar (a string, number, boolean or null); merge keys (``<<: *base``) merge
  as YAML says, a key given in the mapping itself overriding the merged one.
* :func:`load_json`: a JSON document; a duplicate key in an object is refused.
* :func:`load_document`: a ``.yaml`` / ``.yml`` / ``.json`` file read with the above, YAML numbers as YAML 1.2 reads
  them (:func:`yaml12_loader`): the one reader of rig files and config files.
* :func:`short_repr`: a value's ``repr`` bounded in length (and in the time it takes), for error messages.

Every error is a :class:`DocumentError` (a ``ValueError``) whose message starts with ``<what> <path>``.
"""
from __future__ import annotations

import json
import reprlib
from pathlib import Path

MAX_FILE_BYTES = 4 * 2**20  # a rig or config file is a few KB
MAX_ALIASES = 1000  # YAML aliases (``*name``) in one document
MAX_NODES = 100_000  # values of a document with every alias expanded
MAX_INT_DIGITS = 40  # digits of an integer in a document (an int64 has 19)

_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxdict, _REPR.maxlist, _REPR.maxtuple, _REPR.maxset = 3, 6, 6, 6, 6
_REPR.maxstring, _REPR.maxlong, _REPR.maxother = 80, 40, 80


class DocumentError(ValueError):
    """A document file that cannot be read as a plain mapping within the limits of this module."""


def short_repr(value) -> str:
    """``repr(value)`` for an error message: nested containers, long strings and long integers abbreviated with
    ``...`` (at most a few hundred characters, computed without walking the whole value)."""
    return _REPR.repr(value)


def read_text(path, what: str) -> str:
    """The UTF-8 text of ``path``; ``what`` names the file in errors (``"rig file"``, ``"config file"``)."""
    p = Path(path)
    if not p.exists():
        raise DocumentError(f"{what} {p} does not exist")
    if p.is_dir():
        raise DocumentError(f"{what} {p} is a directory; expected a file")
    if not p.is_file():
        raise DocumentError(f"{what} {p} is not a regular file (a FIFO, socket or device); expected a file")
    size = p.stat().st_size
    if size > MAX_FILE_BYTES:
        raise DocumentError(f"{what} {p} is {size} bytes; a {what} may be at most {MAX_FILE_BYTES} bytes")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise DocumentError(f"{what} {p} could not be read: {exc.strerror or exc}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DocumentError(f"{what} {p} is not UTF-8 text ({exc.reason} at byte {exc.start})") from None


def _check_int(text: str, what: str, path) -> None:
    digits = text.lstrip("+-").replace("_", "")
    if len(digits) > MAX_INT_DIGITS:
        raise DocumentError(f"{what} {path}: an integer of {len(digits)} digits ({short_repr(text)}); at most "
                            f"{MAX_INT_DIGITS} digits")


def load_json(text: str, path, what: str):
    """The parsed JSON document ``text`` of file ``path``; duplicate keys, integers of more than
    :data:`MAX_INT_DIGITS` digits and documents nested too deeply are refused."""
    def pairs(items):
        out = {}
        for k, v in items:
            if k in out:
                raise DocumentError(f"{what} {path}: duplicate key {short_repr(k)} in an object (JSON keeps the "
                                    "last one silently; give each key once)")
            out[k] = v
        return out

    def parse_int(s: str) -> int:
        _check_int(s, what, path)
        return int(s)

    try:
        return json.loads(text, object_pairs_hook=pairs, parse_int=parse_int)
    except json.JSONDecodeError as exc:
        raise DocumentError(f"{what} {path} is not valid JSON: {exc}") from None
    except RecursionError:
        raise DocumentError(f"{what} {path} is nested too deeply") from None


_MERGE_TAG = "tag:yaml.org,2002:merge"


def _check_graph(loader, root, what: str, path) -> None:
    """The composed document ``root``: expanded size, cycles, mapping keys (module docstring)."""
    import yaml
    from yaml.nodes import MappingNode, ScalarNode, SequenceNode

    def where(node) -> str:
        m = getattr(node, "start_mark", None)
        return f", line {m.line + 1}, column {m.column + 1}" if m is not None else ""

    size: dict[int, int] = {}
    on_path: set[int] = set()
    stack = [(root, False)]
    while stack:
        node, done = stack.pop()
        nid = id(node)
        if done:
            on_path.discard(nid)
            kids = _children(node)
            size[nid] = min(MAX_NODES + 1, 1 + sum(size[id(c)] for c in kids))
            if size[nid] > MAX_NODES:
                raise DocumentError(f"{what} {path}: its aliases expand to more than {MAX_NODES} values (the limit "
                                    f"of a {what}; {MAX_ALIASES} aliases at most){where(node)}")
            continue
        if nid in size:
            continue
        if nid in on_path:
            raise DocumentError(f"{what} {path}: a recursive alias (a value that contains itself){where(node)}")
        if isinstance(node, ScalarNode):
            if node.tag == "tag:yaml.org,2002:int":
                _check_int(node.value, what, path)
            size[nid] = 1
            continue
        if isinstance(node, MappingNode):
            seen = set()
            for k, _ in node.value:
                if k.tag == _MERGE_TAG:
                    continue
                if not isinstance(k, ScalarNode):
                    kind = "list" if isinstance(k, SequenceNode) else "mapping"
                    raise DocumentError(f"{what} {path}: a mapping key is a {kind}{where(k)}; keys must be plain "
                                        "names or numbers")
                try:
                    key = loader.construct_object(k)
                except yaml.YAMLError as exc:
                    raise DocumentError(f"{what} {path} is not a plain YAML mapping: {exc}") from None
                try:
                    dup = key in seen
                except TypeError:
                    raise DocumentError(f"{what} {path}: a mapping key is not a plain name or number"
                                        f"{where(k)}") from None
                if dup:
                    raise DocumentError(f"{what} {path}: duplicate key {short_repr(key)}{where(k)} (give each key "
                                        "once)")
                seen.add(key)
        on_path.add(nid)
        stack.append((node, True))
        stack.extend((c, False) for c in _children(node))


def _children(node) -> list:
    from yaml.nodes import MappingNode, SequenceNode

    if isinstance(node, SequenceNode):
        return list(node.value)
    if isinstance(node, MappingNode):
        return [x for kv in node.value for x in kv]
    return []


def bounded_loader(base, what: str, path):
    """A subclass of the ``yaml`` loader class ``base`` that counts aliases while composing and checks the composed
    document (:func:`_check_graph`) before constructing it."""
    import yaml

    class Bounded(base):
        def __init__(self, stream):
            super().__init__(stream)
            self._aliases = 0

        def compose_node(self, parent, index):
            if self.check_event(yaml.events.AliasEvent):
                self._aliases += 1
                if self._aliases > MAX_ALIASES:
                    raise DocumentError(f"{what} {path}: more than {MAX_ALIASES} YAML aliases (the limit of a "
                                        f"{what})")
            return super().compose_node(parent, index)

        def construct_document(self, node):
            _check_graph(self, node, what, path)
            return super().construct_document(node)

    return Bounded


def load_yaml(text: str, path, what: str, base=None):
    """The parsed YAML document ``text`` of file ``path`` through ``base`` (a ``yaml.SafeLoader`` subclass; default
    ``yaml.SafeLoader``), bounded and checked as the module docstring says."""
    import yaml

    loader = bounded_loader(base or yaml.SafeLoader, what, path)
    try:
        return yaml.load(text, Loader=loader)  # noqa: S506 - a SafeLoader subclass
    except DocumentError:
        raise
    except yaml.YAMLError as exc:  # a python/* tag (ConstructorError), a syntax error
        raise DocumentError(f"{what} {path} is not a plain YAML mapping: {exc}") from None
    except RecursionError:
        raise DocumentError(f"{what} {path} is nested too deeply") from None
    except (ValueError, OverflowError) as exc:  # a constructor's own conversion (int / float of a scalar)
        raise DocumentError(f"{what} {path}: a value could not be read ({short_repr(str(exc))})") from None


_YAML12 = None


def yaml12_loader():
    """``yaml.SafeLoader`` with YAML 1.2's numbers: PyYAML follows YAML 1.1, which reads ``1:30`` as the base-60
    integer 90, ``012`` as octal 10, and ``1e-3`` or ``1.0e400`` (no dot or no exponent sign) as strings."""
    global _YAML12
    if _YAML12 is not None:
        return _YAML12
    import re

    import yaml

    class Loader(yaml.SafeLoader):
        pass

    int_tag, float_tag = "tag:yaml.org,2002:int", "tag:yaml.org,2002:float"
    Loader.yaml_implicit_resolvers = {k: [(tag, rx) for tag, rx in v if tag not in (int_tag, float_tag)]
                                      for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()}
    Loader.add_implicit_resolver(int_tag, re.compile(r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$"),
                                 list("-+0123456789"))
    Loader.add_implicit_resolver(
        float_tag, re.compile(r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?|[-+]?\.(?:inf|Inf|INF)"
                              r"|\.(?:nan|NaN|NAN))$"), list("-+0123456789."))

    def to_int(loader, node):
        v = loader.construct_scalar(node)
        return int(v[2:], 8) if v.startswith("0o") else int(v[2:], 16) if v.startswith("0x") else int(v, 10)

    def to_float(loader, node):
        v = loader.construct_scalar(node).lower()
        return float(v.replace(".inf", "inf").replace(".nan", "nan"))

    Loader.add_constructor(int_tag, to_int)
    Loader.add_constructor(float_tag, to_float)
    _YAML12 = Loader
    return Loader


DOCUMENT_SUFFIXES = (".yaml", ".yml", ".json")


def load_document(path, what: str):
    """The parsed document of a ``.yaml`` / ``.yml`` / ``.json`` file: :func:`read_text`, then :func:`load_yaml`
    (with :func:`yaml12_loader`) or :func:`load_json` by the suffix. A ``ValueError`` names ``what`` and the file."""
    p = Path(path)
    if p.suffix not in DOCUMENT_SUFFIXES:
        raise DocumentError(f"{what} {p}: expected a .yaml, .yml or .json file")
    text = read_text(p, what)
    if p.suffix in (".yaml", ".yml"):
        return load_yaml(text, p, what, yaml12_loader())
    return load_json(text, p, what)
