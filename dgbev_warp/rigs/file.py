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
    training:                         # optional, each key optional (rigs.settings: defaults from the cameras)
      input_size: [256, 704]          # (H, W)
      resize_delta: [-0.04, 0.18]
      idd_depth_range: [2.0, 90.0]
      difl_thresholds: [500.0, 550.0, 600.0, 650.0, 700.0, 750.0]

Convention:
    * frames of ``docs/conventions.md``: ego x forward, y left, z up, origin on the ground under the rear axle; the
      rotation maps OpenCV camera axes (x right, y down, z forward) to ego (``p_ego = R p_cam + t``), as nuScenes'
      ``calibrated_sensor`` records do; ``yaw_pitch_roll_deg`` is :func:`rigs.rig.camera_rotation`.
    * integer pixel coordinates are pixel centres; the image spans ``[-0.5, W - 0.5] × [-0.5, H - 0.5]``.

Every error is a ``ValueError`` naming the file, the camera and the field.
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from ..doc_files import load_document, short_repr as _r

from ..constants import REFERENCE_WIDTH, RIGS as FORMATS
from .rig import CameraSpec, K_of, LidarSpec, Rig, camera_rotation, pose, quat_to_rot
from .settings import MAX_DIFL_THRESHOLDS, MAX_IDD_DEPTH, MAX_INPUT_SIDE, SETTING_NAMES, STRIDE, \
    RigSettings, SettingLimitError, check_resized_heights, default_input_size, multiplicative_resize, resolve_settings

MAX_CAMERAS = 8
ROTATION_KEYS = ("quaternion", "yaw_pitch_roll_deg", "rotation_matrix")
_RIG_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}")  # matched whole (fullmatch); it names folders
_CAM_NAME = re.compile(r"[A-Za-z0-9_]{1,64}")
_TOP_KEYS = ("name", "format", "cameras", "lidar", "training")
_CAM_KEYS = ("name", "width", "height", "intrinsics", "translation") + ROTATION_KEYS
_LIDAR_KEYS = ("name", "translation", "quaternion", "beams", "upper_deg", "lower_deg", "azimuth_steps", "min_range",
               "max_range")
F704_RANGE = (1.0, 1e5)  # focal lengths at the 704-wide network input (fx * 704 / width), pixels
MAX_TRANSLATION = 1000.0  # |x|, |y|, |z| of a sensor in the ego frame, metres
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
        cam = f", camera {_r(self.camera)}" if self.camera is not None else ""
        return ValueError(f"rig file {self.path}{cam}, field {field}: {msg}")


def _number(v, where: _Where, field: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise where.err(field, f"expected a number, got {_r(v)}")
    try:
        x = float(v)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        raise where.err(field, f"expected a finite number, got {_r(v)}")
    return x


def _integer(v, where: _Where, field: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise where.err(field, f"expected an integer, got {_r(v)}")
    if not lo <= v <= hi:
        raise where.err(field, f"expected an integer in [{lo}, {hi}], got {_r(v)}")
    return int(v)


def _numbers(v, n: int | None, where: _Where, field: str) -> list[float]:
    if not isinstance(v, (list, tuple)) or (n is not None and len(v) != n):
        raise where.err(field, f"expected a list of {n if n is not None else 'some'} numbers, got {_r(v)}")
    return [_number(x, where, f"{field}[{i}]") for i, x in enumerate(v)]


def _mapping(v, keys, where: _Where, field: str) -> dict:
    if not isinstance(v, dict):
        raise where.err(field, f"expected a mapping, got {_r(v)}")
    unknown = [k for k in v if k not in keys]
    if unknown:
        key = str(unknown[0]) if isinstance(unknown[0], str) and len(unknown[0]) <= 80 else _r(unknown[0])
        raise where.err(f"{field}.{key}" if field else key,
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
        raise where.err(key, f"expected 3 rows of 3 numbers, got {_r(m)}")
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
    if not isinstance(name, str) or not _CAM_NAME.fullmatch(name):
        raise where.err("name", f"expected a name of letters, digits and '_' (at most 64), got {_r(name)}")
    if fmt == "waymo":
        from .waymo_names import CAMERA_NAMES, camera_enum

        try:
            camera_enum(name)
        except ValueError:
            raise where.err("name", f"format waymo needs Waymo camera names ({', '.join(CAMERA_NAMES.values())}, "
                                    f"with or without CAM_, any case), got {_r(name)}") from None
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
            raise where.err(f"intrinsics.{k}", f"a focal length must be positive, got {_r(vals[k])}")
    for k, size, axis in (("cx", w, "width"), ("cy", h, "height")):
        if not -0.5 <= vals[k] <= size - 0.5:
            raise where.err(f"intrinsics.{k}", f"principal point {_r(vals[k])} is outside the image (pixel centres "
                                               f"are integers: [-0.5, {size - 0.5}] for {axis} {size})")
    for k in ("fx", "fy"):
        f704 = vals[k] * REFERENCE_WIDTH / w
        if not F704_RANGE[0] <= f704 <= F704_RANGE[1]:
            raise where.err(f"intrinsics.{k}", f"the focal length at the {REFERENCE_WIDTH}-wide network input "
                                               f"({k} * {REFERENCE_WIDTH} / width = {f704:.6g} px) must be in "
                                               f"[{F704_RANGE[0]:g}, {F704_RANGE[1]:g}] px, got {k} = {_r(vals[k])}")
    t = _numbers(cam["translation"], 3, where, "translation")
    for j, x in enumerate(t):
        if abs(x) > MAX_TRANSLATION:
            raise where.err(f"translation[{j}]", f"expected a camera within {MAX_TRANSLATION:g} m of the ego origin, "
                                                 f"got {_r(x)} m")
    if not t[2] > 0:
        raise where.err("translation[2]", f"the camera is below the ground: mount height z = {_r(t[2])} m must be > 0 "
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
            if not isinstance(v, str) or not _CAM_NAME.fullmatch(v):
                raise where.err(f, f"expected a name of letters, digits and '_' (at most 64), got {_r(v)}")
            out[k] = v
        elif k == "translation":
            out[k] = _numbers(v, 3, where, f)
            for j, x in enumerate(out[k]):
                if abs(x) > MAX_TRANSLATION:
                    raise where.err(f"{f}[{j}]", f"expected a LiDAR within {MAX_TRANSLATION:g} m of the ego origin, "
                                                 f"got {_r(x)} m")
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
        raise where.err("lidar.translation[2]", f"the LiDAR is below the ground: z = {_r(out['translation'][2])} m")
    return out


def _training(tr, cams: list[dict], path) -> dict:
    where = _Where(path)
    _mapping(tr, SETTING_NAMES, where, "training")
    out = {}
    native_w = max(c["width"] for c in cams)
    if "input_size" in tr:
        v = tr["input_size"]
        if not isinstance(v, (list, tuple)) or len(v) != 2:
            raise where.err("training.input_size", f"expected [H, W], got {_r(v)}")
        hw = [_integer(x, where, f"training.input_size[{i}]", STRIDE, MAX_INPUT_SIDE) for i, x in enumerate(v)]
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
        if not 0 < lo < hi <= MAX_IDD_DEPTH:
            raise where.err("training.idd_depth_range", f"need 0 < lo < hi <= {MAX_IDD_DEPTH:g} (the limit of IDD's "
                                                        f"range), got {[lo, hi]}")
        out["idd_depth_range"] = [lo, hi]
    if "difl_thresholds" in tr:
        th = tr["difl_thresholds"]
        if isinstance(th, (list, tuple)) and len(th) > MAX_DIFL_THRESHOLDS:
            raise where.err("training.difl_thresholds", f"at most {MAX_DIFL_THRESHOLDS} thresholds, got {len(th)}")
        th = _numbers(th, None, where, "training.difl_thresholds")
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
    if not isinstance(name, str) or not _RIG_NAME.fullmatch(name):
        raise where.err("name", f"expected a rig name of letters, digits, '_', '-' and '.' (at most 64), got "
                                   f"{_r(name)}")
    fmt = doc.get("format", "nuscenes")
    if fmt not in FORMATS:
        raise where.err("format", f"expected one of {', '.join(FORMATS)}, got {_r(fmt)}")
    cams = doc.get("cameras")
    if not isinstance(cams, list) or not 1 <= len(cams) <= MAX_CAMERAS:
        raise where.err("cameras", f"expected a list of 1 to {MAX_CAMERAS} cameras, got "
                                   f"{len(cams) if isinstance(cams, list) else _r(cams)}")
    out_cams, seen = [], set()
    for i, c in enumerate(cams):
        cam = _camera(c, i, fmt, path)
        if cam["name"] in seen:
            raise _Where(path, cam["name"]).err("name", f"duplicate camera name (camera #{i})")
        seen.add(cam["name"])
        out_cams.append(cam)
    if fmt == "waymo":
        from .waymo_names import camera_enum

        check_waymo_names([c["name"] for c in out_cams], camera_enum, path)
    out = {"name": name, "format": fmt, "cameras": out_cams}
    if "lidar" in doc:
        out["lidar"] = _lidar(doc["lidar"], path)
    if "training" in doc:
        out["training"] = _training(doc["training"], out_cams, path)
    _check_derived(out, path)
    return out


def check_waymo_names(names, camera_enum, path) -> None:
    """Cameras written in the Waymo format each need their own Waymo camera (``FRONT``, ``CAM_FRONT`` and ``front``
    are one camera there); a ``ValueError`` names the two cameras otherwise."""
    seen = {}
    for n in names:
        e = camera_enum(n)
        if e in seen:
            raise _Where(path, n).err("name", f"names the same Waymo camera as camera {_r(seen[e])} (Waymo "
                                              "camera names ignore case and the CAM_ prefix); give each camera its "
                                              "own Waymo camera")
        seen[e] = n


def _check_derived(doc: dict, path) -> None:
    """The training settings the rig resolves to (given or derived from the cameras) within the bounds of
    ``rigs.settings``: checked here, before anything is rendered or allocated."""
    from types import SimpleNamespace

    cams = [SimpleNamespace(name=c["name"], width=c["width"], height=c["height"],
                            intrinsics=np.array([[c["intrinsics"]["fx"]]])) for c in doc["cameras"]]
    tr = doc.get("training", {})
    try:
        given = RigSettings(**{k: tuple(v) for k, v in tr.items()})
        input_size = given.input_size if given.input_size is not None else default_input_size(cams)
        check_resized_heights(cams, input_size[1])  # the cameras' shapes first: they are what a limit is about
        resolve_settings(given, cams)
    except SettingLimitError as exc:
        raise _Where(path, exc.camera).err(exc.field, str(exc)) from None


def rig_from_document(doc: dict, path="<memory>"):
    """The native-resolution :class:`~dgbev_warp.rigs.rig.Rig` of a rig document (validated here)."""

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


def read_rig_document(path) -> dict:
    """The parsed (not yet validated) document of a ``.yaml`` / ``.yml`` / ``.json`` rig file
    (:func:`dgbev_warp.doc_files.load_document`: size, alias expansion, duplicate keys, UTF-8, YAML 1.2 numbers)."""
    return load_document(path, "rig file")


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
