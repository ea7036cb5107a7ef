"""The training settings that belong to a camera rig, and their defaults derived from the rig's cameras.

Convention:
    * focal lengths and DIFL thresholds are in pixels of the paper's 704-wide network input
      (:data:`REFERENCE_WIDTH`): a camera of width ``W`` and focal ``fx`` has ``f704 = fx · 704 / W``.
    * ``input_size`` is the network input ``(H, W)`` before ``data.input_scale``; the test-time transform resizes
      each camera to the input width and keeps the bottom of the image (``pipeline.augment``).
    * ``resize_delta`` are the paper's additive offsets around ``W_in / W`` at the rig's native width ``W`` (the
      widest camera); :func:`multiplicative_resize` turns them into the multiplicative range the batch builder draws.
    * ``idd_depth_range`` is the scale-invariant bin range ``(lo, hi)`` of IDD (``dg.idd``).

Defaults when a rig file leaves a setting out (``docs/rigs.md``):
    * ``input_size``: ``W = 704``, ``H = 16 · round(0.65 · 704 · a / 16)`` with ``a`` the largest ``height / width``
      of the rig's cameras (the paper's three input heights are 0.65, 0.65 and 0.68 of the full image height at
      704 wide: 256 of 396 nuScenes, 384 of 589 Lyft, 320 of 469 Waymo).
    * ``resize_delta``: ``(-0.04, 0.18)``, the paper's offsets for nuScenes and Lyft.
    * ``difl_thresholds``: every 50 px (the paper's spacing) from ``ceil50(a)`` to ``floor50(b)``, where
      ``[a, b]`` is the median camera's ``f704`` under the resize range; one threshold at ``round(f704)`` when the
      range holds no multiple of 50.
    * ``idd_depth_range``: ``(1, hi)``, ``hi = max(60, 10 · ceil(58 · f_ref / (10 · f_min)))`` with ``f_min`` the
      smallest camera ``f704`` at the low end of the resize range and ``f_ref`` = ``constants.DEFAULT_F_REF``: every
      camera's bins reach BEVDepth's 58 m at every resize.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

from ..constants import DEFAULT_F_REF, REFERENCE_WIDTH

STRIDE = 16  # the network's image-feature stride: input sizes are multiples of it
DEFAULT_RESIZE_DELTA = (-0.04, 0.18)
INPUT_HEIGHT_FRACTION = 0.65
THRESHOLD_SPACING = 50.0
# Bounds of the settings, given or derived: sizes, ranges and counts that memory and time stay bounded with.
MAX_INPUT_SIDE = 4096  # network input H and W, pixels
MAX_RESIZED_SIDE = 8192  # a camera's image height once resized to the input width, pixels
MAX_IDD_DEPTH = 1000.0  # the upper end of idd_depth_range (scale-invariant metres at f_ref)
MAX_DIFL_THRESHOLDS = 256  # pseudo-domain thresholds (the paper has 4 to 7)


class SettingLimitError(ValueError):
    """A setting (given or derived from the cameras) outside its bound; ``field`` is the rig-file field to blame
    (``training.<name>`` or a camera's ``width`` / ``height`` / ``intrinsics.fx``) and ``camera`` its camera (or
    None)."""

    def __init__(self, msg: str, field: str, camera: str | None = None):
        super().__init__(msg)
        self.field, self.camera = field, camera


@dataclass(frozen=True)
class RigSettings:
    """Training settings of one rig; ``None`` in a rig file's own settings = the derived default."""

    input_size: tuple[int, int] | None = None  # (H, W) network input, multiples of 16
    resize_delta: tuple[float, float] | None = None  # additive offsets around W_in / W at the native width
    idd_depth_range: tuple[float, float] | None = None  # scale-invariant IDD bins (lo, hi)
    difl_thresholds: tuple[float, ...] | None = None  # pseudo-domain thresholds, 704-wide pixels


SETTING_NAMES = tuple(f.name for f in fields(RigSettings))


def multiplicative_resize(resize_delta: tuple[float, float], native_width: int) -> tuple[float, float]:
    """``s ∈ [W_in/W + lo, W_in/W + hi]`` at ``W_in = 704`` as ``(W_in / W) · [1 + lo·W/704, 1 + hi·W/704]``."""
    k = native_width / REFERENCE_WIDTH
    lo, hi = resize_delta
    return (1.0 + lo * k, 1.0 + hi * k)


def _cams(cameras):
    """``[(width, height, fx)]`` of camera specs (anything with ``width``, ``height``, ``intrinsics``)."""
    return [(int(c.width), int(c.height), float(c.intrinsics[0, 0])) for c in cameras]


def _name(c) -> str | None:
    return getattr(c, "name", None)


def default_input_size(cameras) -> tuple[int, int]:
    cams = _cams(cameras)
    i = max(range(len(cams)), key=lambda j: cams[j][1] / cams[j][0])
    a = cams[i][1] / cams[i][0]
    h = max(STRIDE, STRIDE * int(round(INPUT_HEIGHT_FRACTION * REFERENCE_WIDTH * a / STRIDE)))
    if h > MAX_INPUT_SIDE:
        raise SettingLimitError(
            f"the camera's aspect ({cams[i][0]}x{cams[i][1]}, height / width = {a:.6g}) derives a network input "
            f"{h} px high at the input width {REFERENCE_WIDTH}; at most {MAX_INPUT_SIDE} px (the limit of "
            f"training.input_size)", "height", _name(list(cameras)[i]))
    return (h, REFERENCE_WIDTH)


def check_resized_heights(cameras, input_width: int) -> None:
    """Every camera's image, resized to ``input_width`` (the test-time resize), is at least 1 and at most
    :data:`MAX_RESIZED_SIDE` px high; a :class:`SettingLimitError` names the camera otherwise."""
    for c, (w, h, _) in zip(cameras, _cams(cameras)):
        hr = h * input_width / w
        if not 1.0 <= hr <= MAX_RESIZED_SIDE:
            raise SettingLimitError(
                f"the camera's image ({w}x{h}) resized to the input width {input_width} is {hr:.6g} px high; it "
                f"must be between 1 and {MAX_RESIZED_SIDE} px (the limit of a resized camera image)",
                "height" if hr > 1 else "width", _name(c))


def default_difl_thresholds(cameras, resize_delta: tuple[float, float]) -> tuple[float, ...]:
    cams = _cams(cameras)
    f704 = sorted(f * REFERENCE_WIDTH / w for w, _, f in cams)
    med = f704[len(f704) // 2] if len(f704) % 2 else 0.5 * (f704[len(f704) // 2 - 1] + f704[len(f704) // 2])
    lo_m, hi_m = multiplicative_resize(resize_delta, max(w for w, _, _ in cams))
    a, b = med * lo_m, med * hi_m
    first, last = math.ceil(a / THRESHOLD_SPACING), math.floor(b / THRESHOLD_SPACING)
    if last - first + 1 > MAX_DIFL_THRESHOLDS:
        raise SettingLimitError(
            f"the median camera focal length at the {REFERENCE_WIDTH}-wide input ({med:.6g} px) derives "
            f"{last - first + 1} DIFL thresholds (every {THRESHOLD_SPACING:g} px from {a:.6g} to {b:.6g} px); at most "
            f"{MAX_DIFL_THRESHOLDS}: check the cameras' intrinsics.fx or give training.difl_thresholds",
            "training.difl_thresholds")
    if last < first:
        return (float(round(med)),)
    return tuple(float(THRESHOLD_SPACING * k) for k in range(first, last + 1))


def default_idd_depth_range(cameras, resize_delta: tuple[float, float]) -> tuple[float, float]:
    cams = _cams(cameras)
    lo_m, _ = multiplicative_resize(resize_delta, max(w for w, _, _ in cams))
    i = min(range(len(cams)), key=lambda j: cams[j][2] / cams[j][0])
    f_min = cams[i][2] * REFERENCE_WIDTH / cams[i][0] * lo_m
    hi = 58.0 * DEFAULT_F_REF / (10.0 * f_min) if f_min > 0 else math.inf
    if not hi * 10.0 <= MAX_IDD_DEPTH:
        raise SettingLimitError(
            f"the camera's focal length at the {REFERENCE_WIDTH}-wide input at the low end of the resize range "
            f"({f_min:.6g} px) derives IDD bins reaching {hi * 10.0:.6g}; at most {MAX_IDD_DEPTH:g} (the limit of "
            "training.idd_depth_range): check its intrinsics.fx or give training.idd_depth_range",
            "intrinsics.fx", _name(list(cameras)[i]))
    return (1.0, float(max(60, 10 * math.ceil(hi))))


def resolve_settings(given: RigSettings, cameras) -> RigSettings:
    """``given`` with every ``None`` replaced by its default derived from ``cameras`` (module docstring)."""
    delta = given.resize_delta if given.resize_delta is not None else DEFAULT_RESIZE_DELTA
    return RigSettings(
        input_size=given.input_size if given.input_size is not None else default_input_size(cameras),
        resize_delta=delta,
        idd_depth_range=given.idd_depth_range if given.idd_depth_range is not None
        else default_idd_depth_range(cameras, delta),
        difl_thresholds=given.difl_thresholds if given.difl_thresholds is not None
        else default_difl_thresholds(cameras, delta),
    )
