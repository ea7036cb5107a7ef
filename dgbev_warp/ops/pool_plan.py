"""Pooling plan: which depth/feature element goes to which BEV cell, sorted by cell, built once on the device.

Convention:
    ``geometry`` ``[B, N, D, fH, fW, 3]`` holds, for every (camera, depth bin, feature pixel), the point's ``(x, y, z)``
    in the *augmented ego frame* (x forward, y left, z up, metres) — the frame the :class:`~dgbev_warp.grid.BEVGrid`
    lives in. Cell indices follow ``docs/conventions.md``: ``ix = floor((x - xmin) / dx)``, a point is kept iff
    ``min <= p < max`` on all three axes (and finite). Flat cell rank ``((b*nz + iz)*ny + iy)*nx + ix``; depth rank is
    the flat index into ``depth [B, N, D, fH, fW]``; feature rank is the row of ``feat [B, N, fH, fW, C]`` viewed
    ``[-1, C]``.

Cameras that do not move between calls can reuse one plan and skip the sort. The feature-sorted arrays needed by
the backward of ``feat`` are built lazily on first use and cached in the plan.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from dgbev_warp.grid import BEVGrid

_INT32_MAX = 2**31 - 1


def intervals_of(sorted_keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Runs of equal consecutive values of a sorted 1-D tensor: ``(starts, lengths)`` as int32 ``[M]``."""
    if sorted_keys.numel() == 0:
        empty = torch.zeros(0, dtype=torch.int32, device=sorted_keys.device)
        return empty, empty.clone()
    _, counts = torch.unique_consecutive(sorted_keys, return_counts=True)  # [M]
    starts = torch.cumsum(counts, 0) - counts
    return starts.to(torch.int32).contiguous(), counts.to(torch.int32).contiguous()


def feat_sorted_arrays(
    ranks_depth: torch.Tensor, ranks_feat: torch.Tensor, ranks_bev: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Re-sort the point lists by feature rank (stable) for the backward of ``feat``.

    Returns int32 ``(ranks [3, P], intervals [2, M])``: rows ``ranks_depth, ranks_feat, ranks_bev`` in feature order,
    and rows ``starts, lengths`` of the runs of points that read one feature pixel.
    """
    order = torch.argsort(ranks_feat, stable=True)  # [P]
    ranks = gather_rows((ranks_depth, ranks_feat, ranks_bev), order)  # [3, P]
    return ranks, torch.stack(intervals_of(ranks[1]))


def gather_rows(rows: tuple[torch.Tensor, ...], order: torch.Tensor) -> torch.Tensor:
    """``torch.stack([r[order] for r in rows])`` as int32, written in place: ``[len(rows), len(order)]``."""
    out = torch.empty((len(rows), order.shape[0]), dtype=torch.int32, device=order.device)
    for i, r in enumerate(rows):
        torch.index_select(r.to(torch.int32), 0, order, out=out[i])
    return out


MAX_CHUNK = 64  # points per thread chain in the interval sums (see ``interval_schedule``)


def interval_schedule(starts: torch.Tensor, lengths: torch.Tensor, keys: torch.Tensor,
                      max_chunk: int = MAX_CHUNK) -> list[torch.Tensor]:
    """How the kernels sum a set of intervals: ``[direct [3, Md], chunks [3, Mc], long [3, Ml]]`` (int32).

    ``keys [P]`` is the sorted key the intervals group (``ranks_bev`` for cells, ``ranks_feat`` for feature pixels):
    an interval's output row is its key, ``out_row = keys[start]``. ``direct`` rows ``(start, length, out_row)``: intervals of at most ``max_chunk`` points, summed in one pass.
    Longer intervals are split into chunks of at most ``max_chunk`` points, ``chunks`` rows ``(start, length, j)``
    (``j`` numbers the chunks, the row of the partial sums), and ``long`` rows ``(out_row, first_chunk, n_chunks)``
    add each long interval's chunks in order. ``max_chunk = 0`` sums every interval in one pass.
    """
    dev = starts.device
    out_rows = keys[starts.long()]  # [M]
    empty = torch.zeros(3, 0, dtype=torch.int32, device=dev)
    if max_chunk <= 0 or starts.numel() == 0:
        return [torch.stack((starts, lengths, out_rows)).to(torch.int32), empty, empty.clone()]
    is_long = lengths > max_chunk  # [M]
    short = ~is_long
    direct = torch.stack((starts[short], lengths[short], out_rows[short])).to(torch.int32)
    ls, ll = starts[is_long].long(), lengths[is_long].long()  # [Ml]
    n = (ll + max_chunk - 1) // max_chunk  # [Ml] chunks per long interval
    first = torch.cumsum(n, 0) - n
    owner = torch.repeat_interleave(torch.arange(n.shape[0], device=dev), n)  # [Mc]
    off = (torch.arange(owner.shape[0], device=dev) - first[owner]) * max_chunk
    chunks = torch.stack((ls[owner] + off, torch.clamp(ll[owner] - off, max=max_chunk),
                          torch.arange(owner.shape[0], device=dev))).to(torch.int32)
    long = torch.stack((out_rows[is_long].long(), first, n)).to(torch.int32)
    return [direct.contiguous(), chunks.contiguous(), long.contiguous()]


@dataclass(frozen=True)
class PoolPlan:
    """Device-resident pooling plan built by :func:`build_pool_plan`.

    Convention: see the module docstring. All index tensors are int32 and live on the plan's device.
    """

    ranks: torch.Tensor  # [3, P] int32: rows ranks_depth, ranks_feat, ranks_bev; points sorted by BEV cell, within a
    #                      cell by (camera, pixel, depth bin)
    intervals: torch.Tensor  # [2, M] int32: rows interval_starts, interval_lengths (>= 1), one per non-empty cell
    input_shape: tuple[int, int, int, int, int]  # (B, N, D, fH, fW) of the depth it was built for
    bev_shape: tuple[int, int, int, int]  # (B, nz, ny, nx)
    max_chunk: int = MAX_CHUNK  # longest chain of points one thread sums (see interval_schedule)
    _cache: dict = field(default_factory=dict, compare=False, repr=False)

    # the rows as 1-D views (BEVDet's names); packed so that the custom op takes few arguments (torch's autograd
    # wrapper of a custom op costs time quadratic in its argument count)
    @property
    def ranks_depth(self) -> torch.Tensor:  # [P]
        return self.ranks[0]

    @property
    def ranks_feat(self) -> torch.Tensor:  # [P]
        return self.ranks[1]

    @property
    def ranks_bev(self) -> torch.Tensor:  # [P]
        return self.ranks[2]

    @property
    def interval_starts(self) -> torch.Tensor:  # [M]
        return self.intervals[0]

    @property
    def interval_lengths(self) -> torch.Tensor:  # [M]
        return self.intervals[1]

    @property
    def device(self) -> torch.device:
        return self.ranks_bev.device

    @property
    def num_points(self) -> int:
        return int(self.ranks_bev.shape[0])

    @property
    def num_intervals(self) -> int:
        return int(self.interval_starts.shape[0])

    def output_shape(self, channels: int) -> tuple[int, int, int, int]:
        """Shape of :func:`~dgbev_warp.ops.bev_pool.bev_pool`'s output: ``(B, nz*C, ny, nx)``."""
        b, nz, ny, nx = self.bev_shape
        return (b, nz * channels, ny, nx)

    def schedule(self) -> list[torch.Tensor]:
        """:func:`interval_schedule` of the cell intervals (output rows: the cells), built on first call, cached."""
        if "schedule" not in self._cache:
            self._cache["schedule"] = interval_schedule(self.interval_starts, self.interval_lengths, self.ranks_bev,
                                                        self.max_chunk)
        return self._cache["schedule"]

    def feat_schedule(self) -> list[torch.Tensor]:
        """:func:`interval_schedule` of the feature-pixel intervals of :meth:`feat_sorted` (output rows: pixels)."""
        if "feat_schedule" not in self._cache:
            ranks, intervals = self.feat_sorted()
            self._cache["feat_schedule"] = interval_schedule(intervals[0], intervals[1], ranks[1], self.max_chunk)
        return self._cache["feat_schedule"]

    def feat_sorted(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Feature-sorted ``(ranks [3, P], intervals [2, M'])`` for the backward of ``feat`` (see
        :func:`feat_sorted_arrays`; built on first call, then cached)."""
        if "feat_sorted" not in self._cache:
            self._cache["feat_sorted"] = feat_sorted_arrays(self.ranks_depth, self.ranks_feat, self.ranks_bev)
        return self._cache["feat_sorted"]


def build_pool_plan(geometry: torch.Tensor, grid: BEVGrid, max_chunk: int = MAX_CHUNK) -> PoolPlan:
    """Build the pooling plan of ``geometry`` ``[B, N, D, fH, fW, 3]`` (augmented-ego-frame points) on ``grid``.

    ``max_chunk``: cells with more points are summed in chunks of this many points and then added (0: never split;
    see :func:`interval_schedule`).

    Convention: see the module docstring. Everything runs as torch ops on ``geometry``'s device (one stable sort).
    """
    if not isinstance(geometry, torch.Tensor):
        raise TypeError(f"geometry must be a torch.Tensor [B, N, D, fH, fW, 3], got {type(geometry).__name__}")
    if not isinstance(grid, BEVGrid):
        raise TypeError(f"grid must be a dgbev_warp.grid.BEVGrid, got {type(grid).__name__}")
    if geometry.ndim != 6 or geometry.shape[-1] != 3:
        raise ValueError(f"geometry must have shape [B, N, D, fH, fW, 3], got {tuple(geometry.shape)}")
    if not geometry.is_floating_point():
        raise TypeError(f"geometry must be a floating-point tensor, got {geometry.dtype}")
    if geometry.device.type not in ("cpu", "cuda"):
        raise ValueError(f"geometry must be on a cpu or cuda device, got {geometry.device}")
    if not isinstance(max_chunk, int) or isinstance(max_chunk, bool) or max_chunk < 0:
        raise ValueError(f"max_chunk must be an int >= 0 (0: never split a cell's points), got {max_chunk!r}")
    B, N, D, fH, fW, _ = (int(s) for s in geometry.shape)
    nz, ny, nx = grid.shape_zyx
    n_points = B * N * D * fH * fW
    if n_points > _INT32_MAX or B * nz * ny * nx > _INT32_MAX:
        raise ValueError(
            f"geometry {tuple(geometry.shape)} / grid {grid.shape_zyx} too large: point and cell counts must fit int32"
        )
    dev = geometry.device
    cdt = torch.float64 if geometry.dtype == torch.float64 else torch.float32
    # enumerate points ray by ray: (b, n, h, w, d), so that after the stable sort by cell the depth bins of one ray
    # that share a cell are consecutive (the kernels then read that pixel's feature row once per run)
    HW = fH * fW
    pts = geometry.detach().reshape(B * N, D, HW, 3).transpose(1, 2).reshape(-1, 3).to(cdt)  # [P0, 3] (b, n, hw, d)
    lo = torch.tensor([grid.xbound[0], grid.ybound[0], grid.zbound[0]], dtype=cdt, device=dev)
    hi = torch.tensor([grid.xbound[1], grid.ybound[1], grid.zbound[1]], dtype=cdt, device=dev)
    step = torch.tensor([grid.xbound[2], grid.ybound[2], grid.zbound[2]], dtype=cdt, device=dev)
    inside = ((pts >= lo) & (pts < hi)).all(dim=1)  # [P0]; NaN compares False
    kept = torch.nonzero(inside).squeeze(1)  # [P] int64, ascending = ray order
    cell = torch.floor((pts[kept] - lo) / step).long()  # [P, 3] (x, y, z)
    upper = torch.tensor([nx - 1, ny - 1, nz - 1], device=dev)
    cell = torch.minimum(cell.clamp_min(0), upper)  # guard against rounding at max
    ray = kept // D  # (b*N + n) * HW + hw: the feature row
    bn = ray // HW
    b = bn // N
    ranks_feat = ray.to(torch.int32)
    ranks_depth = (bn * D + kept % D) * HW + ray % HW  # flat index into depth [B, N, D, fH, fW]
    # int32 keys (the counts were checked above): a radix sort over 32 instead of 64 key bits
    ranks_bev = (((b * nz + cell[:, 2]) * ny + cell[:, 1]) * nx + cell[:, 0]).to(torch.int32)
    order = torch.argsort(ranks_bev, stable=True)
    ranks = gather_rows((ranks_depth, ranks_feat, ranks_bev), order)  # [3, P]
    return PoolPlan(
        ranks=ranks,
        intervals=torch.stack(intervals_of(ranks[2])),
        input_shape=(B, N, D, fH, fW),
        bev_shape=(B, nz, ny, nx),
        max_chunk=max_chunk,
    )
