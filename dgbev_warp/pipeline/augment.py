"""Image and BEV augmentation as matrices.

Convention:
    * image augmentation is one 3×3 matrix ``A`` mapping original-image pixels to network-input pixels
      (``p_in ~ A @ p_orig``), integer coordinates at pixel centres. Resize by ``r`` about pixel centres is
      ``u' = r (u + 0.5) - 0.5``; then crop, horizontal flip and rotation about the input image centre. The whole chain
      is applied to the image in one pass by :func:`dgbev_warp.ops.warp_perspective.warp_perspective`.
    * BEV augmentation is one 4×4 matrix ``M`` mapping ego-frame points to the augmented ego frame (rotation about +z,
      isotropic scale, flips of x and/or y).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def resize_matrix(r: float) -> np.ndarray:
    return np.array([[r, 0.0, 0.5 * r - 0.5], [0.0, r, 0.5 * r - 0.5], [0.0, 0.0, 1.0]])


def translate_matrix(tx: float, ty: float) -> np.ndarray:
    return np.array([[1.0, 0.0, tx], [0.0, 1.0, ty], [0.0, 0.0, 1.0]])


def hflip_matrix(width: int) -> np.ndarray:
    return np.array([[-1.0, 0.0, width - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def rotate_matrix(deg: float, width: int, height: int) -> np.ndarray:
    """Rotation of the image content by ``deg`` (counter-clockwise as seen on screen) about the image centre."""
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return translate_matrix(cx, cy) @ rot @ translate_matrix(-cx, -cy)


@dataclass(frozen=True)
class ImageAugParams:
    resize: float
    crop: tuple[float, float]  # (x0, y0) of the crop window in resized pixels
    flip: bool
    rotate_deg: float

    def matrix(self, input_hw: tuple[int, int]) -> np.ndarray:
        h_in, w_in = input_hw
        a = translate_matrix(-self.crop[0], -self.crop[1]) @ resize_matrix(self.resize)
        if self.flip:
            a = hflip_matrix(w_in) @ a
        if self.rotate_deg:
            a = rotate_matrix(self.rotate_deg, w_in, h_in) @ a
        return a


def sample_image_aug(rng: np.random.Generator | None, orig_hw: tuple[int, int], input_hw: tuple[int, int],
                     resize_range: tuple[float, float], rot_range_deg: float, flip: bool) -> ImageAugParams:
    """BEVDet/BEVDepth-style augmentation. ``rng=None`` gives the deterministic test-time transform: resize to the
    input width, keep the bottom of the image (where the road is), centre horizontally.

    ``resize_range = (lo, hi)`` is multiplicative: the resize is ``(W_in / W) · U(lo, hi)`` of the stored image's width
    ``W``, so the distribution of the network-input focal length does not depend on the resolution the images are
    stored at (:meth:`dgbev_warp.rigs.Rig.resize_range` turns the paper's additive offsets into this range).
    """
    h, w = orig_hw
    h_in, w_in = input_hw
    base = w_in / w
    if rng is None:
        r = base
        new_w, new_h = w * r, h * r
        return ImageAugParams(r, ((new_w - w_in) / 2.0, new_h - h_in), False, 0.0)
    r = base * rng.uniform(*resize_range)
    new_w, new_h = w * r, h * r
    crop_x = rng.uniform(0.0, max(0.0, new_w - w_in))
    crop_y = max(0.0, new_h - h_in)  # bottom kept, as BEVDet (bot_pct_lim = (0, 0))
    do_flip = bool(flip and rng.uniform() < 0.5)
    rot = float(rng.uniform(-rot_range_deg, rot_range_deg)) if rot_range_deg > 0 else 0.0
    return ImageAugParams(r, (crop_x, crop_y), do_flip, rot)


@dataclass(frozen=True)
class BEVAugParams:
    rotate_deg: float = 0.0
    scale: float = 1.0
    flip_x: bool = False  # x -> -x
    flip_y: bool = False  # y -> -y

    def matrix(self) -> np.ndarray:
        a = math.radians(self.rotate_deg)
        c, s = math.cos(a), math.sin(a)
        m = np.eye(4)
        m[:2, :2] = np.array([[c, -s], [s, c]]) * self.scale
        m[2, 2] = self.scale
        f = np.diag([-1.0 if self.flip_x else 1.0, -1.0 if self.flip_y else 1.0, 1.0, 1.0])
        return f @ m

    def apply_to_boxes(self, centers: np.ndarray, sizes: np.ndarray, yaws: np.ndarray, velocities: np.ndarray):
        m = self.matrix()
        centers = centers @ m[:3, :3].T
        velocities = velocities @ m[:2, :2].T
        sizes = sizes * self.scale
        yaws = yaws + math.radians(self.rotate_deg)
        if self.flip_x:
            yaws = math.pi - yaws
        if self.flip_y:
            yaws = -yaws
        yaws = (yaws + math.pi) % (2 * math.pi) - math.pi
        return centers, sizes, yaws, velocities


def sample_bev_aug(rng: np.random.Generator | None, rot_range_deg: float, scale_range: tuple[float, float],
                   flip: bool) -> BEVAugParams:
    if rng is None:
        return BEVAugParams()
    return BEVAugParams(
        rotate_deg=float(rng.uniform(-rot_range_deg, rot_range_deg)) if rot_range_deg > 0 else 0.0,
        scale=float(rng.uniform(*scale_range)),
        flip_x=bool(flip and rng.uniform() < 0.5),
        flip_y=bool(flip and rng.uniform() < 0.5),
    )
