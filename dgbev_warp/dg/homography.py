"""Homography fitting (normalised DLT) and the camera Euler-angle convention used by DPA.

Convention:
    * Camera frame OpenCV (x right, y down, z forward); ``sensor2ego`` rotation ``R_c2e`` maps camera → ego
      (ego: x forward, y left, z up). The paper's ``R`` (Algorithm 1, "rotation from ego car to camera") is ``R_c2eᵀ``.
    * Euler angles of a camera are those of its *body* frame FLU = (optical axis z, left = −x, up = −y) in the ego
      frame, intrinsic Z-Y′-X″ (yaw, then pitch, then roll)::

          R_c2e = Rz(yaw) · Ry(pitch) · Rx(roll) · R_CAM2BODY,   R_CAM2BODY = [[0,0,1],[-1,0,0],[0,-1,0]]

      i.e. yaw turns the camera about its (levelled) up axis (positive = to the left, seen from above), pitch about
      its left/right axis (positive = optical axis tilts *down*), roll about its optical axis (positive = the camera's
      right side goes down, so the image content turns counter-clockwise on screen). A level forward-looking camera is
      (0, 0, 0); nuScenes' CAM_BACK has yaw ±π. Valid for |pitch| < π/2 (every road camera).
    * Homographies map source pixels to destination pixels, ``p_dst ~ H p_src`` (docs/conventions.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "R_CAM2BODY",
    "rotation_from_euler",
    "rotations_from_euler",
    "euler_from_rotation",
    "eulers_from_rotations",
    "apply_homography",
    "HomographyFit",
    "fit_homography",
    "fit_homographies",
    "rotation_homographies",
]

R_CAM2BODY = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera (RDF) → body (FLU)


def rotation_from_euler(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Camera → ego rotation ``[3, 3]`` (float64) of a camera with the given Euler angles (radians; see module)."""
    return rotations_from_euler(np.array([[yaw, pitch, roll]], dtype=np.float64))[0]


def rotations_from_euler(angles: np.ndarray) -> np.ndarray:
    """:func:`rotation_from_euler` of ``[C, 3]`` (yaw, pitch, roll) rows → ``[C, 3, 3]``."""
    a = np.asarray(angles, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)  # [C, 3]
    cy, cp, cr = c.T
    sy, sp, sr = s.T
    b = np.empty((a.shape[0], 3, 3))  # body → ego = Rz(yaw) Ry(pitch) Rx(roll)
    b[:, 0, 0], b[:, 0, 1], b[:, 0, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    b[:, 1, 0], b[:, 1, 1], b[:, 1, 2] = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
    b[:, 2, 0], b[:, 2, 1], b[:, 2, 2] = -sp, cp * sr, cp * cr
    return b @ R_CAM2BODY


def euler_from_rotation(r_c2e: np.ndarray) -> tuple[float, float, float]:
    """``(yaw, pitch, roll)`` of a camera → ego rotation ``[3, 3]``; inverse of :func:`rotation_from_euler`."""
    r = np.asarray(r_c2e, dtype=np.float64)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise ValueError(f"r_c2e must be a finite [3, 3] rotation, got shape {r.shape}")
    return tuple(float(v) for v in eulers_from_rotations(r[None])[0])


def eulers_from_rotations(r_c2e: np.ndarray) -> np.ndarray:
    """:func:`euler_from_rotation` of ``[C, 3, 3]`` rotations → ``[C, 3]`` (yaw, pitch, roll) rows."""
    r = np.asarray(r_c2e, dtype=np.float64)
    if r.ndim != 3 or r.shape[1:] != (3, 3) or not np.all(np.isfinite(r)):
        raise ValueError(f"r_c2e must be finite [C, 3, 3] rotations, got shape {r.shape}")
    orth = np.abs(r.transpose(0, 2, 1) @ r - np.eye(3)).max(axis=(1, 2)) if r.shape[0] else np.zeros(0)
    if np.any(np.abs(np.linalg.det(r) - 1.0) > 1e-6) or np.any(orth > 1e-6):
        raise ValueError("r_c2e must be a rotation matrix (orthonormal, det +1)")
    b = r @ R_CAM2BODY.T  # body → ego = Rz Ry Rx
    pitch = np.arcsin(np.clip(-b[:, 2, 0], -1.0, 1.0))
    yaw = np.arctan2(b[:, 1, 0], b[:, 0, 0])
    roll = np.arctan2(b[:, 2, 1], b[:, 2, 2])
    return np.stack([yaw, pitch, roll], axis=1)


def apply_homography(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Map ``[..., M, 2]`` pixels through ``H`` ``[..., 3, 3]`` → ``[..., M, 2]`` (no check of the sign of w)."""
    pts = np.asarray(pts, dtype=np.float64)
    q = pts @ np.swapaxes(h[..., :, :2], -1, -2) + h[..., None, :, 2]
    return q[..., :2] / q[..., 2:3]


def rotation_homographies(k: np.ndarray, r_c2e: np.ndarray, r_c2e_new: np.ndarray) -> np.ndarray:
    """The exact homographies of cameras turned about their optical centres: ``[C, 3, 3]``
    ``H = K R'_{e2c} R_{e2c}⁻¹ K⁻¹ = K R'_{c2e}ᵀ R_{c2e} K⁻¹`` (pixels of the camera ``(K, r_c2e)`` → pixels of
    ``(K, r_c2e_new)``, same centre), scaled to ``det(H) = 1`` like :func:`fit_homography`'s result.

    Args: ``k`` ``[C, 3, 3]`` intrinsics (invertible), ``r_c2e`` / ``r_c2e_new`` ``[C, 3, 3]`` camera → ego rotations.
    """
    k = np.asarray(k, dtype=np.float64)
    r, r_new = np.asarray(r_c2e, dtype=np.float64), np.asarray(r_c2e_new, dtype=np.float64)
    for name, a in (("k", k), ("r_c2e", r), ("r_c2e_new", r_new)):
        if a.ndim != 3 or a.shape[1:] != (3, 3) or a.shape[0] != k.shape[0] or not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be a finite [C, 3, 3] array (C = {k.shape[0] if k.ndim == 3 else '?'}), "
                             f"got shape {a.shape}")
    det_k = np.linalg.det(k) if k.shape[0] else np.zeros(0)
    if np.any(~(np.abs(det_k) > 1e-12 * np.abs(k).max(axis=(1, 2)) ** 3)):
        raise ValueError("k must be invertible intrinsics")
    h = k @ r_new.transpose(0, 2, 1) @ r @ np.linalg.inv(k)
    return h / np.cbrt(np.linalg.det(h))[:, None, None]


@dataclass
class HomographyFit:
    """Result of :func:`fit_homography`. ``H`` is ``None`` unless ``status == "ok"``."""

    status: str  # "ok" | "too_few" | "collinear" | "rank_deficient" | "ill_conditioned" | "residual"
    H: np.ndarray | None = None  # [3, 3] float64, det(H) = 1
    rms_px: float = float("nan")  # reprojection RMS of the fit (destination pixels)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def _masked_mean(x: np.ndarray, w: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Mean over axis 1 of ``x`` ``[C, M, k]`` with weights ``w`` ``[C, M]`` (0/1) and counts ``m`` ``[C]``."""
    return (x * w[..., None]).sum(axis=1) / m[:, None]


def _flatness(pts: np.ndarray, w: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``[C]`` sqrt(λ_min / λ_max) of each 2-D scatter: 0 for collinear points, 1 for an isotropic cloud."""
    d = (pts - _masked_mean(pts, w, m)[:, None]) * w[..., None]  # [C, M, 2], zero where not valid
    cov = d.transpose(0, 2, 1) @ d / np.maximum(m - 1, 1)[:, None, None]
    ev = np.linalg.eigvalsh(cov)  # [C, 2] ascending
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ev[:, 1] > 0, np.sqrt(np.maximum(ev[:, 0], 0.0) / ev[:, 1]), 0.0)


def _masked_median(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``[R]`` median of each row of ``x`` ``[R, M]`` over its ``valid`` entries (at least one per row)."""
    xs = np.sort(np.where(valid, x, np.inf), axis=1)
    m = valid.sum(axis=1)
    lo = np.take_along_axis(xs, ((m - 1) // 2)[:, None], axis=1)[:, 0]
    hi = np.take_along_axis(xs, (m // 2)[:, None], axis=1)[:, 0]
    return (lo + hi) / 2


def _normaliser(pts: np.ndarray, w: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hartley: translate the centroid to 0, scale the mean distance to sqrt(2). Returns the centroids ``[C, 2]``,
    the scales ``[C]`` and ``[C]`` bool, False where all points coincide (no normalisation exists)."""
    c = _masked_mean(pts, w, m)
    d = (np.sqrt(((pts - c[:, None]) ** 2).sum(axis=2)) * w).sum(axis=1) / m
    ok = np.isfinite(d) & (d > 1e-12 * np.maximum(1.0, np.abs(c).max(axis=1)))
    with np.errstate(divide="ignore"):
        return c, np.where(ok, math.sqrt(2.0) / np.where(ok, d, 1.0), 0.0), ok


def fit_homography(src: np.ndarray, dst: np.ndarray, min_pairs: int = 4, collinear_tol: float = 1e-3,
                   rank_tol: float = 1e-6, cond_max: float = 1e8, max_rms_px: float = 1.0) -> HomographyFit:
    """Least-squares homography ``dst ~ H src`` by the normalised DLT (Hartley & Zisserman, Alg. 4.2).

    Args:
        src, dst: ``[M, 2]`` corresponding pixels.
        min_pairs: fewest pairs accepted (≥ 4: a homography has 8 degrees of freedom).
        collinear_tol: reject when either point set's scatter has ``sqrt(λ_min/λ_max) < collinear_tol``.
        rank_tol: reject when the DLT system's second-smallest singular value is below ``rank_tol ×`` the largest
            (the null space is not one-dimensional: e.g. 4 points of which 3 are collinear).
        cond_max: reject a fit whose 2-norm condition number exceeds this, that maps a source point through the line
            at infinity (w ≤ 0), or that reverses orientation (det ≤ 0).
        max_rms_px: reject a fit whose reprojection RMS exceeds this many destination pixels.

    Returns a :class:`HomographyFit`; never raises for degenerate *data* (only for malformed arguments).
    :func:`fit_homographies` fits many point sets at once with the same result for each.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1:] != (2,) or dst.shape != src.shape:
        raise ValueError(f"src and dst must both be [M, 2], got {src.shape} and {dst.shape}")
    return fit_homographies(src[None], dst[None], None, min_pairs, collinear_tol, rank_tol, cond_max, max_rms_px)[0]


def fit_homographies(src: np.ndarray, dst: np.ndarray, valid: np.ndarray | None = None, min_pairs: int = 4,
                     collinear_tol: float = 1e-3, rank_tol: float = 1e-6, cond_max: float = 1e8,
                     max_rms_px: float = 1.0) -> list[HomographyFit]:
    """:func:`fit_homography` of ``C`` point sets at once (one batched SVD): ``src``, ``dst`` ``[C, M, 2]``, ``valid``
    ``[C, M]`` bool (the pairs that belong to each set; None = all). Values at invalid pairs are ignored (they may be
    non-finite: points behind a camera). Returns ``C`` :class:`HomographyFit` s, in the order of the sets."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 3 or src.shape[2:] != (2,) or dst.shape != src.shape:
        raise ValueError(f"src and dst must both be [C, M, 2], got {src.shape} and {dst.shape}")
    n_sets, n_pts = src.shape[:2]
    valid = np.ones((n_sets, n_pts), dtype=bool) if valid is None else np.asarray(valid)
    if valid.shape != (n_sets, n_pts) or valid.dtype != bool:
        raise ValueError(f"valid must be a bool array of shape [{n_sets}, {n_pts}], got {valid.dtype} {valid.shape}")
    src, dst = np.where(valid[..., None], src, 0.0), np.where(valid[..., None], dst, 0.0)
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise ValueError("src and dst must be finite")
    if isinstance(min_pairs, bool) or not isinstance(min_pairs, int) or min_pairs < 4:
        raise ValueError(f"min_pairs must be an int >= 4, got {min_pairs!r}")
    fits: list[HomographyFit | None] = [None] * n_sets
    m_all = valid.sum(axis=1)

    def reject(rows: np.ndarray, bad: np.ndarray, status: str, rms=None) -> np.ndarray:
        for k in np.flatnonzero(bad):
            fits[rows[k]] = HomographyFit(status) if rms is None else HomographyFit(status, None, float(rms[k]))
        return ~bad

    rows = np.arange(n_sets)
    keep = reject(rows, m_all < min_pairs, "too_few")
    rows = rows[keep]
    if not rows.size:
        return fits
    s, d, w = src[rows], dst[rows], valid[rows].astype(np.float64)  # [R, M, 2], [R, M, 2], [R, M]
    m = m_all[rows].astype(np.float64)
    keep = reject(rows, (_flatness(s, w, m) < collinear_tol) | (_flatness(d, w, m) < collinear_tol), "collinear")
    rows, s, d, w, m = rows[keep], s[keep], d[keep], w[keep], m[keep]
    if not rows.size:
        return fits
    cs, ss, oks = _normaliser(s, w, m)
    cd, sd, okd = _normaliser(d, w, m)
    keep = reject(rows, ~(oks & okd), "collinear")
    rows, s, d, w, cs, ss, cd, sd = (a_[keep] for a_ in (rows, s, d, w, cs, ss, cd, sd))
    if not rows.size:
        return fits
    xs = (s - cs[:, None]) * ss[:, None, None]  # [R, M, 2] normalised
    xd = (d - cd[:, None]) * sd[:, None, None]
    ps = np.concatenate([xs, np.ones_like(xs[..., :1])], axis=2) * w[..., None]  # [R, M, 3], zero rows if invalid
    zero = np.zeros_like(ps)
    # rows of A h = 0 for h = vec(H) (row-major): x' = (h0·p)/(h2·p), y' = (h1·p)/(h2·p); zero rows change nothing
    a = np.concatenate([
        np.concatenate([ps, zero, -xd[..., :1] * ps], axis=2),
        np.concatenate([zero, ps, -xd[..., 1:] * ps], axis=2),
    ], axis=1)  # [R, 2M, 9]
    if a.shape[1] < 9:  # at least 9 rows, so that the last right singular vector spans the null space
        a = np.concatenate([a, np.zeros((a.shape[0], 9 - a.shape[1], 9))], axis=1)
    _, sv, vt = np.linalg.svd(a, full_matrices=False)  # sv [R, 9], vt [R, 9, 9]
    keep = reject(rows, sv[:, 7] < rank_tol * sv[:, 0], "rank_deficient")
    rows, s, d, w, cs, ss, cd, sd, vt = (a_[keep] for a_ in (rows, s, d, w, cs, ss, cd, sd, vt))
    if not rows.size:
        return fits
    hn = vt[:, -1].reshape(-1, 3, 3)
    ts = np.zeros((rows.size, 3, 3))
    ts[:, 0, 0] = ts[:, 1, 1] = ss
    ts[:, :2, 2] = -ss[:, None] * cs
    ts[:, 2, 2] = 1.0
    td_inv = np.zeros((rows.size, 3, 3))
    td_inv[:, 0, 0] = td_inv[:, 1, 1] = 1.0 / sd
    td_inv[:, :2, 2] = cd
    td_inv[:, 2, 2] = 1.0
    h = td_inv @ hn @ ts
    wz = (s @ h[:, 2, :2, None])[..., 0] + h[:, 2, 2:]  # [R, M] projective depth of each source point
    flip = _masked_median(wz, w > 0) < 0
    h = np.where(flip[:, None, None], -h, h)
    wz = np.where(flip[:, None], -wz, wz)
    det = np.linalg.det(h)
    keep = reject(rows, ~(np.all((wz > 0) | (w == 0), axis=1) & (det > 0)), "ill_conditioned")
    rows, s, d, w, h, det = rows[keep], s[keep], d[keep], w[keep], h[keep], det[keep]
    if not rows.size:
        return fits
    h = h / np.cbrt(det)[:, None, None]
    keep = reject(rows, np.linalg.cond(h) > cond_max, "ill_conditioned")
    rows, s, d, w, h = rows[keep], s[keep], d[keep], w[keep], h[keep]
    with np.errstate(divide="ignore", invalid="ignore"):  # (w > 0 at every valid point; others are masked)
        err = ((apply_homography(h, s) - d) ** 2).sum(axis=2)  # [R, M]
    rms = np.sqrt(np.where(w > 0, err, 0.0).sum(axis=1) / w.sum(axis=1))
    keep = reject(rows, ~(rms <= max_rms_px), "residual", rms)
    for r, hk, e in zip(rows[keep], h[keep], rms[keep]):
        fits[r] = HomographyFit("ok", hk, float(e))
    return fits
