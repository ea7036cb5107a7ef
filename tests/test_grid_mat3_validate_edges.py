"""Edges of the grid's cell counts, the 3×3 helpers' batch behaviour and the validators' messages, each against a
hand computation or a definition (what the sampled mutants of grid.py, mat3.py and validate.py left uncovered)."""
from __future__ import annotations

import itertools
import math

import pytest
import torch

from dgbev_warp.grid import BEVGrid
from dgbev_warp.ops.mat3 import abs_permanent_3x3, scaled_inverse_3x3
from dgbev_warp.ops.validate import check_finite, check_index_array, check_tensor


@pytest.mark.parametrize("bound, cells", [
    ((0.0, 12.3, 0.3), 41),  # 12.3 / 0.3 = 41.00000000000001 in floats: a whole number of cells, not 42
    ((0.7, 12.3, 0.1), 116),  # an asymmetric range (min + max != 0), 116.00000000000001 in floats: 116 cells
    ((0.0, 10.0, 3.0), 4),   # not a whole number: the last cell reaches past max (ceil)
    ((1.0, 8.0, 2.0), 4),    # the same with min != 0: ceil(7 / 2)
    ((-51.2, 51.2, 0.8), 128),
])
def test_grid_cell_counts_by_hand(bound, cells):
    g = BEVGrid(xbound=bound, ybound=(-4.0, 4.0, 1.0), zbound=(-2.0, 2.0, 4.0))
    assert g.nx == cells
    g = BEVGrid(xbound=(-4.0, 4.0, 1.0), ybound=bound, zbound=(-2.0, 2.0, 4.0))
    assert g.ny == cells


def _permanent_by_definition(m: torch.Tensor) -> float:
    a = m.abs().double()
    return sum(math.prod(float(a[i, p[i]]) for i in range(3)) for p in itertools.permutations(range(3)))


def test_abs_permanent_is_the_sum_over_the_six_permutations():
    g = torch.Generator().manual_seed(3)
    m = torch.randn(40, 3, 3, generator=g, dtype=torch.float64) * torch.rand(40, 1, 1, generator=g, dtype=torch.float64) * 10
    got = abs_permanent_3x3(m)
    want = torch.tensor([_permanent_by_definition(x) for x in m], dtype=torch.float64)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=0)
    # a translation: no terms cancel, perm(|H|) = |det| = 1 whatever the offset
    t = torch.tensor([[1.0, 0.0, 1e7], [0.0, 1.0, -3e6], [0.0, 0.0, 1.0]], dtype=torch.float64)
    assert float(abs_permanent_3x3(t)) == 1.0


def test_scaled_inverse_treats_each_matrix_of_a_batch_alone():
    """A [2, 3, 3, 3] batch mixing scales 1e-30 ... 1e30, a non-finite and a singular matrix: each matrix's result and
    flag are those it gets alone (scale, plain-or-scaled choice and finiteness are per matrix, not per batch)."""
    g = torch.Generator().manual_seed(5)
    base = torch.randn(2, 3, 3, 3, generator=g, dtype=torch.float64) + 3 * torch.eye(3, dtype=torch.float64)
    scales = torch.tensor([[1.0, 1e30, 1e-30], [1e5, 1.0, 1.0]], dtype=torch.float64)
    m = base * scales[..., None, None]
    m[1, 1, 0, 0] = float("nan")
    m[1, 2] = torch.tensor([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 1.0, 1.0]], dtype=torch.float64)  # rows 0, 1 dependent
    inv, ok = scaled_inverse_3x3(m)
    assert ok.tolist() == [[True, True, True], [True, False, False]]
    for i, j in itertools.product(range(2), range(3)):
        one_inv, one_ok = scaled_inverse_3x3(m[i, j])
        assert bool(one_ok) == bool(ok[i, j])
        if ok[i, j]:
            torch.testing.assert_close(inv[i, j], one_inv, rtol=1e-12, atol=0)
    # the ordinary matrices get their true inverse (not one scaled to largest entry 1)
    for i, j in ((0, 0), (1, 0)):
        torch.testing.assert_close(inv[i, j], torch.linalg.inv(m[i, j]), rtol=1e-9, atol=0)
    # the extreme ones an inverse up to scale: H · H⁻¹ is a multiple of the identity, largest |entry| 1
    for j in (1, 2):
        prod = m[0, j] / m[0, j].abs().amax() @ inv[0, j]
        torch.testing.assert_close(prod / prod[0, 0], torch.eye(3, dtype=torch.float64), rtol=0, atol=1e-9)
        assert float(inv[0, j].abs().amax()) == pytest.approx(1.0)


def test_validators_name_the_argument_and_what_they_expected():
    with pytest.raises(TypeError, match=r"^idx must be int32, got torch.int64"):
        check_index_array("idx", torch.zeros(3, dtype=torch.int64), torch.device("cpu"))  # int64 only when asked
    check_index_array("idx", torch.zeros(3, dtype=torch.int64), torch.device("cpu"), int64=True)
    with pytest.raises(TypeError) as e:
        check_tensor("x", torch.zeros(2, dtype=torch.int32), dtypes=(torch.float32, torch.float64))
    assert "x" in str(e.value) and "float32, float64" in str(e.value) and "torch.float32" not in str(e.value)
    with pytest.raises(ValueError, match=r"x must be on device meta .*got cpu"):
        check_tensor("x", torch.zeros(2), device=torch.device("meta"))
    with pytest.raises(ValueError, match=r"^depth must be finite, got a tensor with NaN or inf entries$"):
        check_finite("depth", torch.tensor([1.0, float("inf")]))
    check_finite("depth", torch.tensor([1.0, -2.0]))
