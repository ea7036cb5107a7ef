"""Closed-form 3×3 inverse: against LAPACK, gradients, leading dims, singular matrices."""
import torch

from dgbev_warp.ops.mat3 import inverse_3x3


def test_matches_linalg_and_is_differentiable(device):
    g = torch.Generator().manual_seed(3)
    m = (torch.randn(2, 5, 3, 3, dtype=torch.float64, generator=g) + 2 * torch.eye(3, dtype=torch.float64)).to(device)
    inv, det = inverse_3x3(m)
    assert inv.shape == (2, 5, 3, 3) and det.shape == (2, 5)
    torch.testing.assert_close(inv, torch.linalg.inv(m), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(det, torch.linalg.det(m), rtol=1e-10, atol=1e-12)
    x = m[0, :2].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: inverse_3x3(t)[0], (x,))


def test_intrinsics_in_float32_and_singular_matrices(device):
    K = torch.tensor([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]], device=device)
    inv, det = inverse_3x3(K)
    torch.testing.assert_close(inv @ K, torch.eye(3, device=device), rtol=0, atol=1e-6)
    rank2 = torch.tensor([[1.0, 2, 3], [2, 4, 6], [0, 0, 1]], device=device)
    assert float(inverse_3x3(rank2)[1]) == 0.0 and float(inverse_3x3(torch.zeros(3, 3, device=device))[1]) == 0.0
