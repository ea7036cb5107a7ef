"""The package's import graph (every ``import`` statement of every module, at module level or inside a function)
has no cycle, imports downwards across the layers of ``docs/architecture.md`` (at most one upward import), and no
module under ``dgbev_warp/`` is longer than 600 lines."""
import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "dgbev_warp"
MAX_LINES = 600
MAX_UPWARD = 1
ALLOWED_CYCLES: list[set[str]] = []  # none


def _modules() -> dict[str, Path]:
    mods = {}
    for p in PKG.rglob("*.py"):
        rel = p.relative_to(ROOT)
        if rel.parts[1] == "kernels":  # the Warp kernels: a link to ../kernels, outside the package's layers
            continue
        name = ".".join(rel.with_suffix("").parts)
        mods[name[: -len(".__init__")] if name.endswith(".__init__") else name] = p
    return mods


def import_graph(mods: dict[str, Path]) -> dict[str, set[str]]:
    """``{module: {modules of dgbev_warp it imports}}``; ``from a import b`` counts ``a.b`` when that is a module,
    else ``a``."""
    graph = {}
    for mod, path in mods.items():
        package = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                deps.update(a.name for a in node.names if a.name in mods)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    parts = package.split(".")
                    base = ".".join(parts[: len(parts) - node.level + 1] + ([node.module] if node.module else []))
                else:
                    base = node.module or ""
                for a in node.names:
                    sub = f"{base}.{a.name}"
                    if sub in mods:
                        deps.add(sub)
                    elif base in mods:
                        deps.add(base)
        deps.discard(mod)
        graph[mod] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components of more than one module (Tarjan, iteratively)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = set()
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.add(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(comp)
    return out


def layers() -> list[tuple[str, list[str]]]:
    """The layers of ``docs/architecture.md``, bottom first: its table's rows ``| n | name | `prefix`, ... |``."""
    text = (ROOT / "docs" / "architecture.md").read_text()
    rows = re.findall(r"^\|\s*(\d+)\s*\|\s*([\w-]+)\s*\|([^|\n]*)\|", text, re.M)
    out = [(name, re.findall(r"`([\w.]+)`", prefixes)) for _, name, prefixes in sorted(rows, key=lambda r: int(r[0]))]
    assert out and all(p for _, p in out), "docs/architecture.md has no layer table"
    return out


def layer_of(mod: str, table) -> int:
    """The layer of the longest prefix that names ``mod`` (a module or a package above it)."""
    best = None
    for i, (_, prefixes) in enumerate(table):
        for p in prefixes:
            if (mod == p or mod.startswith(p + ".")) and (best is None or len(p) > best[1]):
                best = (i, len(p))
    if best is None:
        raise AssertionError(f"{mod} is in no layer of docs/architecture.md")
    return best[0]


@pytest.fixture(scope="module")
def graph():
    return import_graph(_modules())


def test_the_graph_sees_known_imports(graph):
    """The parser itself: imports the code is known to make are edges (relative, absolute, ``from pkg import mod``)."""
    assert "dgbev_warp.rigs" in graph["dgbev_warp.config.schema"]  # from ..rigs import Rig: the package
    assert "dgbev_warp.rigs.file" in graph["dgbev_warp.rigs.registry"]  # relative: from .file import ...
    assert "dgbev_warp.model.reduce" in graph["dgbev_warp.model.losses"]  # absolute
    assert "dgbev_warp.training.trainer" in graph["dgbev_warp.training.cli"]
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [{"a", "b", "c"}]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle(graph):
    found = [c for c in cycles(graph) if c not in ALLOWED_CYCLES]
    assert not found, f"import cycles: {[sorted(c) for c in found]}"


def test_imports_go_down_the_layers(graph):
    table = layers()
    up = [(a, b, table[layer_of(a, table)][0], table[layer_of(b, table)][0])
          for a, deps in sorted(graph.items()) for b in sorted(deps)
          if layer_of(b, table) > layer_of(a, table)]
    assert len(up) <= MAX_UPWARD, "imports up the layers of docs/architecture.md:\n" + "\n".join(
        f"  {a} ({la}) -> {b} ({lb})" for a, b, la, lb in up)


def test_no_module_over_600_lines():
    long = {str(p.relative_to(ROOT)): n for p in _modules().values()
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines: {long}"
