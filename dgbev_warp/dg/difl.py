"""Domain-invariant feature learning (DIFL, DG-BEV Sec. 3.3.3): focal-length pseudo-domains, a domain classifier
behind a gradient-reversal layer, and the ordinal / cross-entropy / focal domain losses (paper Table 5).

Convention:
    * Pseudo-domain label of an image: ``l = #{k : t_k ≤ f}`` for the ``K+1`` sorted thresholds ``t_0 < … < t_K``
      and the image's post-augmentation focal length ``f`` (network-input pixels; :func:`dgbev_warp.dg.idd.
      equivalent_focal`), so ``l ∈ {0, …, K+1}`` (``K+2`` classes). Tie rule: ``f = t_k`` belongs to the class
      *above* ``t_k`` (class ``l`` covers ``[t_{l−1}, t_l)``), which keeps the paper's reading of ``γ(k, l) = 1``
      ⇔ ``l ≤ k`` ⇔ "``f`` is *less than* ``t_k``" exact.
    * Ordinal loss (paper, after DORN): outputs ``y`` ``[M, 2(K+1)]``; for threshold ``k = 0 … K`` (the ``K+1``
      thresholds: the paper's ``Σ_{k=0}^{K+1}`` would need ``2(K+2)`` outputs, an off-by-one), ``P^k = softmax(y_2k,
      y_2k+1)[0]`` is the probability that ``f < t_k``. The paper writes ``L = Σ_k γ log P^k + (1−γ) log(1−P^k)``,
      a log-likelihood; the classifier *minimises* its negative: ``L = −(1/M) Σ_m Σ_k [γ log P^k + (1−γ) log(1−P^k)]``
      (summed over thresholds, mean over images). The feature extractor maximises it through the GRL.
    * GRL: identity forward, ``−λ · grad`` backward. ``λ`` constant, or Ganin & Lempitsky's ramp
      ``λ(p) = λ_max · (2 / (1 + exp(−10 p)) − 1)`` over training progress ``p ∈ [0, 1]``.
    * Images are ``[M, C, H, W]`` feature maps, ``M = B·N`` (every camera image is one domain sample).
"""
from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..transfer import to_device

from dgbev_warp.dg.settings import DIFLConfig, uniform_thresholds
from dgbev_warp.ops.validate import check_bool

__all__ = [
    "DIFLConfig",
    "uniform_thresholds",
    "pseudo_domain_labels",
    "GradReverse",
    "grad_reverse",
    "grl_lambda",
    "DomainClassifier",
    "ordinal_domain_loss",
    "ce_domain_loss",
    "focal_domain_loss",
    "DIFLHead",
]



def pseudo_domain_labels(focal: torch.Tensor, thresholds) -> torch.Tensor:
    """``#{k : t_k ≤ f}`` for each focal length: int64, same shape as ``focal`` (tie → class above)."""
    if not isinstance(focal, torch.Tensor) or not focal.is_floating_point():
        raise TypeError(f"focal must be a floating-point torch.Tensor, got {type(focal).__name__}")
    t = torch.as_tensor(thresholds, dtype=focal.dtype).reshape(-1)  # [K+1], checked on the host first
    if t.numel() < 1 or bool((t[1:] <= t[:-1]).any()):
        raise ValueError(f"thresholds must be strictly increasing and non-empty, got {thresholds!r}")
    if not bool(torch.isfinite(focal).all()):
        raise ValueError("focal must be finite")
    return torch.bucketize(focal.contiguous(), to_device(t, focal.device), right=True)


class GradReverse(torch.autograd.Function):
    """Identity forward; backward multiplies the incoming gradient by ``−λ``."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, lam: float) -> torch.Tensor:
        ctx.lam = float(lam)
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return -ctx.lam * grad, None


def grad_reverse(x: torch.Tensor, lam: float) -> torch.Tensor:
    """Gradient-reversal layer (Ganin & Lempitsky 2015)."""
    if isinstance(lam, bool) or not isinstance(lam, (int, float)) or not math.isfinite(lam):
        raise TypeError(f"lam must be a finite float, got {lam!r}")
    return GradReverse.apply(x, lam)


def grl_lambda(cfg: DIFLConfig, progress: float | None = None) -> float:
    """λ for training progress ``p ∈ [0, 1]`` (``None`` → 1, i.e. the full value)."""
    if cfg.lambda_schedule == "constant":
        return float(cfg.grl_lambda)
    p = 1.0 if progress is None else float(progress)
    if not (0.0 <= p <= 1.0):
        raise ValueError(f"progress must be in [0, 1], got {progress!r}")
    return float(cfg.grl_lambda) * (2.0 / (1.0 + math.exp(-10.0 * p)) - 1.0)


class DomainClassifier(nn.Module):
    """Small conv head + global average pooling: ``[M, C, H, W]`` → ``[M, num_outputs]``."""

    def __init__(self, in_channels: int, num_outputs: int, hidden: int = 128):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(in_channels, hidden, 3, padding=1, bias=False), nn.BatchNorm2d(hidden), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(hidden),
            nn.ReLU(inplace=True),
        )
        self.fc = nn.Linear(hidden, num_outputs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(self.body(x).mean(dim=(2, 3)))  # [M, num_outputs]


def _check_logits(name: str, logits: torch.Tensor, labels: torch.Tensor, width: int | None) -> None:
    if not isinstance(logits, torch.Tensor) or logits.dim() != 2 or not logits.is_floating_point():
        raise TypeError(f"{name}: logits must be a float tensor [M, C], got {getattr(logits, 'shape', type(logits))}")
    if width is not None and logits.shape[1] != width:
        raise ValueError(f"{name}: logits must have {width} columns, got {logits.shape[1]}")
    if not isinstance(labels, torch.Tensor) or labels.dtype != torch.int64 or labels.shape != logits.shape[:1]:
        raise TypeError(f"{name}: labels must be int64 [M] with M = {logits.shape[0]}, got "
                        f"{getattr(labels, 'dtype', type(labels))} {list(getattr(labels, 'shape', []))}")


def _check_label_range(name: str, labels: torch.Tensor, n_classes: int, check: bool) -> None:
    """Labels in ``[0, n_classes)``: one host read (one sync on CUDA) when ``check``; skipped otherwise, for labels in
    range by construction (the training pipeline's, from :func:`pseudo_domain_labels`)."""
    if check_bool(f"{name}: check", check) and labels.numel():
        lo, hi = torch.stack(torch.aminmax(labels)).tolist()
        if lo < 0 or hi >= n_classes:
            raise ValueError(f"{name}: labels must be in [0, {n_classes - 1}], got {lo}..{hi}")


def ordinal_domain_loss(logits: torch.Tensor, labels: torch.Tensor, *, check: bool = True) -> torch.Tensor:
    """Negative ordinal log-likelihood (module docstring). logits ``[M, 2(K+1)]``, labels ``[M]`` in ``0 … K+1``
    (``check=False``: their range is not read back, see :func:`_check_label_range`)."""
    _check_logits("ordinal_domain_loss", logits, labels, None)
    if logits.shape[1] % 2 or logits.shape[1] < 2:
        raise ValueError(f"ordinal_domain_loss: logits must have 2(K+1) columns, got {logits.shape[1]}")
    n_thr = logits.shape[1] // 2
    _check_label_range("ordinal_domain_loss", labels, n_thr + 1, check)
    pairs = logits.view(-1, n_thr, 2)  # [M, K+1, 2]  (y_2k, y_2k+1)
    logp = F.log_softmax(pairs, dim=-1)  # [..., 0] = log P^k, [..., 1] = log(1 − P^k)
    k = torch.arange(n_thr, device=logits.device)
    gamma = (labels[:, None] <= k[None, :]).to(logits.dtype)  # [M, K+1]
    ll = gamma * logp[..., 0] + (1.0 - gamma) * logp[..., 1]
    return -ll.sum(dim=1).mean()


def ce_domain_loss(logits: torch.Tensor, labels: torch.Tensor, *, check: bool = True) -> torch.Tensor:
    """Cross-entropy over the ``K+2`` pseudo-domain classes, mean over images (``check``: as
    :func:`ordinal_domain_loss`)."""
    _check_logits("ce_domain_loss", logits, labels, None)
    _check_label_range("ce_domain_loss", labels, logits.shape[1], check)
    return F.cross_entropy(logits, labels)


def focal_domain_loss(logits: torch.Tensor, labels: torch.Tensor, gamma: float = 2.0, *,
                      check: bool = True) -> torch.Tensor:
    """Focal loss (Lin et al. 2017) ``−(1 − p_t)^γ log p_t`` over the ``K+2`` classes, mean over images (``check``: as
    :func:`ordinal_domain_loss`)."""
    _check_logits("focal_domain_loss", logits, labels, None)
    _check_label_range("focal_domain_loss", labels, logits.shape[1], check)
    logp_t = F.log_softmax(logits, dim=1).gather(1, labels[:, None])[:, 0]  # [M]
    return (-(1.0 - logp_t.exp()).pow(gamma) * logp_t).mean()


class DIFLHead(nn.Module):
    """GRL + domain classifier + the configured loss. ``forward(feats, labels, progress) → weighted loss``.

    ``in_channels``: the channels of the image features it classifies (the detector's, ``img_channels``);
    ``rig_thresholds``: the training rig's DIFL thresholds, used when ``cfg`` sets neither ``thresholds`` nor
    ``uniform`` (:meth:`DIFLConfig.resolved_thresholds`)."""

    def __init__(self, cfg: DIFLConfig, in_channels: int, rig_thresholds=None):
        super().__init__()
        if not isinstance(cfg, DIFLConfig):
            raise TypeError(f"cfg must be a DIFLConfig, got {type(cfg).__name__}")
        if isinstance(in_channels, bool) or not isinstance(in_channels, int) or in_channels < 1:
            raise ValueError(f"DIFLHead: in_channels must be a positive int, got {in_channels!r}")
        self.cfg = dataclasses.replace(cfg)  # its own copy (checked)
        self.in_channels = in_channels
        thresholds = cfg.resolved_thresholds(rig_thresholds)
        self.register_buffer("thresholds", torch.tensor(thresholds, dtype=torch.float32), persistent=False)
        self.classifier = DomainClassifier(in_channels, cfg.num_outputs(thresholds), cfg.hidden_channels)

    def labels(self, focal: torch.Tensor) -> torch.Tensor:
        return pseudo_domain_labels(focal, self.thresholds.to(focal.dtype))

    def logits(self, feats: torch.Tensor, progress: float | None = None) -> torch.Tensor:
        if not isinstance(feats, torch.Tensor) or feats.dim() != 4 or feats.shape[1] != self.in_channels:
            raise ValueError(f"feats must be [M, {self.in_channels}, H, W], got "
                             f"{list(getattr(feats, 'shape', []))}")
        return self.classifier(grad_reverse(feats, grl_lambda(self.cfg, progress)))

    def loss(self, logits: torch.Tensor, labels: torch.Tensor, *, check: bool = True) -> torch.Tensor:
        if self.cfg.loss == "ordinal":
            return ordinal_domain_loss(logits, labels, check=check)
        if self.cfg.loss == "ce":
            return ce_domain_loss(logits, labels, check=check)
        return focal_domain_loss(logits, labels, self.cfg.focal_gamma, check=check)

    def forward(self, feats: torch.Tensor, labels: torch.Tensor, progress: float | None = None, *,
                check_labels: bool = True) -> torch.Tensor:
        """``feats`` ``[M, C, H, W]``, ``labels`` ``[M]`` int64 (from :meth:`labels`) → ``loss_weight ×`` loss.
        ``check_labels=False``: the labels' range is not read back (labels from :meth:`labels` /
        :func:`pseudo_domain_labels` are in range by construction)."""
        check_labels = check_bool("check_labels", check_labels)
        return self.cfg.loss_weight * self.loss(self.logits(feats, progress), labels, check=check_labels)
