"""The index arrays of a pooling plan as torch ops on the plan's device: runs, interval schedules, the kernels'
locality orders, and compaction with known counts (what :mod:`~dgbev_warp.ops.pool_plan` builds a
:class:`~dgbev_warp.ops.pool_plan.PoolPlan`'s derived arrays from).

Convention: as :mod:`~dgbev_warp.ops.pool_plan` (points sorted by cell, ``ranks [3, P]`` rows ranks_depth,
ranks_feat, ranks_bev; runs ``[4, R]`` rows start, length, cell, pixel; all index arrays int32).

Host reads: :func:`intervals_of`, :func:`runs_of` and :func:`interval_schedule` read their output sizes back unless
given them (a device sync each on CUDA); :func:`derive_runs` reads everything its schedules need at once where
:func:`counts_first` holds; the rest read nothing.
"""
from __future__ import annotations

import math

import torch


def intervals_of(sorted_keys: torch.Tensor, m: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Runs of equal consecutive values of a sorted 1-D tensor: ``(starts, lengths)`` as int32 ``[M]``. ``m``: the
    number of runs when the caller knows it (then no host read); otherwise ``unique_consecutive`` finds it."""
    n = sorted_keys.shape[0]
    if n == 0 or m == 0:
        empty = torch.zeros(0, dtype=torch.int32, device=sorted_keys.device)
        return empty, empty.clone()
    if m is None:
        _, counts = torch.unique_consecutive(sorted_keys, return_counts=True)  # [M]
        starts = torch.cumsum(counts, 0) - counts
        return starts.to(torch.int32).contiguous(), counts.to(torch.int32).contiguous()
    new = torch.ones(n, dtype=torch.bool, device=sorted_keys.device)  # [n]: entry starts an interval
    new[1:] = sorted_keys[1:] != sorted_keys[:-1]
    starts = where_true(new, m)  # [m]
    return starts.to(torch.int32), _lengths(starts, n).to(torch.int32)


def _lengths(starts: torch.Tensor, n: int) -> torch.Tensor:
    """The lengths of the intervals that start at ascending ``starts`` and end at the next start (the last at ``n``),
    on the device (no host-to-device copy)."""
    lengths = torch.empty_like(starts)
    lengths[:-1] = starts[1:] - starts[:-1]
    lengths[-1:] = n - starts[-1:]
    return lengths


COUNTS_FIRST = False
"""Whether the builders count what they will gather first and read all the counts at once (a build one host read,
its preparation one more, on any device) instead of reading each array's size where it is made (``nonzero`` /
``unique_consecutive``: about six reads). Counting first saves device syncs but takes more torch launches: 100
against 61 for the bench rig's build and 176 + 79 against 124 + 58 for its preparation (counted on the CPU,
2026-12-25). On an H100 (2026-12-25, ``docs/benchmarks.md``) a build and its preparation at B = 1 took 1.7 ms
with reads per array and plan order (tree a52ae76) and 2.9 ms counting first in locality order (6662d43). Off by
default; ``python -m dgbev_warp.bench --only pool`` times both (``pool_plan`` rows ``torch-sort`` and
``torch-sort-counts-first``) so that the choice is measured."""

LOCALITY_ORDER = False
"""Whether a plan's kernels take the cells, pixels and the depth gradient's runs in :func:`cell_locality_order`,
:func:`pixel_locality_order` and :func:`runs_in_cell_order` (else in plan order; the results are the same bits
either way). Measured kernel by kernel on an H200 (2026-12-25, ``pool_sweep --orders``) within ±5 % of plan order,
faster in some kernels and slower in others, while building the orders adds about 40 torch launches to a
preparation: off by default."""


def counts_first(device: torch.device) -> bool:
    """Whether the plan's builders on ``device`` count what they will gather first and read all the counts at once
    (:data:`COUNTS_FIRST`), instead of ``nonzero`` / ``unique_consecutive`` per array."""
    return COUNTS_FIRST


def where_true(flags: torch.Tensor, n: int) -> torch.Tensor:
    """``torch.nonzero(flags).squeeze(1)`` (int64, ascending) when the caller already knows its length ``n`` (the
    number of true entries): made by a scan and a scatter, with no host read (``nonzero`` reads its length back)."""
    dev = flags.device
    pos = torch.where(flags, torch.cumsum(flags, 0) - 1, n)  # [L]: each true entry's place; n for the others
    out = torch.empty(n + 1, dtype=torch.int64, device=dev)
    out.index_put_((pos,), torch.arange(flags.shape[0], device=dev))  # (slot n takes the false entries: dropped)
    return out[:n]


def derive_runs(ranks: torch.Tensor, n_cells: int, n_pixels: int, max_chunk: int):
    """The runs of a cell-sorted point list ``ranks [3, P]`` with :func:`runs_of`'s result, and what the schedules
    built from them need to know, with **one** host read (the run count, the chunked schedule's sizes and the number of
    feature pixels the runs read). Returns ``(runs [4, R], (cells, starts, lengths), (n_long, n_chunks), n_groups)``:
    the non-empty cells ``[M]`` with where their runs start and how many they have (int32), the numbers of cells of
    more than ``max_chunk`` runs and of their chunks (:func:`interval_schedule`'s ``sizes``), and the number of pixel
    groups (:func:`runs_by_pixel`'s ``n_groups``). Where :func:`counts_first` is false (the CPU) the last two are
    None: the schedules read them themselves."""
    dev = ranks.device
    P = ranks.shape[1]
    if P == 0:
        empty = torch.zeros(0, dtype=torch.int32, device=dev)
        return torch.zeros(4, 0, dtype=torch.int32, device=dev), (empty, empty.clone(), empty.clone()), (0, 0), 0
    if not counts_first(dev):  # the CPU: the sizes are read where they are needed (no sync to save)
        runs = runs_of(ranks)
        return runs, cell_intervals(runs), None, None
    rf, rb = ranks[1], ranks[2]
    new_run = _run_starts(ranks)  # [P]
    new_cell = torch.ones(P, dtype=torch.bool, device=dev)  # [P]: point starts a cell's points
    new_cell[1:] = rb[1:] != rb[:-1]
    run_id = torch.cumsum(new_run, 0) - 1  # [P] each point's run
    cell_id = torch.cumsum(new_cell, 0) - 1  # [P] each point's place among the non-empty cells
    n_runs = run_id[-1:] + 1  # [1], on the device
    # runs per non-empty cell, without knowing M yet: the run of each cell's last point minus that of its first,
    # scattered to the cell's place (slot P takes the other points: dropped)
    last_point = torch.ones(P, dtype=torch.bool, device=dev)  # [P]: point ends a cell's points
    last_point[:-1] = new_cell[1:]
    first_run = torch.zeros(P + 1, dtype=torch.int64, device=dev)
    first_run.index_put_((torch.where(new_cell, cell_id, P),), run_id)
    last_run = torch.zeros(P + 1, dtype=torch.int64, device=dev)
    last_run.index_put_((torch.where(last_point, cell_id, P),), run_id)
    per_cell = (last_run - first_run + 1)[:P]  # [P]: the first M entries are the cells' run counts, the rest 1
    if max_chunk > 0:  # (the entries past M hold 1 run: never long)
        is_long = per_cell > max_chunk
        chunk_sizes = (is_long.sum(), torch.where(is_long, (per_cell + max_chunk - 1) // max_chunk, 0).sum())
    else:
        chunk_sizes = (per_cell[:0].sum(), per_cell[:0].sum())
    read_pixel = torch.zeros(n_pixels, dtype=torch.bool, device=dev).index_fill_(0, rf.long(), True)
    R, M, n_long, n_chunks, n_groups = torch.stack(  # the one host read
        (n_runs[0], cell_id[-1] + 1, *chunk_sizes, read_pixel.sum())).tolist()
    runs = runs_of(ranks, R, new_run)
    cells = rb[where_true(new_cell, M)].contiguous()  # [M]
    cell_starts = first_run[:M].to(torch.int32)
    cell_lengths = per_cell[:M].to(torch.int32)
    return runs, (cells, cell_starts, cell_lengths), (n_long, n_chunks), n_groups


def _run_starts(ranks: torch.Tensor) -> torch.Tensor:
    """``[P]`` bool: the points of cell-sorted ``ranks [3, P]`` that start a run (a new cell or a new pixel)."""
    rf, rb = ranks[1], ranks[2]
    new = torch.ones(ranks.shape[1], dtype=torch.bool, device=ranks.device)
    new[1:] = (rb[1:] != rb[:-1]) | (rf[1:] != rf[:-1])
    return new


def runs_of(ranks: torch.Tensor, n_runs: int | None = None, starts: torch.Tensor | None = None) -> torch.Tensor:
    """The runs of a cell-sorted point list ``ranks [3, P]`` (rows ranks_depth, ranks_feat, ranks_bev).

    A run is a maximal stretch of consecutive points with one cell and one feature pixel (depth bins of one ray that
    fall into one cell). Returns int32 ``[4, R]``: rows ``start`` (first point), ``length``, ``cell``, ``pixel``.
    ``n_runs``: R when the caller knows it (then no host read; ``starts``: the run-start flags, if already made).
    """
    n = ranks.shape[1]
    if n == 0:
        return torch.zeros(4, 0, dtype=torch.int32, device=ranks.device)
    rf, rb = ranks[1], ranks[2]
    new = _run_starts(ranks) if starts is None else starts  # [P]
    start = torch.nonzero(new).squeeze(1) if n_runs is None else where_true(new, n_runs)  # [R] int64
    return torch.stack((start, _lengths(start, n), rb[start].long(), rf[start].long())).to(torch.int32).contiguous()


def runs_by_pixel(runs: torch.Tensor, n_groups: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The runs re-sorted by feature pixel (stable) for the backward of ``feat`` (``n_groups``: the number of distinct
    pixels, when known: then no host read).

    Returns ``(feat_runs [3, R], pixel_groups [3, M'])``, int32: rows ``start, length, cell`` of each run in pixel
    order, and rows ``start, length, pixel`` of the groups of runs that read one pixel (the ``direct`` part of an
    :func:`interval_schedule`). A pixel has at most D runs (one per depth bin), so the groups are never split into
    chunks.
    """
    order = torch.argsort(runs[3], stable=True)  # [R]
    feat_runs = gather_rows((runs[0], runs[1], runs[2]), order)  # [3, R]
    pixel = runs[3][order].contiguous()  # [R]
    starts, lengths = intervals_of(pixel, n_groups)
    return feat_runs, interval_schedule(starts, lengths, pixel, 0)[0]


def gather_rows(rows: tuple[torch.Tensor, ...], order: torch.Tensor) -> torch.Tensor:
    """``torch.stack([r[order] for r in rows])`` as int32, written in place: ``[len(rows), len(order)]``."""
    out = torch.empty((len(rows), order.shape[0]), dtype=torch.int32, device=order.device)
    for i, r in enumerate(rows):
        torch.index_select(r.to(torch.int32), 0, order, out=out[i])
    return out


def every_row(direct: torch.Tensor, n_rows: int) -> torch.Tensor:
    """The one-pass part ``direct`` of an :func:`interval_schedule` (rows start, length, out_row) extended to every
    output row ``0 .. n_rows-1``, in row order: a row without an interval gets length 0, so that a sum over this
    schedule writes its zeros and the output needs no zero fill. The rows of long intervals are in it too, with
    length 0: their chunk reduction runs after the one-pass sums and overwrites them. ``[3, n_rows]`` int32, made
    without a host read."""
    dev = direct.device
    starts = torch.zeros(n_rows, dtype=torch.int32, device=dev)
    lengths = torch.zeros(n_rows, dtype=torch.int32, device=dev)
    rows = direct[2].long()
    starts[rows] = direct[0].to(torch.int32)
    lengths[rows] = direct[1].to(torch.int32)
    return torch.stack((starts, lengths, torch.arange(n_rows, dtype=torch.int32, device=dev)))


def ray_major_key(ranks_depth: torch.Tensor, input_shape: tuple[int, int, int, int, int]) -> torch.Tensor:
    """``[P]`` int64: each depth index of ``ranks_depth`` renumbered ``((b*N + n)*fW + w)*D + d)*fH + h`` — by camera,
    image column, depth bin, image row. Under a camera without roll, the rows of one image column at one depth bin
    land in one BEV cell, so cells or pixels taken in this order read the same few rows of the other operand one
    after another (:func:`cell_locality_order`, :func:`pixel_locality_order`)."""
    _, _, D, fH, fW = input_shape
    HW = fH * fW
    rd = ranks_depth.long()
    bn, rest = rd // (D * HW), rd % (D * HW)
    d, hw = rest // HW, rest % HW
    h, w = hw // fW, hw % fW
    return (((bn * fW + w) * D + d) * fH + h)


def cell_locality_order(cells: torch.Tensor, first_points: torch.Tensor, ranks_depth: torch.Tensor, input_shape,
                        n_cells: int) -> torch.Tensor:
    """``[n_cells]`` int64: the cells ordered by the :func:`ray_major_key` of their first points (the non-empty
    ``cells [M]``, whose first points are ``first_points [M]``; cells without points last, in index order). Cells in
    this order follow each image column's rays outwards, so the cell sums that read feature rows run, side by side,
    over the same few rows (cache hits instead of gathers from memory); the sums themselves, and so the results, do
    not depend on the order the cells are taken in. No host read."""
    key = math.prod(input_shape) + torch.arange(n_cells, dtype=torch.int64, device=cells.device)  # [n_cells]
    if cells.numel():  # (every key is distinct: a point is in one cell, an empty cell's key is its own)
        key[cells.long()] = ray_major_key(ranks_depth[first_points.long()], input_shape)
    return torch.argsort(key)


def pixel_locality_order(input_shape, device: torch.device | str = "cpu") -> torch.Tensor:
    """``[B*N*fH*fW]`` int64 on ``device``: the feature pixels column by column (camera, column, row), the order in
    which the backward's per-pixel sums over grad_out's cell rows read the same cells one after another (all rows of
    a column land in the same cells)."""
    B, N, _, fH, fW = input_shape
    return torch.arange(B * N * fH * fW, device=device).view(B * N, fH, fW).transpose(1, 2).reshape(-1)


def runs_in_cell_order(cells: torch.Tensor, starts: torch.Tensor, lengths: torch.Tensor, order: torch.Tensor,
                       n_runs: int) -> torch.Tensor:
    """``[n_runs]`` int32: the run numbers taken cell by cell in ``order`` (a permutation of all cells), each cell's
    runs in plan order; the non-empty ``cells [M]`` hold the runs ``starts[i] .. starts[i] + lengths[i] - 1``. No
    host read."""
    dev = order.device
    if n_runs == 0:
        return torch.zeros(0, dtype=torch.int32, device=dev)
    counts = torch.zeros(order.shape[0], dtype=torch.int64, device=dev)
    first = torch.zeros(order.shape[0], dtype=torch.int64, device=dev)
    counts[cells.long()] = lengths.long()
    first[cells.long()] = starts.long()
    c, f = counts[order], first[order]  # [n_cells] in the order
    shift = f - (torch.cumsum(c, 0) - c)  # where each cell's runs start, minus where they go
    return (torch.repeat_interleave(shift, c, output_size=n_runs) + torch.arange(n_runs, device=dev)).to(torch.int32)


MAX_CHUNK = 64  # runs per thread chain in the cell sums (see ``interval_schedule``)


def interval_schedule(starts: torch.Tensor, lengths: torch.Tensor, keys: torch.Tensor,
                      max_chunk: int = MAX_CHUNK,
                      sizes: tuple[int, int] | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """How the kernels sum a set of intervals: ``(direct [3, Md], chunks [3, Mc], long [3, Ml])`` (int32).

    An interval is ``lengths[i]`` consecutive items (runs, in the op) from ``starts[i]``; ``keys`` (one per item,
    constant within an interval) is the row the interval's sum goes to: ``out_row = keys[start]``. ``direct`` rows
    ``(start, length, out_row)``: intervals of at most ``max_chunk`` items, summed in one pass. Longer intervals are
    split into chunks of at most ``max_chunk`` items, ``chunks`` rows ``(start, length, j)`` (``j`` numbers the
    chunks, the row of the partial sums), and ``long`` rows ``(out_row, first_chunk, n_chunks)`` add each long
    interval's chunks in order. ``max_chunk = 0`` sums every interval in one pass. ``sizes``: the numbers of
    long intervals and of their chunks when the caller knows them (then no host read).
    """
    dev = starts.device
    out_rows = keys[starts.long()]  # [M]
    empty = torch.zeros(3, 0, dtype=torch.int32, device=dev)
    if max_chunk <= 0 or starts.numel() == 0:
        return torch.stack((starts, lengths, out_rows)).to(torch.int32), empty, empty.clone()
    is_long = lengths > max_chunk  # [M]
    n_per = torch.where(is_long, (lengths.long() + max_chunk - 1) // max_chunk, 0)  # [M] chunks of each interval
    # the one host read unless given: how many long intervals and chunks (the sizes of what follows; a sync on CUDA)
    n_long, n_chunks = torch.stack((is_long.sum(), n_per.sum())).tolist() if sizes is None else sizes
    # short intervals first, long ones after, each in their order (a stable sort of the flags, no boolean indexing)
    order = torch.argsort(is_long.to(torch.uint8), stable=True)  # [M]
    short_i, long_i = order[:order.shape[0] - n_long], order[order.shape[0] - n_long:]
    direct = torch.stack((starts[short_i], lengths[short_i], out_rows[short_i])).to(torch.int32)
    ls, ll, n = starts[long_i].long(), lengths[long_i].long(), n_per[long_i]  # [Ml]
    first = torch.cumsum(n, 0) - n
    owner = torch.repeat_interleave(torch.arange(n.shape[0], device=dev), n, output_size=n_chunks)  # [Mc]
    off = (torch.arange(n_chunks, device=dev) - first[owner]) * max_chunk
    chunks = torch.stack((ls[owner] + off, torch.clamp(ll[owner] - off, max=max_chunk),
                          torch.arange(n_chunks, device=dev))).to(torch.int32)
    long = torch.stack((out_rows[long_i].long(), first, n)).to(torch.int32)
    return direct.contiguous(), chunks.contiguous(), long.contiguous()


def cell_schedule(runs: torch.Tensor, max_chunk: int = MAX_CHUNK) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`interval_schedule` of cell-sorted ``runs [4, R]`` grouped by cell (output rows: the cells)."""
    _, starts, lengths = cell_intervals(runs)
    return interval_schedule(starts, lengths, runs[2], max_chunk)


def cell_intervals(runs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The cells of cell-sorted ``runs [4, R]``: ``(cells, starts, lengths)`` ``[M]`` int32, the non-empty cells and
    where their runs start and how many there are (one host read: M)."""
    starts, lengths = intervals_of(runs[2])
    return runs[2][starts.long()], starts, lengths
