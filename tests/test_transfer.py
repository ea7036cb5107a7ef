"""Host → device copies (pinned staging on CUDA): values, dtype and device, for tensors and arrays, and that a later
write to the caller's host buffer does not reach the copy."""
import numpy as np
import pytest
import torch

from dgbev_warp.transfer import to_device


def test_to_device_values_dtype_device(device):
    a = np.random.default_rng(0).normal(size=(2, 6, 3, 3))  # float64, as the batch builder's matrices are
    t = to_device(a, device, torch.float32)
    assert t.device.type == device.type and t.dtype == torch.float32 and t.shape == (2, 6, 3, 3)
    assert torch.equal(t.cpu(), torch.from_numpy(a).float())
    x = torch.arange(10, dtype=torch.int64)
    y = to_device(x, device)
    if device.type == "cpu":
        assert y is x  # like Tensor.to: no copy on the same device
    else:
        x += 100  # the caller reuses its buffer: the copy was taken from a staged one
        torch.cuda.synchronize()
        assert y.dtype == torch.int64 and torch.equal(y.cpu(), torch.arange(10))
    nc = torch.arange(12.0).view(3, 4).t()  # non-contiguous input
    assert torch.equal(to_device(nc, device).cpu(), nc)
    z = torch.ones(3, device=device)
    assert to_device(z, device) is z  # already there


def test_to_device_rejects_other_types():
    with pytest.raises(TypeError, match="x must be a torch.Tensor or a numpy.ndarray"):
        to_device([1.0, 2.0], "cpu")
