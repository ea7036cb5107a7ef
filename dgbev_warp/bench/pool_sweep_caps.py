"""Kernel-only rows of :mod:`dgbev_warp.bench.pool_sweep` for the frustum plan's kernels and for register caps.

    python -m dgbev_warp.bench.pool_sweep [--device cuda] [--batch 8] --frustum [--max-registers 40,48,stride,stride40]
    python -m dgbev_warp.bench.pool_sweep [--device cuda] [--batch 8] --max-registers 40,48,stride,stride40

* ``frustum fwd``: the frustum plan's forward (one thread per cell and channel quad over the cell's points sorted by
  cell, runs summed on the way), as ``bev_pool`` launches it on that plan.
* ``frustum bwd``: its backward, one launch for both gradients (a thread per point for the depth gradient, then one
  per ray and channel quad for the feature gradient).
* ``cap N``: the same kernel compiled with ``cuda_max_registers=N`` (Warp's per-kernel ``__maxnreg__``), so that more
  threads fit an SM; ``--max-registers`` without ``--frustum`` times the plan path's forward sums (the op's schedule)
  and its backward's first launch (depth gradient, run weights, zeros) that way. The CPU ignores the cap: there the
  rows repeat the uncapped ones.
* ``stride`` / ``stride N``: the same kernel compiled with ``grid_stride=True`` (a grid-stride loop over 64-bit
  indices, Warp's default), uncapped or at cap N, against the op's own lean launches (``kernels/``: one thread per
  item, no loop). Every launch of these kernels covers its items with one thread each, so the loop never takes a
  second trip: the two differ only in registers and instructions a thread.

Every row's output is checked against the op's (``max|diff|``) before it is timed; a cap changes no arithmetic, so
the capped rows must match bit for bit.
"""
from __future__ import annotations

import torch
import warp as wp

from dgbev_warp.kernels import bev_pool as K
from dgbev_warp.kernels import frustum_pool as KF
from dgbev_warp.ops.bev_pool import bev_pool
from dgbev_warp.ops.frustum_plan import build_frustum_plan
from dgbev_warp.ops.plan_arrays import MAX_CHUNK, cell_schedule
from dgbev_warp.warp_runtime import to_warp, warp_stream

_CAPPED: dict = {}


Variant = tuple  # (cap: int | None, stride: bool)


def capped(kernel, cap: int | None, stride: bool = False):
    """``kernel`` itself (``cap`` None, not ``stride``), else the same Python function compiled with
    ``cuda_max_registers=cap`` and with (``stride``) or without the grid-stride loop, in a module of its own (made
    once per kernel and variant)."""
    if cap is None and not stride:
        return kernel
    key = (kernel.key, cap, stride)
    if key not in _CAPPED:
        opts = {"cuda_max_registers": cap} if cap is not None else {}
        _CAPPED[key] = wp.kernel(kernel.func, module="unique", grid_stride=stride, **opts)
    return _CAPPED[key]


def variant_label(variant: Variant) -> str:
    cap, stride = variant
    return ("stride" if stride else "") + ("" if cap is None else (" " if stride else "") + f"cap {cap}")


def parse_caps(text: str | None) -> list[Variant]:
    """``"32,stride,stride40"`` → ``[(32, False), (None, True), (40, True)]``: register counts in [16, 255] (what
    ``__maxnreg__`` accepts), each optionally after ``stride`` (a grid-stride loop)."""
    if not text:
        return []
    out = []
    for part in text.split(","):
        part = part.strip()
        stride = part.startswith("stride")
        digits = part[6:] if stride else part
        if digits and (not digits.isdigit() or not 16 <= int(digits) <= 255) or not (digits or stride):
            raise ValueError("--max-registers must be comma-separated register counts in [16, 255], each optionally "
                             f"prefixed by 'stride' (or 'stride' alone), got {text!r}")
        out.append((int(digits) if digits else None, stride))
    return out


def frustum_rows(dev, geom, grid, depth, feat, grad_out, rec, t, show, diff_of, caps) -> None:
    """The frustum plan's forward and backward kernels on ``geom``, as ``bev_pool`` launches them, uncapped and at
    each cap; ``grad_out [n_cells, C]`` cell-major."""
    plan = build_frustum_plan(geom, grid)
    B, N, D, fH, fW = plan.input_shape
    C = feat.shape[-1]
    per, n = C // 4, plan.num_cells
    v4 = lambda x: to_warp(x.reshape(-1, 4), wp.vec4f)  # noqa: E731
    d, f = depth.detach().requires_grad_(True), feat.detach().requires_grad_(True)
    ny, nx = plan.bev_shape[2], plan.bev_shape[3]
    out_op = bev_pool(d, f, plan)  # [B, C, ny, nx] (nz = 1)
    ref = out_op.permute(0, 2, 3, 1).reshape(n, C).detach()
    gd_ref, gf_ref = torch.autograd.grad(out_op, (d, f), grad_out.view(B, ny, nx, C).permute(0, 3, 1, 2))
    P = plan._keys.shape[0]
    print(f"  frustum plan: {P} points ({int(plan._cell_start[-1])} in the grid), {n} cells", flush=True)
    depth, feat = depth.detach(), feat.detach()
    stream = warp_stream(dev) if dev.type == "cuda" else None
    for variant in [(None, False), *caps]:
        label = "" if variant == (None, False) else ", " + variant_label(variant)
        out = torch.full((n, C), float("nan"), device=dev)
        cmd = rec(capped(KF.frustum_fwd_kernel, *variant), n * per,
                  [to_warp(depth.view(-1)), v4(feat), to_warp(plan._order[0]), to_warp(plan._order[1]),
                   to_warp(plan._cell_start), per, wp.float32(0.0), wp.vec4f(), v4(out)])
        cmd.launch(stream=stream)
        show(f"frustum fwd (cell x quad over its points){label}", t(lambda: cmd.launch(stream=stream)),
             diff_of(out, ref))
        gd, gf = torch.full_like(depth, float("nan")), torch.full_like(feat, float("nan"))
        cmd = rec(capped(KF.frustum_bwd_kernel, *variant), P + B * N * fH * fW * per,
                  [v4(grad_out), to_warp(depth.view(-1)), v4(feat), to_warp(plan._keys), to_warp(plan._ray_range[0]),
                   to_warp(plan._ray_range[1]), D, fH * fW, per, n, P,
                   wp.float32(0.0), wp.vec4f(), to_warp(gd.view(-1)), v4(gf)])
        cmd.launch(stream=stream)
        show(f"frustum bwd (point; ray x quad){label}", t(lambda: cmd.launch(stream=stream)),
             max(diff_of(gd, gd_ref), diff_of(gf, gf_ref)))


def first_bwd_launch(rec, kernel, plan, grad_out, feat, depth, run_order, grad_depth, w_f):
    """The plan path's first backward launch (``run_grad_depth_weight_vec4_kernel`` or a capped copy) as the op
    records it: the depth gradient of the runs in ``run_order``, the pixel-order run weights into ``w_f [R]``, zeros
    where no run reads, into ``grad_depth``."""
    runs = plan.runs()
    feat_runs, _ = plan.feat_runs()
    covered = plan._covered()
    R, quads = runs.shape[1], feat.shape[-1] // 4
    v4 = lambda x: to_warp(x.reshape(-1, 4), wp.vec4f)  # noqa: E731
    return rec(kernel, 2 * R + covered.shape[0],
               [v4(grad_out), v4(feat), to_warp(depth.view(-1)), to_warp(plan.ranks_depth), to_warp(runs),
                to_warp(run_order), to_warp(feat_runs[0]), to_warp(feat_runs[1]), to_warp(covered), quads, R, 0,
                to_warp(grad_depth.view(-1)), to_warp(w_f)])


def plan_cap_rows(dev, plan, depth, feat, grad_out, ref, gd_ref, w, rec, t, show, diff_of, sum_cmds, caps) -> None:
    """The plan path's forward sums (the op's schedule and kernel) and its backward's first launch, at each cap;
    ``w [R]`` the forward's run weights."""
    runs = plan.runs()
    R, C = runs.shape[1], feat.shape[-1]
    n_cells = ref.shape[0]
    stream = warp_stream(dev) if dev.type == "cuda" else None
    w_f = torch.empty(R, device=dev)
    run_order = torch.arange(R, dtype=torch.int32, device=dev)
    sched = cell_schedule(runs, MAX_CHUNK)
    for variant in [(None, False), *caps]:
        label = "uncapped" if variant == (None, False) else variant_label(variant)
        out = torch.zeros(n_cells, C, device=dev)
        cmds = sum_cmds(capped(K.run_sum_vec4_kernel, *variant), 4, feat, wp.vec4f, runs[3], sched, out, wp.vec4f,
                        weights=w)
        for c in cmds:
            c.launch(stream=stream)
        show(f"fwd sums, 4 ch/thread, max_chunk {MAX_CHUNK}, {label}",
             t(lambda: [c.launch(stream=stream) for c in cmds]), diff_of(out, ref))
        gd = torch.full_like(depth, float("nan"))
        cmd = first_bwd_launch(rec, capped(K.run_grad_depth_weight_vec4_kernel, *variant), plan, grad_out, feat, depth,
                               run_order, gd, w_f)
        cmd.launch(stream=stream)
        show(f"bwd launch 1 (depth grad, weights, zeros), {label}", t(lambda: cmd.launch(stream=stream)),
             diff_of(gd, gd_ref))
