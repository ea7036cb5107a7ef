"""Resolving a rig: a built-in name or a rig file path becomes a :class:`~dgbev_warp.rigs.rig.Rig`.

:func:`get_rig` is the one place a rig is read (each file once, cached by path, modification time and size);
:func:`rig_digest` names a rendered set by what it depends on.
"""
from __future__ import annotations

import copy
import hashlib
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..constants import RIGS
from .file import load_rig_file
from .rig import Rig

RIG_FILES_DIR = Path(__file__).resolve().parent / "rig_files"  # the built-in rigs, shipped with the package
EXAMPLES_DIR = RIG_FILES_DIR / "examples"
RIG_FILE_SUFFIXES = (".yaml", ".yml", ".json")


def builtin_rig_file(name: str) -> Path:
    """The shipped rig file of built-in rig ``name`` (one of :data:`RIGS`)."""
    if name not in RIGS:
        raise ValueError(f"unknown rig {name!r}; known rigs: {', '.join(RIGS)}, or a rig file "
                         f"({', '.join(RIG_FILE_SUFFIXES)})")
    return RIG_FILES_DIR / f"{name}.yaml"


def is_rig_file(spec) -> bool:
    """Whether ``spec`` names a rig file (by its suffix) rather than a built-in rig."""
    return isinstance(spec, (str, Path)) and str(spec).endswith(RIG_FILE_SUFFIXES)


_CACHE: dict = {}


def get_rig(spec) -> Rig:
    """The native-resolution rig ``spec``: a built-in name (one of :data:`RIGS`, read from its shipped rig file) or
    the path of a rig file (``rig_file``); use ``.scaled(s)`` for smaller images. A ``ValueError`` names the file,
    camera and field of a bad rig file."""
    if isinstance(spec, Rig):
        return spec
    if isinstance(spec, Path):
        spec = str(spec)
    if not isinstance(spec, (str, Path)) or not str(spec):
        raise ValueError(f"a rig is a name ({', '.join(RIGS)}) or a rig file path, got {spec!r}")
    path = Path(spec) if is_rig_file(spec) else builtin_rig_file(str(spec))
    if path.is_dir():
        raise ValueError(f"rig file {path} is a directory; expected a rig file ({', '.join(RIG_FILE_SUFFIXES)})")
    if path.exists() and not path.is_file():
        raise ValueError(f"rig file {path} is not a regular file (a FIFO, socket or device); expected a rig file")
    if not path.is_file():
        raise ValueError(f"rig file {path} does not exist (a rig is one of {', '.join(RIGS)} or a rig file)")
    st = path.stat()
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
    if key not in _CACHE:
        rig = load_rig_file(path)
        if is_rig_file(spec) and rig.name in RIGS and rig_digest(rig) != rig_digest(rig.name):
            raise ValueError(f"rig file {path}, field name: {rig.name!r} is a built-in rig's name, but the cameras "
                             f"differ from the built-in {rig.name} rig; give your rig its own name")
        _CACHE[key] = rig
    return replace(copy.deepcopy(_CACHE[key]), spec=str(spec))  # a fresh rig per call: a caller may change its arrays


def rig_label(spec) -> str:
    """The rig's name: what tables, folder names and prediction files call a domain given as ``spec``."""
    return get_rig(spec).name


# LiDAR fields a rendered set depends on besides its pose and beams, with the values of the built-in rigs: hashed
# only when a rig's differ, so that the digests of sets rendered with the built-in LiDAR stay what they were
_LIDAR_DIGEST_DEFAULTS = {"name": "LIDAR_TOP", "azimuth_steps": 1024, "max_range": 70.0, "min_range": 1.0}


def rig_digest(spec) -> str:
    """A short digest of everything of a rig that its rendered set depends on: camera names, sizes, intrinsics and
    poses, the LiDAR's pose, beams, name, azimuth steps and range: names a rendered set. ``spec``: a built-in name, a
    rig file path or a :class:`Rig` (hashed as it is, at its own scale)."""
    r = get_rig(spec)
    h = hashlib.sha256()
    for cam in r.cameras:
        h.update(f"{cam.name}:{cam.width}x{cam.height}".encode())
        h.update(np.ascontiguousarray(cam.intrinsics, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(cam.sensor2ego, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(r.lidar.sensor2ego, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(r.lidar.inclinations, dtype=np.float64).tobytes())
    lidar = {k: getattr(r.lidar, k) for k in _LIDAR_DIGEST_DEFAULTS}
    if lidar != _LIDAR_DIGEST_DEFAULTS:
        h.update(("lidar:" + repr(sorted((k, str(v) if k == "name" else float(v)) for k, v in lidar.items())))
                 .encode())
    return h.hexdigest()[:12]
