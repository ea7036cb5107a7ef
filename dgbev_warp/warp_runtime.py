"""Shared Warp runtime plumbing: one-time init, torch-device → Warp-device mapping, launching on torch's stream.

Every op in ``dgbev_warp.ops`` launches its kernels through :func:`launch` so that

* Warp is initialised once, quietly;
* a kernel runs on the Warp device that matches the torch tensor's device (``cpu`` or ``cuda:N``);
* on CUDA the launch is enqueued on PyTorch's *current* stream (no implicit synchronisation, correct ordering with
  surrounding torch work and CUDA graphs).
"""
from __future__ import annotations

import copy
import ctypes
import functools
import math
import os
import threading
import typing

import torch
import warp as wp

from dgbev_warp.graph_modes import traced


# printed by Warp's native library (to file descriptor 2) on every machine without an NVIDIA driver
_NO_DRIVER = "Could not find or load the NVIDIA CUDA driver"


@functools.lru_cache(maxsize=1)
def init() -> None:
    """Initialise Warp once, quietly: no banner or module-load lines, and without an NVIDIA driver no
    "could not find the CUDA driver" line (CPU execution is what such a machine is for). Other warnings stay;
    ``DGBEV_WARP_VERBOSE=1`` shows everything."""
    if os.environ.get("DGBEV_WARP_VERBOSE", "0") == "1":
        wp.init()
        return
    # Warp >= 1.10 uses log_level (older releases: quiet); keep warnings, drop the banner and module-load lines.
    if hasattr(wp, "LOG_WARNING") and hasattr(wp.config, "log_level"):
        wp.config.log_level = wp.LOG_WARNING
    else:
        wp.config.quiet = True
    _without_driver_warning(wp.init)


def _without_driver_warning(fn) -> None:
    """Run ``fn`` with file descriptor 2 captured, then pass on what it wrote except the no-driver line."""
    import sys
    import tempfile

    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no real stderr descriptor (an embedded interpreter): nothing to filter
        fn()
        return
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            fn()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read().decode(errors="replace")
            kept = "".join(line for line in text.splitlines(keepends=True) if _NO_DRIVER not in line)
            if kept:
                sys.stderr.write(kept)
                sys.stderr.flush()


def warp_device(device: torch.device) -> str:
    """Warp device alias for a torch device."""
    init()
    if device.type == "cpu":
        return "cpu"
    if device.type == "cuda":
        index = device.index if device.index is not None else torch.cuda.current_device()
        return f"cuda:{index}"
    raise ValueError(f"dgbev_warp ops run on cpu or cuda tensors, got device {device}")


functorch_wrapped = torch._C._functorch.is_functorch_wrapped_tensor  # vmap / grad / jvp wrappers


def to_warp(t: torch.Tensor, dtype=None, requires_grad: bool = False) -> wp.array:
    """Zero-copy view of a contiguous torch tensor as a Warp array (the caller keeps ``t`` alive). A tensor that a
    ``torch.func`` transform wraps (``vmap``, ``grad``, ``jvp``) has no memory of its own to view: refused."""
    init()
    if functorch_wrapped(t):
        raise RuntimeError("a tensor wrapped by a torch.func transform (vmap, grad, jvp) reached a Warp kernel, which "
                           "cannot read it: call the op with backend='torch' (the reference) inside torch.func "
                           "transforms")
    return wp.from_torch(t, dtype=dtype, requires_grad=requires_grad)


_STREAMS: dict[tuple[int, int], wp.Stream] = {}  # (device index, torch stream id) -> its Warp wrapper
# torch's own lookup of the current stream, which torch.cuda.current_stream wraps in a new Stream object per call:
# (stream id, device index, device type)
_CURRENT_STREAM = getattr(torch._C, "_cuda_getCurrentStream", None)


def warp_stream(device: torch.device) -> wp.Stream:
    """The Warp wrapper of torch's current CUDA stream on ``device``, made once per stream and then reused (instead of
    a new ``wp.Stream`` object per launch)."""
    index = device.index if device.index is not None else torch.cuda.current_device()
    if _CURRENT_STREAM is None:
        ts = torch.cuda.current_stream(index)
        key = (index, ts.stream_id)
    else:
        ts, key = None, (index, _CURRENT_STREAM(index)[0])
    stream = _STREAMS.get(key)
    if stream is None:
        ts = ts if ts is not None else torch.cuda.current_stream(index)
        stream = _STREAMS[key] = wp.stream_from_torch(ts)  # keeps a reference to ts, so the handle stays valid
    return stream


# (kernel, Warp device, thread, argument signature) -> a recorded wp.Launch whose parameters are re-set per call
_LAUNCHES: dict[tuple, object] = {}
_LAUNCHES_MAX = 512
_RECORD_LOCK = threading.Lock()


class Typed(typing.NamedTuple):
    """A tensor passed to a kernel as an array of ``dtype`` (a Warp vector/matrix type): its last dimension(s) are
    absorbed into the element, e.g. ``Typed(t.view(-1, 4), wp.vec4f)`` is a 1-D array of 4-vectors."""
    tensor: torch.Tensor
    dtype: object


try:  # the kernel-side array struct (Warp keeps it in its private types module)
    from warp._src.types import array_t as _ArrayT
except ImportError:  # older Warp releases
    _ArrayT = getattr(wp.types, "array_t", None)

# (pointer, shape, strides, element dims, element size) -> its kernel-side array struct: the plan's index tensors are
# the same every call and the caching allocator hands back the same blocks, so most arguments hit. A struct holds
# only these numbers (no reference to the tensor), so a stale entry can only be reused for an equal tensor view.
_STRUCTS: dict[tuple, object] = {}
_STRUCTS_MAX = 4096


def _array_ctype(t: torch.Tensor, element_dims: int = 0):
    """The kernel-side array struct of a tensor (pointer, shape, byte strides); holds no reference to ``t``. The last
    ``element_dims`` dimensions form the element (a vector or matrix, contiguous)."""
    shape, stride = t.shape, t.stride()
    key = (t.data_ptr(), shape, stride, element_dims, t.element_size())
    struct = _STRUCTS.get(key)
    if struct is None:
        size = key[4]
        nd = t.dim() - element_dims
        struct = _ArrayT(data=key[0], grad=0, ndim=nd, shape=shape[:nd], strides=[st * size for st in stride[:nd]])
        if len(_STRUCTS) >= _STRUCTS_MAX:
            _STRUCTS.clear()
        _STRUCTS[key] = struct
    return struct


# ctypes that a Python int/float/bool argument is written into as it is. Warp packs float16 scalars as their bit
# pattern in a c_uint16, so unsigned 16-bit (and anything else) keeps going through Warp's own conversion.
_PLAIN_SCALARS = (ctypes.c_int32, ctypes.c_int64, ctypes.c_uint32, ctypes.c_uint64, ctypes.c_float, ctypes.c_double,
                  ctypes.c_bool, ctypes.c_int8, ctypes.c_uint8, ctypes.c_int16)


def _record(kernel, dim, inputs, wdev: str):
    """The first launch of a signature: through ``wp.launch`` (overload resolution, argument checks), recorded.

    The recorded launch also keeps the dims it was last set to (``_dgbev_dim``) and which of its parameters are
    plain ctypes scalars that a Python number can be written into directly (``_dgbev_plain``)."""
    args = [to_warp(x.tensor, dtype=x.dtype) if isinstance(x, Typed) else to_warp(x) if isinstance(x, torch.Tensor)
            else x for x in inputs]
    with _RECORD_LOCK:  # one recording at a time: the first also loads the module (not safe to race on the CPU)
        cmd = wp.launch(kernel, dim=dim, inputs=args, device=wdev, record_cmd=True)
        if len(_LAUNCHES) >= _LAUNCHES_MAX:
            _LAUNCHES.clear()
    cmd._dgbev_dim = dim
    cmd._dgbev_plain = tuple(type(p) in _PLAIN_SCALARS and type(x) in (int, float, bool)
                             for p, x in zip(cmd.params[1:], inputs))
    return cmd


def _signature(inputs) -> tuple:
    """What selects a kernel's overload and its recorded parameter types: per argument its Warp element type and the
    tensor's dtype and rank, or the Python type of a scalar."""
    sig = []
    for x in inputs:
        if isinstance(x, Typed):
            sig.append((x.dtype, x.tensor.dtype, x.tensor.dim()))
        elif isinstance(x, torch.Tensor):
            sig.append((x.dtype, x.dim()))
        elif isinstance(x, wp.array):
            sig.append((wp.array, x.dtype, x.ndim))
        else:
            sig.append(type(x))
    return tuple(sig)


# (kernel, Warp device, thread, signature) -> the first recorded wp.Launch of that signature, copied for every later
# binding (:func:`_record_copy`) instead of going through wp.launch again
_TEMPLATES: dict[tuple, object] = {}
_CTYPE_BASES = (ctypes.Structure, ctypes.Array, ctypes._SimpleCData)


def _record_copy(kernel, dim, inputs, wdev: str):
    """A recorded launch of ``kernel`` over ``dim`` with the signature of ``inputs``, whose parameters the caller then
    sets: a copy of the signature's first recording (its own parameter structs and, on CUDA, its own table of their
    addresses), so that binding a launch for a new plan costs no ``wp.launch`` (argument conversion, overload lookup,
    module lookup: ≈ 0.2 ms of host time each on the CI VM's CPU). The copy's parameters hold the template's
    values until set; every caller sets all of them (the fixed ones at binding, the changing ones per call)."""
    key = (kernel, wdev, threading.get_ident(), _signature(inputs))
    tmpl = _TEMPLATES.get(key)
    if tmpl is None:
        tmpl = _record(kernel, dim, inputs, wdev)
        if not all(isinstance(v, _CTYPE_BASES) for v in tmpl.params):
            return tmpl  # (a parameter this copy does not know how to duplicate: a recording of its own each time)
        # the template keeps no argument objects (the recording's wp.arrays hold their tensors alive): its parameter
        # structs hold raw pointers only, and copies set every parameter before a launch
        tmpl.fwd_args = tmpl.adj_args = None
        if len(_TEMPLATES) >= _LAUNCHES_MAX:
            _TEMPLATES.clear()
        _TEMPLATES[key] = tmpl  # (the template itself is never launched or changed: callers get copies)
    cmd = copy.copy(tmpl)
    cmd.params = [type(v).from_buffer_copy(v) for v in tmpl.params]
    cmd.bounds = cmd.params[0]
    if tmpl.params_addr:
        cmd.params_addr = (ctypes.c_void_p * len(cmd.params))(*[ctypes.addressof(v) for v in cmd.params])
    if cmd._dgbev_dim != dim:
        cmd.set_dim(dim)
        cmd._dgbev_dim = dim
    return cmd


def launch(kernel, dim, inputs, device: torch.device) -> None:
    """Launch ``kernel`` over ``dim`` on the Warp device of ``device`` and on torch's current stream.

    ``inputs`` may hold torch tensors (plain dtypes, passed as Warp arrays of the same shape without a ``wp.array``
    wrapper), ``Typed`` tensors, ``wp.array`` objects and scalars. The first launch of a kernel with a given argument
    signature goes through ``wp.launch`` (overload resolution, argument checks) and is recorded
    (``record_cmd=True``); later ones re-set only the parameters of that ``wp.Launch`` — tensors as raw array
    structs, themselves cached — and launch it. This cuts the Python overhead per launch from ≈ 10 µs per array
    argument plus ≈ 10–30 µs of packing to a few µs in all (measured on the CPU; it matters on CUDA, where the
    kernels themselves take tens of µs). Tensors must be contiguous or explicitly strided; the callers (the ops)
    keep them alive until the launch has been enqueued, and CUDA's stream order keeps their memory valid until the
    kernel has run.
    """
    if (dim if isinstance(dim, int) else math.prod(dim)) == 0:
        return  # an empty launch does nothing
    wdev = warp_device(device)
    # each argument's parameter: a tensor with its elements' dims and type (a Typed one), else the argument itself
    params = [(x.tensor, len(getattr(x.dtype, "_shape_", ())) or 1, x.dtype) if isinstance(x, Typed)
              else (x, 0, None) if isinstance(x, torch.Tensor) else x for x in inputs]
    key = (kernel, wdev, threading.get_ident(), _signature(inputs))
    cmd = _LAUNCHES.get(key)
    if cmd is None:
        cmd = _LAUNCHES[key] = _record(kernel, dim, inputs, wdev)
    elif cmd._dgbev_dim != dim:  # (set_dim validates and rebuilds the launch bounds: only when they change)
        cmd.set_dim(dim)
        cmd._dgbev_dim = dim
    plain, values = cmd._dgbev_plain, cmd.params
    for i, x in enumerate(params):
        if plain[i]:  # (the key holds each scalar's type, so x is a Python number as at the recording)
            values[i + 1].value = x  # in place: CUDA's argument-address table keeps pointing at it
        elif type(x) is not tuple:
            cmd.set_param_at_index(i, x)
        elif _ArrayT is None:
            cmd.set_param_at_index(i, to_warp(x[0], dtype=x[2]))
        else:  # also drops the recorded call's array references
            cmd.set_param_at_index_from_ctype(i, _array_ctype(x[0], x[1]))
    cmd.launch(stream=warp_stream(device) if device.type == "cuda" else None)


_ARG_STRUCTS: dict[tuple, type] = {}  # (kernel, parameter ctypes) -> the argument struct class of its CPU function


class _CpuCall:
    """A recorded CPU launch's kernel called directly, with one argument struct kept across calls: Warp's own CPU
    launch builds that struct anew every call, one attribute write per argument; here a call writes only the
    arguments that change (``set``) and then calls the kernel. For plain launches only (one thread per block, no
    adjoint); :func:`cpu_call` returns None for any other."""

    __slots__ = ("args", "names", "refs", "forward")

    def __init__(self, cmd):
        self.names = [a.label for a in cmd.kernel.adj.args]
        values = cmd.params[1:1 + len(self.names)]
        key = (cmd.kernel, tuple(type(v) for v in values))
        struct = _ARG_STRUCTS.get(key)
        if struct is None:  # (a new ctypes Structure class costs ≈ 40 µs: one per kernel signature)
            struct = type("Args", (ctypes.Structure,), {"_fields_": [(n, type(v)) for n, v in zip(self.names, values)]})
            if len(_ARG_STRUCTS) >= _LAUNCHES_MAX:
                _ARG_STRUCTS.clear()
            _ARG_STRUCTS[key] = struct
        self.args = struct()
        for n, v in zip(self.names, values):
            setattr(self.args, n, v)
        self.forward = cmd.hooks.forward
        self.refs = (ctypes.byref(cmd.params[0]), ctypes.byref(self.args))  # the bounds (written in place) and args

    def set(self, i: int, value) -> None:
        setattr(self.args, self.names[i], value)

    def __call__(self) -> None:
        self.forward(*self.refs)


def cpu_call(cmd):
    """A :class:`_CpuCall` of a recorded launch on the CPU, or None (a CUDA launch, or one Warp launches otherwise)."""
    if not cmd.device.is_cpu or getattr(cmd, "block_dim", 1) > 1 or getattr(cmd, "adjoint", False):
        return None
    if getattr(cmd.hooks, "forward", None) is None or len(cmd.params) < 1 + len(cmd.kernel.adj.args):
        return None
    return _CpuCall(cmd)


class BoundLaunch:
    """A recorded launch whose fixed arguments (a plan's index arrays, sizes) are set once: a call sets only the
    arguments that change (flat contiguous tensors) and launches on torch's current stream. Each changing argument
    has one kernel-side array struct of its own in the recorded launch (on the CPU, in its argument struct), into
    which a call writes the tensor's data pointer and length in place.

    ``inputs`` is a full argument list as for :func:`launch` (the changing tensors included, with the dtypes and
    element types they will have: a call passes tensors of those dtypes); ``variable`` maps each changing argument's
    index to its elements per kernel element (1, or 4 for a 4-vector array). The caller keeps the fixed tensors alive
    as long as the object and uses it from one thread."""

    __slots__ = ("cmd", "slots", "device", "cuda", "_fallback", "cpu", "arrays")

    def __init__(self, kernel, dim, inputs, device: torch.device, variable: dict[int, int]):
        self.cpu = None
        self.device = device
        self.cuda = device.type == "cuda"
        self._fallback = None
        if (dim if isinstance(dim, int) else math.prod(dim)) == 0:
            self.cmd, self.slots = None, ()
            return
        if _ArrayT is None:  # a Warp release without the array struct: every call through launch()
            self.cmd, self.slots = None, tuple(variable.items())
            self._fallback = (kernel, dim, list(inputs))
            return
        wdev = warp_device(device)
        self.cmd = _record_copy(kernel, dim, inputs, wdev)
        for i, x in enumerate(inputs):
            if i in variable:
                continue
            if isinstance(x, Typed):
                self.cmd.set_param_at_index_from_ctype(i, _array_ctype(x.tensor, len(getattr(x.dtype, "_shape_", ()))
                                                                      or 1))
            elif isinstance(x, torch.Tensor):
                self.cmd.set_param_at_index_from_ctype(i, _array_ctype(x, 0))
            elif self.cmd._dgbev_plain[i]:  # a Python number into its recorded ctypes scalar, in place
                self.cmd.params[i + 1].value = x
            else:
                self.cmd.set_param_at_index(i, x)
        self.slots = tuple(variable.items())
        self.cpu = cpu_call(self.cmd)
        self.arrays = tuple(_in_place_array(self.cmd, self.cpu, i, per, inputs[i]) for i, per in self.slots)

    def __call__(self, *tensors: torch.Tensor) -> None:
        cmd = self.cmd
        if cmd is None:
            if self._fallback is not None:
                kernel, dim, inputs = self._fallback
                args = list(inputs)
                for (i, per), t in zip(self.slots, tensors):
                    x = inputs[i]
                    args[i] = Typed(t.reshape(-1, per), x.dtype) if isinstance(x, Typed) else t.reshape(-1)
                launch(kernel, dim, args, self.device)
            return
        for (struct, per), t in zip(self.arrays, tensors):
            struct.data = t.data_ptr()
            struct.shape[0] = t.numel() // per
        if self.cpu is not None:
            self.cpu()
            return
        cmd.launch(stream=warp_stream(self.device) if self.cuda else None)


def _in_place_array(cmd, cpu, i: int, per: int, template):
    """A flat 1-D array struct for argument ``i`` of a recorded launch, installed in it (on the CPU, in the argument
    struct of ``cpu``), with the element size of ``template`` (a tensor or ``Typed``) times ``per``: ``(struct,
    per)``, the struct being the one the launch reads, so that writing its ``data`` and ``shape[0]`` sets the
    argument."""
    t = template.tensor if isinstance(template, Typed) else template
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{cmd.kernel.key}: a changing argument ({i}) must be given as a tensor of its dtype, got "
                        f"{type(template).__name__}")
    struct = _ArrayT(data=0, grad=0, ndim=1, shape=(0,), strides=(t.element_size() * per,))
    if cpu is not None:
        cpu.set(i, struct)
        return getattr(cpu.args, cpu.names[i]), per  # (a view into the argument struct)
    cmd.set_param_at_index_from_ctype(i, struct)
    return cmd.params[i + 1], per


class FlatLaunch:
    """A recorded 1-D launch of one kernel signature whose every argument is set per call: tensors as flat contiguous
    arrays, Python numbers written into the recorded scalars in place, and the thread count written into the recorded
    launch bounds in place. For ops whose arrays change every call (no plan to bind them to): a call costs a few
    attribute writes per argument instead of :func:`launch`'s signature lookup and conversion.

    Each tensor argument has one kernel-side array struct of its own (1-D, the template's element size), kept in the
    recorded launch (on the CPU, in its argument struct): a call writes the tensor's data pointer and length into it
    in place, so no struct is looked up or swapped per call.

    ``template`` is an argument list as for :func:`launch` with the types the calls will pass (tensors of the right
    dtype, ``Typed`` for vector elements, any size; Python numbers for scalars); a call passes ``(dim, *args)`` in the
    same order, the tensors contiguous and of the template's dtypes. A scalar that is not a plain ctypes number (a
    Warp vector or a typed Warp scalar such as ``wp.vec4f()``) keeps its template value: a call's value in that place
    is not read, so whatever selects such a value must be part of the launch's key (:func:`flat_launch`). Use from one
    thread (the callers keep one per thread)."""

    __slots__ = ("cmd", "per", "device", "cuda", "_fallback", "cpu", "arrays", "scalars")

    def __init__(self, kernel, template, device: torch.device):
        self.cpu = None
        self.device = device
        self.cuda = device.type == "cuda"
        per = []
        for x in template:
            if isinstance(x, Typed):
                per.append(int(math.prod(getattr(x.dtype, "_shape_", (1,)))))  # scalars per kernel element
            elif isinstance(x, torch.Tensor):
                per.append(1)
            else:
                per.append(0)
        self.per = tuple(per)
        self._fallback = None
        if _ArrayT is None:  # a Warp release without the array struct: every call through launch()
            self.cmd = None
            self._fallback = (kernel, list(template))
            return
        self.cmd = _record(kernel, 1, list(template), warp_device(device))
        self.cpu = cpu_call(self.cmd)
        # per tensor argument: (index, its array struct, written in place per call, elements per kernel element)
        self.arrays = tuple((i,) + _in_place_array(self.cmd, self.cpu, i, p, template[i])
                            for i, p in enumerate(self.per) if p)
        # the scalars written per call: the plain ctypes numbers (the others keep their recorded template values)
        self.scalars = tuple(i for i, p in enumerate(self.per) if not p and self.cmd._dgbev_plain[i])

    def __call__(self, dim: int, *args) -> None:
        if dim <= 0:
            return
        cmd = self.cmd
        if cmd is None:
            kernel, template = self._fallback
            launch(kernel, dim, [Typed(a.reshape(-1, p), t.dtype) if isinstance(t, Typed) else
                                 a.reshape(-1) if p else a for a, p, t in zip(args, self.per, template)], self.device)
            return
        bounds = cmd.bounds
        if bounds.size != dim:  # 1-D: the shape and the size of the recorded bounds, in place
            if dim > _INT32_MAX:
                raise ValueError(f"{cmd.kernel.key}: {dim} threads, more than 2**31-1")
            bounds.shape[0] = dim
            bounds.size = dim
        for i, struct, per in self.arrays:
            t = args[i]
            struct.data = t.data_ptr()
            struct.shape[0] = t.numel() // per
        cpu = self.cpu
        if cpu is not None:  # (the struct holds the scalars by value: they are written there)
            for i in self.scalars:
                cpu.set(i, args[i])
            cpu()
            return
        params = cmd.params
        for i in self.scalars:
            params[i + 1].value = args[i]
        cmd.launch(stream=warp_stream(self.device) if self.cuda else None)


_INT32_MAX = 2**31 - 1
_FLAT_LAUNCHES: dict[tuple, FlatLaunch] = {}


def flat_launch(kernel, template, device: torch.device, key) -> FlatLaunch:
    """The :class:`FlatLaunch` of ``kernel`` for ``key`` (what fixes its signature, e.g. the dtype) on ``device`` in
    this thread, recorded on first use from ``template`` (a callable returning the template list)."""
    k = (kernel, key, device, threading.get_ident())
    fl = _FLAT_LAUNCHES.get(k)
    if fl is None:
        if len(_FLAT_LAUNCHES) >= _LAUNCHES_MAX:
            _FLAT_LAUNCHES.clear()
        fl = _FLAT_LAUNCHES[k] = FlatLaunch(kernel, template(), device)
    return fl


def aligned(t: torch.Tensor, nbytes: int = 16) -> torch.Tensor:
    """``t`` itself when its data starts on a multiple of ``nbytes``, else a copy (fresh allocations do): the
    four-channel kernels read rows as 8- or 16-byte vectors, which CUDA needs aligned. A contiguous tensor may start
    anywhere in its storage (``x[1:]`` of a flat buffer: 4 bytes in)."""
    return t if t.data_ptr() % nbytes == 0 else t.clone()


def direct_call_ok(*tensors: torch.Tensor) -> bool:
    """True when an op may run its implementation directly instead of through its ``torch.library`` custom op:
    eager mode (not :func:`traced`) and plain tensors only (no FakeTensor or other subclass, and none wrapped by a
    ``torch.func`` transform: a ``vmap`` batch has no storage for a kernel to read, and the custom op runs it sample
    by sample). Callers also require that no autograd graph is needed. The custom op's dispatch and autograd wrapper
    cost ≈ 20–45 µs per call on the CPU of the CI VM, as much as a small kernel; a direct call skips them."""
    if traced():
        return False
    return all(type(t) is torch.Tensor and not functorch_wrapped(t) for t in tensors)



# ---------------------------------------------------------------------------------- CPU launches in concurrent parts
_POOL: list = []  # [ThreadPoolExecutor, size, pid] once created
_POOL_LOCK = threading.Lock()


def cpu_pool(workers: int):
    """A shared pool of at least ``workers`` threads for concurrent CPU launches (Warp runs a CPU launch on the calling
    thread and ctypes releases the GIL meanwhile, so each part gets a core). A smaller old pool is dropped, not shut
    down: a concurrent call may still be submitting to it. A process forked after the pool was made gets its own (a
    forked child has none of its parent's threads: the parent's pool would never run what it is given)."""
    from concurrent.futures import ThreadPoolExecutor

    with _POOL_LOCK:
        if not _POOL or _POOL[1] < workers or _POOL[2] != os.getpid():
            _POOL[:] = [ThreadPoolExecutor(workers, thread_name_prefix="dgbev_warp_cpu"), workers, os.getpid()]
        return _POOL[0]


def run_side_by_side(fns) -> None:
    """Call every function of ``fns`` concurrently (the first on this thread) and wait for all; the first error is
    raised after all have finished."""
    if len(fns) == 1:
        fns[0]()
        return
    futures = [cpu_pool(len(fns) - 1).submit(f) for f in fns[1:]]
    try:
        fns[0]()
    finally:
        errors = [f.exception() for f in futures]
    for e in errors:
        if e is not None:
            raise e


MIN_ITEMS_PER_PART = 1024  # below this many items a part, a thread hand-over costs more than the part saves


def cpu_parts(n_items: int, device: torch.device, minimum: int | None = None) -> int:
    """How many concurrent parts a CPU launch over ``n_items`` items takes: ``torch.get_num_threads()``, fewer for
    small launches (at least ``minimum`` items each, default :data:`MIN_ITEMS_PER_PART`), 1 on CUDA."""
    if device.type != "cpu":
        return 1
    return max(1, min(torch.get_num_threads(), n_items // (MIN_ITEMS_PER_PART if minimum is None else minimum)))


def balanced_ranges(n_items: int, parts: int, work: torch.Tensor | None = None) -> list[tuple[int, int]]:
    """``parts`` consecutive item ranges ``[lo, hi)`` covering ``0 .. n_items``, each non-empty when
    ``n_items >= parts``: of equal item counts, or of about equal total ``work`` (a CPU tensor, one non-negative
    cost per item)."""
    parts = max(1, min(parts, n_items))
    if work is None or parts == 1:
        cuts = [n_items * k // parts for k in range(parts + 1)]
    else:
        total = torch.cumsum(work.to(torch.float64), 0)
        targets = total[-1] * torch.arange(1, parts, dtype=torch.float64) / parts
        inner = torch.searchsorted(total, targets).tolist()
        cuts = [0]
        for k, c in enumerate(inner, 1):  # strictly increasing, leaving at least one item to every later part
            cuts.append(min(max(int(c) + 1, cuts[-1] + 1), n_items - (parts - k)))
        cuts.append(n_items)
    return list(zip(cuts[:-1], cuts[1:]))


class PartedLaunch:
    """A :class:`BoundLaunch` of one kernel split into launches over disjoint item ranges, run side by side on the CPU
    (:func:`run_side_by_side`). Called as a BoundLaunch is (the changing tensors in order); the changing tensors whose
    positions are in ``sliced`` are indexed by item and passed to each part as their ``[lo * k : hi * k]`` slice
    (``k``: the value in ``sliced``, elements per item). Each part's writes must be disjoint from the others' (no
    atomics across parts). ``bind(lo, hi)`` returns the part's BoundLaunch (its fixed arrays cut to the range)."""

    __slots__ = ("parts", "sliced")

    def __init__(self, ranges: list[tuple[int, int]], bind, sliced: dict[int, int] | None = None):
        self.parts = [(bind(lo, hi), lo, hi) for lo, hi in ranges]
        self.sliced = dict(sliced or {})

    def __call__(self, *tensors: torch.Tensor) -> None:
        sliced = self.sliced
        fns = []
        for launch_part, lo, hi in self.parts:
            args = tuple(t[lo * sliced[i]:hi * sliced[i]] if i in sliced else t for i, t in enumerate(tensors))
            fns.append(functools.partial(launch_part, *args))
        run_side_by_side(fns)
