"""Pooling plan: which depth/feature element goes to which BEV cell, sorted by cell, built once on the device.

Convention:
    ``geometry`` ``[B, N, D, fH, fW, 3]`` holds, for every (camera, depth bin, feature pixel), the point's ``(x, y, z)``
    in the *augmented ego frame* (x forward, y left, z up, metres) — the frame the :class:`~dgbev_warp.grid.BEVGrid`
    lives in. Cell indices follow ``docs/conventions.md``: ``ix = floor((x - xmin) / dx)``, a point is kept iff
    ``min <= p < max`` on all three axes (and finite). Flat cell rank ``((b*nz + iz)*ny + iy)*nx + ix``; depth rank is
    the flat index into ``depth [B, N, D, fH, fW]``; feature rank is the row of ``feat [B, N, fH, fW, C]`` viewed
    ``[-1, C]``.

The kernels work on *runs* (:func:`runs_of`): stretches of a cell's points that share one feature pixel, i.e. the
depth bins of one camera ray inside one cell. Their depths are summed once and their feature row is read once.
Cameras that do not move between calls can reuse one plan and skip the sort. The runs, their schedule and the
pixel-sorted runs the backward of ``feat`` needs are built lazily on first use and cached in the plan. Building them
(and validating an unsealed plan) reads values back to the host; :meth:`PoolPlan.prepare` does it up front, after
which a call reads nothing from the device and can be captured into a CUDA graph (:meth:`PoolPlan.unprepared` says
what is still missing). The builders read each array's size where ``nonzero`` / ``unique_consecutive`` make it
(the bench rig: two reads for :func:`build_pool_plan`, four for the preparation); with
``plan_arrays.COUNTS_FIRST`` they count what they will gather first and read all the counts at once (one read each,
:func:`counts_first`, :func:`derive_runs`), at the price of more launches.

Order: the kernels take the cells, the feature pixels and (for the depth gradient) the runs in plan order; with
``plan_arrays.LOCALITY_ORDER`` in an order that follows each image column's rays (:func:`cell_locality_order`,
:func:`pixel_locality_order`, :func:`runs_in_cell_order`), so that neighbouring threads read the same feature or
gradient rows. Every sum runs over its runs in plan order whatever order its thread comes in, so the results are the
same bits either way.

Trust: the Warp kernels index memory with the plan's values unchecked, so a plan is *sealed* once its index values are
known to fit its shapes. :func:`build_pool_plan` seals the plans it builds (correct by construction);
:meth:`PoolPlan.validate` checks every invariant of any other plan, reading the index values back a few times, and
seals it. Sealing takes a private copy of ``ranks``: the kernels, and the runs, schedule and pixel-sorted runs built
from it, only ever read that copy, and :meth:`PoolPlan.runs`, :meth:`PoolPlan.schedule` and
:meth:`PoolPlan.feat_runs` hand out copies. The seal records the identity, storage pointer, shape and in-place
version counter of ``ranks`` and ``intervals`` and the plan's ``input_shape``, ``bev_shape`` and ``max_chunk``;
:meth:`PoolPlan.ensure_valid` (called by :func:`~dgbev_warp.ops.bev_pool.bev_pool` on every call) compares it with
the plan's current state on the host (no device sync) and validates again when anything changed.

What is and is not detected (the one list; :class:`PoolPlan` points here):

* Detected, raised as ``TypeError`` / ``ValueError`` naming the field: a plan built by hand or copied with
  ``dataclasses.replace`` (no seal: validated in full on first use); ``ranks`` / ``intervals`` written in place by a
  torch op (version counter) or given a new storage through ``.data =`` (storage pointer) — validated again; a field
  replaced by something else (``object.__setattr__``).
* Harmless, not detected: writes into ``ranks`` that bypass torch's version counter (``plan.ranks.data[...] = ...``,
  a NumPy view from ``.numpy()``, DLPack or Warp aliases): the kernels keep pooling the values the plan was sealed
  with; writes into what ``runs()`` / ``schedule()`` / ``feat_runs()`` returned (copies).
* Not detected (memory-unsafe; the kernels may read or write out of bounds and crash the process): the raw custom-op
  layer ``torch.ops.dgbev_warp.*`` (no checks at all: it trusts its caller); anything written into the private
  ``_cache``.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import torch

from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops import plan_arrays
from dgbev_warp.ops.plan_arrays import (MAX_CHUNK, cell_locality_order, counts_first, derive_runs, every_row,
                                        gather_rows, interval_schedule, intervals_of, pixel_locality_order,
                                        runs_by_pixel, runs_in_cell_order, where_true)
from dgbev_warp.ops.validate import refuse_trace

_INT32_MAX = 2**31 - 1


def _tracked_tensors():
    """A context in which new tensors get version counters: under ``torch.inference_mode()`` torch makes inference
    tensors, whose in-place writes the seal could not see, so a plan's arrays are made with inference mode off."""
    if not torch.compiler.is_compiling() and torch.is_inference_mode_enabled():
        return torch.inference_mode(False)
    return contextlib.nullcontext()


@dataclass(frozen=True)
class PoolPlan:
    """Device-resident pooling plan built by :func:`build_pool_plan`.

    Convention: see the module docstring. All index tensors are int32 and live on the plan's device. A plan made any
    other way is checked in full (:meth:`validate`) the first time :func:`~dgbev_warp.ops.bev_pool.bev_pool` sees it.
    What is and is not detected after that (in-place writes, ``.data`` swaps, NumPy views, the raw op layer,
    ``torch.compile``): the list under "Trust" in the module docstring.
    """

    ranks: torch.Tensor  # [3, P] int32: rows ranks_depth, ranks_feat, ranks_bev; points sorted by BEV cell, within a
    #                      cell by (camera, pixel, depth bin)
    intervals: torch.Tensor  # [2, M] int32: rows interval_starts, interval_lengths (>= 1), one per non-empty cell
    input_shape: tuple[int, int, int, int, int]  # (B, N, D, fH, fW) of the depth it was built for
    bev_shape: tuple[int, int, int, int]  # (B, nz, ny, nx)
    max_chunk: int = MAX_CHUNK  # longest chain of runs one thread sums for a cell (see interval_schedule)
    # derived arrays, their version counters and the seal; not an __init__ argument, so that a copy made with
    # dataclasses.replace starts empty (unsealed) instead of sharing the original's
    _cache: dict = field(default_factory=dict, init=False, compare=False, repr=False)

    def __getstate__(self) -> dict:
        """For pickle, ``copy`` and ``torch.save``: the fields without the derived arrays, the recorded launches
        (ctypes pointers, which do not pickle) and the seal, so that a loaded or copied plan is checked in full on its
        first use (:meth:`validate`) and derives them again."""
        return {**self.__dict__, "_cache": {}}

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
        return self.ranks.device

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

    # the arrays the kernels read: built from the plan's private copy of its ranks (taken when it was sealed), so
    # that no write into ``ranks`` through any alias (a NumPy view, DLPack, ``.data``) reaches a kernel unchecked
    def _kernel_ranks(self) -> torch.Tensor:  # [3, P], the sealed copy
        return self._cache["kranks"]

    def _runs(self) -> torch.Tensor:
        """:func:`runs_of` the sealed points, built by :func:`derive_runs` with what the schedules need (one host
        read for all of it)."""
        runs = self._cache.get("runs")
        if runs is None:
            B, N, _, fH, fW = self.input_shape
            b, nz, ny, nx = self.bev_shape
            with _tracked_tensors():
                runs, cell_runs, chunk_sizes, n_groups = derive_runs(self._kernel_ranks(), b * nz * ny * nx,
                                                                     B * N * fH * fW, self.max_chunk)
            self._cache["run_cells"] = (cell_runs, chunk_sizes, n_groups)
            self._cache["runs"] = runs
        return runs

    def _schedule(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        sched = self._cache.get("schedule")
        if sched is None:
            runs = self._runs()
            with _tracked_tensors():
                (cells, starts, lengths), chunk_sizes, _ = self._cache["run_cells"]
                sched = tuple(interval_schedule(starts, lengths, runs[2], self.max_chunk, sizes=chunk_sizes))
                b, nz, ny, nx = self.bev_shape
                n_cells = b * nz * ny * nx
                rows = every_row(sched[0], n_cells)
                if plan_arrays.LOCALITY_ORDER:
                    order = cell_locality_order(cells, runs[0][starts.long()], self._kernel_ranks()[0],
                                                self.input_shape, n_cells)
                    self._cache["cell_order"] = order
                    rows = rows.index_select(1, order)
                self._cache["cell_rows"] = rows
                self._cache["schedule"] = sched
        return sched

    def _cell_rows(self) -> torch.Tensor:
        """:func:`every_row` of the schedule's one-pass part over all cells, the cells in plan order or in
        :func:`cell_locality_order` (``plan_arrays.LOCALITY_ORDER``; built with the schedule)."""
        self._schedule()
        return self._cache["cell_rows"]

    def _pixel_rows(self) -> torch.Tensor:
        """:func:`every_row` of the runs' groups by pixel over all feature pixels, the pixels in plan order or in
        :func:`pixel_locality_order` (``plan_arrays.LOCALITY_ORDER``; built with them)."""
        self._feat_runs()
        return self._cache["pixel_rows"]

    def _run_order(self) -> torch.Tensor:
        """``[R]`` int32: the order the backward's depth gradient takes the runs in: ``0 .. R-1``, or cell by cell in
        :func:`cell_locality_order` (:func:`runs_in_cell_order`, ``plan_arrays.LOCALITY_ORDER``; built with the
        pixel-sorted runs)."""
        self._feat_runs()
        return self._cache["run_order"]

    def _feat_runs(self) -> tuple[torch.Tensor, torch.Tensor]:
        fr = self._cache.get("feat_runs")
        if fr is None:
            runs = self._runs()
            with _tracked_tensors():
                fr = tuple(runs_by_pixel(runs, n_groups=self._cache["run_cells"][2]))
                B, N, D, fH, fW = self.input_shape
                rows = every_row(fr[1], B * N * fH * fW)
                self._schedule()
                if "cell_order" in self._cache:  # (the schedule's choice of order, made once per plan)
                    rows = rows.index_select(1, pixel_locality_order(self.input_shape, self.device))
                    run_order = runs_in_cell_order(*self._cache["run_cells"][0], self._cache["cell_order"],
                                                   runs.shape[1])
                else:
                    run_order = torch.arange(runs.shape[1], dtype=torch.int32, device=self.device)  # (its own:
                    # a plan's run count is its own, so a shared constant per count would pile up)
                self._cache["pixel_rows"] = rows
                self._cache["run_order"] = run_order
                if "covered" not in self._cache:
                    covered = torch.zeros(B * N * D * fH * fW, dtype=torch.uint8, device=self.device)
                    covered[self._kernel_ranks()[0].long()] = 1
                    self._cache["covered"] = covered
                self._cache["feat_runs"] = fr
        return fr

    def _covered(self) -> torch.Tensor:
        """``[B*N*D*fH*fW]`` uint8: 1 for the depth entries a point of the plan reads (built with the pixel-sorted
        runs), so that the backward writes a zero into every other entry instead of filling the gradient first."""
        self._feat_runs()
        return self._cache["covered"]

    def runs(self) -> torch.Tensor:
        """:func:`runs_of` the points: ``[4, R]`` rows start, length, cell, pixel (cell order). Built once and cached
        inside the plan; this returns a copy (what the kernels read cannot be written through it)."""
        self.ensure_valid()
        return self._runs().clone()

    def schedule(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:func:`interval_schedule` of the runs grouped by cell (output rows: the cells; chunks of at most
        ``max_chunk`` runs): ``(direct, chunks, long)``. Built on first use and cached inside the plan; this returns
        copies."""
        self.ensure_valid()
        return tuple(t.clone() for t in self._schedule())

    def feat_runs(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The runs in pixel order and their groups by pixel (:func:`runs_by_pixel`), for the backward of ``feat``.
        Built on first use and cached inside the plan (inference never builds them); this returns copies."""
        self.ensure_valid()
        return tuple(t.clone() for t in self._feat_runs())

    def prepare(self, backward: bool = True) -> PoolPlan:
        """Do now what :func:`~dgbev_warp.ops.bev_pool.bev_pool` does on first use with host reads (device syncs):
        validate an unsealed or changed plan (:meth:`ensure_valid`), build the runs and their schedule and, with
        ``backward``, the pixel-sorted runs of the backward of ``feat``. Afterwards a call with this plan reads
        nothing from the device, so it can be captured into a CUDA graph. Returns the plan."""
        self.ensure_valid()
        self._runs()
        self._schedule()
        if backward:
            self._feat_runs()
        return self

    def unprepared(self, backward: bool = True) -> list[str]:
        """What a call of :func:`~dgbev_warp.ops.bev_pool.bev_pool` would still check or build with host reads, in
        order: ``"validation"`` (not sealed, or changed since), ``"runs"``, ``"schedule"`` and, with ``backward``,
        ``"feat_runs"``. Empty after :meth:`prepare`, until the plan's tensors are written in place. Host reads
        only."""
        keys = ["runs", "schedule"] + (["feat_runs"] if backward else [])
        if not self._sealed():
            return ["validation", *keys]  # validation (re)seals the plan, which drops the derived arrays
        return [k for k in keys if k not in self._cache]

    # ------------------------------------------------------------------------------------------------ seal / checks
    def _fingerprint(self) -> tuple:
        """What the seal records, read on the host: ``(static, dynamic)``. ``static``: ids and shapes of ``ranks`` and
        ``intervals``, ``input_shape``, ``bev_shape``, ``max_chunk`` (the seal keeps ``ranks`` and ``intervals``
        alive, so their ids cannot be reused while it holds); ``dynamic``: their in-place version counters and
        storage pointers."""
        r, iv = self.ranks, self.intervals
        return self._static_fingerprint(), (r._version, r.data_ptr(), iv._version, iv.data_ptr())

    def _static_fingerprint(self) -> tuple:
        """The ``static`` part of :meth:`_fingerprint` (what ``torch.compile`` can evaluate while tracing)."""
        r, iv = self.ranks, self.intervals
        return (id(r), r.shape, id(iv), iv.shape, self.input_shape, self.bev_shape, self.max_chunk)

    def _seal(self) -> None:
        """Mark the current state as valid: the kernels' private copy of ``ranks`` is taken now, and derived arrays
        built before are dropped."""
        for key in ("runs", "run_cells", "schedule", "cell_order", "cell_rows", "feat_runs", "pixel_rows", "run_order",
                    "covered", "kranks", "programs"):
            self._cache.pop(key, None)
        with _tracked_tensors():
            self._cache["kranks"] = self.ranks.clone()
        self._cache["seal"] = (self._fingerprint(), (self.ranks, self.intervals))

    def ensure_valid(self) -> None:
        """The per-call check of :func:`~dgbev_warp.ops.bev_pool.bev_pool`: host reads only (no device sync) when the
        plan is sealed and unchanged; otherwise the full :meth:`validate` (which raises on a bad plan, and seals a
        good one).

        While ``torch.compile`` traces, only the ``static`` part of the seal is compared (the tracer cannot read
        version counters or storage pointers as constants): in-place writes to a sealed plan's index tensors between
        calls of a compiled function are not seen there (the kernels keep reading the sealed copy)."""
        if not self._sealed():
            self.validate()

    def _sealed(self) -> bool:
        """Whether the seal matches the plan now (host reads only): its whole fingerprint, or while ``torch.compile``
        traces its ``static`` part (see :meth:`ensure_valid`)."""
        seal = self._cache.get("seal")
        try:
            if seal is None:
                return False
            if torch.compiler.is_compiling():
                return seal[0][0] == self._static_fingerprint()
            r, iv = self.ranks, self.intervals
            return seal[0] == ((id(r), r.shape, id(iv), iv.shape, self.input_shape, self.bev_shape, self.max_chunk),
                               (r._version, r.data_ptr(), iv._version, iv.data_ptr()))
        except (AttributeError, TypeError, RuntimeError):  # a field replaced by something that is not a tensor
            return False

    def validate(self) -> None:
        """Check every invariant the kernels of :func:`~dgbev_warp.ops.bev_pool.bev_pool` rely on, then seal the plan.

        Checked (``TypeError`` for a wrong type or dtype, ``ValueError`` otherwise, naming the field and the
        expectation): ``input_shape`` 5 and ``bev_shape`` 4 positive ints with the same B; ``max_chunk`` an int >= 0;
        ``ranks`` ``[3, P]`` and ``intervals`` ``[2, M]`` contiguous int32 on one cpu/cuda device; ``ranks_depth`` in
        ``[0, B*N*D*fH*fW)`` without repeats, ``ranks_feat`` the feature row of each ``ranks_depth`` (same b, n, h,
        w), ``ranks_bev`` in ``[0, B*nz*ny*nx)``, sorted, each point in its own sample's cells; ``intervals`` exactly
        the runs of equal ``ranks_bev`` (:func:`intervals_of`). Reads values back to the host a few times (on CUDA: a
        few device syncs), once per plan object and state.
        """
        B, N, D, fH, fW = _check_shape_field("input_shape", self.input_shape, "(B, N, D, fH, fW)")
        b, nz, ny, nx = _check_shape_field("bev_shape", self.bev_shape, "(B, nz, ny, nx)")
        if b != B:
            raise ValueError(f"plan.bev_shape[0] must be the batch size B={B} of plan.input_shape {self.input_shape}, "
                             f"got bev_shape {self.bev_shape}")
        mc = self.max_chunk
        if isinstance(mc, bool) or not isinstance(mc, int) or mc < 0:
            raise ValueError(f"plan.max_chunk must be an int >= 0 (0: never split a cell's runs), got {mc!r}")
        HW = fH * fW
        n_depth, n_pixels, cells = B * N * D * HW, B * N * HW, nz * ny * nx
        if n_depth > _INT32_MAX or B * cells > _INT32_MAX:
            raise ValueError(f"plan.input_shape {self.input_shape} / plan.bev_shape {self.bev_shape}: point and cell "
                             "counts must fit int32")
        ranks, intervals = self.ranks, self.intervals
        _check_index_field("ranks", ranks, 3, "[3, P] (rows ranks_depth, ranks_feat, ranks_bev)")
        _check_index_field("intervals", intervals, 2, "[2, M] (rows interval_starts, interval_lengths)")
        if intervals.device != ranks.device:
            raise ValueError(f"plan.intervals must be on plan.ranks' device {ranks.device}, got {intervals.device}")
        P, M = int(ranks.shape[1]), int(intervals.shape[1])
        if P > n_depth:
            raise ValueError(f"plan.ranks has {P} points but plan.input_shape {self.input_shape} holds only {n_depth} "
                             "depth entries (each at most once)")
        if P == 0:
            if M != 0:
                raise ValueError(f"plan.intervals must be [2, 0] for a plan without points, got {list(intervals.shape)}")
            self._seal()
            return
        r = ranks.long()
        rd, rf, rb = r[0], r[1], r[2]
        lo, hi = torch.aminmax(r, dim=1)  # [3], [3]
        flags = torch.stack((
            (rb[1:] < rb[:-1]).any(),  # not sorted by cell
            (rf != (rd // (D * HW)) * HW + rd % HW).any(),  # feature row is not the depth index's pixel
            (rb // cells != rd // (N * D * HW)).any(),  # point in another sample's cells
        )).long()
        vals = torch.cat((lo, hi, flags)).tolist()  # one host read
        lo, hi, flags = vals[0:3], vals[3:6], vals[6:]
        bounds = (
            ("ranks_depth", n_depth, f"the flat indices into depth of plan.input_shape {self.input_shape}"),
            ("ranks_feat", n_pixels, f"the rows of feat [B, N, fH, fW, C] of plan.input_shape {self.input_shape}"),
            ("ranks_bev", B * cells, f"the flat cells of plan.bev_shape {self.bev_shape}"),
        )
        for row, (name, upper, what) in enumerate(bounds):
            if lo[row] < 0 or hi[row] >= upper:
                raise ValueError(f"plan.{name} must lie in [0, {upper}), {what}, got values in [{lo[row]}, {hi[row]}]")
        if flags[0]:
            raise ValueError("plan.ranks_bev must be sorted (non-decreasing): the points are grouped by BEV cell")
        if flags[1]:
            raise ValueError(f"plan.ranks_feat must be the feature row (b, n, h, w) of each plan.ranks_depth under "
                             f"plan.input_shape {self.input_shape}")
        if flags[2]:
            raise ValueError(f"plan.ranks_bev must put each point into its own sample's cells: sample b's cells are "
                             f"[b*{cells}, (b+1)*{cells}) under plan.bev_shape {self.bev_shape}")
        # the values are in range now: checks that index with them
        seen = torch.zeros(n_depth, dtype=torch.bool, device=ranks.device)
        seen[rd] = True
        expected = torch.stack(intervals_of(ranks[2]))  # [2, M']
        same = tuple(expected.shape) == tuple(intervals.shape)
        dup, differ = torch.stack((seen.sum() != P, (expected != intervals).any() if same else seen[:0].any())).tolist()
        if dup:
            raise ValueError("plan.ranks_depth must not repeat a value (each depth entry is one point at most once)")
        if not same or differ:
            raise ValueError(f"plan.intervals must be the runs of equal plan.ranks_bev ([2, {expected.shape[1]}] "
                             f"rows start, length), got a different [2, {M}] tensor")
        self._seal()


def _check_shape_field(name: str, value, names: str) -> tuple[int, ...]:
    n = names.count(",") + 1
    if not isinstance(value, tuple) or len(value) != n:
        raise ValueError(f"plan.{name} must be a tuple of {n} positive ints {names}, got {value!r}")
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int):
            raise TypeError(f"plan.{name} must be a tuple of {n} positive ints {names}, got {value!r}")
        if v <= 0:
            raise ValueError(f"plan.{name} must be a tuple of {n} positive ints {names}, got {value!r}")
    return value


def _check_index_field(name: str, t, rows: int, shape: str) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"plan.{name} must be a torch.Tensor {shape}, got {type(t).__name__}")
    if t.dtype != torch.int32:
        raise TypeError(f"plan.{name} must be int32, got {t.dtype}")
    if t.ndim != 2 or t.shape[0] != rows:
        raise ValueError(f"plan.{name} must have shape {shape}, got {list(t.shape)}")
    if t.device.type not in ("cpu", "cuda"):
        raise ValueError(f"plan.{name} must be on a cpu or cuda device, got {t.device}")
    if not t.is_contiguous():
        raise ValueError(f"plan.{name} must be contiguous, got strides {t.stride()}")
    if t.is_inference():
        raise ValueError(f"plan.{name} must not be an inference tensor (one made under torch.inference_mode()): its "
                         "in-place writes have no version counter, so the plan's seal could not see them; make it "
                         "outside inference mode (build_pool_plan does so itself) or clone it there")


def check_geometry(geometry, grid, dtypes: tuple[torch.dtype, ...] | None = None) -> None:
    """What a plan builder takes: ``geometry`` a ``[B, N, D, fH, fW, 3]`` floating-point tensor (of ``dtypes`` when
    given) on a cpu/cuda device, ``grid`` a :class:`~dgbev_warp.grid.BEVGrid`; ``TypeError``/``ValueError`` naming
    the argument otherwise."""
    if not isinstance(geometry, torch.Tensor):
        raise TypeError(f"geometry must be a torch.Tensor [B, N, D, fH, fW, 3], got {type(geometry).__name__}")
    if not isinstance(grid, BEVGrid):
        raise TypeError(f"grid must be a dgbev_warp.grid.BEVGrid, got {type(grid).__name__}")
    if geometry.ndim != 6 or geometry.shape[-1] != 3:
        raise ValueError(f"geometry must have shape [B, N, D, fH, fW, 3], got {tuple(geometry.shape)}")
    if dtypes is not None and geometry.dtype not in dtypes:
        names = " or ".join(str(d).removeprefix("torch.") for d in dtypes)
        raise TypeError(f"geometry must be {names}, got {geometry.dtype}")
    if not geometry.is_floating_point():
        raise TypeError(f"geometry must be a floating-point tensor, got {geometry.dtype}")
    if geometry.device.type not in ("cpu", "cuda"):
        raise ValueError(f"geometry must be on a cpu or cuda device, got {geometry.device}")


_ARANGE: dict[tuple, torch.Tensor] = {}  # (device, n) -> arange(n) int32, reused by the ops' searchsorted calls
_GRID_BOUNDS: dict[tuple, tuple[torch.Tensor, ...]] = {}  # (grid bounds, dtype, device) -> lo, hi, step, upper


def _device_constant(cache: dict, key: tuple, make):
    """``cache[key]``, made by ``make()`` on first use: tensors that stay on the device between calls (on CUDA, each
    made anew would be a host-to-device copy or a launch every time). Not cached while ``torch.compile`` traces (no
    traced tensor may outlive its trace); at most 64 entries. Callers must not write into them."""
    if torch.compiler.is_compiling():
        return make()
    value = cache.get(key)
    if value is None:
        if len(cache) > 64:
            cache.clear()
        value = cache[key] = make()
    return value


def grid_bounds(grid: BEVGrid, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, ...]:
    """``(lo, hi, step)`` ``[3]`` of ``dtype`` (x, y, z) and ``upper = (nx-1, ny-1, nz-1)`` int64 of ``grid`` on
    ``device``, made once per (bounds, dtype, device) (:func:`_device_constant`)."""
    def make():
        nz, ny, nx = grid.shape_zyx
        rows = torch.tensor([[grid.xbound[0], grid.ybound[0], grid.zbound[0]],
                             [grid.xbound[1], grid.ybound[1], grid.zbound[1]],
                             [grid.xbound[2], grid.ybound[2], grid.zbound[2]]], dtype=dtype).to(device)
        return rows[0], rows[1], rows[2], torch.tensor([nx - 1, ny - 1, nz - 1]).to(device)

    return _device_constant(_GRID_BOUNDS, (grid.xbound, grid.ybound, grid.zbound, dtype, device), make)


def arange_int32(n: int, device: torch.device) -> torch.Tensor:
    """``torch.arange(n, dtype=int32)`` on ``device``, made once per (device, n) (:func:`_device_constant`)."""
    return _device_constant(_ARANGE, (device, n), lambda: torch.arange(n, dtype=torch.int32, device=device))


def build_pool_plan(geometry: torch.Tensor, grid: BEVGrid, max_chunk: int = MAX_CHUNK) -> PoolPlan:
    """Build the pooling plan of ``geometry`` ``[B, N, D, fH, fW, 3]`` (augmented-ego-frame points) on ``grid``.

    ``max_chunk``: cells with more runs (see :func:`runs_of`) are summed in chunks of this many runs and then added
    (0: never split; see :func:`interval_schedule`).

    Convention: see the module docstring. Everything runs as torch ops on ``geometry``'s device (one stable sort),
    with two host reads (the kept points, the cells they fill; one with ``plan_arrays.COUNTS_FIRST``);
    :meth:`PoolPlan.prepare` (or the first pooling call) builds the runs and their schedules with a few more.
    """
    refuse_trace("build_pool_plan")
    check_geometry(geometry, grid)
    if not isinstance(max_chunk, int) or isinstance(max_chunk, bool) or max_chunk < 0:
        raise ValueError(f"max_chunk must be an int >= 0 (0: never split a cell's runs), got {max_chunk!r}")
    B, N, D, fH, fW, _ = (int(s) for s in geometry.shape)
    nz, ny, nx = grid.shape_zyx
    n_points = B * N * D * fH * fW
    if n_points > _INT32_MAX or B * nz * ny * nx > _INT32_MAX:
        raise ValueError(
            f"geometry {tuple(geometry.shape)} / grid {grid.shape_zyx} too large: point and cell counts must fit int32"
        )
    with _tracked_tensors():  # the plan's arrays get version counters even under torch.inference_mode()
        dev = geometry.device
        cdt = torch.float64 if geometry.dtype == torch.float64 else torch.float32
        # enumerate points ray by ray: (b, n, h, w, d), so that after the stable sort by cell the depth bins of one ray
        # that share a cell are consecutive (the kernels then read that pixel's feature row once per run)
        HW = fH * fW
        pts = geometry.detach().reshape(B * N, D, HW, 3).transpose(1, 2).reshape(-1, 3).to(cdt)  # [P0, 3] (b, n, hw, d)
        lo, hi, step, upper = grid_bounds(grid, cdt, dev)  # [3] each (x, y, z); upper (nx-1, ny-1, nz-1)
        inside = ((pts >= lo) & (pts < hi)).all(dim=1)  # [P0]; NaN compares False

        def cells_of(p: torch.Tensor, b: torch.Tensor) -> torch.Tensor:  # flat cells of points p [*, 3] of samples b
            cell = torch.minimum(torch.floor((p - lo) / step).long().clamp_min(0), upper)  # (clamp: rounding at max)
            return ((b * nz + cell[:, 2]) * ny + cell[:, 1]) * nx + cell[:, 0]

        if counts_first(dev):
            # every point's cell (the points outside: one past the last cell), so that the kept points and the
            # cells they fill are counted before either is gathered: the build's one host read
            n_cells = B * nz * ny * nx
            b_all = torch.arange(B, device=dev).repeat_interleave(N * HW * D)  # [P0] each point's sample
            rank_all = torch.where(inside, cells_of(pts, b_all), n_cells)  # [P0]
            filled = torch.zeros(n_cells + 1, dtype=torch.bool, device=dev).index_fill_(0, rank_all, True)
            P, M = torch.stack((inside.sum(), filled[:n_cells].sum())).tolist()  # the one host read
            kept = where_true(inside, P)  # [P] int64, ascending = ray order
            rank = rank_all[kept]
        else:
            kept = torch.nonzero(inside).squeeze(1)  # [P] int64, ascending = ray order
            rank, M = cells_of(pts[kept], kept // (N * HW * D)), None
        ray = kept // D  # (b*N + n) * HW + hw: the feature row
        bn = ray // HW
        ranks_feat = ray.to(torch.int32)
        ranks_depth = (bn * D + kept % D) * HW + ray % HW  # flat index into depth [B, N, D, fH, fW]
        # int32 keys (the counts were checked above): a radix sort over 32 instead of 64 key bits
        ranks_bev = rank.to(torch.int32)
        order = torch.argsort(ranks_bev, stable=True)
        ranks = gather_rows((ranks_depth, ranks_feat, ranks_bev), order)  # [3, P]
        plan = PoolPlan(
            ranks=ranks,
            intervals=torch.stack(intervals_of(ranks[2], M)),
            input_shape=(B, N, D, fH, fW),
            bev_shape=(B, nz, ny, nx),
            max_chunk=max_chunk,
        )
        plan._seal()  # in range by construction: kept points only, cells clamped to the grid
        # the depth entries the plan reads, in depth's layout [B, N, D, fH, fW] (what _covered() would build)
        plan._cache["covered"] = inside.view(B * N, HW, D).transpose(1, 2).reshape(-1).view(torch.uint8)
    return plan
