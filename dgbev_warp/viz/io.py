"""The predictions file the trainer writes and the viz / evaluation tools read: ``RUN_DIR/predictions/<domain>.pt``.

Format (a plain ``torch.save`` of builtins and tensors, so ``torch.load(..., weights_only=True)`` reads it)::

    {"format": "dgbev_warp.predictions", "version": 1, "class_names": [str, ...],
     "samples": [{"sample_token": str,
                  "pred": {centers [K,3] f32, sizes [K,3] f32 (l,w,h), yaws [K] f32, velocities [K,2] f32,
                           scores [K] f32, labels [K] i64, (attributes: list[str])},
                  "gt":   {centers [M,3], sizes [M,3], yaws [M], velocities [M,2], labels [M] i64 (-1 = ignored),
                           (num_lidar_pts [M] i64) (num_radar_pts [M] i64), (attributes: list[str])},
                  "cameras": [{name: str, image_path: str, intrinsics [3,3] f64, sensor2ego [4,4] f64,
                               width: int, height: int}, ...]}, ...]}

Convention: boxes in the sample's ego frame (x forward, y left, z up), size (l, w, h), yaw about +z from +x;
``intrinsics`` map camera (OpenCV) coordinates to pixels of the ORIGINAL image at ``image_path``; ``sensor2ego`` maps
camera → ego. Velocities are NaN when unknown.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

FORMAT = "dgbev_warp.predictions"
VERSION = 1
_FLOAT_KEYS = {"centers": (3,), "sizes": (3,), "yaws": (), "velocities": (2,), "scores": ()}
_INT_KEYS = ("labels", "num_lidar_pts", "num_radar_pts")


def _tensor(v, dtype, where: str) -> torch.Tensor:
    if isinstance(v, torch.Tensor):
        t = v.detach().cpu()
    else:
        try:
            t = torch.as_tensor(np.asarray(v))
        except Exception as exc:  # noqa: BLE001 - re-raised with the argument's name
            raise TypeError(f"{where} must be a tensor / array / list of numbers") from exc
    return t.to(dtype).contiguous()


def _boxes(d: dict, where: str, is_gt: bool) -> dict:
    if not isinstance(d, dict):
        raise TypeError(f"{where} must be a dict of box fields, got {type(d).__name__}")
    required = ("centers", "sizes", "yaws", "labels") + (() if is_gt else ("scores",))
    for k in required:
        if k not in d:
            raise ValueError(f"{where}: missing key {k!r}")
    n = int(_tensor(d["centers"], torch.float32, f"{where}['centers']").reshape(-1, 3).shape[0])
    out = {}
    for k, tail in _FLOAT_KEYS.items():
        if k not in d:
            continue
        t = _tensor(d[k], torch.float32, f"{where}[{k!r}]")
        if tuple(t.shape) != (n,) + tail and not (t.numel() == 0 and n == 0):
            raise ValueError(f"{where}[{k!r}] must have shape {[n, *tail]}, got {list(t.shape)}")
        out[k] = t.reshape((n,) + tail)
    if "velocities" not in out:
        out["velocities"] = torch.full((n, 2), float("nan"))
    for k in _INT_KEYS:
        if k in d and d[k] is not None:
            t = _tensor(d[k], torch.int64, f"{where}[{k!r}]").reshape(-1)
            if t.shape[0] != n:
                raise ValueError(f"{where}[{k!r}] must have shape [{n}], got {list(t.shape)}")
            out[k] = t
    if d.get("attributes") is not None:  # None: a dataset without attributes (Waymo)
        attrs = [str(a) for a in d["attributes"]]
        if len(attrs) != n:
            raise ValueError(f"{where}['attributes'] must have {n} entries, got {len(attrs)}")
        out["attributes"] = attrs
    return out


def _camera(c, where: str) -> dict:
    if not isinstance(c, dict):  # a dgbev_warp.data.sample.CameraFrame
        if not hasattr(c, "intrinsics"):
            raise TypeError(f"{where} must be a camera dict or a CameraFrame, got {type(c).__name__}")
        c = dict(name=c.name, image_path=c.image_path, intrinsics=c.intrinsics, sensor2ego=c.sensor2ego,
                 width=c.width, height=c.height)
    for k in ("name", "image_path", "intrinsics", "sensor2ego"):
        if k not in c:
            raise ValueError(f"{where}: missing key {k!r}")
    K = _tensor(c["intrinsics"], torch.float64, f"{where}['intrinsics']")
    T = _tensor(c["sensor2ego"], torch.float64, f"{where}['sensor2ego']")
    if tuple(K.shape) != (3, 3) or tuple(T.shape) != (4, 4):
        raise ValueError(f"{where}: intrinsics must be [3, 3] and sensor2ego [4, 4], got {list(K.shape)}, {list(T.shape)}")
    size = []
    for k in ("width", "height"):
        v = c.get(k, 0) or 0
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"{where}[{k!r}] must be an int >= 0 (0 = unknown), got {v!r:.80}")
        size.append(int(v))
    return dict(name=str(c["name"]), image_path=str(c["image_path"]), intrinsics=K, sensor2ego=T,
                width=size[0], height=size[1])


def save_predictions(path, preds: list[dict], gts: list[dict], samples_meta: list[dict],
                     class_names: list[str] | None = None) -> Path:
    """Write one domain's predictions, GT and camera metadata (format in the module docstring).

    preds / gts: one box dict per sample (the :func:`dgbev_warp.eval.metrics.evaluate_detections` input format, with
    a ``sample_token``); samples_meta: one dict per sample with ``sample_token`` and ``cameras`` (dicts with name,
    image_path, intrinsics, sensor2ego, width, height — or ``CameraFrame`` objects). The three lists align by index
    and must agree on the sample tokens.
    """
    if not (len(preds) == len(gts) == len(samples_meta)):
        raise ValueError(f"preds, gts and samples_meta must have one entry per sample, got lengths "
                         f"{len(preds)}, {len(gts)}, {len(samples_meta)}")
    samples = []
    for i, (p, g, m) in enumerate(zip(preds, gts, samples_meta)):
        token = m.get("sample_token") if isinstance(m, dict) else None
        if not isinstance(token, str) or not token:
            raise ValueError(f"samples_meta[{i}]['sample_token'] must be a non-empty string, got {token!r}")
        for name, d in (("preds", p), ("gts", g)):
            if isinstance(d, dict) and d.get("sample_token", token) != token:
                raise ValueError(f"{name}[{i}] has sample_token {d.get('sample_token')!r} but samples_meta[{i}] "
                                 f"has {token!r}")
        cams = [_camera(c, f"samples_meta[{i}]['cameras'][{j}]") for j, c in enumerate(m.get("cameras", []))]
        samples.append(dict(sample_token=token, pred=_boxes(p, f"preds[{i}]", False), gt=_boxes(g, f"gts[{i}]", True),
                            cameras=cams))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(dict(format=FORMAT, version=VERSION, class_names=list(class_names or []), samples=samples), path)
    return path


def load_predictions(path) -> dict:
    """Read a predictions file; returns dict(class_names, predictions, ground_truth, samples_meta).

    ``predictions`` / ``ground_truth`` are lists of box dicts with ``sample_token`` (ready for
    ``evaluate_detections``); ``samples_meta`` holds ``sample_token`` and ``cameras`` per sample. Everything is
    checked as :func:`save_predictions` checks it: a truncated, damaged or hand-edited file (a sample without
    ``pred``, boxes of disagreeing lengths, a 2x2 intrinsic, ...) is a ``ValueError`` naming the file, the sample and
    the key; a file that needs code to load is refused (``weights_only=True``).
    """
    import pickle

    path = Path(path)
    if not path.is_file():
        if path.exists():
            raise ValueError(f"predictions file {path} is not a regular file")
        raise FileNotFoundError(f"predictions file {path} does not exist")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        from dgbev_warp.load_errors import load_error_reason as _reason

        raise ValueError(f"predictions file {path} was refused by the safe loader (weights_only=True): it holds more "
                         f"than tensors and plain containers ({_reason(exc)[:300]}); a predictions file written by "
                         "this package never does, so this one is not used") from None
    except (MemoryError, RecursionError) as exc:
        raise ValueError(f"predictions file {path} could not be read ({type(exc).__name__}): damaged, or not a "
                         "predictions file") from None
    except Exception as exc:  # noqa: BLE001 - truncated, damaged, not a torch file at all
        from dgbev_warp.load_errors import load_error_reason as _reason

        reason = _reason(exc)[:300] if str(exc) else ""
        raise ValueError(f"predictions file {path} could not be read: the file is not a predictions file, or is "
                         f"damaged or truncated ({type(exc).__name__}: {reason})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError(f"{path} is not a dgbev_warp predictions file (expected format {FORMAT!r})")
    if data.get("version") != VERSION:
        raise ValueError(f"{path}: unsupported predictions-file version {data.get('version')!r} (expected {VERSION})")
    names = data.get("class_names", [])
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise ValueError(f"{path}: class_names must be a list of strings, got {names!r:.80}")
    samples = data.get("samples")
    if not isinstance(samples, list):
        raise ValueError(f"{path}: samples must be a list of per-sample dicts, got {type(samples).__name__}")
    preds, gts, meta = [], [], []
    for i, s in enumerate(samples):
        where = f"{path}: samples[{i}]"
        if not isinstance(s, dict):
            raise ValueError(f"{where} must be a dict (sample_token, pred, gt, cameras), got {type(s).__name__}")
        token = s.get("sample_token")
        if not isinstance(token, str) or not token:
            raise ValueError(f"{where}['sample_token'] must be a non-empty string, got {token!r:.80}")
        where = f"{path}: sample {token} (samples[{i}])"
        for k in ("pred", "gt"):
            if k not in s:
                raise ValueError(f"{where} has no {k!r} boxes (a sample without "
                                 f"{'predictions' if k == 'pred' else 'ground truth'})")
        cams = s.get("cameras", [])
        if not isinstance(cams, list):
            raise ValueError(f"{where}['cameras'] must be a list of camera dicts, got {type(cams).__name__}")
        try:
            pred = _boxes(s["pred"], f"{where}['pred']", False)
            gt = _boxes(s["gt"], f"{where}['gt']", True)
            cams = [_camera(c, f"{where}['cameras'][{j}]") for j, c in enumerate(cams)]
        except (TypeError, AttributeError, RuntimeError, OverflowError) as exc:
            raise ValueError(f"{where}: {exc}") from None
        preds.append(dict(sample_token=token, **pred))
        gts.append(dict(sample_token=token, **gt))
        meta.append(dict(sample_token=token, cameras=cams))
    return dict(class_names=list(names), predictions=preds, ground_truth=gts, samples_meta=meta)
