"""The launch layer: recorded launches re-targeted per call, no references kept, concurrent first launches."""
import gc
import threading
import weakref

import torch
import warp as wp

from dgbev_warp.warp_runtime import _LAUNCHES, init, launch, warp_device

init()


@wp.kernel
def axpy_kernel(x: wp.array(dtype=float), a: float, y: wp.array(dtype=float)):
    i = wp.tid()
    y[i] = a * x[i] + y[i]


@wp.kernel
def fill_rows_kernel(out: wp.array2d(dtype=float), value: float):
    i, j = wp.tid()
    out[i, j] = value + float(i)


def test_recorded_launch_follows_new_tensors_sizes_and_scalars(device):
    for n, a in ((5, 2.0), (17, -1.0), (3, 0.5), (17, 4.0)):
        x = torch.arange(n, dtype=torch.float32, device=device)
        y = torch.ones(n, device=device)
        launch(axpy_kernel, n, [x, a, y], device)
        torch.testing.assert_close(y, a * x + 1)
    mine = [k for k in _LAUNCHES if k[0] is axpy_kernel and k[1] == warp_device(device) and k[2] == threading.get_ident()]
    assert len(mine) == 1  # one recorded command per (kernel, device, thread, argument signature), re-used


def test_strided_2d_tensor_and_empty_launch(device):
    base = torch.zeros(4, 6, device=device)
    view = base[:, ::2]  # [4, 3], strides (6, 2): passed with its byte strides
    launch(fill_rows_kernel, (4, 3), [view, 1.5], device)
    assert torch.equal(base[:, ::2], 1.5 + torch.arange(4.0, device=device)[:, None].expand(4, 3))
    assert torch.equal(base[:, 1::2], torch.zeros(4, 3, device=device))
    launch(fill_rows_kernel, (0, 3), [base[:0, ::2], 9.0], device)  # nothing to do, nothing happens
    assert float(base.max()) == 4.5


def test_no_reference_to_the_tensors_of_earlier_calls(device):
    x = torch.rand(8, device=device)
    y = torch.zeros(8, device=device)
    launch(axpy_kernel, 8, [x, 1.0, y], device)
    refs = [weakref.ref(x), weakref.ref(y)]
    del x, y
    gc.collect()
    assert all(r() is None for r in refs)  # the recorded command holds raw pointers only


def test_first_launches_from_several_threads():
    errors = []

    def work(k):
        try:
            for n in range(1, 40):
                x = torch.full((n,), float(k))
                y = torch.zeros(n)
                launch(axpy_kernel, n, [x, 2.0, y], torch.device("cpu"))
                assert torch.equal(y, torch.full((n,), 2.0 * k))
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors


def test_no_cuda_driver_line_on_a_machine_without_one():
    """Warp's native "could not find the CUDA driver" line is not printed by every command (stderr of a fresh
    process that initialises Warp the way every op does)."""
    import os
    import subprocess
    import sys

    code = "import dgbev_warp.warp_runtime as r; r.init(); print('ran')"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    env.pop("DGBEV_WARP_VERBOSE", None)
    quiet = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert quiet.returncode == 0 and "ran" in quiet.stdout, quiet.stderr
    assert "NVIDIA CUDA driver" not in quiet.stderr, quiet.stderr


def test_aligned_copies_exactly_the_tensors_that_start_off_the_boundary(device):
    from dgbev_warp.warp_runtime import aligned

    flat = torch.arange(65, dtype=torch.float32, device=device)
    for offset in range(5):  # float32: 16 bytes are 4 elements
        t = flat[offset:offset + 60]
        out = aligned(t)
        assert out.data_ptr() % 16 == 0 and torch.equal(out, t)
        assert (out is t) == (t.data_ptr() % 16 == 0)
    view = flat[1:]
    assert aligned(view, nbytes=4) is view  # 4-byte aligned is enough for 4 bytes


def test_bound_launches_of_one_signature_keep_their_own_arguments(device):
    """Bindings of one kernel signature are copies of one recording: each keeps its own fixed arrays, scalars and
    size, whatever the others were bound or called with, in any order (a copy that shared a parameter, its address
    table or its bounds with another would compute with the other's)."""
    from dgbev_warp.warp_runtime import BoundLaunch

    dev = torch.device(device)
    xs = [torch.arange(n, dtype=torch.float32, device=dev) * (k + 1) for k, n in enumerate((5, 9, 3))]
    scales = (2.0, -1.0, 0.25)
    stub = torch.empty(0, device=dev)
    bound = [BoundLaunch(axpy_kernel, x.shape[0], [x, a, stub], dev, {2: 1}) for x, a in zip(xs, scales)]
    for order in ((0, 1, 2), (2, 0, 1), (1, 1, 0, 2)):
        for k in order:
            y = torch.ones(xs[k].shape[0] + 2, device=dev)[:-2]  # (a view of a larger buffer: only its n are written)
            bound[k](y)
            torch.testing.assert_close(y, scales[k] * xs[k] + 1)
    x_plain, y_plain = torch.arange(4.0, device=dev), torch.ones(4, device=dev)
    launch(axpy_kernel, 4, [x_plain, 3.0, y_plain], dev)  # the plain launch of the same signature is unaffected
    torch.testing.assert_close(y_plain, 3.0 * x_plain + 1)
    y = torch.ones(5, device=dev)
    bound[0](y)
    torch.testing.assert_close(y, scales[0] * xs[0] + 1)


def test_a_dropped_binding_keeps_none_of_its_tensors(device):
    """A BoundLaunch holds raw pointers: once it and its tensors are dropped, the tensors are freed, also when it was
    the first binding of its signature (whose recording later bindings copy)."""
    from dgbev_warp.warp_runtime import BoundLaunch

    @wp.kernel
    def scale_kernel(x: wp.array(dtype=float), a: float, y: wp.array(dtype=float)):  # a signature of its own
        i = wp.tid()
        y[i] = a * x[i]

    dev = torch.device(device)
    x, y = torch.arange(6.0, device=dev), torch.zeros(6, device=dev)
    first = BoundLaunch(scale_kernel, 6, [x, 2.0, y], dev, {2: 1})
    first(y)
    torch.testing.assert_close(y, 2.0 * x)
    refs = [weakref.ref(x), weakref.ref(y)]
    del first, x, y
    gc.collect()
    assert all(r() is None for r in refs)
    x2, y2 = torch.ones(4, device=dev), torch.zeros(4, device=dev)
    second = BoundLaunch(scale_kernel, 4, [x2, 3.0, torch.empty(0, device=dev)], dev, {2: 1})
    second(y2)
    torch.testing.assert_close(y2, torch.full((4,), 3.0, device=dev))


def test_launch_objects_read_the_structs_written_in_place(device, monkeypatch):
    """BoundLaunch and FlatLaunch write each call's tensors into array structs kept in the recorded launch. With the
    direct CPU call switched off, a launch goes through Warp's own launch object (as every CUDA launch does), which
    reads those structs from its parameter list: several bindings of one signature, called in any order with new
    tensors, each compute with their own."""
    import dgbev_warp.warp_runtime as wr

    monkeypatch.setattr(wr, "cpu_call", lambda cmd: None)
    dev = torch.device(device)
    xs = [torch.arange(n, dtype=torch.float32, device=dev) * (k + 1) for k, n in enumerate((5, 9, 3))]
    scales = (2.0, -1.0, 0.25)
    stub = torch.empty(0, device=dev)
    bound = [wr.BoundLaunch(axpy_kernel, x.shape[0], [x, a, stub], dev, {2: 1}) for x, a in zip(xs, scales)]
    assert all(b.cpu is None for b in bound)
    flat = wr.FlatLaunch(axpy_kernel, [stub, 0.0, stub], dev)
    assert flat.cpu is None
    for order in ((0, 1, 2), (2, 0, 1), (1, 1, 0, 2)):
        for k in order:
            y = torch.ones(xs[k].shape[0] + 2, device=dev)[:-2]
            bound[k](y)
            torch.testing.assert_close(y, scales[k] * xs[k] + 1)
            z = torch.ones_like(xs[k])
            flat(xs[k].shape[0], xs[k], scales[k] * 2, z)
            torch.testing.assert_close(z, 2 * scales[k] * xs[k] + 1)
