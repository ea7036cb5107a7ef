"""A run folder's guards: one trainer at a time (a lock file), no silent overwrite of an earlier run, safe names.

Convention:
    a folder *holds a run* when it has any of :data:`RUN_OUTPUTS` (what ``train/run.py`` writes). The lock is
    ``<folder>/.lock`` holding ``"<pid> <host>"`` of the process that owns the folder; it is created atomically
    (``O_CREAT | O_EXCL``) and removed when that process ends. A lock of a process that no longer runs on this host
    (a killed trainer) is stale and is removed by the next :func:`acquire_lock`. An evaluation asked to write into a
    folder that holds a run writes into a new subfolder of it instead (:func:`evaluation_folder`), holding the run
    folder's lock meanwhile: it never writes over a run's files, nor into a folder a live trainer holds.
"""
from __future__ import annotations

import atexit
import os
import re
import shutil
import socket
import time
from pathlib import Path

from .checkpoint import _alive

LOCK_NAME = ".lock"
# everything train/run.py writes into a run folder (--overwrite removes exactly these)
RUN_OUTPUTS = ("config.json", "eval_config.json", "train_log.jsonl", "metrics.json", "results.txt", "checkpoints",
               "tensorboard", "predictions", "viz")
_SAFE_NAME = re.compile(r"^[A-Za-z0-9_.+-]+$")


class RunFolderError(ValueError):
    """A run folder that may not be used as asked (held by another trainer, or holding a run)."""


def check_name(name: str, key: str = "name") -> str:
    """``name`` is one path component (letters, digits, ``_ . + -``; not ``.``/``..``): the default run folder
    ``runs/<name>-...`` stays inside ``runs/``. Returns it; a ``ValueError`` names ``key`` otherwise."""
    if not isinstance(name, str) or not _SAFE_NAME.fullmatch(name) or set(name) == {"."}:
        raise ValueError(f"config key {key} must be a plain name (letters, digits, '_', '.', '+', '-'; no path "
                         f"separators, no '..'), got {name!r}: it names the run folder runs/<name>-<method>-<time>")
    return name


def holds_run(folder: Path) -> list[str]:
    """The entries of :data:`RUN_OUTPUTS` that ``folder`` has (empty: no run there)."""
    folder = Path(folder)
    return [n for n in RUN_OUTPUTS if (folder / n).exists()] if folder.is_dir() else []


def clear_run(folder: Path) -> list[str]:
    """``--overwrite``: remove the earlier run's outputs (:data:`RUN_OUTPUTS` only; other files stay)."""
    removed = []
    for name in holds_run(folder):
        p = Path(folder) / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
        removed.append(name)
    return removed


def _holder(lock: Path) -> tuple[int | None, str]:
    try:
        parts = lock.read_text().split()
    except OSError:
        return None, ""
    pid = int(parts[0]) if parts and parts[0].isdigit() else None
    return pid, parts[1] if len(parts) > 1 else ""


def acquire_lock(folder: Path) -> Path:
    """Take ``folder``'s lock for this process (creating the folder), or raise :class:`RunFolderError` naming the
    folder and the pid (and host) of the live process that holds it. A stale lock (its process is gone) is
    removed first. The lock is released by :func:`release_lock` or when this process exits."""
    folder = Path(folder)
    lock = folder / LOCK_NAME
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunFolderError(f"run folder {folder} could not be created ({exc.strerror or exc}): choose a writable "
                             f"folder with --out") from None
    me = f"{os.getpid()} {socket.gethostname()}"
    for _ in range(3):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            pid, host = _holder(lock)
            here = host in ("", socket.gethostname())
            if pid == os.getpid() and here:
                return lock  # this process holds it already
            if pid is not None and here and not _alive(pid):
                lock.unlink(missing_ok=True)  # stale: its trainer died
                continue
            if pid is None:  # being written this instant, or damaged: name it, do not guess
                raise RunFolderError(f"run folder {folder} is locked ({lock} exists but names no process); if no "
                                     f"trainer uses {folder}, delete {lock}")
            where = f" on host {host}" if host and not here else ""
            raise RunFolderError(f"run folder {folder} is in use by another trainer (pid {pid}{where}; lock file "
                                 f"{lock}): two processes must not write one run folder. Wait for it to finish or "
                                 f"use another --out. If pid {pid}{where} is not a process of this run (the lock "
                                 f"was left by a process that died and its pid now belongs to another program), "
                                 f"delete {lock}")
        except OSError as exc:
            raise RunFolderError(f"run folder {folder}: the lock file {lock} could not be created "
                                 f"({exc.strerror or exc}): the folder is not writable; choose another --out") from None
        try:
            with os.fdopen(fd, "w") as f:
                f.write(me + "\n")
        except OSError as exc:
            lock.unlink(missing_ok=True)
            raise RunFolderError(f"run folder {folder}: the lock file {lock} could not be written "
                                 f"({exc.strerror or exc}; a full disk?); choose another --out") from None
        atexit.register(release_lock, lock)
        return lock
    raise RunFolderError(f"run folder {folder}: could not take the lock {lock}")


def release_lock(lock: Path) -> None:
    """Remove ``lock`` if this process holds it."""
    lock = Path(lock)
    pid, _ = _holder(lock)
    if pid == os.getpid():
        lock.unlink(missing_ok=True)


def evaluation_folder(out: Path, stem: str = "eval") -> tuple[Path, list[Path]]:
    """Where an evaluation asked to write into ``out`` writes, and the locks it took (release each with
    :func:`release_lock`): ``out`` itself when it holds no run (:func:`holds_run`); else a new subfolder
    ``out/<stem>-<time>`` while this process also holds ``out``'s lock, so that a live trainer of ``out`` refuses
    the evaluation and the run's files are never written over. A run folder above ``out`` with a lock file is
    locked too (an evaluation into a live run's ``checkpoints/`` is refused). A :class:`RunFolderError` names the
    folder."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"--out {out} is a file, not a folder")
    locks = []
    try:
        for parent in Path(os.path.abspath(out)).parents:  # inside a run folder a process holds: that lock too
            if (parent / LOCK_NAME).exists() and holds_run(parent):
                locks.append(acquire_lock(parent))
        if holds_run(out):
            locks.append(acquire_lock(out))
            base = f"{stem}-{time.strftime('%Y%m%d-%H%M%S')}"
            sub, i = out / base, 2
            while sub.exists():
                sub, i = out / f"{base}-{i}", i + 1
            out = sub
        locks.append(acquire_lock(out))
    except RunFolderError:
        for lock in locks:
            release_lock(lock)
        raise
    return out, locks
