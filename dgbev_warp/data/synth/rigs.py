"""Camera rigs (intrinsics + camera-to-ego poses) and the spinning LiDAR of the synthetic world.

Convention:
    * ego frame: x forward, y left, z up (metres), origin on the ground under the rear axle.
    * camera frame: OpenCV (x right, y down, z forward); ``sensor2ego`` maps camera -> ego
      (``p_ego = R p_cam + t``).
    * LiDAR frame: x/y horizontal, z up; a beam of inclination ``el`` (radians, positive up) at azimuth ``az``
      (counter-clockwise from LiDAR +x) has direction ``(cos el cos az, cos el sin az, sin el)``;
      ``sensor2ego`` maps LiDAR -> ego.
    * intrinsics map camera coordinates to pixels of the (native or scaled) image; integer pixel coordinates are
      pixel centres.

The built-in rigs (``nuscenes``, ``lyft``, ``waymo``) are rig files shipped in ``rig_files/`` and read like any
user rig (``rig_file``); ``docs/rigs.md`` gives the schema and the calibration sources.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .rig_settings import RigSettings, resolve_settings


@dataclass(frozen=True)
class CameraSpec:
    name: str
    width: int
    height: int
    intrinsics: np.ndarray  # [3, 3] float64
    sensor2ego: np.ndarray  # [4, 4] float64, camera (OpenCV axes) -> ego

    @property
    def yaw(self) -> float:
        """Heading of the optical axis in the ego frame (radians about +z from +x)."""
        f = self.sensor2ego[:3, 2]
        return math.atan2(f[1], f[0])

    @property
    def mount_height(self) -> float:
        return float(self.sensor2ego[2, 3])


@dataclass(frozen=True)
class LidarSpec:
    name: str
    sensor2ego: np.ndarray  # [4, 4] float64, LiDAR -> ego
    inclinations: np.ndarray  # [n_beams] float64, radians, positive up
    azimuth_steps: int = 1024
    max_range: float = 70.0
    min_range: float = 1.0


@dataclass(frozen=True)
class Rig:
    name: str
    cameras: list[CameraSpec]
    lidar: LidarSpec
    scale: float = 1.0  # scale relative to the native resolution
    format: str = "nuscenes"  # dataset format its synthetic sets are written in
    settings: RigSettings | None = None  # training settings, resolved (rig_settings); None = derived from the cameras
    given_settings: tuple[str, ...] = ()  # the settings its rig file gave (the others are derived defaults)

    @property
    def training(self) -> RigSettings:
        """The rig's training settings, every field filled (``rig_settings`` derives what the rig file left out)."""
        return self.settings if self.settings is not None else resolve_settings(RigSettings(), self.cameras)

    @property
    def native_width(self) -> int:
        """The widest camera's native width: the ``W`` of the paper's resize offsets."""
        return int(round(max(c.width for c in self.cameras) / self.scale))

    def camera(self, name: str) -> CameraSpec:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(f"rig {self.name}: no camera named {name!r}; it has {[c.name for c in self.cameras]}")

    def scaled(self, factor: float) -> "Rig":
        """The rig with every image resized by ``factor`` (relative to this rig's sizes).

        New sizes are ``W' = max(1, round(W * factor))`` (same for ``H``); the exact per-axis scales
        ``sx = W'/W``, ``sy = H'/H`` are used so the image borders map onto each other, and because integer pixel
        coordinates are pixel centres the principal point moves as ``cx' = sx (cx + 0.5) - 0.5``
        (``cy' = sy (cy + 0.5) - 0.5``); ``fx' = sx fx``, ``fy' = sy fy``, skew scales with ``sx``.
        """
        if not (isinstance(factor, (int, float)) and math.isfinite(factor) and factor > 0):
            raise ValueError(f"Rig.scaled: factor must be a positive finite number, got {factor!r}")
        cams = []
        for cam in self.cameras:
            w2 = max(1, int(round(cam.width * factor)))
            h2 = max(1, int(round(cam.height * factor)))
            cams.append(replace(cam, width=w2, height=h2, intrinsics=scale_intrinsics(cam.intrinsics, w2 / cam.width, h2 / cam.height)))
        return replace(self, cameras=cams, scale=self.scale * float(factor))


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Pixel-centre-correct resize of intrinsics: ``u' = sx (u + 0.5) - 0.5``, ``v' = sy (v + 0.5) - 0.5``."""
    S = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return S @ np.asarray(K, dtype=np.float64)


def quat_to_rot(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``(w, x, y, z)`` (nuScenes / pyquaternion order)."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


# OpenCV camera looking along ego +x: cam x (right) = ego -y, cam y (down) = ego -z, cam z (forward) = ego +x.
_CAM_FORWARD_X = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def camera_rotation(yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """camera -> ego rotation of a camera with heading ``yaw`` (about ego +z), ``pitch`` (positive = looking down)
    and ``roll`` (about the optical axis)."""
    y, p, r = (math.radians(a) for a in (yaw_deg, pitch_deg, roll_deg))
    Rz = np.array([[math.cos(y), -math.sin(y), 0.0], [math.sin(y), math.cos(y), 0.0], [0.0, 0.0, 1.0]])
    # pitch about camera x (looking down = optical axis towards +y_cam = ego -z)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(p), -math.sin(p)], [0.0, math.sin(p), math.cos(p)]])
    Rr = np.array([[math.cos(r), -math.sin(r), 0.0], [math.sin(r), math.cos(r), 0.0], [0.0, 0.0, 1.0]])
    return Rz @ _CAM_FORWARD_X @ Rx.T @ Rr


def K_of(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


RIG_FILES_DIR = Path(__file__).resolve().parent / "rig_files"  # the built-in rigs, shipped with the package
EXAMPLES_DIR = RIG_FILES_DIR / "examples"
RIGS: tuple[str, ...] = ("nuscenes", "lyft", "waymo")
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
        from .rig_file import load_rig_file

        rig = load_rig_file(path)
        if is_rig_file(spec) and rig.name in RIGS and rig_digest(rig) != rig_digest(rig.name):
            raise ValueError(f"rig file {path}, field name: {rig.name!r} is a built-in rig's name, but the cameras "
                             f"differ from the built-in {rig.name} rig; give your rig its own name")
        _CACHE[key] = rig
    return copy.deepcopy(_CACHE[key])  # a fresh rig per call: a caller may change its arrays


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
    import hashlib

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


if __name__ == "__main__":  # python -m dgbev_warp.data.synth.rigs show RIG [--against RIG]
    import sys

    from dgbev_warp.data.synth.rig_report import main

    sys.exit(main())
