"""Losses: BEVDepth depth BCE (hand-computed, -1 ignored), Gaussian focal loss, weighted L1."""
import math

import pytest
import torch

from dgbev_warp.model.losses import box_l1_loss, depth_loss, gaussian_focal_loss


def test_depth_loss_hand_computed_two_cells(device):
    # B=1, N=1, D=3, fH=1, fW=3: cells 0 and 2 have targets, cell 1 has none
    logits = torch.tensor([[0.0, 1.0, 2.0], [5.0, -5.0, 9.0], [1.0, 1.0, 1.0]], device=device).T.reshape(1, 1, 3, 1, 3)
    targets = torch.tensor([2, -1, 0], device=device).reshape(1, 1, 1, 3)

    def bce_cell(z, k):
        p = [math.exp(v) / sum(math.exp(w) for w in z) for v in z]
        return -sum(math.log(pi) if i == k else math.log(1 - pi) for i, pi in enumerate(p))

    expected = (bce_cell([0.0, 1.0, 2.0], 2) + bce_cell([1.0, 1.0, 1.0], 0)) / 2
    got = depth_loss(logits, targets)
    assert float(got) == pytest.approx(expected, rel=1e-5)
    # the ignored cell does not matter
    logits2 = logits.clone()
    logits2[..., 1] = torch.tensor([-3.0, 7.0, 0.5], device=device).view(1, 1, 3, 1)
    assert float(depth_loss(logits2, targets)) == pytest.approx(expected, rel=1e-5)
    # no target at all: zero, still differentiable
    z = depth_loss(logits.requires_grad_(), torch.full_like(targets, -1))
    z.backward()
    assert float(z.detach()) == 0.0 and logits.grad is not None


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_depth_loss_is_torchs_bce_over_the_cells_with_a_target(device, seed):
    """Against torch's own BCE on the cells with a target (boolean-indexed, one-hot), with logits large enough that
    some probabilities hit 0 or 1 (the -100 clamp of the logs), for both checks."""
    import torch.nn.functional as F

    g = torch.Generator().manual_seed(seed)
    logits = (torch.randn(2, 3, 5, 4, 6, generator=g) * (1 + 40 * seed)).to(device).requires_grad_(True)
    targets = torch.randint(-1, 5, (2, 3, 4, 6), generator=g).to(device)
    prob = logits.permute(0, 1, 3, 4, 2).reshape(-1, 5).softmax(-1)
    valid = targets.reshape(-1) >= 0
    want = F.binary_cross_entropy(prob[valid], F.one_hot(targets.reshape(-1)[valid], 5).float(), reduction="sum")
    want = want / valid.sum()
    (gw,) = torch.autograd.grad(want, logits)
    for check in (True, False):
        got = depth_loss(logits, targets, check=check)
        (gg,) = torch.autograd.grad(got, logits)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(gg, gw, rtol=1e-4, atol=1e-6)


def test_depth_loss_unchecked_reads_nothing_back():
    """check=False: no torch op that reads device data back (a sync on CUDA); check=True: exactly one."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Reads(TorchDispatchMode):
        names: list

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            name = func.overloadpacket.__name__
            if name in {"nonzero", "_local_scalar_dense", "masked_select", "is_nonzero", "item", "equal"}:
                self.names.append(name)
            return func(*args, **(kwargs or {}))

    logits = torch.randn(1, 2, 4, 3, 3, requires_grad=True)
    targets = torch.randint(-1, 4, (1, 2, 3, 3))
    for check, most in ((False, 0), (True, 2)):  # (aminmax's two values, read in one .tolist())
        with Reads() as r:
            r.names = []
            depth_loss(logits, targets, check=check).backward()
        assert len(r.names) <= most and "nonzero" not in r.names and "masked_select" not in r.names, r.names
    with pytest.raises(ValueError, match=r"\[0, 4\)"):
        depth_loss(logits, torch.full_like(targets, 4))
    assert torch.isfinite(depth_loss(logits, torch.full_like(targets, 4), check=False))


def test_depth_loss_validates(device):
    logits = torch.zeros(1, 2, 4, 2, 2, device=device)
    with pytest.raises(TypeError, match="int64"):
        depth_loss(logits, torch.zeros(1, 2, 2, 2, device=device))
    with pytest.raises(ValueError, match=r"\[B, N, fH, fW\]"):
        depth_loss(logits, torch.zeros(1, 2, 2, 3, dtype=torch.long, device=device))
    with pytest.raises(ValueError, match=r"\[0, 4\)"):
        depth_loss(logits, torch.full((1, 2, 2, 2), 4, dtype=torch.long, device=device))
    with pytest.raises(ValueError, match=r"\[0, 4\)"):
        depth_loss(logits, torch.full((1, 2, 2, 2), -2, dtype=torch.long, device=device))


def test_gaussian_focal_loss_hand_computed(device):
    x = torch.tensor([2.0, -1.0, 0.5], device=device)
    t = torch.tensor([1.0, 0.5, 0.0], device=device)
    p = torch.sigmoid(x).tolist()
    pos = -math.log(p[0]) * (1 - p[0]) ** 2
    neg = -math.log(1 - p[1]) * p[1] ** 2 * 0.5**4 - math.log(1 - p[2]) * p[2] ** 2
    assert float(gaussian_focal_loss(x, t)) == pytest.approx(pos + neg, rel=1e-5)
    with pytest.raises(ValueError, match="same shape"):
        gaussian_focal_loss(x, t[:2])


def test_box_l1_loss_weights(device):
    pred = torch.tensor([[1.0, 2.0], [0.0, 0.0]], device=device)
    tgt = torch.tensor([[0.0, 0.0], [1.0, 4.0]], device=device)
    w = torch.tensor([[1.0, 1.0], [1.0, 0.0]], device=device)
    cw = torch.tensor([1.0, 0.5], device=device)
    assert float(box_l1_loss(pred, tgt, w, cw)) == pytest.approx((1 + 1 + 1) / 2)
    assert float(box_l1_loss(pred[:0], tgt[:0], w[:0], cw)) == 0.0


@pytest.mark.parametrize("bad", [torch.tensor(True), "no", 0, None])
def test_the_check_switches_take_only_a_bool(bad):
    """Every ``check`` switch of the losses and the depth targets refuses what is not a bool, naming itself, instead
    of reading a tensor or a string as truthy."""
    from dgbev_warp.dg.difl import DIFLHead, ce_domain_loss, focal_domain_loss, ordinal_domain_loss
    from dgbev_warp.dg.settings import DIFLConfig
    from dgbev_warp.model.depth_target import nearest_bin

    logits, targets = torch.zeros(1, 1, 3, 2, 2), torch.zeros(1, 1, 2, 2, dtype=torch.long)
    with pytest.raises(TypeError, match=r"^check must be True or False"):
        depth_loss(logits, targets, check=bad)
    with pytest.raises(TypeError, match=r"^check must be True or False"):
        nearest_bin(torch.ones(3), torch.tensor([0.0, 1.0, 2.0]), check=bad)
    for fn in (ordinal_domain_loss, ce_domain_loss, focal_domain_loss):
        with pytest.raises(TypeError, match=rf"^{fn.__name__}: check must be True or False"):
            fn(torch.zeros(2, 4), torch.tensor([0, 1]), check=bad)
    head = DIFLHead(DIFLConfig(hidden_channels=4, thresholds=(500.0, 600.0)), in_channels=2)
    with pytest.raises(TypeError, match=r"^check_labels must be True or False"):
        head(torch.zeros(2, 2, 4, 4), torch.tensor([0, 1]), check_labels=bad)
