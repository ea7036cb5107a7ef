"""Atomic, durable, code-free and checked checkpoints.

A checkpoint is a ``torch.save`` of plain containers and tensors (model, optimizer and scheduler state, step, RNG
states, the resolved config as a dict) plus a SHA-256 digest of that content (:func:`payload_digest`, key
``payload_sha256``). It is written to a temporary file in the same folder, fsynced and renamed over the target, so a
crash never leaves a half-written checkpoint (a dead writer's temporary file is removed by the next write, or by
:func:`remove_stale_temp_files`). It is loaded with ``torch.load(weights_only=True)``, so a checkpoint from elsewhere
cannot run code, and its content is checked against the digest, so a damaged file is an error rather than wrong
weights. Checkpoints without a digest (written before digests were stored, or bare state dicts) load with a warning.
"""
from __future__ import annotations

import hashlib
import os
import pickle
import random
import re
import warnings
from pathlib import Path

import numpy as np
import torch

from ..config.compat import resume_may_differ
from ..load_errors import load_error_reason as _reason


def rng_state() -> dict:
    state = {"torch": torch.get_rng_state(), "python": list(random.getstate()[1]),
             "python_version": random.getstate()[0], "python_gauss": random.getstate()[2],
             "numpy": _np_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _np_state() -> dict:
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    return {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos), "has_gauss": int(has_gauss),
            "gauss": float(gauss)}


def check_rng_state(state, what: str = "rng state") -> None:
    """``ValueError`` naming ``what`` and the entry unless ``state`` is what :func:`rng_state` returns (the
    entries :func:`set_rng_state` restores, of the right types and sizes)."""
    if not isinstance(state, dict):
        raise ValueError(f"{what} must be a dict of RNG states (torch, python, numpy), got a {type(state).__name__}")
    missing = [k for k in ("torch", "python", "python_version", "python_gauss", "numpy") if k not in state]
    if missing:
        raise ValueError(f"{what} lacks the entries {missing} (it has {sorted(map(str, state))})")
    t = state["torch"]
    if not isinstance(t, torch.Tensor) or t.dtype != torch.uint8 or t.ndim != 1 or t.layout != torch.strided:
        raise ValueError(f"{what}: entry 'torch' must be a 1-D uint8 tensor (torch.get_rng_state()), got "
                         f"{type(t).__name__} {getattr(t, 'dtype', '')} {list(getattr(t, 'shape', []))}")
    py = state["python"]
    if (not isinstance(py, (list, tuple)) or len(py) != 625
            or not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2**32 for v in py)):
        raise ValueError(f"{what}: entry 'python' must be the 625 ints of random.getstate()[1]")
    if not isinstance(state["python_version"], int) or isinstance(state["python_version"], bool):
        raise ValueError(f"{what}: entry 'python_version' must be an int, got {state['python_version']!r}")
    if state["python_gauss"] is not None and not isinstance(state["python_gauss"], float):
        raise ValueError(f"{what}: entry 'python_gauss' must be None or a float, got {state['python_gauss']!r}")
    npy = state["numpy"]
    ok = (isinstance(npy, dict) and isinstance(npy.get("keys"), torch.Tensor) and npy["keys"].shape == (624,)
          and npy["keys"].dtype == torch.int64 and npy["keys"].layout == torch.strided
          and isinstance(npy.get("pos"), int) and isinstance(npy.get("has_gauss"), int)
          and isinstance(npy.get("gauss"), float))
    if not ok:
        raise ValueError(f"{what}: entry 'numpy' must be {{keys: int64 tensor [624], pos: int, has_gauss: int, "
                         "gauss: float} (numpy.random.get_state())")
    if "cuda" in state and not (isinstance(state["cuda"], (list, tuple))
                                and all(isinstance(c, torch.Tensor) and c.dtype == torch.uint8 for c in state["cuda"])):
        raise ValueError(f"{what}: entry 'cuda' must be a list of uint8 tensors (torch.cuda.get_rng_state_all())")


def set_rng_state(state: dict, what: str = "rng state") -> None:
    """Restore what :func:`rng_state` returned; ``ValueError`` naming ``what`` for anything else (checked before any
    generator is touched)."""
    check_rng_state(state, what)
    # a checkpoint loaded with map_location="cuda" holds the states on the GPU; the generators take CPU tensors
    torch.set_rng_state(state["torch"].cpu())
    random.setstate((state["python_version"], tuple(state["python"]), state["python_gauss"]))
    np_s = state["numpy"]
    np.random.set_state(("MT19937", np_s["keys"].cpu().numpy().astype(np.uint32), np_s["pos"], np_s["has_gauss"],
                         np_s["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([t.cpu() for t in state["cuda"]])


DIGEST_KEY = "payload_sha256"
_TMP = re.compile(r"^\.(?P<name>.+)\.tmp-(?P<pid>\d+)$")


def payload_digest(content) -> str:
    """SHA-256 over a checkpoint's content: its structure (container kinds, keys, order), every leaf value, and each
    tensor's dtype, shape and bytes (in row-major order, whatever its strides or device). The same content gives the
    same digest after a ``torch.save`` / ``torch.load`` round trip; a changed byte of any tensor changes it."""
    h = hashlib.sha256()

    def feed(obj) -> None:
        if isinstance(obj, torch.Tensor):
            t = obj.detach()
            if t.layout != torch.strided:
                raise TypeError(f"checkpoint content holds a {t.layout} tensor of shape {list(t.shape)}; a checkpoint "
                                "holds dense (strided) tensors only")
            if t.numel() * t.element_size() > t.untyped_storage().nbytes():
                raise TypeError(f"checkpoint content holds a tensor of shape {list(t.shape)} larger than its "
                                f"storage ({t.untyped_storage().nbytes()} bytes: an expanded or overlapping view); "
                                "a checkpoint holds plain tensors only")
            h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
            if t.numel():
                h.update(t.cpu().contiguous().reshape(-1).view(torch.uint8).numpy())
        elif isinstance(obj, dict):
            h.update(f"D{len(obj)}".encode())
            for k, v in obj.items():
                feed(k)
                feed(v)
        elif isinstance(obj, (list, tuple)):
            h.update(f"{'L' if isinstance(obj, list) else 'U'}{len(obj)}".encode())
            for v in obj:
                feed(v)
        elif obj is None or isinstance(obj, (bool, int, str, bytes)):
            h.update(f"{type(obj).__name__}:{obj!r}".encode())
        elif isinstance(obj, float):
            h.update(f"float:{obj.hex()}".encode())
        else:
            raise TypeError(f"checkpoint content holds a {type(obj).__name__} ({obj!r}); a checkpoint holds tensors, "
                            "numbers, strings, None and dicts/lists/tuples of them only")

    feed(content)
    return h.hexdigest()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    except OSError:
        return False
    return True


def remove_stale_temp_files(folder: Path) -> list[Path]:
    """Delete the ``.<name>.tmp-<pid>`` files in ``folder`` left by a checkpoint write that never finished (its
    process ``pid`` is no longer alive on this host; this process's own pid counts as alive). Returns the removed
    paths."""
    folder = Path(folder)
    removed = []
    if not folder.is_dir():
        return removed
    for p in folder.iterdir():
        m = _TMP.match(p.name)
        if m is None or not p.is_file():
            continue
        pid = int(m["pid"])
        if pid == os.getpid() or _alive(pid):
            continue
        try:
            p.unlink()
            removed.append(p)
        except FileNotFoundError:
            pass
    return removed


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # a platform without directory file descriptors
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def save_checkpoint(path: Path, **content) -> None:
    """``torch.save`` of ``content`` plus its :func:`payload_digest` (key ``payload_sha256``): written to
    ``.<name>.tmp-<pid>`` in the same folder, flushed to disk (``fsync``), renamed over ``path`` and the rename made
    durable (``fsync`` of the folder). Stale temp files of dead writers in the folder are removed first; a failed
    write removes its own."""
    path = Path(path)
    if DIGEST_KEY in content:
        raise ValueError(f"save_checkpoint: {DIGEST_KEY!r} is reserved for the payload digest")
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temp_files(path.parent)
    payload = {**content, DIGEST_KEY: payload_digest(content)}
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:  # a read-only folder, a full disk: named, the old checkpoint left as it was
        tmp.unlink(missing_ok=True)
        raise OSError(exc.errno, f"checkpoint {path} could not be written ({exc.strerror or exc}); the previous "
                                 "checkpoint of that name, if any, is unchanged") from None
    except RuntimeError as exc:  # torch's writer reports a failed write (e.g. a full disk) as an "enforce fail"
        tmp.unlink(missing_ok=True)
        raise OSError(f"checkpoint {path} could not be written (the write failed: disk full or an I/O error; "
                      f"{_reason(exc).splitlines()[0][:200]}); the previous checkpoint of that name, if any, is "
                      "unchanged") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def load_checkpoint(path: Path, map_location="cpu") -> dict:
    """The content of a checkpoint written by :func:`save_checkpoint`, loaded with ``torch.load(weights_only=True)``
    (no code in the file can run) and checked against its stored payload digest; the digest key is not returned.

    Errors (each names the file): a missing file (``FileNotFoundError``); an empty file, a file that is not a
    checkpoint or is damaged, one that needs code to load, or content that does not match its digest
    (``ValueError``). A file without a digest (an older checkpoint or a bare ``torch.save`` of a state dict) loads
    with a ``UserWarning`` that it could not be checked.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    if path.is_dir():
        raise ValueError(f"checkpoint {path} is a directory, not a checkpoint file")
    if not path.is_file():  # a FIFO, socket or device: reading it could block or never end
        raise ValueError(f"checkpoint {path} is not a regular file (a FIFO, socket or device); expected a checkpoint "
                         "file")
    if path.stat().st_size == 0:
        raise ValueError(f"checkpoint {path} cannot be loaded: the file is empty (0 bytes)")
    try:
        ck = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:  # weights_only refused a global or an opcode: the file needs code to load
        raise ValueError(f"checkpoint {path} was refused by the safe loader (weights_only=True): it holds more than "
                         f"tensors and plain containers ({_reason(exc)})") from None
    except MemoryError:
        raise ValueError(f"checkpoint {path} could not be read: it asks for more memory than there is (damaged, or "
                         "not a checkpoint)") from None
    except RecursionError:
        raise ValueError(f"checkpoint {path} could not be read: its content is nested too deeply (not a checkpoint "
                         "written by save_checkpoint)") from None
    except Exception as exc:  # not a checkpoint at all, truncated or damaged
        raise ValueError(f"checkpoint {path} could not be read: the file is not a checkpoint, or is damaged or "
                         f"truncated ({_reason(exc)})") from None
    if not isinstance(ck, dict) or DIGEST_KEY not in ck:
        warnings.warn(f"checkpoint {path} holds no payload digest (written without one): loaded without an "
                      "integrity check", UserWarning, stacklevel=2)
        return ck
    stored = ck.pop(DIGEST_KEY)
    try:
        actual = payload_digest(ck)
    except RecursionError:  # (a RuntimeError: caught first)
        raise ValueError(f"checkpoint {path} is damaged: its content is nested too deeply") from None
    except (TypeError, RuntimeError, MemoryError) as exc:  # RuntimeError: torch's own (e.g. an allocation failure)
        raise ValueError(f"checkpoint {path} is damaged: {_reason(exc) if str(exc) else type(exc).__name__}") from None
    if actual != stored:
        raise ValueError(f"checkpoint {path} is damaged: its content does not match the digest stored with it "
                         f"(sha256 {str(stored)[:16]}..., content {actual[:16]}...); use another checkpoint")
    return ck


TRAINING_KEYS = ("model", "optimizer", "scheduler", "step", "rng")


def load_training_checkpoint(path: Path, map_location="cpu") -> dict:
    """:func:`load_checkpoint` of a trainer checkpoint (what ``--resume`` continues), checked before anything uses
    it: the entries :data:`TRAINING_KEYS` present, ``step`` an int >= 0, ``rng`` what :func:`rng_state` returns,
    ``model`` / ``optimizer`` / ``scheduler`` dicts. A ``ValueError`` names the file and the entry."""
    return check_training_checkpoint(load_checkpoint(path, map_location=map_location), path)


def check_training_checkpoint(ck, path: Path) -> dict:
    """The checks of :func:`load_training_checkpoint` on checkpoint content ``ck`` already loaded from ``path``."""
    if not isinstance(ck, dict) or not set(TRAINING_KEYS) <= set(ck):
        have = sorted(map(str, ck)) if isinstance(ck, dict) else type(ck).__name__
        raise ValueError(f"resume: {path} is not a training checkpoint (it lacks the optimizer, scheduler, step or "
                         f"RNG state; it has {have}); --eval-only evaluates bare weights")
    step = ck["step"]
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise ValueError(f"resume: checkpoint {path} has step={step!r}; expected an int >= 0 (the steps it trained)")
    for key in ("model", "optimizer", "scheduler"):
        if not isinstance(ck[key], dict):
            raise ValueError(f"resume: checkpoint {path} entry {key!r} must be a state dict, got a "
                             f"{type(ck[key]).__name__}")
    check_rng_state(ck["rng"], f"resume: checkpoint {path} entry 'rng'")
    return ck


# Config keys a run may be continued (--resume) with other values of, and why (the fields' ``resume`` metadata,
# dgbev_warp.config.schema): how long it trains, where and how the same computation runs, how often it logs and
# checkpoints, and how it is evaluated. Every other key must equal the checkpoint's config (``config=to_dict(cfg)``
# in the checkpoint), so a resumed run is the run it continues.
RESUME_MAY_DIFFER = resume_may_differ()


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = tuple(v) if isinstance(v, list) else v
    return out


def config_differences(saved: dict, requested: dict, defaults: dict | None = None,
                       may_differ=RESUME_MAY_DIFFER) -> list[tuple[str, object, object]]:
    """``(key, saved value, requested value)`` for each config key (dotted, e.g. ``train.lr``) whose values differ,
    except the keys of ``may_differ``. Both configs are nested dicts as :func:`dgbev_warp.config.to_dict` gives; a
    key that ``saved`` lacks (a config written before the key existed) counts as its value in ``defaults``; a key
    that ``requested`` lacks is not compared."""
    s, r = _flatten(saved), _flatten(requested)
    d = _flatten(defaults) if defaults is not None else {}
    missing = object()
    diffs = []
    for key, want in r.items():
        if key in may_differ:
            continue
        have = s.get(key, d.get(key, missing))
        if have is missing or have != want:
            diffs.append((key, "(absent)" if have is missing else have, want))
    return diffs
