"""A host-side digest of a batch's cameras, for a forward without device reads.

The detector's view transform reads the device twice when it plans the pooling of new cameras: once to compare them
with the cached plan's, once to check their values (finite, invertible) before lifting the frustum. Both reads wait
for all GPU work queued before them. The batch builder holds the same cameras on the host (numpy), so it can do both
there: :func:`camera_digest` checks the values and returns a digest of the exact float32 values the device receives.
The view transform then compares digests (equal digests, equal cameras) and skips the device check.

Convention:
    ``K`` and ``img_aug`` ``[B, N, 3, 3]``, ``sensor2ego`` ``[B, N, 4, 4]``, ``bev_aug`` ``[B, 4, 4]``,
    ``depth_scale`` ``[B, N]`` or None, as :class:`~dgbev_warp.pipeline.batch.ModelBatch` holds them after the
    float32 upload.
"""
from __future__ import annotations

import hashlib

import numpy as np

# Every entry of the cameras and of the inverses of K and img_aug at most this large in magnitude: the frustum lift
# (two inverses times a pixel of at most 1e4, a depth of at most 1e3 m times depth_scale, times the rotation) then
# stays below about 1e33, so it cannot overflow float32 (about 3.4e38), which the device's check of the lifted
# geometry guards against.
MAX_MAGNITUDE = 1e6


def camera_digest(K, sensor2ego, img_aug, bev_aug, depth_scale=None) -> bytes | None:
    """A digest of the cameras' float32 values, or None where the host cannot vouch for them: any entry not finite,
    ``K`` or ``img_aug`` singular in float32 (an inverse that is not finite), any entry or inverse entry larger than
    :data:`MAX_MAGNITUDE`, an ``img_aug`` that is not affine (last row other than ``[0, 0, 1]``: a homography that
    may send a feature cell to infinity, which only the lift can tell), or a ``depth_scale`` that is not positive.
    With None the view transform checks and compares on the device, as for cameras from any other caller (so its
    errors still name the bad argument)."""
    arrays = [np.ascontiguousarray(np.asarray(a, dtype=np.float32)) for a in (K, sensor2ego, img_aug, bev_aug)]
    exact = list(arrays)  # what is hashed: the uploaded values (the cameras go up as float32, depth_scale as given)
    if depth_scale is not None:
        given = np.ascontiguousarray(np.asarray(depth_scale))
        ds = given.astype(np.float32)
        if not (np.isfinite(ds).all() and (ds > 0).all()):
            return None
        arrays.append(ds)
        exact.append(given)
    if not all(np.isfinite(a).all() and (np.abs(a) <= MAX_MAGNITUDE).all() for a in arrays):
        return None
    if not (arrays[2][..., 2, :] == np.float32([0, 0, 1])).all():
        return None
    for m in (arrays[0], arrays[2]):
        with np.errstate(all="ignore"):
            try:
                inv = np.linalg.inv(m)
            except np.linalg.LinAlgError:
                return None
        if not (np.isfinite(inv).all() and (np.abs(inv) <= MAX_MAGNITUDE).all()):
            return None
    h = hashlib.blake2b(digest_size=16)
    for a in exact:
        h.update(f"{a.shape}{a.dtype}".encode())
        h.update(a.tobytes())
    h.update(b"with depth_scale" if depth_scale is not None else b"no depth_scale")
    return h.digest()
