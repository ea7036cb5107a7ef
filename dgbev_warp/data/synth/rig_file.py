"""Rig files: a camera rig (and its training settings) described in YAML or JSON, strictly validated.

Schema (``docs/rigs.md`` documents every field)::

    name: my_car                      # letters, digits, '_', '-', '.'
    format: nuscenes                  # dataset format a synthetic set is written in: nuscenes (default) | lyft | waymo
    cameras:                          # 1 to 8
      - name: CAM_FRONT               # letters, digits, '_'; unique in the rig
        width: 1600                   # pixels of the native image
        height: 900
        intrinsics: {fx: 1266.4, fy: 1266.4, cx: 816.3, cy: 491.5}
        translation: [1.70, 0.016, 1.51]          # camera centre in the ego frame, metres (z = mount height)
        quaternion: [0.4998, -0.5030, 0.4998, -0.4974]   # exactly one of: quaternion (w, x, y, z),
        # yaw_pitch_roll_deg: [0.0, 0.0, 0.0]     # yaw / pitch (> 0 looks down) / roll in degrees,
        # rotation_matrix: [[...], [...], [...]]  # or the 3x3 matrix (rows)
    lidar:                            # optional; default: the LIDAR_TOP every built-in rig carries
      name: LIDAR_TOP
      translation: [0.943713, 0.0, 1.84023]
      quaternion: [0.7078, -0.0065, 0.0106, -0.7063]
      beams: 32
      upper_deg: 10.67
      lower_deg: -30.67
      azimuth_steps: 1024
      min_range: 1.0
      max_range: 70.0
    training:                         # optional, each key optional (rig_settings: defaults from the cameras)
      input_size: [256, 704]          # (H, W)
      resize_delta: [-0.04, 0.18]
      idd_depth_range: [2.0, 90.0]
      difl_thresholds: [500.0, 550.0, 600.0, 650.0, 700.0, 750.0]

Convention:
    * frames of ``docs/conventions.md``: ego x forward, y left, z up, origin on the ground under the rear axle; the
      rotation maps OpenCV camera axes (x right, y down, z forward) to ego (``p_ego = R p_cam + t``), as nuScenes'
      ``calibrated_sensor`` records do; ``yaw_pitch_roll_deg`` is :func:`rigs.camera_rotation`.
    * integer pixel coordinates are pixel centres; the image spans ``[-0.5, W - 0.5] × [-0.5, H - 0.5]``.

Every error is a ``ValueError`` naming the file, the camera and the field.
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from .rig_settings import REFERENCE_WIDTH, SETTING_NAMES, STRIDE, RigSettings, multiplicative_resize, \
    resolve_settings

FORMATS = ("nuscenes", "lyft", "waymo")
MAX_CAMERAS = 8
ROTATION_KEYS = ("quaternion", "yaw_pitch_roll_deg", "rotation_matrix")
_RIG_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")
_CAM_NAME = re.compile(r"^[A-Za-z0-9_]+$")
_TOP_KEYS = ("name", "format", "cameras", "lidar", "training")
_CAM_KEYS = ("name", "width", "height", "intrinsics", "translation") + ROTATION_KEYS
_LIDAR_KEYS = ("name", "translation", "quaternion", "beams", "upper_deg", "lower_deg", "azimuth_steps", "min_range",
               "max_range")
ORTHONORMAL_TOL = 1e-4  # max |R^T R - I| of a rotation matrix (used as given: 1e-4 is 0.006 deg)
QUATERNION_TOL = 1e-3  # max |‖q‖ - 1| of a quaternion (normalised before use)

# The LiDAR every built-in rig carries (nuScenes n015 LIDAR_TOP calibration, Velodyne HDL-32E beams).
DEFAULT_LIDAR = {"name": "LIDAR_TOP", "translation": [0.943713, 0.0, 1.84023],
                 "quaternion": [0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817],
                 "beams": 32, "upper_deg": 10.67, "lower_deg": -30.67, "azimuth_steps": 1024, "min_range": 1.0,
                 "max_range": 70.0}


class _Where:
    """The place an error is about: ``rig file F, camera 'C', field x.y``."""

    def __init__(self, path, camera: str | None = None):
        self.path, self.camera = path, camera

    def err(self, field: str, msg: str) -> ValueError:
        cam = f", camera {self.camera!r}" if self.camera is not None else ""
        return ValueError(f"rig file {self.path}{cam}, field {field}: {msg}")


def _number(v, where: _Where, field: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise where.err(field, f"expected a number, got {v!r}")
    if not math.isfinite(float(v)):
        raise where.err(field, f"expected a finite number, got {v!r}")
    return float(v)


def _integer(v, where: _Where, field: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise where.err(field, f"expected an integer, got {v!r}")
    if not lo <= v <= hi:
        raise where.err(field, f"expected an integer in [{lo}, {hi}], got {v!r}")
    return int(v)


def _numbers(v, n: int | None, where: _Where, field: str) -> list[float]:
    if not isinstance(v, (list, tuple)) or (n is not None and len(v) != n):
        raise where.err(field, f"expected a list of {n if n is not None else 'some'} numbers, got {v!r}")
    return [_number(x, where, f"{field}[{i}]") for i, x in enumerate(v)]


def _mapping(v, keys, where: _Where, field: str) -> dict:
    if not isinstance(v, dict):
        raise where.err(field, f"expected a mapping, got {v!r}")
    unknown = [k for k in v if k not in keys]
    if unknown:
        raise where.err(f"{field}.{unknown[0]}" if field else str(unknown[0]),
                        f"unknown key; expected some of {', '.join(keys)}")
    return v


def _rotation(cam: dict, where: _Where) -> tuple[str, list]:
    """The camera's one rotation key and its checked value."""
    given = [k for k in ROTATION_KEYS if k in cam]
    if len(given) != 1:
        raise where.err("rotation", f"give exactly one of {', '.join(ROTATION_KEYS)}, got "
                                    f"{', '.join(given) if given else 'none'}")
    key = given[0]
    if key == "quaternion":
        q = _numbers(cam[key], 4, where, key)
        n = math.sqrt(sum(x * x for x in q))
        if abs(n - 1.0) > QUATERNION_TOL:
            raise where.err(key, f"not a unit quaternion (norm {n:.9g}, tolerance {QUATERNION_TOL:g}): not a "
                                 "rotation")
        return key, q
    if key == "yaw_pitch_roll_deg":
        return key, _numbers(cam[key], 3, where, key)
    m = cam[key]
    if not isinstance(m, (list, tuple)) or len(m) != 3:
        raise where.err(key, f"expected 3 rows of 3 numbers, got {m!r}")
    rows = [_numbers(r, 3, where, f"{key}[{i}]") for i, r in enumerate(m)]
    R = np.array(rows)
    dev = float(np.abs(R.T @ R - np.eye(3)).max())
    if dev > ORTHONORMAL_TOL or np.linalg.det(R) < 0:
        raise where.err(key, f"not a rotation: R^T R differs from the identity by {dev:.3g} (tolerance "
                             f"{ORTHONORMAL_TOL:g}), det {np.linalg.det(R):.6g}; it must be orthonormal with det +1")
    return key, rows


def _camera(cam, i: int, fmt: str, path) -> dict:
    where = _Where(path, cam.get("name", f"#{i}") if isinstance(cam, dict) else f"#{i}")
    _mapping(cam, _CAM_KEYS, where, "")
    for k in ("name", "width", "height", "intrinsics", "translation"):
        if k not in cam:
            raise where.err(k, "missing")
    name = cam["name"]
    if not isinstance(name, str) or not _CAM_NAME.match(name):
        raise where.err("name", f"expected a name of letters, digits and '_', got {name!r}")
    if fmt == "waymo":
        from dgbev_warp.data.formats.waymo_common import CAMERA_NAMES

        if name.removeprefix("CAM_").upper() not in CAMERA_NAMES.values():
            raise where.err("name", f"format waymo needs Waymo camera names ({', '.join(CAMERA_NAMES.values())}), "
                                    f"got {name!r}")
    w = _integer(cam["width"], where, "width", 1, 16384)
    h = _integer(cam["height"], where, "height", 1, 16384)
    intr = _mapping(cam["intrinsics"], ("fx", "fy", "cx", "cy"), where, "intrinsics")
    vals = {}
    for k in ("fx", "fy", "cx", "cy"):
        if k not in intr:
            raise where.err(f"intrinsics.{k}", "missing")
        vals[k] = _number(intr[k], where, f"intrinsics.{k}")
    for k in ("fx", "fy"):
        if not vals[k] > 0:
            raise where.err(f"intrinsics.{k}", f"a focal length must be positive, got {vals[k]!r}")
    for k, size, axis in (("cx", w, "width"), ("cy", h, "height")):
        if not -0.5 <= vals[k] <= size - 0.5:
            raise where.err(f"intrinsics.{k}", f"principal point {vals[k]!r} is outside the image (pixel centres "
                                               f"are integers: [-0.5, {size - 0.5}] for {axis} {size})")
    t = _numbers(cam["translation"], 3, where, "translation")
    if not t[2] > 0:
        raise where.err("translation[2]", f"the camera is below the ground: mount height z = {t[2]!r} m must be > 0 "
                                          "(the ego origin is on the ground)")
    rkey, rot = _rotation(cam, where)
    return {"name": name, "width": w, "height": h, "intrinsics": vals, "translation": t, rkey: rot}


def _lidar(lid, path) -> dict:
    where = _Where(path)
    _mapping(lid, _LIDAR_KEYS, where, "lidar")
    out = dict(DEFAULT_LIDAR)
    for k, v in lid.items():
        f = f"lidar.{k}"
        if k == "name":
            if not isinstance(v, str) or not _CAM_NAME.match(v):
                raise where.err(f, f"expected a name of letters, digits and '_', got {v!r}")
            out[k] = v
        elif k == "translation":
            out[k] = _numbers(v, 3, where, f)
        elif k == "quaternion":
            q = _numbers(v, 4, where, f)
            n = math.sqrt(sum(x * x for x in q))
            if abs(n - 1.0) > QUATERNION_TOL:
                raise where.err(f, f"not a unit quaternion (norm {n:.9g}, tolerance {QUATERNION_TOL:g})")
            out[k] = q
        elif k in ("beams", "azimuth_steps"):
            out[k] = _integer(v, where, f, 1, 4096)
        else:
            out[k] = _number(v, where, f)
    if not out["upper_deg"] > out["lower_deg"] and out["beams"] > 1:
        raise where.err("lidar.upper_deg", f"must be above lidar.lower_deg ({out['lower_deg']}), got {out['upper_deg']}")
    if not 0 < out["min_range"] < out["max_range"]:
        raise where.err("lidar.min_range", f"need 0 < min_range < max_range, got {out['min_range']}, "
                                           f"{out['max_range']}")
    if not out["translation"][2] > 0:
        raise where.err("lidar.translation[2]", f"the LiDAR is below the ground: z = {out['translation'][2]!r} m")
    return out


def _training(tr, cams: list[dict], path) -> dict:
    where = _Where(path)
    _mapping(tr, SETTING_NAMES, where, "training")
    out = {}
    native_w = max(c["width"] for c in cams)
    if "input_size" in tr:
        v = tr["input_size"]
        if not isinstance(v, (list, tuple)) or len(v) != 2:
            raise where.err("training.input_size", f"expected [H, W], got {v!r}")
        hw = [_integer(x, where, f"training.input_size[{i}]", STRIDE, 4096) for i, x in enumerate(v)]
        for i, x in enumerate(hw):
            if x % STRIDE:
                raise where.err(f"training.input_size[{i}]", f"must be a multiple of the network stride {STRIDE}, "
                                                             f"got {x}")
        tallest = max(c["height"] * hw[1] / c["width"] for c in cams)
        if hw[0] > tallest + 0.5:
            raise where.err("training.input_size[0]",
                            f"input height {hw[0]} does not fit: the tallest camera is {tallest:.1f} px high at the "
                            f"input width {hw[1]} (the test-time resize), so every camera's input would be padding")
        out["input_size"] = hw
    if "resize_delta" in tr:
        lo, hi = _numbers(tr["resize_delta"], 2, where, "training.resize_delta")
        if lo > hi:
            raise where.err("training.resize_delta", f"need lo <= hi, got {[lo, hi]}")
        if multiplicative_resize((lo, hi), native_w)[0] <= 0:
            raise where.err("training.resize_delta[0]", f"gives a resize factor <= 0 at the native width {native_w}: "
                                                        f"lo must be > {-REFERENCE_WIDTH / native_w:.4f}, got {lo}")
        out["resize_delta"] = [lo, hi]
    if "idd_depth_range" in tr:
        lo, hi = _numbers(tr["idd_depth_range"], 2, where, "training.idd_depth_range")
        if not 0 < lo < hi:
            raise where.err("training.idd_depth_range", f"need 0 < lo < hi, got {[lo, hi]}")
        out["idd_depth_range"] = [lo, hi]
    if "difl_thresholds" in tr:
        th = _numbers(tr["difl_thresholds"], None, where, "training.difl_thresholds")
        if not th or th[0] <= 0 or any(b <= a for a, b in zip(th, th[1:])):
            raise where.err("training.difl_thresholds", f"need at least one positive threshold, strictly increasing, "
                                                        f"got {th}")
        out["difl_thresholds"] = th
    return out


def validate_rig_document(doc, path="<memory>") -> dict:
    """The checked, normalised rig document (integers as ``int``, every number else as ``float``, lists for
    sequences): what :func:`save_rig_file` writes and :func:`rig_from_document` builds."""
    where = _Where(path)
    _mapping(doc, _TOP_KEYS, where, "")
    name = doc.get("name")
    if not isinstance(name, str) or not _RIG_NAME.match(name):
        raise where.err("name", f"expected a rig name of letters, digits, '_', '-' and '.', got {name!r}")
    fmt = doc.get("format", "nuscenes")
    if fmt not in FORMATS:
        raise where.err("format", f"expected one of {', '.join(FORMATS)}, got {fmt!r}")
    cams = doc.get("cameras")
    if not isinstance(cams, list) or not 1 <= len(cams) <= MAX_CAMERAS:
        raise where.err("cameras", f"expected a list of 1 to {MAX_CAMERAS} cameras, got "
                                   f"{len(cams) if isinstance(cams, list) else repr(cams)}")
    out_cams, seen = [], set()
    for i, c in enumerate(cams):
        cam = _camera(c, i, fmt, path)
        if cam["name"] in seen:
            raise _Where(path, cam["name"]).err("name", f"duplicate camera name (camera #{i})")
        seen.add(cam["name"])
        out_cams.append(cam)
    out = {"name": name, "format": fmt, "cameras": out_cams}
    if "lidar" in doc:
        out["lidar"] = _lidar(doc["lidar"], path)
    if "training" in doc:
        out["training"] = _training(doc["training"], out_cams, path)
    return out


def rig_from_document(doc: dict, path="<memory>"):
    """The native-resolution :class:`~dgbev_warp.data.synth.rigs.Rig` of a rig document (validated here)."""
    from .rigs import CameraSpec, K_of, LidarSpec, Rig, camera_rotation, pose, quat_to_rot

    doc = validate_rig_document(doc, path)
    cams = []
    for c in doc["cameras"]:
        if "quaternion" in c:
            R = quat_to_rot(c["quaternion"])
        elif "yaw_pitch_roll_deg" in c:
            R = camera_rotation(*c["yaw_pitch_roll_deg"])
        else:
            R = np.array(c["rotation_matrix"], dtype=np.float64)
        k = c["intrinsics"]
        cams.append(CameraSpec(c["name"], c["width"], c["height"], K_of(k["fx"], k["fy"], k["cx"], k["cy"]),
                               pose(R, c["translation"])))
    lid = doc.get("lidar", DEFAULT_LIDAR)
    lidar = LidarSpec(lid["name"], pose(quat_to_rot(lid["quaternion"]), lid["translation"]),
                      np.radians(np.linspace(lid["upper_deg"], lid["lower_deg"], lid["beams"])),
                      lid["azimuth_steps"], lid["max_range"], lid["min_range"])
    tr = doc.get("training", {})
    given = RigSettings(**{k: tuple(v) for k, v in tr.items()})
    return Rig(doc["name"], cams, lidar, format=doc["format"], settings=resolve_settings(given, cams),
               given_settings=tuple(sorted(tr)))


class _Loader:
    """A ``yaml.SafeLoader`` that refuses duplicate keys and reads ``1e-5`` (no dot) as a number."""

    _cls = None

    @classmethod
    def get(cls):
        if cls._cls is None:
            import yaml

            class L(yaml.SafeLoader):
                pass

            def mapping(loader, node, deep=False):
                keys = set()
                for k, _ in node.value:
                    key = loader.construct_object(k, deep=deep)
                    if key in keys:
                        raise yaml.constructor.ConstructorError(None, None, f"duplicate key {key!r}", k.start_mark)
                    keys.add(key)
                return loader.construct_mapping(node, deep)

            L.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, mapping)
            L.add_implicit_resolver("tag:yaml.org,2002:float",
                                    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
                                    list("-+0123456789"))
            cls._cls = L
        return cls._cls


def read_rig_document(path) -> dict:
    """The parsed (not yet validated) document of a ``.yaml`` / ``.yml`` / ``.json`` rig file."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"rig file {p} does not exist")
    text = p.read_text()
    if p.suffix in (".yaml", ".yml"):
        import yaml

        try:
            return yaml.load(text, Loader=_Loader.get())  # noqa: S506 - a SafeLoader subclass
        except yaml.YAMLError as exc:
            raise ValueError(f"rig file {p} is not a plain YAML mapping: {exc}") from None
    if p.suffix == ".json":
        try:
            return json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"rig file {p} is not valid JSON: {exc}") from None
    raise ValueError(f"rig file {p}: expected a .yaml, .yml or .json file")


def load_rig_file(path):
    """The native-resolution rig of a rig file (:func:`rig_from_document`)."""
    return rig_from_document(read_rig_document(path), path)


def save_rig_file(doc: dict, path) -> Path:
    """Write a rig document (validated first) as YAML or JSON, by ``path``'s suffix; numbers are written with
    ``repr`` so that loading the file back gives the same bits."""
    p = Path(path)
    doc = validate_rig_document(doc, p)
    if p.suffix in (".yaml", ".yml"):
        import yaml

        p.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120))
    elif p.suffix == ".json":
        p.write_text(json.dumps(doc, indent=1))
    else:
        raise ValueError(f"rig file {p}: expected a .yaml, .yml or .json file")
    return p
