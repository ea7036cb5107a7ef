"""DG-BEV's settings, torch-free: :class:`DPAConfig` (dynamic perspective augmentation, :mod:`.dpa`) and
:class:`DIFLConfig` (domain-invariant feature learning, :mod:`.difl`), which are also the experiment config's
``dpa`` and ``difl`` sections (``--set dpa.pitch_range=0.05``). Both are off by default: a method (``dgbev``)
switches them on (``dgbev_warp.config.presets.apply_method``).

``check(where)`` checks a settings object's types (its annotations, through :mod:`dgbev_warp.typed_fields`) and
values, naming a bad field as ``where.field``; construction runs it with the class name.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from dgbev_warp.constants import DIFL_LOSSES, DIFL_SCHEDULES, DPA_MODES  # noqa: F401 (the Literal annotations)
from dgbev_warp.rigs.settings import MAX_DIFL_THRESHOLDS
from dgbev_warp.typed_fields import check_types

__all__ = ["DPAConfig", "DIFLConfig", "uniform_thresholds"]


# the largest |angle| of each DPA range, radians: a yaw or pitch of 90 degrees turns the optical axis into the image
# plane (the homography sends the principal point to infinity), so those stay below pi/2; a roll turns the image
# about the principal point, where a half turn either way covers every roll
MAX_DPA_ANGLE = {"yaw_range": math.pi / 2, "pitch_range": math.pi / 2, "roll_range": math.pi}


def _range(where: str, name: str, r) -> tuple[float, float]:
    if isinstance(r, bool):
        raise TypeError(f"{where}.{name} must be a float or a (lo, hi) pair of radians, got {r!r}")
    if isinstance(r, (int, float)):
        if not math.isfinite(r) or r < 0:
            raise ValueError(f"{where}.{name} must be a finite non-negative half-range in radians, got {r!r}")
        lo, hi = -float(r), float(r)
    elif isinstance(r, (tuple, list)) and len(r) == 2 and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                             for v in r):
        lo, hi = float(r[0]), float(r[1])
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ValueError(f"{where}.{name} must be (lo, hi) of finite radians with lo <= hi, got {r!r}")
    else:
        raise TypeError(f"{where}.{name} must be a float or a (lo, hi) pair of radians, got {r!r}")
    limit, reach = MAX_DPA_ANGLE[name], max(abs(lo), abs(hi))
    if reach > limit or (reach == limit and name != "roll_range"):
        bound = "at most pi" if name == "roll_range" else "below pi/2"
        raise ValueError(f"{where}.{name} must stay {bound} ({limit:.4f}) radians either way (the paper's ranges are "
                         f"0.01 to 0.08: radians, not degrees), got {r!r}")
    return (lo, hi)


def _positive(where: str, obj, names) -> None:
    for name in names:
        v = getattr(obj, name)
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{where}.{name} must be a positive finite number, got {v!r}")


def _non_negative(where: str, obj, names) -> None:
    for name in names:
        v = getattr(obj, name)
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{where}.{name} must be a finite number >= 0, got {v!r}")


@dataclass
class DPAConfig:
    """DPA settings. Ranges in radians: ``r`` → ``U(−r, r)``, ``(lo, hi)`` → ``U(lo, hi)`` (the paper's Table 3
    "Δp = 0.02" is ``pitch_range = 0.02``). ``mode``: ``"points"`` (fit ``H`` to the GT box points, the paper's
    Algorithm 1) or ``"closed_form"`` (``H = K R̂ R⁻¹ K⁻¹`` for every camera; :mod:`.dpa`). ``min_pairs`` and the
    tolerances apply to ``"points"`` only (:func:`dgbev_warp.dg.homography.fit_homography`). ``enabled`` is False
    by default, as in an experiment config, where the method presets switch it: a
    :class:`~dgbev_warp.dg.dpa.DynamicPerspectiveAugmentation` built directly needs ``DPAConfig(enabled=True, ...)``
    to perturb anything (disabled, it draws zeros and leaves every camera as it is, status ``disabled``)."""

    enabled: bool = False
    yaw_range: float | tuple[float, float] = 0.0
    pitch_range: float | tuple[float, float] = 0.02
    roll_range: float | tuple[float, float] = 0.0
    mode: Literal[DPA_MODES] = "points"
    min_pairs: int = 4  # point pairs a fit needs (8 degrees of freedom)
    collinear_tol: float = 1e-3
    rank_tol: float = 1e-6
    cond_max: float = 1e8
    max_rms_px: float = 1.0  # largest RMS reprojection error of a fit, original pixels

    def __post_init__(self):
        self.check()

    def check(self, where: str = "DPAConfig") -> "DPAConfig":
        check_types(self, where + ".")
        self.ranges(where)
        if self.min_pairs < 4:
            raise ValueError(f"{where}.min_pairs must be an integer >= 4 (8 degrees of freedom), got "
                             f"{self.min_pairs!r}")
        _positive(where, self, ("collinear_tol", "rank_tol", "cond_max", "max_rms_px"))
        return self

    def ranges(self, where: str = "DPAConfig") -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
        """``(lo, hi)`` of yaw, pitch and roll (radians)."""
        return tuple(_range(where, name, getattr(self, name)) for name in ("yaw_range", "pitch_range", "roll_range"))


def uniform_thresholds(alpha: float, beta: float, k: int) -> tuple[float, ...]:
    """Uniform discretisation (paper): ``t_i = α + (β − α)·i/K``, ``i = 0 … K`` → ``K+1`` thresholds."""
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"K (number of sub-intervals) must be an int >= 1, got {k!r}")
    if not (math.isfinite(alpha) and math.isfinite(beta) and beta > alpha):
        raise ValueError(f"need finite alpha < beta, got alpha={alpha!r}, beta={beta!r}")
    return tuple(alpha + (beta - alpha) * i / k for i in range(k + 1))


@dataclass
class DIFLConfig:
    """DIFL settings. The pseudo-domain thresholds (focal lengths in pixels of a 704-wide input) are, in this order:
    ``uniform = (alpha, beta, K)`` when given (:func:`uniform_thresholds`), else ``thresholds`` when given (sorted,
    at least one), else the training rig's (``training.difl_thresholds`` of its rig file: the built-in rig files
    carry the paper's, supplement C), which :meth:`resolved_thresholds` takes as ``rig_thresholds``. The classifier
    sees the detector's image features; their channels are the detector's (``DIFLHead(cfg, in_channels)``).
    ``enabled`` is False by default, as in an experiment config (the method presets switch it)."""

    enabled: bool = False
    loss: Literal[DIFL_LOSSES] = "ordinal"
    thresholds: tuple[float, ...] | None = None
    grl_lambda: float = 0.1  # λ (the maximum of the ramp for "ganin")
    lambda_schedule: Literal[DIFL_SCHEDULES] = "constant"
    loss_weight: float = 1.0
    uniform: tuple[float, float, int] | None = None  # (alpha, beta, K): K+1 thresholds, before `thresholds`
    focal_gamma: float = 2.0  # the focal loss's γ
    hidden_channels: int = 128  # the domain classifier's conv channels

    def __post_init__(self):
        self.check()

    def check(self, where: str = "DIFLConfig") -> "DIFLConfig":
        check_types(self, where + ".")
        _non_negative(where, self, ("grl_lambda", "loss_weight", "focal_gamma"))
        if self.hidden_channels < 1:
            raise ValueError(f"{where}.hidden_channels must be an integer >= 1, got {self.hidden_channels!r}")
        if self.uniform is not None:
            try:
                uniform_thresholds(float(self.uniform[0]), float(self.uniform[1]), self.uniform[2])
            except ValueError as exc:
                raise ValueError(f"{where}.uniform must be (alpha, beta, K) with alpha < beta and K >= 1: {exc}") \
                    from None
            if not self.uniform[0] > 0:
                raise ValueError(f"{where}.uniform must have alpha > 0 (the thresholds are focal lengths in pixels), "
                                 f"got {self.uniform!r}")
            if self.uniform[2] + 1 > MAX_DIFL_THRESHOLDS:
                raise ValueError(f"{where}.uniform: at most {MAX_DIFL_THRESHOLDS} thresholds (K <= "
                                 f"{MAX_DIFL_THRESHOLDS - 1}), got K = {self.uniform[2]}")
        t = self.thresholds
        if t is not None:
            if len(t) < 1 or not all(math.isfinite(v) for v in t) or any(b <= a for a, b in zip(t, t[1:])):
                raise ValueError(f"{where}.thresholds must be null (the training rig's) or at least one finite "
                                 f"number, strictly increasing, got {t!r}")
            if t[0] <= 0:
                raise ValueError(f"{where}.thresholds must be positive focal lengths in pixels (as a rig file's "
                                 f"training.difl_thresholds), got {t!r}")
            if len(t) > MAX_DIFL_THRESHOLDS:
                raise ValueError(f"{where}.thresholds: at most {MAX_DIFL_THRESHOLDS} thresholds, got {len(t)}")
        return self

    def resolved_thresholds(self, rig_thresholds=None) -> tuple[float, ...]:
        """The thresholds DIFL uses: ``uniform``'s, else ``thresholds``, else ``rig_thresholds`` (the training
        rig's); a ``ValueError`` when all three are missing."""
        if self.uniform is not None:
            a, b, k = self.uniform
            return uniform_thresholds(float(a), float(b), k)
        t = self.thresholds if self.thresholds is not None else rig_thresholds
        if t is None:
            raise ValueError("DIFLConfig.thresholds is null (the training rig's) and no rig thresholds were given: "
                             "pass the training rig's training.difl_thresholds, or set thresholds or uniform")
        t = tuple(float(v) for v in t)
        if len(t) < 1 or not all(math.isfinite(v) for v in t) or any(b <= a for a, b in zip(t, t[1:])):
            raise ValueError(f"DIFL thresholds must be at least one finite number, strictly increasing, got {t}")
        return t

    def num_outputs(self, rig_thresholds=None) -> int:
        """Classifier outputs: ``2(K+1)`` for the ordinal loss, ``K+2`` class logits for ce / focal."""
        n = len(self.resolved_thresholds(rig_thresholds))
        return 2 * n if self.loss == "ordinal" else n + 1
