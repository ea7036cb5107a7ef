"""Inference from a checkpoint: images + intrinsics + camera poses as a user has them -> 3D boxes in the ego frame.

Convention:
    * ``images``: one RGB image per camera, ``[H, W, 3]`` uint8 (numpy, as ``cv2.imread(...)[..., ::-1]`` or
      :meth:`~dgbev_warp.data.sample.CameraFrame.load_image` give them), or one uint8 tensor ``[N, 3, H, W]``;
      the cameras may differ in size.
    * ``intrinsics``: ``[N, 3, 3]`` pixels of those images (OpenCV camera: x right, y down, z forward; pixel centres
      at integer coordinates).
    * ``cam2ego``: ``[N, 4, 4]`` camera → ego (``p_ego = T[:3, :3] @ p_cam + T[:3, 3]``), the ego frame x forward,
      y left, z up (metres) — nuScenes' ``calibrated_sensor`` of each camera as a matrix.
    * boxes come back in that ego frame: centre ``(x, y, z)`` (the box's geometric centre), size ``(l, w, h)``, yaw
      about +z from +x, velocity ``(vx, vy)`` m/s (NaN without a velocity head), sorted by score.

The images go through the evaluation's own preprocessing (:class:`~dgbev_warp.pipeline.preprocess.Preprocessor`, no
augmentation: resize and crop to the paper's input geometry of the images' rig, one homography warp), so a sample of
a dataset gives the boxes ``train/run.py --eval-only`` scores for it. The rig is a built-in name, a rig file
(``docs/rigs.md``) or a :class:`~dgbev_warp.rigs.Rig`, given to :meth:`Inference.from_checkpoint` (``rig=``) or per
call (``dataset=``).

Example (after ``bash scripts/main.sh``; README "Use")::

    det = Inference.from_checkpoint("runs/cpu_smoke/checkpoints/last.pt")
    boxes = det(images, intrinsics, cam2ego, dataset="nuscenes")   # boxes.centers [M, 3], boxes.scores [M]
    van = Inference.from_checkpoint("runs/cpu_smoke/checkpoints/last.pt", rig="my_van.yaml")
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .config import ExperimentConfig, from_dict
from .pipeline.detector import WeightsMismatch, build_detector, load_weights
from .pipeline.item import Item
from .constants import RIGS
from .rigs import Rig, get_rig

__all__ = ["Detections", "Inference"]


@dataclass
class Detections:
    """One sample's boxes in the ego frame (module docstring), as numpy arrays sorted by descending score."""

    centers: np.ndarray  # [M, 3]
    sizes: np.ndarray  # [M, 3] (l, w, h)
    yaws: np.ndarray  # [M]
    velocities: np.ndarray  # [M, 2] (NaN without a velocity head)
    scores: np.ndarray  # [M]
    labels: np.ndarray  # [M] int64 indices into class_names
    class_names: list[str]

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    @property
    def names(self) -> list[str]:
        return [self.class_names[i] for i in self.labels]


class Inference:
    """A trained detector, rebuilt from a checkpoint written by ``train/run.py`` (its config and model metadata are
    stored in it: no dataset is needed)."""

    def __init__(self, cfg: ExperimentConfig, state: dict, class_names: list[str], with_velocity: bool,
                 train_rig: Rig | str, device: str | torch.device = "cpu", rig: Rig | str | None = None):
        self.cfg = cfg
        self.device = _device(device)
        self.train_rig = _rig(train_rig, "train_rig")
        self.train_dataset = self.train_rig.spec  # the training rig as the config names it
        self.rig = self.train_rig if rig is None else _rig(rig, "rig")  # the images' rig when a call names none
        self.class_names = list(class_names)
        self.detector = load_weights(build_detector(cfg, self.class_names, with_velocity, self.train_rig,
                                                    self.device), state)
        self.model, self.dg = self.detector.model, self.detector.hooks
        self._preprocessors = {}

    @classmethod
    def from_checkpoint(cls, path, device: str | torch.device = "cpu", rig: Rig | str | None = None) -> "Inference":
        """Load ``path`` (a ``train/run.py`` checkpoint: ``last.pt``, ``best.pt``, ``step-*.pt``). A file without a
        config (bare weights) is a ``ValueError``: the network cannot be rebuilt from tensors alone. ``rig``: the rig
        the images will come from (a built-in name, a rig file or a :class:`Rig`; default: the training rig)."""
        from .training.checkpoint import load_checkpoint

        device = _device(device)
        ck = load_checkpoint(Path(path), map_location="cpu")  # the model is moved to ``device`` when built
        if not (isinstance(ck, dict) and isinstance(ck.get("model"), dict) and isinstance(ck.get("config"), dict)):
            raise ValueError(f"checkpoint {path} is not a train/run.py checkpoint with its config (it needs the "
                             f"'model' and 'config' entries)")
        try:
            cfg = from_dict(ck["config"], stored=True).validate()
        except ValueError as exc:
            raise ValueError(f"checkpoint {path}: its config cannot be used here ({exc})") from None
        cfg.train.device = str(device)
        meta = ck.get("model_meta") if isinstance(ck.get("model_meta"), dict) else {}
        state = ck["model"]
        # checkpoints without model_meta: the default benchmark class, the velocity head as the weights show
        with_vel = meta.get("with_velocity", any(k.startswith("head.") and ".vel." in k for k in state))
        try:
            return cls(cfg, state, meta.get("class_names", ["vehicle"]), with_vel,
                       meta.get("train_dataset", cfg.train_dataset), device, rig)
        except WeightsMismatch as exc:
            raise ValueError(f"checkpoint {path}: {exc}. Its weights and its config belong to different runs; use "
                             f"the checkpoint as train/run.py wrote it") from None

    # ---------------------------------------------------------------------------------------------------------------
    def _preprocessor(self, rig: Rig):
        from .pipeline.preprocess import Preprocessor

        if rig.spec not in self._preprocessors:
            self._preprocessors[rig.spec] = Preprocessor(self.cfg, rig, self.device, self.dg)
        return self._preprocessors[rig.spec]

    @torch.no_grad()
    def __call__(self, images, intrinsics, cam2ego, dataset: Rig | str | None = None,
                 score_threshold: float | None = None, max_boxes: int = 100) -> Detections:
        """Boxes of one sample (module docstring for the conventions). ``dataset``: the rig the images come from
        (``nuscenes``, ``lyft``, ``waymo``, a rig file or a :class:`Rig`), which picks the input geometry for them;
        default: the ``rig`` given when loading, else the training rig. ``score_threshold``: in [0, 1], default the
        config's ``train.eval_score_threshold`` (what the evaluation keeps); ``max_boxes``: an int >= 1."""
        rig = self.rig if dataset is None or (isinstance(dataset, str) and not dataset) else _rig(dataset, "dataset")
        if score_threshold is not None:
            if isinstance(score_threshold, bool) or not isinstance(score_threshold, (int, float, np.floating)) \
                    or not 0.0 <= float(score_threshold) <= 1.0:
                raise ValueError(f"score_threshold must be a number in [0, 1] (or None: the config's), got "
                                 f"{score_threshold!r}")
        if isinstance(max_boxes, bool) or not isinstance(max_boxes, (int, np.integer)) or max_boxes < 1:
            raise ValueError(f"max_boxes must be an int >= 1, got {max_boxes!r}")
        imgs = _images(images)
        n = len(imgs)
        K = _matrices(intrinsics, n, (3, 3), "intrinsics")
        T = _matrices(cam2ego, n, (4, 4), "cam2ego")
        for i in range(n):
            if not (K[i, 0, 0] > 0 and K[i, 1, 1] > 0 and K[i, 2, 2] == 1 and not K[i, 2, :2].any()):
                raise ValueError(f"intrinsics[{i}] must be a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] "
                                 f"with fx, fy > 0, got {K[i].tolist()}")
            R = T[i, :3, :3]
            if not (np.allclose(R @ R.T, np.eye(3), atol=1e-4) and np.linalg.det(R) > 0
                    and np.allclose(T[i, 3], [0, 0, 0, 1])):
                raise ValueError(f"cam2ego[{i}] must be a rigid 4x4 pose (rotation, translation, last row 0 0 0 1), "
                                 f"got {T[i].tolist()}")
        batch = self._preprocessor(rig)([Item.from_cameras(imgs, K, T)], self.model.stride)
        out = self.model(batch.images, batch.intrinsics, batch.sensor2ego, batch.img_aug, batch.bev_aug,
                         depth_scale=batch.depth_scale, camera_digest=batch.camera_digest)
        thr = self.cfg.train.eval_score_threshold if score_threshold is None else float(score_threshold)
        det = self.model.decode(out, score_threshold=thr, max_per_sample=max_boxes)[0]
        a = {k: v.float().cpu().numpy() for k, v in det.items()}
        return Detections(a["centers"], a["sizes"], a["yaws"], a["velocities"], a["scores"],
                          a["labels"].astype(np.int64), self.class_names)


def _rig(spec, name: str) -> Rig:
    """``spec`` (a rig name, a rig file path or a :class:`Rig`) resolved; a ``ValueError`` names the argument."""
    try:
        return get_rig(spec)
    except ValueError as exc:
        raise ValueError(f"{name} must be one of {', '.join(RIGS)} or a rig file (.yaml / .yml / .json), or a Rig; "
                         f"it picks the input geometry: {exc}") from None


def _device(device) -> torch.device:
    """``device`` as a ``torch.device`` that this machine has; a ``ValueError`` says what is missing otherwise."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {device!r} ({exc})") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r}: CUDA is not available on this machine (no GPU or no CUDA build of "
                             f"torch); use device='cpu'")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"device {device!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    elif dev.type != "cpu":
        raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    return dev


def _images(images) -> list[torch.Tensor]:
    """``images`` as N uint8 ``[3, H, W]`` tensors (the dataset's item layout)."""
    if isinstance(images, torch.Tensor):
        if images.ndim != 4 or images.shape[1] != 3 or images.dtype != torch.uint8:
            raise ValueError(f"images as a tensor must be [N, 3, H, W] uint8, got {list(images.shape)} {images.dtype}")
        return [im.cpu().contiguous() for im in images]
    if not isinstance(images, (list, tuple)) or not images:
        raise ValueError(f"images must be a non-empty list of [H, W, 3] uint8 RGB arrays (one per camera) or a "
                         f"uint8 tensor [N, 3, H, W], got {type(images).__name__}")
    out = []
    for i, im in enumerate(images):
        a = np.asarray(im)
        if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8 or min(a.shape[:2]) < 1:
            raise ValueError(f"images[{i}] must be [H, W, 3] uint8 RGB, got shape {list(a.shape)} {a.dtype}")
        out.append(torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1).contiguous())
    return out


def _matrices(m, n: int, shape: tuple[int, int], name: str) -> np.ndarray:
    a = np.asarray(m.cpu() if isinstance(m, torch.Tensor) else m, dtype=np.float64)
    if a.shape != (n, *shape):
        raise ValueError(f"{name} must be [{n}, {shape[0]}, {shape[1]}] (one per image), got {list(a.shape)}")
    if not np.isfinite(a).all():
        bad = int(np.where(~np.isfinite(a).reshape(n, -1).all(1))[0][0])
        raise ValueError(f"{name}[{bad}] holds non-finite values")
    return a
