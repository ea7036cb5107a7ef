"""DIFL: GRL = −λ·grad, the ordinal loss against a hand computation, labels of known focal lengths (tie rule),
the reversed gradient reaching a toy backbone, λ schedules, loss variants, config and bad input."""
import math

import pytest
import torch
import torch.nn as nn

from dgbev_warp.dg.difl import (DIFLConfig, DIFLHead, ce_domain_loss, focal_domain_loss,
                                grad_reverse, grl_lambda, ordinal_domain_loss, pseudo_domain_labels,
                                uniform_thresholds)

# Supplement C: focal-length thresholds (pixels of the 704-wide input) per source dataset
PAPER_THRESHOLDS = {"nuscenes": (500.0, 550.0, 600.0, 650.0, 700.0, 750.0),
                    "waymo": (600.0, 650.0, 700.0, 750.0, 800.0, 850.0, 900.0),
                    "lyft": (500.0, 550.0, 600.0, 650.0)}


def test_grl_is_identity_forward_and_minus_lambda_grad_backward(device):
    x = torch.randn(4, 3, 5, 5, device=device, requires_grad=True)
    g = torch.randn(4, 3, 5, 5, device=device)
    for lam in (0.0, 0.1, 1.0, 2.5):
        y = grad_reverse(x, lam)
        assert torch.equal(y, x)
        (gx,) = torch.autograd.grad(y, x, g)
        assert torch.equal(gx, -lam * g)


def test_ordinal_loss_hand_computed(device):
    # K+1 = 2 thresholds -> 4 outputs; image 0 has label 1, image 1 has label 0
    y = torch.tensor([[1.0, 0.0, 0.0, 2.0], [0.5, 0.5, 3.0, -1.0]], device=device)
    labels = torch.tensor([1, 0], device=device)
    p = lambda a, b: math.exp(a) / (math.exp(a) + math.exp(b))  # P^k = softmax(y_2k, y_2k+1)[0]
    # image 0, l = 1: gamma(0,1) = 0 (1 > 0), gamma(1,1) = 1 (1 <= 1)
    l0 = -(math.log(1 - p(1.0, 0.0)) + math.log(p(0.0, 2.0)))
    # image 1, l = 0: gamma(0,0) = 1, gamma(1,0) = 1
    l1 = -(math.log(p(0.5, 0.5)) + math.log(p(3.0, -1.0)))
    want = (l0 + l1) / 2  # = ((1.31326 + 2.12693) + (0.69315 + 0.01815)) / 2
    assert abs(want - 2.07574) < 1e-4
    got = ordinal_domain_loss(y, labels)
    assert abs(float(got) - want) < 1e-6
    # label K+1 = 2 (focal above every threshold): every gamma is 0
    got2 = ordinal_domain_loss(y[:1], torch.tensor([2], device=device))
    assert abs(float(got2) + math.log(1 - p(1.0, 0.0)) + math.log(1 - p(0.0, 2.0))) < 1e-6


def test_labels_of_known_focal_lengths_and_tie_rule():
    t = PAPER_THRESHOLDS["nuscenes"]  # 500 .. 750, 6 thresholds -> 7 classes
    f = torch.tensor([400.0, 499.9, 500.0, 525.0, 550.0, 749.0, 750.0, 900.0])
    assert pseudo_domain_labels(f, t).tolist() == [0, 0, 1, 1, 2, 5, 6, 6]
    assert pseudo_domain_labels(f.double(), t).dtype == torch.int64
    assert uniform_thresholds(600.0, 900.0, 6) == PAPER_THRESHOLDS["waymo"]
    cfg = DIFLConfig(uniform=(500.0, 650.0, 3), loss="ordinal")
    assert cfg.resolved_thresholds() == PAPER_THRESHOLDS["lyft"] and cfg.num_outputs() == 8
    assert DIFLConfig(thresholds=(1.0, 2.0, 3.0), loss="ce").num_outputs() == 4  # K+2 classes
    # gamma(k, l) = 1 iff f < t_k, for every k: the ordinal targets implied by the labels
    lab = pseudo_domain_labels(f, t)
    tt = torch.tensor(t)
    assert torch.equal(lab[:, None] <= torch.arange(6)[None], f[:, None] < tt[None])


def test_classifier_gradient_reaches_backbone_reversed():
    torch.manual_seed(0)
    backbone = nn.Conv2d(3, 8, 3, padding=1)
    cfg = DIFLConfig(hidden_channels=16, grl_lambda=1.0, thresholds=(500.0, 600.0))
    head = DIFLHead(cfg, in_channels=8)
    x = torch.randn(6, 3, 12, 12)
    labels = head.labels(torch.tensor([450.0, 520.0, 610.0, 700.0, 590.0, 480.0]))
    assert labels.tolist() == [0, 1, 2, 2, 1, 0]

    def backbone_grad(lam_override):
        backbone.zero_grad()
        head.zero_grad()
        feats = backbone(x)
        logits = head.classifier(feats) if lam_override is None else head.logits(feats)
        head.loss(logits, labels).backward()
        return backbone.weight.grad.clone(), head.classifier.fc.weight.grad.clone()

    g_plain, h_plain = backbone_grad(None)  # no GRL
    g_rev, h_rev = backbone_grad(True)  # through the GRL, λ = 1
    assert g_plain.abs().max() > 0
    torch.testing.assert_close(g_rev, -g_plain, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(h_rev, h_plain, rtol=1e-5, atol=1e-7)  # the classifier itself still minimises


def test_lambda_schedules():
    c = DIFLConfig(grl_lambda=0.3, thresholds=(500.0, 600.0))
    assert grl_lambda(c, 0.0) == 0.3 and grl_lambda(c, 0.7) == 0.3
    g = DIFLConfig(grl_lambda=0.5, lambda_schedule="ganin", thresholds=(500.0, 600.0))
    assert grl_lambda(g, 0.0) == 0.0
    assert abs(grl_lambda(g, 0.25) - 0.5 * (2 / (1 + math.exp(-2.5)) - 1)) < 1e-12
    assert abs(grl_lambda(g, 1.0) - 0.5 * (2 / (1 + math.exp(-10)) - 1)) < 1e-12
    with pytest.raises(ValueError, match="progress"):
        grl_lambda(g, 1.5)


def test_ce_and_focal_variants(device):
    logits = torch.tensor([[2.0, 0.0, -1.0], [0.1, 0.2, 0.3]], device=device)
    labels = torch.tensor([0, 2], device=device)
    lse = lambda r: math.log(sum(math.exp(v) for v in r))
    nll = [lse([2.0, 0.0, -1.0]) - 2.0, lse([0.1, 0.2, 0.3]) - 0.3]
    assert abs(float(ce_domain_loss(logits, labels)) - sum(nll) / 2) < 1e-6
    fl = [(1 - math.exp(-v)) ** 2 * v for v in nll]
    assert abs(float(focal_domain_loss(logits, labels, 2.0)) - sum(fl) / 2) < 1e-6
    assert abs(float(focal_domain_loss(logits, labels, 0.0)) - sum(nll) / 2) < 1e-6  # γ = 0 is CE
    # the head applies the configured loss (each checked by hand above) to its classifier's outputs, times loss_weight
    # (not compared with its own .loss/.logits: that would hold for any loss it picked)
    thresholds = PAPER_THRESHOLDS["nuscenes"]  # 500 ... 750, 6 thresholds
    standalone = {"ce": ce_domain_loss, "focal": lambda y, l: focal_domain_loss(y, l, 2.0),
                  "ordinal": ordinal_domain_loss}
    for loss, outputs in (("ce", len(thresholds) + 1), ("focal", len(thresholds) + 1),
                          ("ordinal", 2 * len(thresholds))):
        cfg = DIFLConfig(hidden_channels=8, loss=loss, loss_weight=2.0, thresholds=thresholds)
        head = DIFLHead(cfg, in_channels=4).to(device).eval()
        feats = torch.randn(3, 4, 8, 8, device=device, requires_grad=True)
        lab = head.labels(torch.tensor([480.0, 610.0, 800.0], device=device))
        assert lab.tolist() == [0, 3, 6]  # #{t <= f}: none, 500/550/600, all six
        out = head(feats, lab, progress=0.5)
        assert out.dim() == 0 and torch.isfinite(out)
        with torch.no_grad():
            y = head.classifier(feats)  # the GRL is the identity forward
        assert y.shape == (3, outputs)
        assert torch.allclose(out, 2.0 * standalone[loss](y, lab), rtol=1e-5, atol=1e-6)
        if loss != "ordinal":  # ce and focal take the same K+2 logits: the check tells them apart
            other = standalone["focal" if loss == "ce" else "ce"](y, lab)
            assert not torch.allclose(out, 2.0 * other, rtol=1e-3)


def test_bad_input():
    with pytest.raises(ValueError, match="loss"):
        DIFLConfig(loss="hinge")
    with pytest.raises(ValueError, match="lambda_schedule"):
        DIFLConfig(lambda_schedule="linear")
    with pytest.raises(ValueError, match="increasing"):
        DIFLConfig(thresholds=(600.0, 500.0))
    with pytest.raises(ValueError, match="K"):
        uniform_thresholds(1.0, 2.0, 0)
    with pytest.raises(ValueError, match="labels"):
        ordinal_domain_loss(torch.zeros(2, 4), torch.tensor([0, 3]))
    with pytest.raises(ValueError, match="2\\(K\\+1\\)"):
        ordinal_domain_loss(torch.zeros(2, 5), torch.tensor([0, 1]))
    with pytest.raises(TypeError, match="labels"):
        ordinal_domain_loss(torch.zeros(2, 4), torch.tensor([0.0, 1.0]))
    with pytest.raises(TypeError, match="focal"):
        pseudo_domain_labels(torch.tensor([500]), (1.0,))
    head = DIFLHead(DIFLConfig(hidden_channels=8, thresholds=(500.0, 600.0)), in_channels=4)
    with pytest.raises(ValueError, match="feats"):
        head.logits(torch.zeros(2, 5, 4, 4))


@pytest.mark.parametrize("loss", ["ordinal", "ce", "focal"])
def test_domain_losses_refuse_labels_out_of_range_and_unchecked_read_nothing_back(loss):
    """Every domain loss names a label outside its classes (ce and focal too: an index out of range is a device-side
    assert on CUDA); with ``check=False`` a loss of in-range labels runs no op that reads device data back."""
    from torch.utils._python_dispatch import TorchDispatchMode

    from dgbev_warp.dg.difl import ce_domain_loss, focal_domain_loss, ordinal_domain_loss

    fn = {"ordinal": ordinal_domain_loss, "ce": ce_domain_loss, "focal": focal_domain_loss}[loss]
    n_classes = 4  # ordinal: 2(K+1) = 6 columns for labels 0..3; ce / focal: 4 classes
    logits = torch.randn(5, 6 if loss == "ordinal" else 4, requires_grad=True)
    for bad in (-1, n_classes):
        labels = torch.tensor([0, 1, bad, 2, 3])
        with pytest.raises(ValueError, match=rf"{loss}_domain_loss: labels must be in \[0, {n_classes - 1}\]"):
            fn(logits, labels)

    class Reads(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func.overloadpacket.__name__ in {"nonzero", "_local_scalar_dense", "is_nonzero", "item", "equal"}:
                raise AssertionError(f"host read: {func}")
            return func(*args, **(kwargs or {}))

    labels = torch.tensor([0, 1, 3, 2, 3])
    want = fn(logits, labels)
    with Reads():
        got = fn(logits, labels, check=False)
        got.backward()
    assert torch.equal(got.detach(), want.detach())


def test_domain_losses_name_themselves_and_the_labels_they_got():
    from dgbev_warp.dg.difl import ce_domain_loss, focal_domain_loss, ordinal_domain_loss

    for fn, name in ((ordinal_domain_loss, "ordinal_domain_loss"), (ce_domain_loss, "ce_domain_loss"),
                     (focal_domain_loss, "focal_domain_loss")):
        with pytest.raises(TypeError, match=rf"^{name}: labels must be int64 \[M\] with M = 2, got torch.float32 \[2\]"):
            fn(torch.zeros(2, 4), torch.tensor([0.0, 1.0]))
        with pytest.raises(TypeError, match=rf"^{name}: labels must be int64 \[M\] with M = 2, got torch.int64 \[3\]"):
            fn(torch.zeros(2, 4), torch.tensor([0, 1, 1]))
