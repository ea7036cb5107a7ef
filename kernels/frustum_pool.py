"""Warp kernels of BEV pooling over a *frustum plan*: every frustum point in ray order with its BEV cell, plus the
points sorted by cell. No compaction, so building the plan needs no host read and every output element is written by
one thread (no zero fill). Deterministic: no float atomics.

Convention:
    The frustum's points are enumerated ray by ray: ``p = ray * D + d`` with ``ray = (b*N + n) * HW + hw`` (the
    feature pixel, i.e. the row of ``feat [B*N*HW, C]``) and ``d`` the depth bin; its depth entry is
    ``depth[(b*N + n) * D + d, hw]`` of ``depth [B*N*D*HW]``. ``keys[p]`` is the point's flat BEV cell
    ``((b*nz + iz)*ny + iy)*nx + ix``, or ``n_cells`` when it lies outside the grid. ``order [2, P]`` holds the points
    sorted by key (stable: within a cell by ray, then bin) as their ray (row 0) and their depth entry (row 1), so that
    the forward reads them instead of dividing the point index by D and HW in every thread; cell ``c``'s points are
    columns ``cell_start[c] : cell_start[c+1]`` of ``order``. ``ray_lo`` / ``ray_hi`` (``frustum_ray_range_kernel``)
    hold each ray's first bin inside the grid and one past its last: the feature gradient walks only those bins.
    A *run* is a ray's consecutive points in one cell: their depths are summed first and multiply the feature row
    once. Rows are ``per`` elements (C scalars, or C/4 four-vectors): the kernels' ``zero`` argument is the
    accumulator element (a float, or ``vec4f``), ``wzero`` the scalar accumulator (float32, or float64).

The kernels trust the plan (made only by ``dgbev_warp.ops.frustum_plan.build_frustum_plan``, keys in
``[0, n_cells]`` by construction); the geometry kernel clamps cells to the grid.
"""
from typing import Any

import warp as wp

# one thread per launched item, no grid-stride loop (Warp's lean launch: fewer registers and instructions a thread)
wp.set_module_options({"default_grid_stride": False})


@wp.kernel
def frustum_keys_kernel(
    geometry: wp.array(dtype=Any),  # [B*N*D*HW * 3] of float32/float64: (x, y, z) of bin d at pixel hw
    D: wp.int32,
    HW: wp.int32,
    N: wp.int32,
    lo: Any,  # grid minimum (x, y, z), a 3-vector of the geometry's type
    hi: Any,  # grid maximum
    step: Any,  # cell size
    nx: wp.int32,
    ny: wp.int32,
    nz: wp.int32,
    n_cells: wp.int32,  # B * nz * ny * nx: the key of a point outside the grid
    keys: wp.array(dtype=wp.int32),  # [P] in ray order
):
    # keys[p] = the point's flat cell (ix = floor((x - xmin) / dx), kept iff min <= p < max on all axes; NaN is
    # outside), else n_cells; the arithmetic in the geometry's own type, as build_pool_plan's
    p = wp.tid()
    ray = p // D
    d = p - ray * D
    bn = ray // HW
    hw = ray - bn * HW
    g = ((bn * D + d) * HW + hw) * 3
    x = geometry[g]
    y = geometry[g + 1]
    z = geometry[g + 2]
    if x >= lo[0] and x < hi[0] and y >= lo[1] and y < hi[1] and z >= lo[2] and z < hi[2]:
        ix = wp.min(wp.max(int(wp.floor((x - lo[0]) / step[0])), 0), nx - 1)
        iy = wp.min(wp.max(int(wp.floor((y - lo[1]) / step[1])), 0), ny - 1)
        iz = wp.min(wp.max(int(wp.floor((z - lo[2]) / step[2])), 0), nz - 1)
        keys[p] = (((bn // N) * nz + iz) * ny + iy) * nx + ix
    else:
        keys[p] = n_cells


@wp.func
def _dot(a: wp.float32, b: wp.float32):
    return a * b


@wp.func
def _dot(a: wp.float64, b: wp.float64):
    return a * b


@wp.func
def _dot(a: wp.vec4f, b: wp.vec4f):
    return wp.dot(a, b)


@wp.func
def _depth_at(p: int, ray: int, D: int, HW: int):
    # the depth entry of point p (bin p - ray*D of ray's pixel): depth[(b*N + n) * D + d, hw]
    bn = ray // HW
    return (bn * D + (p - ray * D)) * HW + (ray - bn * HW)


_NO_LIMIT = wp.constant(2147483647)  # (every key of the forward's runs counts)


@wp.func
def _run_step(key: int, prev: int, limit: int, v: Any, row: Any, acc: Any, w: Any, r: Any, wzero: Any):
    # one point of a run sum, in order: a key other than the run's closes the run (its summed depths w times its row r
    # into acc, when its key is in [0, limit)) and starts the next one, with row `row`; v joins the run when its key is
    # below limit. Returns (acc, w, r, prev).
    if key != prev:
        if prev >= 0 and prev < limit:
            acc += r * w
        w = wzero
        prev = key
        r = row
    if key < limit:
        w += v
    return acc, w, r, prev


@wp.kernel
def frustum_order_kernel(
    sorted_points: wp.array(dtype=wp.int64),  # [P] the point indices sorted by key (torch.sort's indices)
    D: wp.int32,
    HW: wp.int32,
    order: wp.array2d(dtype=wp.int32),  # [2, P]: each sorted point's ray and depth entry
):
    o = wp.tid()
    p = wp.int32(sorted_points[o])
    ray = p // D
    order[0, o] = ray
    order[1, o] = _depth_at(p, ray, D, HW)


@wp.kernel
def frustum_ray_range_kernel(
    keys: wp.array(dtype=wp.int32),  # [P] in ray order
    D: wp.int32,
    n_cells: wp.int32,
    ray_lo: wp.array(dtype=wp.int32),  # [B*N*HW]: the ray's first bin inside the grid (0 when none is)
    ray_hi: wp.array(dtype=wp.int32),  # [B*N*HW]: one past its last bin inside the grid (0 when none is)
):
    # the stretch of bins the feature gradient walks: outside it every bin is outside the grid and adds nothing
    ray = wp.tid()
    base = ray * D
    lo = int(0)
    hi = int(0)  # 0 until the first bin inside the grid
    for d in range(D):
        if keys[base + d] < n_cells:
            if hi == 0:
                lo = d
            hi = d + 1
    ray_lo[ray] = lo
    ray_hi[ray] = hi


@wp.kernel
def frustum_fwd_kernel(
    depth: wp.array(dtype=Any),  # [B*N*D*HW] of T
    feat: wp.array(dtype=Any),  # [B*N*HW * per] rows of T or of 4-vectors of T
    order_ray: wp.array(dtype=wp.int32),  # [P] the points sorted by cell: their rays (order[0])
    order_depth: wp.array(dtype=wp.int32),  # [P] and their depth entries (order[1])
    cell_start: wp.array(dtype=wp.int32),  # [n_cells + 1]
    per: wp.int32,
    wzero: Any,
    zero: Any,
    out: wp.array(dtype=Any),  # [n_cells * per], every element written
):
    # one thread per (cell, row element): the cell's runs in order, each run's depths summed, times its feature row.
    # Four points per trip: their depths and feature rows are loaded before any is used (eight loads in flight
    # instead of a chain of dependent ones), then added in point order as one point per trip would.
    tid = wp.tid()
    c = tid // per
    q = tid - c * per
    acc = zero
    w = wzero
    f = zero  # the feature row of the run being summed
    prev = int(-1)
    o = cell_start[c]
    end = cell_start[c + 1]
    while o + 4 <= end:
        r0 = order_ray[o]
        r1 = order_ray[o + 1]
        r2 = order_ray[o + 2]
        r3 = order_ray[o + 3]
        v0 = type(wzero)(depth[order_depth[o]])
        v1 = type(wzero)(depth[order_depth[o + 1]])
        v2 = type(wzero)(depth[order_depth[o + 2]])
        v3 = type(wzero)(depth[order_depth[o + 3]])
        f0 = type(zero)(feat[r0 * per + q])
        f1 = type(zero)(feat[r1 * per + q])
        f2 = type(zero)(feat[r2 * per + q])
        f3 = type(zero)(feat[r3 * per + q])
        acc, w, f, prev = _run_step(r0, prev, _NO_LIMIT, v0, f0, acc, w, f, wzero)
        acc, w, f, prev = _run_step(r1, prev, _NO_LIMIT, v1, f1, acc, w, f, wzero)
        acc, w, f, prev = _run_step(r2, prev, _NO_LIMIT, v2, f2, acc, w, f, wzero)
        acc, w, f, prev = _run_step(r3, prev, _NO_LIMIT, v3, f3, acc, w, f, wzero)
        o += 4
    while o < end:
        ray = order_ray[o]
        acc, w, f, prev = _run_step(ray, prev, _NO_LIMIT, type(wzero)(depth[order_depth[o]]),
                                    type(zero)(feat[ray * per + q]), acc, w, f, wzero)
        o += 1
    if prev >= 0:
        acc += f * w
    out[tid] = out.dtype(acc)


@wp.kernel
def frustum_bwd_kernel(
    grad_out: wp.array(dtype=Any),  # [n_cells * per]
    depth: wp.array(dtype=Any),  # [B*N*D*HW] of T
    feat: wp.array(dtype=Any),  # [B*N*HW * per]
    keys: wp.array(dtype=wp.int32),  # [P] in ray order
    ray_lo: wp.array(dtype=wp.int32),  # [B*N*HW] first bin of each ray inside the grid (frustum_ray_range_kernel)
    ray_hi: wp.array(dtype=wp.int32),  # [B*N*HW] one past its last
    D: wp.int32,
    HW: wp.int32,
    per: wp.int32,
    n_cells: wp.int32,
    n_depth_threads: wp.int32,  # P (depth gradient wanted) or 0
    wzero: Any,
    zero: Any,
    grad_depth: wp.array(dtype=Any),  # [B*N*D*HW] of T, every element written (when wanted)
    grad_feat: wp.array(dtype=Any),  # [B*N*HW * per], every element written (when wanted)
):
    tid = wp.tid()
    if tid < n_depth_threads:
        # one thread per point; a run's first point computes dot(grad_out[cell], feat[ray]) for the whole run
        p = tid
        ray = p // D
        d = p - ray * D
        bn = ray // HW
        hw = ray - bn * HW
        key = keys[p]
        if key >= n_cells:
            grad_depth[(bn * D + d) * HW + hw] = grad_depth.dtype(0.0)
            return
        if d > 0:
            if keys[p - 1] == key:
                return
        dot = wzero
        go = key * per
        fo = ray * per
        q = int(0)
        while q + 4 <= per:  # four row elements a trip, their eight loads first, added in order
            a0 = type(zero)(grad_out[go + q])
            a1 = type(zero)(grad_out[go + q + 1])
            a2 = type(zero)(grad_out[go + q + 2])
            a3 = type(zero)(grad_out[go + q + 3])
            b0 = type(zero)(feat[fo + q])
            b1 = type(zero)(feat[fo + q + 1])
            b2 = type(zero)(feat[fo + q + 2])
            b3 = type(zero)(feat[fo + q + 3])
            dot += _dot(a0, b0)
            dot += _dot(a1, b1)
            dot += _dot(a2, b2)
            dot += _dot(a3, b3)
            q += 4
        while q < per:
            dot += _dot(type(zero)(grad_out[go + q]), type(zero)(feat[fo + q]))
            q += 1
        value = grad_depth.dtype(dot)
        dd = d
        while dd < D:
            if keys[ray * D + dd] != key:
                break
            grad_depth[(bn * D + dd) * HW + hw] = value
            dd += 1
        return
    # one thread per (ray, row element): the ray's runs along d, each run's depths summed, times grad_out[cell];
    # only the bins from the ray's first inside the grid to its last (the others add nothing and only close a run,
    # which the end of the walk does too)
    t = tid - n_depth_threads
    ray = t // per
    q = t - ray * per
    bn = ray // HW
    hw = ray - bn * HW
    # four bins a trip: their keys, depths and gradient rows loaded first (a bin outside the grid loads row 0 and
    # adds nothing), then summed in bin order as one bin per trip would
    acc = zero
    w = wzero
    r = zero  # the gradient row of the run being summed
    prev = int(-1)
    base = ray * D
    dbase = bn * D * HW + hw
    d = ray_lo[ray]
    end = ray_hi[ray]
    while d + 4 <= end:
        k0 = keys[base + d]
        k1 = keys[base + d + 1]
        k2 = keys[base + d + 2]
        k3 = keys[base + d + 3]
        v0 = type(wzero)(depth[dbase + d * HW])
        v1 = type(wzero)(depth[dbase + (d + 1) * HW])
        v2 = type(wzero)(depth[dbase + (d + 2) * HW])
        v3 = type(wzero)(depth[dbase + (d + 3) * HW])
        g0 = type(zero)(grad_out[wp.where(k0 < n_cells, k0, 0) * per + q])
        g1 = type(zero)(grad_out[wp.where(k1 < n_cells, k1, 0) * per + q])
        g2 = type(zero)(grad_out[wp.where(k2 < n_cells, k2, 0) * per + q])
        g3 = type(zero)(grad_out[wp.where(k3 < n_cells, k3, 0) * per + q])
        acc, w, r, prev = _run_step(k0, prev, n_cells, v0, g0, acc, w, r, wzero)
        acc, w, r, prev = _run_step(k1, prev, n_cells, v1, g1, acc, w, r, wzero)
        acc, w, r, prev = _run_step(k2, prev, n_cells, v2, g2, acc, w, r, wzero)
        acc, w, r, prev = _run_step(k3, prev, n_cells, v3, g3, acc, w, r, wzero)
        d += 4
    while d < end:
        key = keys[base + d]
        acc, w, r, prev = _run_step(key, prev, n_cells, type(wzero)(depth[dbase + d * HW]),
                                    type(zero)(grad_out[wp.where(key < n_cells, key, 0) * per + q]), acc, w, r, wzero)
        d += 1
    if prev >= 0 and prev < n_cells:
        acc += r * w
    grad_feat[t] = grad_feat.dtype(acc)
