"""Dynamic perspective augmentation (DPA, DG-BEV Sec. 3.3.2 and supplementary Algorithm 1).

Per camera: perturb its yaw, pitch and roll, project the bottom centre and the four bottom corners of every GT box
with the original and the perturbed camera, keep the pairs in front of the camera and inside both (original) images,
fit the homography ``H`` (original pixels → perturbed-camera pixels) by normalised DLT, and describe the warped image
as the image of the perturbed camera.

Modes (``DPAConfig.mode``):
    * ``"points"`` (default, the paper's Algorithm 1): ``H`` is fitted to the projected box points; a camera with too
      few usable points or a degenerate fit is left unaugmented (its reason counted in :class:`DPAStats`).
    * ``"closed_form"``: every camera gets the exact rotation homography ``H = K R̂ R⁻¹ K⁻¹`` (``R`` ego → camera,
      normalised to det 1 like the fit; :func:`dgbev_warp.dg.homography.rotation_homographies`), whether or not it
      sees any box; counted as ``applied``. Where the fit succeeds it recovers this same ``H`` (see Pivot below), so
      the mode only changes which cameras are augmented. The perturbations are drawn identically in both modes.

Convention:
    * Euler angles and frames: :mod:`dgbev_warp.dg.homography` (yaw about the camera's up axis, pitch about its
      left/right axis, roll about its optical axis; intrinsic Z-Y′-X″ of the camera body frame in the ego frame).
      The perturbed rotation is ``Φ(φ(R) + Δ)``, as Algorithm 1.
    * Ranges: a float ``r`` means ``Δ ~ U(−r, r)`` radians (the paper's Table 3 "Δp = 0.02" read as ±0.02); a pair
      ``(lo, hi)`` means ``U(lo, hi)``. Per camera, in the order yaw, pitch, roll, one draw for each angle whose
      range is not a single value (a zero range draws nothing), for every camera whether or not it ends up augmented,
      so a given ``rng`` state gives the same result.
    * Pivot: the camera rotates about its own optical centre (``sensor2ego`` translation kept). The paper writes the
      perturbed projection as ``K(Φ(P̂)Q + T)`` with ``T`` (ego → camera translation) fixed, which also moves the
      centre by ``(R⁻¹ − R̂⁻¹)T`` (a few cm); keeping the centre makes the homography ``H = K R̂ R⁻¹ K⁻¹``
      (``R`` ego → camera) the exact image of the perturbed camera for the *whole* scene (supplement B, T = 0).
    * Points are projected with ``intrinsics`` into the *original* image (size ``image_size``), so ``H`` acts on
      original pixels. The stored image is turned into the network input with ``image_aug = img_aug · H`` (first
      the perspective warp in original pixels, then the resize/crop/flip/rotation ``img_aug``).
    * The warped image has two exact camera descriptions (they lift identical rays):
        1. perturbed camera (recommended, returned as ``sensor2ego`` / ``img_aug``): ``(K, sensor2ego', img_aug)``;
           the network input is a true pinhole image of this camera, depth bins are along its optical axis and
           IDD's pixel size is that of ``img_aug · K``;
        2. original camera with a projective augmentation: ``(K, original sensor2ego, image_aug)``.
      Do **not** mix them: ``(K, sensor2ego', image_aug)`` applies the rotation twice.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch

from dgbev_warp.constants import DPA_MODES as MODES
from dgbev_warp.dg.homography import (eulers_from_rotations, fit_homographies, rotation_homographies,
                                      rotations_from_euler)
from dgbev_warp.dg.settings import DPAConfig

__all__ = ["DPAConfig", "DPAStats", "DPAResult", "DynamicPerspectiveAugmentation", "box_bottom_points", "MODES"]

STATUSES = ("applied", "disabled", "too_few", "collinear", "rank_deficient", "ill_conditioned", "residual")


@dataclass
class DPAStats:
    """How often each branch was taken, per camera: ``applied`` or the reason it was left unchanged."""

    counts: dict[str, int] = field(default_factory=lambda: {k: 0 for k in STATUSES})

    def add(self, status: str) -> None:
        self.counts[status] = self.counts.get(status, 0) + 1

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def applied_fraction(self) -> float:
        return self.counts["applied"] / self.total if self.total else 0.0

    def as_dict(self) -> dict[str, int]:
        return dict(self.counts)


@dataclass
class DPAResult:
    """Output of :meth:`DynamicPerspectiveAugmentation.apply` for one sample's ``N`` cameras (numpy or torch, as given).

    ``image_aug`` is what the stored image is warped with; ``(intrinsics, sensor2ego, img_aug)`` is the camera of
    the warped image for the frustum lift, depth targets, IDD and DIFL (module docstring, description 1).
    """

    image_aug: object  # [N, 3, 3] img_aug · H: stored-image pixels → network-input pixels (warp the image with this)
    sensor2ego: object  # [N, 4, 4] perturbed camera → ego (centre kept); unchanged where not applied
    img_aug: object  # [N, 3, 3] the camera's img_aug (the input img_aug, unchanged)
    homography: object  # [N, 3, 3] H: original pixels → perturbed-camera original pixels (identity where not applied)
    applied: object  # [N] bool
    statuses: list[str]  # per camera: "applied" or why not
    deltas: np.ndarray  # [N, 3] sampled (Δyaw, Δpitch, Δroll), radians (zeros when disabled)


def box_bottom_points(centers: np.ndarray, sizes: np.ndarray, yaws: np.ndarray) -> np.ndarray:
    """Bottom centre and four bottom corners of each box: ``[M, 5, 3]`` (ego frame; boxes as ``data.sample.Boxes``)."""
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    sizes = np.asarray(sizes, dtype=np.float64).reshape(-1, 3)
    yaws = np.asarray(yaws, dtype=np.float64).reshape(-1)
    if not (centers.shape[0] == sizes.shape[0] == yaws.shape[0]):
        raise ValueError(f"boxes: centers [M,3], sizes [M,3] and yaws [M] must agree on M, got "
                         f"{centers.shape[0]}, {sizes.shape[0]}, {yaws.shape[0]}")
    c, s = np.cos(yaws), np.sin(yaws)
    half_l, half_w = sizes[:, 0] / 2, sizes[:, 1] / 2
    corners = [(0.0, 0.0), (1, 1), (1, -1), (-1, -1), (-1, 1)]
    out = np.empty((centers.shape[0], 5, 3))
    for k, (a, b) in enumerate(corners):
        dx, dy = a * half_l, b * half_w
        out[:, k, 0] = centers[:, 0] + c * dx - s * dy
        out[:, k, 1] = centers[:, 1] + s * dx + c * dy
        out[:, k, 2] = centers[:, 2] - sizes[:, 2] / 2
    return out


def _project(k: np.ndarray, r_c2e: np.ndarray, centre: np.ndarray, pts: np.ndarray, hw: np.ndarray):
    """Each camera's points ``pts`` ``[C, P, 3]`` (ego) into it (``k`` ``[C, 3, 3]``, ``r_c2e`` ``[C, 3, 3]``,
    ``centre`` ``[C, 3]``, image sizes ``hw`` ``[C, 2]`` (H, W)): pixels ``[C, P, 2]`` and ``[C, P]`` bool, in front
    of the camera and inside its image."""
    cam = (pts - centre[:, None]) @ r_c2e  # [C, P, 3] = R_c2eᵀ (p − c)
    z = cam[..., 2]
    q = cam @ k.transpose(0, 2, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = q[..., :2] / q[..., 2:3]
    h, w = hw[:, :1], hw[:, 1:]
    ok = (z > 1e-6) & (uv[..., 0] >= -0.5) & (uv[..., 0] < w - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] < h - 0.5)
    return uv, ok


class DynamicPerspectiveAugmentation:
    """Algorithm 1 of the DG-BEV supplement on one sample's cameras; counts its branches in ``self.stats``."""

    def __init__(self, cfg: DPAConfig):
        if not isinstance(cfg, DPAConfig):
            raise TypeError(f"cfg must be a DPAConfig, got {type(cfg).__name__}")
        self.cfg = replace(cfg)  # its own copy (checked)
        self.stats = DPAStats()

    def apply(self, intrinsics, sensor2ego, img_aug, image_size, boxes, rng: np.random.Generator) -> DPAResult:
        """Augment ``N`` cameras.

        Args:
            intrinsics: ``[N, 3, 3]`` original-image intrinsics (numpy or torch; the output follows the type).
            sensor2ego: ``[N, 4, 4]`` camera → ego.
            img_aug: ``[N, 3, 3]`` original → network-input pixels.
            image_size: original image ``(height, width)``, or ``[N, 2]`` of them per camera.
            boxes: a :class:`dgbev_warp.data.sample.Boxes` or a ``(centers [M,3], sizes [M,3], yaws [M])`` tuple, ego
                frame (before BEV augmentation).
            rng: ``numpy.random.Generator``.

        The same as ``apply_many([(intrinsics, sensor2ego, img_aug, image_size, boxes)], [draw(N, rng)])[0]``.
        """
        sample = self._sample(intrinsics, sensor2ego, img_aug, image_size, boxes)
        return self._apply_samples([sample], [self.draw(sample[0].shape[0], rng)])[0]

    def draw(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """The perturbations of ``n`` cameras, ``[n, 3]`` (Δyaw, Δpitch, Δroll) in radians, drawn from ``rng`` in the
        documented order (module docstring); zeros, and nothing drawn, when DPA is disabled."""
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        deltas = np.zeros((n, 3))
        if self.cfg.enabled:
            ranges = self.cfg.ranges()
            for i in range(n):
                deltas[i] = [rng.uniform(lo, hi) if hi > lo else lo for lo, hi in ranges]
        return deltas

    def apply_many(self, samples: list[tuple], deltas: list[np.ndarray]) -> list[DPAResult]:
        """:meth:`apply` of several samples with one batched homography fit over all their cameras.

        ``samples``: ``(intrinsics, sensor2ego, img_aug, image_size, boxes)`` per sample (as :meth:`apply`);
        ``deltas``: :meth:`draw`'s ``[N, 3]`` per sample. Drawing first lets a caller keep its generators' order
        (e.g. image augmentation, DPA, BEV augmentation per sample) and still fit every camera at once.
        """
        if len(samples) != len(deltas):
            raise ValueError(f"deltas: expected one [N, 3] array per sample ({len(samples)}), got {len(deltas)}")
        checked = [self._sample(*s) for s in samples]
        deltas = [np.asarray(d, dtype=np.float64) for d in deltas]
        for b, (d, s) in enumerate(zip(deltas, checked)):
            if d.shape != (s[0].shape[0], 3) or not np.all(np.isfinite(d)):
                raise ValueError(f"deltas[{b}] must be a finite [{s[0].shape[0]}, 3] array, got shape {d.shape}")
        return self._apply_samples(checked, deltas)

    def _sample(self, intrinsics, sensor2ego, img_aug, image_size, boxes) -> tuple:
        """One sample's arguments checked → (K [N,3,3], sensor2ego [N,4,4], img_aug [N,3,3], sizes [N,2], points [P,3],
        the tensor whose type the output follows or None)."""
        torch_like = intrinsics if isinstance(intrinsics, torch.Tensor) else None
        k_all = self._arr("intrinsics", intrinsics, (3, 3))
        n = k_all.shape[0]
        s2e_all = self._arr("sensor2ego", sensor2ego, (4, 4), n)
        aug_all = self._arr("img_aug", img_aug, (3, 3), n)
        sizes = self._sizes(image_size, n)
        if hasattr(boxes, "centers") and hasattr(boxes, "sizes") and hasattr(boxes, "yaws"):
            boxes = (boxes.centers, boxes.sizes, boxes.yaws)
        if not (isinstance(boxes, (tuple, list)) and len(boxes) == 3):
            raise TypeError("boxes must be a Boxes object or a (centers [M,3], sizes [M,3], yaws [M]) tuple")
        pts = box_bottom_points(*[b.detach().cpu().numpy() if isinstance(b, torch.Tensor) else b for b in boxes])
        pts = pts.reshape(-1, 3)
        if not np.all(np.isfinite(pts)):
            raise ValueError("boxes must be finite")
        return k_all, s2e_all, aug_all, sizes, pts, torch_like

    def _apply_samples(self, samples: list[tuple], deltas: list[np.ndarray]) -> list[DPAResult]:
        counts = [s[0].shape[0] for s in samples]
        k_all, s2e_all, aug_all = (np.concatenate([s[j] for s in samples]) for j in range(3))  # [C, ...] cameras
        sizes = np.concatenate([s[3] for s in samples])  # [C, 2] (H, W)
        n = k_all.shape[0]
        hom = np.tile(np.eye(3), (n, 1, 1))
        s2e_out = s2e_all.copy()
        applied = np.zeros(n, dtype=bool)
        if not self.cfg.enabled:
            statuses = ["disabled"] * n
        elif self.cfg.mode == "closed_form":
            r = s2e_all[:, :3, :3]
            r_new = rotations_from_euler(eulers_from_rotations(r) + np.concatenate(deltas))  # Φ(φ(R) + Δ)
            hom = rotation_homographies(k_all, r, r_new)
            s2e_out[:, :3, :3] = r_new
            applied[:] = True
            statuses = ["applied"] * n
        else:
            p_max = max(s[4].shape[0] for s in samples)
            pts = np.zeros((n, p_max, 3))  # each camera's sample's box points, padded
            has = np.zeros((n, p_max), dtype=bool)
            first = 0
            for s, c in zip(samples, counts):
                pts[first:first + c, : s[4].shape[0]] = s[4]
                has[first:first + c, : s[4].shape[0]] = True
                first += c
            r = s2e_all[:, :3, :3]
            r_new = rotations_from_euler(eulers_from_rotations(r) + np.concatenate(deltas))  # Φ(φ(R) + Δ)
            uv, ok = _project(k_all, r, s2e_all[:, :3, 3], pts, sizes)  # [C, P, 2], [C, P]
            uv2, ok2 = _project(k_all, r_new, s2e_all[:, :3, 3], pts, sizes)
            fits = fit_homographies(uv, uv2, has & ok & ok2, self.cfg.min_pairs, self.cfg.collinear_tol,
                                    self.cfg.rank_tol, self.cfg.cond_max, self.cfg.max_rms_px)
            statuses = ["applied" if fit.ok else fit.status for fit in fits]
            for i, fit in enumerate(fits):
                if fit.ok:
                    hom[i] = fit.H
                    s2e_out[i, :3, :3] = r_new[i]
                    applied[i] = True
        for status in statuses:
            self.stats.add(status)
        image_aug = aug_all @ hom
        results, first = [], 0
        for s, d, c in zip(samples, deltas, counts):
            part = slice(first, first + c)
            out = (image_aug[part], s2e_out[part], aug_all[part].copy(), hom[part], applied[part])
            torch_like = s[5]
            if torch_like is not None:
                out = tuple(torch.as_tensor(a, dtype=torch.bool if a.dtype == bool else torch_like.dtype,
                                            device=torch_like.device) for a in out)
            results.append(DPAResult(*out, statuses=statuses[part], deltas=d))
            first += c
        return results

    @staticmethod
    def _arr(name: str, a, tail: tuple[int, int], n: int | None = None) -> np.ndarray:
        if isinstance(a, torch.Tensor):
            a = a.detach().cpu().double().numpy()
        elif isinstance(a, np.ndarray):
            a = a.astype(np.float64)
        else:
            raise TypeError(f"{name} must be a numpy array or torch tensor, got {type(a).__name__}")
        want = f"[N, {tail[0]}, {tail[1]}]" if n is None else f"[{n}, {tail[0]}, {tail[1]}]"
        if a.ndim != 3 or a.shape[1:] != tail or (n is not None and a.shape[0] != n):
            raise ValueError(f"{name} must have shape {want}, got {list(a.shape)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be finite")
        return a

    @staticmethod
    def _sizes(image_size, n: int) -> np.ndarray:  # [n, 2] (height, width)
        arr = np.asarray(image_size.detach().cpu() if isinstance(image_size, torch.Tensor) else image_size)
        if arr.shape == (2,):
            arr = np.tile(arr, (n, 1))
        if arr.shape != (n, 2) or not np.issubdtype(arr.dtype, np.number) or np.any(arr <= 0):
            raise ValueError(f"image_size must be a positive (height, width) or [{n}, 2] of them, got {image_size!r}")
        return arr.astype(np.float64)
