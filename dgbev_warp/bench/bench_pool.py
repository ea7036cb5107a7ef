"""BEV pooling benchmark: Warp op vs the pure-torch reference, LSS's cumsum trick and BEVDet's BEVPoolv2, plus plan
building.

Setting (BEVDet-like nuScenes): N=6 cameras around the car (1600×900 images, fx≈1260, resized ×0.44 and cropped to a
704×256 network input), stride 16 → fH×fW = 16×44, D=112 depth bins 2..58 m step 0.5, C=80, 128×128 BEV grid
(the default :class:`~dgbev_warp.grid.BEVGrid`). Geometry from :func:`dgbev_warp.ops.frustum.frustum_points` with a
small random yaw/offset per sample so that samples differ.

Implementations (``impl``): ``torch_reference`` (``index_add`` of the ``[points, C]`` products), ``lss_cumsum``,
``warp`` (:func:`~dgbev_warp.ops.bev_pool.bev_pool`, the project's op, per dtype), ``warp_one_pass`` (the same with
``max_chunk = 0``), ``warp_bev_pool_v2`` (the project's drop-in :func:`~dgbev_warp.ops.bev_pool.bev_pool_v2` on
BEVDet's arrays, which checks them and builds its runs on every call; float32) and ``bevpoolv2`` (:mod:`dgbev_warp.bench.bevpoolv2_baseline`: BEVDet's CUDA algorithm, built
here at run time with nvcc, on the same plan's arrays; float16/bfloat16 inputs are converted to float32 as BEVDet's
op does, and its result is float32). Before it is timed, the baseline's output (and, for ``fwd+bwd``, both
gradients) is checked against the reference: the ``max|diff|`` is printed and kept as ``max_abs_err``. The
baseline needs CUDA and nvcc: elsewhere its rows are left out and one ``skipped`` entry says why.

Modes (``mode``, :mod:`dgbev_warp.bench.modes`): ``throughput`` (back-to-back calls, one sync per window),
``latency`` (one call, then a sync; CUDA only: on the CPU the two are one measurement) and ``graph`` (replays of
the call captured into a CUDA graph; the Warp rows, and the baseline's forward; its backward reads a count on the
host and cannot be captured). Plan builds (``op`` ``pool_plan``, latency): ``torch-sort`` (:func:`build_pool_plan`
with what a forward needs, ``build``, then the backward's arrays, ``build_bwd_arrays``), ``torch-sort-counts-first``
(the same with ``plan_arrays.COUNTS_FIRST``: one host read each instead of several, more launches), ``frustum``
(:func:`build_frustum_plan`) and ``bevdet_prepare`` (BEVDet's ``voxel_pooling_prepare_v2`` as torch ops). Each mode
is its own row; ``median_us`` is that mode's number, so the throughput rows carry what the rows of earlier trees
called ``median_us``.

Convention: rows are dicts ``op, impl, B, pass, dtype, mode, median_us, p10_us, p90_us, peak_extra_mb`` plus
``speedup`` (reference median / this median, same B, pass and mode; ``baseline`` names that reference,
``torch_reference``), ``iters``, ``inputs_mb`` (depth + feat) and
``result_mb`` (the output, plus the two input gradients for ``fwd+bwd``), so that ``peak_extra_mb - result_mb`` is
the op's scratch; pooling rows carry ``floor_mb`` (:func:`floor_mb`: the bytes the pass must move at least) and
``floor_us`` (that at the card's peak memory bandwidth, :data:`HBM_GBPS`; None on a CPU or an unlisted card). ``warp_bev_pool_v2`` rows carry ``vs_plan`` (this median / the float32 ``warp`` row's: what the
drop-in's per-call checks and run building cost over the plan path). Warp rows also carry ``vs_bevpoolv2`` (this median / the baseline's median, same B, pass, dtype
and mode: below 1 the project's op is faster), graph rows ``max_abs_diff`` (replay against an eager call) and
baseline rows ``max_abs_err``. An entry with ``skipped`` (a reason) instead of timings stands for rows not measured.
"""
from __future__ import annotations

import math
import os

import torch

from dgbev_warp.bench import bevpoolv2_baseline, modes
from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops import plan_arrays
from dgbev_warp.ops.bev_pool import bev_pool, bev_pool_v2
from dgbev_warp.ops.frustum_plan import build_frustum_plan
from dgbev_warp.ops.pool_plan import build_pool_plan
from dgbev_warp.reference.bev_pool import bev_pool_cumsum, bev_pool_plan_reference

N_CAM, D_BINS, FH, FW, C, STRIDE = 6, (2.0, 58.0, 0.5), 16, 44, 80, 16
CAM_YAWS_DEG = (0.0, -55.0, 55.0, 180.0, -110.0, 110.0)  # front, front-right, front-left, back, back-right, back-left


def nuscenes_like_cameras(B: int, device: torch.device, seed: int = 0):
    """intrinsics [B,N,3,3], sensor2ego [B,N,4,4], img_aug [B,N,3,3], bev_aug [B,4,4] (float32)."""
    gen = torch.Generator().manual_seed(seed)
    K = torch.tensor([[1260.0, 0.0, 800.0], [0.0, 1260.0, 450.0], [0.0, 0.0, 1.0]])
    scale, crop_top = 0.44, 900 * 0.44 - 256  # 1600×900 → 704×396 → crop rows to 704×256
    aug = torch.tensor([[scale, 0.0, 0.0], [0.0, scale, -crop_top], [0.0, 0.0, 1.0]])
    cam_to_ego = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # OpenCV camera looking along +x
    s2e = torch.zeros(B, N_CAM, 4, 4)
    for b in range(B):
        for n, yaw in enumerate(CAM_YAWS_DEG):
            a = math.radians(yaw) + 0.02 * float(torch.randn((), generator=gen))
            rz = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
            s2e[b, n, :3, :3] = rz @ cam_to_ego
            s2e[b, n, :3, 3] = torch.tensor([1.0 + 0.8 * math.cos(a), 0.8 * math.sin(a), 1.6])
            s2e[b, n, 3, 3] = 1.0
    bev = torch.eye(4).repeat(B, 1, 1)
    for b in range(B):
        a = 0.2 * float(torch.rand((), generator=gen)) - 0.1
        bev[b, :2, :2] = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    expand = lambda t: t.expand(B, N_CAM, 3, 3).contiguous().to(device)  # noqa: E731
    return expand(K), s2e.to(device), expand(aug), bev.to(device)


def geometry(B: int, device: torch.device) -> torch.Tensor:
    """[B, 6, 112, 16, 44, 3] augmented-ego points."""
    bins = torch.arange(*D_BINS, device=device)  # [112]
    K, s2e, aug, bev = nuscenes_like_cameras(B, device)
    try:
        from dgbev_warp.ops.frustum import frustum_points
    except ImportError:  # pragma: no cover - the frustum op is another module; fall back to plain torch
        frustum_points = None
    if frustum_points is not None:
        return frustum_points(K, s2e, aug, bev, (FH, FW), STRIDE, bins)
    v, u = torch.meshgrid(torch.arange(FH, device=device), torch.arange(FW, device=device), indexing="ij")
    pix = torch.stack([(u + 0.5) * STRIDE - 0.5, (v + 0.5) * STRIDE - 0.5, torch.ones_like(u, dtype=torch.float)], -1)
    p = torch.einsum("bnij,hwj->bnhwi", torch.linalg.inv(aug), pix.float())
    rays = torch.einsum("bnij,bnhwj->bnhwi", torch.linalg.inv(K), p / p[..., 2:3])  # [B,N,fH,fW,3], z = 1
    cam = rays[:, :, None] * bins.view(1, 1, -1, 1, 1, 1)  # [B,N,D,fH,fW,3]
    m = bev[:, None, :3, :3] @ s2e[:, :, :3, :]  # [B,N,3,4]
    m[..., 3] += bev[:, None, :3, 3]
    return torch.einsum("bnij,bndhwj->bndhwi", m[..., :3], cam) + m[:, :, None, None, None, :, 3]


def bevdet_prepare(geom: torch.Tensor, grid: BEVGrid):
    """The arrays of BEVDet's ``voxel_pooling_prepare_v2`` from the frustum ``geom [B, N, D, fH, fW, 3]``, by its
    algorithm as torch ops (the baseline's plan build): every point's cell by truncation (``.long()``), the points
    inside kept by boolean indexing, sorted by cell (``argsort``, not stable), the interval starts found with
    ``torch.where``. Returns ``(ranks_depth, ranks_feat, ranks_bev, interval_starts, interval_lengths)``, int32."""
    B, N, D, fH, fW, _ = geom.shape
    dev = geom.device
    P = B * N * D * fH * fW
    ranks_depth = torch.arange(P, dtype=torch.int32, device=dev)
    ranks_feat = torch.arange(P // D, dtype=torch.int32, device=dev).view(B, N, 1, fH, fW).expand(B, N, D, fH, fW)
    ranks_feat = ranks_feat.flatten()
    lo = torch.tensor([grid.xbound[0], grid.ybound[0], grid.zbound[0]], device=dev)
    step = torch.tensor([grid.xbound[2], grid.ybound[2], grid.zbound[2]], device=dev)
    size = torch.tensor([grid.nx, grid.ny, grid.nz], device=dev)
    coor = ((geom - lo) / step).long().view(P, 3)
    b = torch.arange(B, device=dev).view(B, 1).expand(B, P // B).reshape(P)
    kept = ((coor >= 0) & (coor < size)).all(1)
    coor, b, ranks_depth, ranks_feat = coor[kept], b[kept], ranks_depth[kept], ranks_feat[kept]
    ranks_bev = ((b * grid.nz + coor[:, 2]) * grid.ny + coor[:, 1]) * grid.nx + coor[:, 0]
    order = ranks_bev.argsort()
    ranks_bev, ranks_depth, ranks_feat = ranks_bev[order], ranks_depth[order], ranks_feat[order]
    new = torch.ones(ranks_bev.shape[0], dtype=torch.bool, device=dev)
    new[1:] = ranks_bev[1:] != ranks_bev[:-1]
    starts = torch.where(new)[0].int()
    lengths = torch.empty_like(starts)
    lengths[:-1] = starts[1:] - starts[:-1]
    lengths[-1] = ranks_bev.shape[0] - starts[-1]
    return (ranks_depth.contiguous(), ranks_feat.contiguous(), ranks_bev.int().contiguous(), starts.contiguous(),
            lengths.contiguous())


# peak memory bandwidth of the cards the bench runs on, GB/s (NVIDIA's data sheets), by a part of torch's device name
HBM_GBPS = (("H200", 4800.0), ("H100 NVL", 3900.0), ("H100 PCIe", 2000.0), ("H100", 3350.0),
            ("A100-SXM4-80GB", 2039.0), ("A100", 1555.0))


def hbm_gbps(device: torch.device) -> float | None:
    """The peak memory bandwidth of ``device`` from :data:`HBM_GBPS` (None for a CPU or a card not listed)."""
    if device.type != "cuda":
        return None
    name = torch.cuda.get_device_name(device)
    return next((gbps for part, gbps in HBM_GBPS if part in name), None)


def floor_mb(pas: str, inputs_mb: float, result_mb: float) -> float:
    """What a pooling pass must move through memory at least, MB: the forward reads depth and feat (``inputs_mb``) and
    writes the output (``result_mb``); forward+backward (``result_mb`` = output + the two input gradients) also reads
    the output's gradient, depth and feat and writes the two gradients: inputs + 2 × result."""
    return inputs_mb + (2 * result_mb if pas == "fwd+bwd" else result_mb)


def _mb(*ts) -> float:
    return sum(t.numel() * t.element_size() for t in ts) / 2**20


def _dt(dtype: torch.dtype) -> str:
    return str(dtype).replace("torch.", "")


def _cells(x: torch.Tensor) -> torch.Tensor:
    """BEVDet's ``[B, C, Z, Y, X]`` as ``bev_pool``'s ``[B, Z*C, Y, X]`` (channel ``z*C + c``)."""
    return torch.cat(x.unbind(2), 1)


def _max_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.detach().float() - b.detach().float()).abs().max()) if a.numel() else 0.0


def check_baseline(depth: torch.Tensor, feat: torch.Tensor, plan, args: tuple, grad: torch.Tensor | None) -> dict:
    """``max|diff|`` of the BEVPoolv2 baseline against the torch reference on the same inputs: the output, and with
    ``grad`` both input gradients. The reference sums in float32 from the inputs as given (rounded to their dtype),
    which is what the baseline computes."""
    d_ref = depth.detach().float().requires_grad_(grad is not None)
    f_ref = feat.detach().float().requires_grad_(grad is not None)
    d = depth.detach().requires_grad_(grad is not None)
    f = feat.detach().requires_grad_(grad is not None)
    with torch.set_grad_enabled(grad is not None):
        ref = bev_pool_plan_reference(d_ref, f_ref, plan)
        out = _cells(bevpoolv2_baseline.bevpoolv2(d, f, *args))
    errs = {"out": _max_diff(out, ref)}
    if grad is not None:
        g_ref = torch.autograd.grad(ref, (d_ref, f_ref), grad.float())
        g = torch.autograd.grad(out, (d, f), grad.float())
        errs["grad_depth"] = _max_diff(g[0], g_ref[0])
        errs["grad_feat"] = _max_diff(g[1], g_ref[1])
    return errs


GRAPH_IMPLS = ("warp", "warp_one_pass", "warp_frustum", "warp_bev_pool_v2", "bevpoolv2")  # timed as CUDA-graph replays too (bevpoolv2: forward only)
BASELINE_BWD_NOT_CAPTURABLE = ("bevpoolv2's backward finds the feature intervals with torch.where on every call (a "
                               "host read of their count): not capturable into a CUDA graph")


def _recover_after_capture(device: torch.device) -> None:
    """After a failed capture: wait for the device and say whether it still works (a capture invalidated by an
    unsafe call leaves the stream usable; a sticky error does not, and the bench should stop here)."""
    try:
        torch.cuda.synchronize(device)
        torch.zeros(1, device=device).add_(1).item()
    except Exception as e:  # noqa: BLE001
        raise RuntimeError(f"the CUDA device is unusable after a failed graph capture: {e}") from e


def run(device: torch.device, quick: bool) -> list[dict]:
    device = torch.device(device)
    cuda = device.type == "cuda"
    # DGBEV_BENCH_BATCHES="1,8": the batch sizes of a full run (default 1, 4, 8)
    batches = (1,) if quick else tuple(int(b) for b in os.environ.get("DGBEV_BENCH_BATCHES", "1,4,8").split(","))
    # warm-up calls, latency calls, throughput windows (calls x windows), seconds at most per (impl, pass, mode)
    warmup, lat_iters, (n, reps), budget = (2, 10, (3, 3), 1.0) if quick else (5, 50, (20, 10), 2.0)
    timed_modes = ("throughput", "latency") if cuda else ("throughput",)  # the CPU: latency = throughput
    dtypes = [torch.float32, torch.float16, torch.bfloat16]
    rows: list[dict] = []
    gbps = hbm_gbps(device)

    def add(op, impl, B, pas, dtype, mode, stats, inputs_mb, result_mb, ref=None, **extra):
        row = {"op": op, "impl": impl, "B": B, "pass": pas, "dtype": _dt(dtype), "mode": mode, **stats,
               "inputs_mb": round(inputs_mb, 2), "result_mb": round(result_mb, 2), **extra}
        row["speedup"] = (ref / stats["median_us"]) if ref else None
        row["baseline"] = "torch_reference" if op == "bev_pool" else None
        if op == "bev_pool":  # the memory floor of the pass (on a card of known bandwidth, in µs too)
            row["floor_mb"] = round(floor_mb(pas, inputs_mb, result_mb), 2)
            row["floor_us"] = round(row["floor_mb"] * 2**20 / (gbps * 1e3), 1) if gbps else None
        rows.append(row)
        return row

    def skip(impl, reason, **where):
        print(" ".join(["skipped: bev_pool", impl, *(f"{k}={v}" for k, v in where.items())]) + f": {reason}", flush=True)
        rows.append({"op": "bev_pool", "impl": impl, **where, "skipped": reason})

    def timed(mode, fn):
        if mode == "latency":
            return modes.latency(fn, device, warmup=warmup, iters=lat_iters, budget_s=budget)
        return modes.throughput(fn, device, warmup=warmup, n=n, reps=reps, budget_s=budget)

    base_reason = bevpoolv2_baseline.unavailable_reason(device)
    if base_reason is not None:
        skip("bevpoolv2", base_reason)
    elif cuda:
        print(f"bevpoolv2 baseline built with {bevpoolv2_baseline.nvcc_version()}", flush=True)
        skip("bevpoolv2", BASELINE_BWD_NOT_CAPTURABLE, **{"pass": "fwd+bwd", "mode": "graph"})
    grid = BEVGrid()
    for B in batches:
        geom = geometry(B, device)
        # the plan with what a forward needs (the sort, its runs and their schedule), then the backward's runs; by
        # the builders' default algorithm (reads per array) and counting first (plan_arrays.COUNTS_FIRST)
        for impl, counts_first in (("torch-sort", False), ("torch-sort-counts-first", True)):
            plan_arrays.COUNTS_FIRST = counts_first
            try:
                plan = build_pool_plan(geom, grid)
                st = modes.latency(lambda: build_pool_plan(geom, grid).schedule(), device, warmup=warmup,
                                   iters=lat_iters)
                add("pool_plan", impl, B, "build", torch.float32, "latency", st, _mb(geom),
                    _mb(plan.ranks, plan.runs()))
                rows[-1].update(points_in_grid=plan.num_points, cells_hit=plan.num_intervals,
                                points_total=geom[..., 0].numel(), runs=int(plan.runs().shape[1]))

                def rebuild_feat_runs():
                    plan._cache.pop("feat_runs", None)
                    return plan.feat_runs()

                st = modes.latency(rebuild_feat_runs, device, warmup=warmup, iters=lat_iters)
                add("pool_plan", impl, B, "build_bwd_arrays", torch.float32, "latency", st, _mb(geom),
                    _mb(plan.feat_runs()[0]))
            finally:
                plan_arrays.COUNTS_FIRST = False
        plan = build_pool_plan(geom, grid)
        st = modes.latency(lambda: build_frustum_plan(geom, grid), device, warmup=warmup, iters=lat_iters)
        add("pool_plan", "frustum", B, "build", torch.float32, "latency", st, _mb(geom), 0.0)
        st = modes.latency(lambda: bevdet_prepare(geom, grid), device, warmup=warmup, iters=lat_iters)
        add("pool_plan", "bevdet_prepare", B, "build", torch.float32, "latency", st, _mb(geom), 0.0)
        plan.schedule()
        plan_one_pass = build_pool_plan(geom, grid, max_chunk=0)
        fplan = build_frustum_plan(geom, grid)
        g = torch.Generator(device=device).manual_seed(B)
        depth32 = torch.rand(B, N_CAM, len(torch.arange(*D_BINS)), FH, FW, device=device, generator=g).softmax(2)
        feat32 = torch.randn(B, N_CAM, FH, FW, C, device=device, generator=g)
        base_args = bevpoolv2_baseline.plan_args(plan, C) if base_reason is None else None

        def baseline(d, f, _p):  # BEVDet's [B, C, Z, Y, X] viewed [B, C*Z, Y, X] (a view; Z = 1 here)
            return bevpoolv2_baseline.bevpoolv2(d, f, *base_args).flatten(1, 2)

        for pas in ("fwd", "fwd+bwd"):
            impls = [("torch_reference", torch.float32, bev_pool_plan_reference),
                     ("lss_cumsum", torch.float32, bev_pool_cumsum)]
            impls += [("warp", dt, bev_pool) for dt in dtypes]
            # the same op with every cell's runs summed in one pass (max_chunk=0), against the default chunked one
            impls += [("warp_one_pass", torch.float32, lambda d, f, _p: bev_pool(d, f, plan_one_pass))]
            # the frustum plan (every point kept, no host read to build or use)
            impls += [("warp_frustum", torch.float32, lambda d, f, _p: bev_pool(d, f, fplan))]
            # the drop-in on BEVDet's arrays: [B, C, Z, Y, X] viewed [B, C*Z, Y, X] (Z = 1 here)
            v2_args = bevpoolv2_baseline.plan_args(plan, C)
            impls += [("warp_bev_pool_v2", torch.float32,
                       lambda d, f, _p, a=v2_args: bev_pool_v2(d, f, *a).flatten(1, 2))]
            if base_args is not None:
                impls += [("bevpoolv2", dt, baseline) for dt in dtypes]
            ref_us: dict[str, float] = {}
            first = len(rows)
            for impl, dt, fn in impls:
                depth = depth32.to(dt).requires_grad_(pas == "fwd+bwd")
                feat = feat32.to(dt).requires_grad_(pas == "fwd+bwd")
                out_dt = torch.float32 if impl == "bevpoolv2" else dt
                out_mb = B * C * grid.ny * grid.nx * out_dt.itemsize / 2**20
                grad = None
                if pas == "fwd":
                    def call(fn=fn, depth=depth, feat=feat):
                        with torch.no_grad():
                            return fn(depth, feat, plan)
                    res_mb = out_mb
                else:
                    # from the bench's own generator: a capture that failed below may leave torch's default
                    # CUDA generator marked as capturing, and every later draw from it raises
                    grad = torch.randn(B, C, grid.ny, grid.nx, device=device, generator=g).to(out_dt)

                    def call(fn=fn, depth=depth, feat=feat, grad=grad):
                        return torch.autograd.grad(fn(depth, feat, plan), (depth, feat), grad)
                    res_mb = out_mb + _mb(depth, feat)
                extra = {}
                if impl == "bevpoolv2":
                    errs = check_baseline(depth, feat, plan, base_args, grad)
                    print(f"bevpoolv2 check B={B} {pas} {_dt(dt)}: max|diff| against the reference: "
                          + ", ".join(f"{k} {v:.3g}" for k, v in errs.items()), flush=True)
                    extra = {"max_abs_err": max(errs.values()), "compute_dtype": "float32"}
                for mode in timed_modes:
                    st = timed(mode, call)
                    row = add("bev_pool", impl, B, pas, dt, mode, st, _mb(depth, feat), res_mb, ref=ref_us.get(mode),
                              **extra)
                    if impl == "torch_reference":
                        ref_us[mode] = st["median_us"]
                        row["speedup"] = 1.0
                if cuda and impl in GRAPH_IMPLS and not (impl == "bevpoolv2" and pas == "fwd+bwd"):
                    # global, then relaxed (allows e.g. an allocation inside the call), then global with the cycle collector off
                    cap, error_mode, failed = modes.capture_or_explain(call, device, warmup,
                                                                       lambda: _recover_after_capture(device))
                    if cap is None:
                        skip(impl, "CUDA graph capture failed (" + "; ".join(failed) + ")", B=B, **{"pass": pas},
                             dtype=_dt(dt), mode="graph")
                        continue
                    extra_graph = {"capture_error_mode": error_mode}
                    if failed:
                        extra_graph["capture_failed"] = failed
                    outs = cap.output if isinstance(cap.output, tuple) else (cap.output,)
                    for o in outs:  # a replay must write them: what the capture left there is not the answer
                        o.detach().zero_()
                    cap.graph.replay()
                    eager = call()
                    eager = eager if isinstance(eager, tuple) else (eager,)
                    diff = max(_max_diff(a, b) for a, b in zip(outs, eager))
                    st = modes.graph_replay(cap, device, n=n, reps=reps, budget_s=budget)
                    add("bev_pool", impl, B, pas, dt, "graph", st, _mb(depth, feat), res_mb, max_abs_diff=diff,
                        **extra, **extra_graph)
                    del cap, outs, eager
            # the project's op against the baseline: same B, pass, dtype and mode
            base = {(r["dtype"], r["mode"]): r["median_us"] for r in rows[first:]
                    if r.get("impl") == "bevpoolv2" and "median_us" in r}
            for r in rows[first:]:
                if r["impl"].startswith("warp") and "median_us" in r and (r["dtype"], r["mode"]) in base:
                    r["vs_bevpoolv2"] = r["median_us"] / base[(r["dtype"], r["mode"])]
            plan_us = {r["mode"]: r["median_us"] for r in rows[first:]
                       if r.get("impl") == "warp" and r.get("dtype") == "float32" and "median_us" in r}
            for r in rows[first:]:
                if r.get("impl") == "warp_bev_pool_v2" and r.get("mode") in plan_us and "median_us" in r:
                    r["vs_plan"] = r["median_us"] / plan_us[r["mode"]]
        rows.extend(train_step_rows(B, geom, grid, depth32, feat32, base_reason is None, timed, timed_modes, device))
    print_ratios(rows)
    return rows


def train_step_rows(B, geom, grid, depth32, feat32, with_baseline: bool, timed, timed_modes, device) -> list[dict]:
    """A training step's pooling, float32: the plan built from the step's geometry, then forward and backward.
    ``bevpoolv2``: BEVDet's prepare + its op; ``warp_bev_pool_v2``: the same prepare + the drop-in; ``warp``:
    ``build_pool_plan`` + ``bev_pool``; ``warp_frustum``: ``build_frustum_plan`` + ``bev_pool`` (the model's)."""
    d = depth32.requires_grad_(True)
    f = feat32.requires_grad_(True)
    g = torch.randn(B, C, grid.ny, grid.nx, device=device)

    def shape5():
        return (B, grid.nz, grid.ny, grid.nx, C)

    steps = {
        "warp": lambda: torch.autograd.grad(bev_pool(d, f, build_pool_plan(geom, grid)), (d, f), g),
        "warp_frustum": lambda: torch.autograd.grad(bev_pool(d, f, build_frustum_plan(geom, grid)), (d, f), g),
    }

    def v2_step(op):
        rd, rf, rb, s, ln = bevdet_prepare(geom, grid)
        return torch.autograd.grad(op(d, f, rd, rf, rb, shape5(), s, ln).flatten(1, 2), (d, f), g)

    steps["warp_bev_pool_v2"] = lambda: v2_step(bev_pool_v2)
    if with_baseline:
        steps["bevpoolv2"] = lambda: v2_step(bevpoolv2_baseline.bevpoolv2)
    out = []
    for impl, fn in steps.items():
        for mode in timed_modes:
            st = timed(mode, fn)
            out.append({"op": "train_step", "impl": impl, "B": B, "pass": "prepare+fwd+bwd", "dtype": "float32",
                        "mode": mode, **st, "baseline": "bevpoolv2" if with_baseline else None})
    base = {r["mode"]: r["median_us"] for r in out if r["impl"] == "bevpoolv2"}
    for r in out:
        r["speedup"] = base[r["mode"]] / r["median_us"] if r["mode"] in base else None
    return out


def ratio_table(rows: list[dict]) -> list[dict]:
    """Per (B, pass, dtype): the project's op (``warp``) over the baseline (``bevpoolv2``), median time ratios per
    mode, and the project's graph replay over the baseline's throughput (what a training step runs today)."""
    med = {(r["impl"], r["B"], r["pass"], r["dtype"], r["mode"]): r["median_us"] for r in rows
           if r.get("op") == "bev_pool" and "median_us" in r}
    out = []
    for (impl, B, pas, dt, mode), us in med.items():
        if impl != "bevpoolv2" or mode != "throughput":
            continue
        entry = {"B": B, "pass": pas, "dtype": dt}
        for m in ("throughput", "latency", "graph"):
            w, b = med.get(("warp", B, pas, dt, m)), med.get(("bevpoolv2", B, pas, dt, m))
            entry[m] = w / b if w and b else None
        w = med.get(("warp", B, pas, dt, "graph"))
        entry["graph_vs_throughput"] = w / us if w else None
        out.append(entry)
    return out


def print_ratios(rows: list[dict]) -> None:
    table = ratio_table(rows)
    if not table:
        return
    cols = ("B", "pass", "dtype", "throughput", "latency", "graph", "graph_vs_throughput")
    print("project/baseline: warp median / bevpoolv2 median, same card and process (below 1: the project's op is "
          "faster; graph_vs_throughput: warp graph replay / bevpoolv2 back-to-back calls)")
    print(" | ".join(cols))
    for e in table:
        print(" | ".join(f"{e[c]:.2f}" if isinstance(e[c], float) else str(e[c] if e[c] is not None else "-")
                         for c in cols))
    print(flush=True)
