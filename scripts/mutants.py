"""Planted-bug runner: apply one-line mutations from a list, run each one's tests, report caught / missed.

Usage (from the repository root, with the project's Python)::

    python scripts/mutants.py [--list scripts/mutants.txt] [--only SUBSTRING] [--exclude-tests GLOB] [--timeout S]
                              [--json OUT] [--check]

The list (``scripts/mutants.txt``) holds one mutant per line::

    module | path/to/file.py | old text | new text | tests/test_a.py tests/test_b.py

``old text`` must occur exactly once in the file (the runner refuses an ambiguous or stale entry); it is replaced by
``new text``, the listed test files run (``pytest -x -q -p no:cacheprovider``, one CPU thread), and the original
file is put back whatever happens (also on Ctrl-C). A mutant is *caught* when the tests fail, *missed* when they
pass, *timeout* when they run past ``--timeout`` (counted as caught: a hang is a visible failure). Lines starting
with ``#`` and blank lines are skipped; ``# equivalent:`` before an entry marks a mutant that cannot change
behaviour (reported apart, not scored).

``--exclude-tests GLOB`` drops matching test files from every entry (e.g. ``'tests/test_oracle_*'`` gives the score
of the suite without the oracle tests). Before the mutants, the unmutated tests of every entry run once; a failing
baseline stops the run (a failing test would count every mutant as caught).
"""
from __future__ import annotations

import argparse
import fnmatch
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


@dataclass
class Mutant:
    line: int  # in the list file
    module: str
    path: str
    old: str
    new: str
    tests: list[str]
    equivalent: bool


def parse(list_path: Path) -> list[Mutant]:
    out, equivalent = [], False
    for i, raw in enumerate(list_path.read_text().splitlines(), 1):
        s = raw.strip()
        if not s:
            continue
        if s.startswith("#"):
            equivalent = equivalent or s.startswith("# equivalent:")
            continue
        parts = [p.strip() for p in (s + " " if s.endswith(" |") else s).split(" | ")]  # (an empty test list)
        if len(parts) != 5:
            raise SystemExit(f"{list_path}:{i}: expected 'module | file | old | new | tests', got {s!r}")
        module, path, old, new, tests = parts
        out.append(Mutant(i, module, path, old, new, tests.split(), equivalent))
        equivalent = False
    return out


def check(m: Mutant) -> None:
    text = (ROOT / m.path).read_text()
    n = text.count(m.old)
    if n != 1:
        raise SystemExit(f"mutant list line {m.line}: {m.old!r} occurs {n} times in {m.path} (must be exactly once)")
    if m.old == m.new:
        raise SystemExit(f"mutant list line {m.line}: old and new text are the same")
    for t in m.tests:
        if not (ROOT / t.split("::")[0]).is_file():
            raise SystemExit(f"mutant list line {m.line}: test file {t} does not exist")


def run_tests(tests: list[str], timeout: float) -> str:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONPATH=str(ROOT),
               PYTHONDONTWRITEBYTECODE="1")
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests]
    try:
        r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout"
    if r.returncode == 5:  # no tests collected
        raise SystemExit(f"no tests collected from {tests}")
    return "missed" if r.returncode == 0 else "caught"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--list", default=str(ROOT / "scripts" / "mutants.txt"))
    ap.add_argument("--only", default=None, help="run the entries whose module or file contains this")
    ap.add_argument("--exclude-tests", default=None, help="glob of test files left out of every entry")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per mutant")
    ap.add_argument("--json", default=None, help="write the per-mutant results here")
    ap.add_argument("--check", action="store_true", help="only check the list (each old text once in its file)")
    args = ap.parse_args(argv)

    mutants = parse(Path(args.list))
    if args.only:
        mutants = [m for m in mutants if args.only in m.module or args.only in m.path]
    for m in mutants:
        if args.exclude_tests:
            m.tests = [t for t in m.tests if not fnmatch.fnmatch(t.split("::")[0], args.exclude_tests)]
        check(m)
    if args.check:
        print(f"{len(mutants)} mutants, each old text found once")
        return 0
    scored = [m for m in mutants if m.tests and not m.equivalent]
    baseline = sorted({t for m in scored for t in m.tests})
    print(f"baseline: {len(baseline)} test files", flush=True)
    if run_tests(baseline, args.timeout * 3) != "missed":
        raise SystemExit("the unmutated tests do not pass; fix them first")

    results = []
    for m in mutants:
        if m.equivalent:
            results.append((m, "equivalent", 0.0))
            print(f"[equivalent] {m.module}: {m.path}: {m.old!r} -> {m.new!r}", flush=True)
            continue
        if not m.tests:  # every test file of the entry was excluded: nothing can catch it
            results.append((m, "missed", 0.0))
            print(f"[missed    ] {m.module}: {m.path}: {m.old!r} -> {m.new!r} (no tests)", flush=True)
            continue
        path = ROOT / m.path
        original = path.read_text()
        t0 = time.time()
        try:
            path.write_text(original.replace(m.old, m.new, 1))
            status = run_tests(m.tests, args.timeout)
        finally:
            path.write_text(original)
        results.append((m, status, time.time() - t0))
        print(f"[{status:<10}] {m.module}: {m.path}: {m.old!r} -> {m.new!r} ({time.time() - t0:.0f} s)", flush=True)

    print("\nmodule                 caught / scored")
    modules = sorted({m.module for m, _, _ in results})
    for mod in modules:
        rs = [s for m, s, _ in results if m.module == mod and s != "equivalent"]
        caught = sum(s in ("caught", "timeout") for s in rs)
        print(f"{mod:<22} {caught:>3} / {len(rs)}")
    rs = [s for _, s, _ in results if s != "equivalent"]
    caught = sum(s in ("caught", "timeout") for s in rs)
    print(f"{'all':<22} {caught:>3} / {len(rs)}")
    missed = [(m, s) for m, s, _ in results if s == "missed"]
    if missed:
        print("\nmissed:")
        for m, _ in missed:
            print(f"  {m.module}: {m.path}: {m.old!r} -> {m.new!r}")
    if args.json:
        Path(args.json).write_text(json.dumps([dict(module=m.module, path=m.path, old=m.old, new=m.new, status=s,
                                                    seconds=round(dt, 1)) for m, s, dt in results], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
