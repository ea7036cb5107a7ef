"""BEV grid specification shared by the pooling op, the detector head and evaluation."""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass


@dataclass(frozen=True)
class BEVGrid:
    """Axis-aligned voxel grid in the (augmented) ego frame.

    Convention:
        ego frame x forward, y left, z up (metres). Cell ``(iz, iy, ix)`` covers
        ``[min + i*step, min + (i+1)*step)`` on each axis; a point is inside the grid iff ``min <= p < max`` on
        all three axes. BEV tensors are laid out ``[B, C, Y, X]`` (row = y index, column = x index), with ``Z``
        collapsed by summation when ``nz == 1`` (the default: one slab from z=-5 m to z=3 m).
    """

    xbound: tuple[float, float, float] = (-51.2, 51.2, 0.8)  # (min, max, step)
    ybound: tuple[float, float, float] = (-51.2, 51.2, 0.8)
    zbound: tuple[float, float, float] = (-5.0, 3.0, 8.0)

    def __post_init__(self):
        for name in ("xbound", "ybound", "zbound"):
            lo, hi, step = _bound(name, getattr(self, name))
            if not all(math.isfinite(v) for v in (lo, hi, step)):
                raise ValueError(f"BEVGrid.{name} must be (min, max, step) of finite numbers, got {(lo, hi, step)}")
            if not (hi > lo and step > 0):
                raise ValueError(f"BEVGrid.{name} must be (min, max, step) with max > min and step > 0, got {(lo, hi, step)}")
            if not math.isfinite((hi - lo) / step):
                raise ValueError(f"BEVGrid.{name} must have a finite cell count (max - min) / step, got {(lo, hi, step)}")

    @staticmethod
    def _count(bound) -> int:
        lo, hi, step = bound
        return int(round((hi - lo) / step)) if math.isclose((hi - lo) / step, round((hi - lo) / step), rel_tol=1e-6) else int(math.ceil((hi - lo) / step))

    @property
    def nx(self) -> int:
        return self._count(self.xbound)

    @property
    def ny(self) -> int:
        return self._count(self.ybound)

    @property
    def nz(self) -> int:
        return self._count(self.zbound)

    @property
    def shape_zyx(self) -> tuple[int, int, int]:
        return (self.nz, self.ny, self.nx)


def _bound(name: str, bound) -> tuple:
    """``BEVGrid.<name>`` as its three entries: ``ValueError`` unless it is a 3-sequence, ``TypeError`` unless its
    entries are real numbers (bools and strings refused)."""
    want = f"BEVGrid.{name} must be (min, max, step) of three real numbers"
    if isinstance(bound, (str, bytes)):
        raise TypeError(f"{want}, got {bound!r}")
    try:
        values = tuple(bound)
    except TypeError:
        raise TypeError(f"{want}, got {type(bound).__name__} {bound!r}") from None
    if len(values) != 3:
        raise ValueError(f"{want}, got {len(values)} entries: {bound!r}")
    if any(isinstance(v, bool) or not isinstance(v, numbers.Real) for v in values):
        raise TypeError(f"{want}, got {bound!r}")
    return values
