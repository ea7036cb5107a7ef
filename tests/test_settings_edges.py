"""The edges of the settings' checks and of the typing engine: each bound exactly where the docstrings put it
(inclusive or not), and each message saying which key and value it refuses."""
from __future__ import annotations

import pytest

from dgbev_warp.config import apply_override, get_preset
from dgbev_warp.dg.settings import DIFLConfig, DPAConfig, uniform_thresholds
from dgbev_warp.model.settings import DetectorConfig, DetectorDims
from dgbev_warp.rigs.settings import MAX_DIFL_THRESHOLDS
from dgbev_warp.typed_fields import typed


# ---------------------------------------------------------------------------------------------- the typing engine
def test_null_on_the_command_line_is_none_for_an_optional_field():
    cfg = get_preset("lyft2nus")
    for text in ("null", "NULL", "None", ""):
        cfg.data.source_root = "/somewhere"
        apply_override(cfg, f"data.source_root={text}")
        assert cfg.data.source_root is None, text


def test_a_refused_optional_value_says_null_is_allowed():
    with pytest.raises(ValueError, match=r"^config key k: expected an integer or a string or null, got \[1\]$"):
        typed([1], int | str | None, "k")


def test_command_line_errors_quote_the_value():
    cfg = get_preset("lyft2nus")
    with pytest.raises(ValueError, match=r"config key train\.steps: expected int, got 'ten'"):
        apply_override(cfg, "train.steps=ten")
    with pytest.raises(ValueError, match=r"config key data\.max_val_samples: .*'ten'"):
        apply_override(cfg, "data.max_val_samples=ten")  # an int | None: the union's message, with the value


def test_an_integer_beyond_64_bits_is_named_with_its_value():
    with pytest.raises(ValueError, match=r"at most 64 bits, got 18446744073709551616$"):
        typed(2**64, int, "k")
    assert typed(2**63 - 1, int, "k") == 2**63 - 1


def test_a_number_error_hints_only_at_quoted_numbers():
    with pytest.raises(ValueError, match=r"^config key k: expected a number, got \[1\]$"):
        typed([1], float, "k")
    with pytest.raises(ValueError, match=r"a number in quotes is a string"):
        typed("1.5", float, "k")


def test_strict_booleans_reach_tuples_and_unions():
    """``bool_strings=False`` (a config object's values) refuses "true" inside a tuple or a union too."""
    for typ, value in ((tuple[bool, ...], ("true",)), (bool | None, "yes"), (tuple[int, bool], (1, "on"))):
        with pytest.raises(ValueError, match="expected a boolean"):
            typed(value, typ, "k", bool_strings=False)
        assert typed(value, typ, "k", bool_strings=True) in ((True,), True, (1, True))


# --------------------------------------------------------------------------------------------- detector settings
def test_detector_bounds_are_inclusive_where_documented():
    DetectorConfig(depth_loss_weight=0.0)  # depth supervision off
    DetectorConfig(metric_depth_range=(0.0, 58.0))  # from the camera centre
    DetectorConfig(metric_depth_range=(0.5, 58.0))
    DetectorConfig(metric_depth_range=(2.0, 2.5), depth_step=0.5)  # exactly one step: two bin edges
    with pytest.raises(ValueError, match=r"DetectorConfig\.metric_depth_range"):
        DetectorConfig(metric_depth_range=(-0.5, 58.0))
    with pytest.raises(ValueError, match=r"DetectorConfig\.metric_depth_range"):
        DetectorConfig(metric_depth_range=(2.0, 2.4), depth_step=0.5)
    with pytest.raises(ValueError, match=r"DetectorConfig\.depth_loss_weight"):
        DetectorConfig(depth_loss_weight=-1e-9)


def test_detector_dims_refuse_empty_bins():
    DetectorDims(depth_bins=(1.0, 1.5, 0.5))
    for bins in ((1.0, 1.0, 0.5), (1.0, 2.0, 0.0), (2.0, 1.0, 0.5)):
        with pytest.raises(ValueError, match=r"DetectorDims\.depth_bins"):
            DetectorDims(depth_bins=bins)
    DetectorDims(num_classes=1)
    with pytest.raises(ValueError, match=r"^DetectorDims\.num_classes must be >= 1, got 0$"):
        DetectorDims(num_classes=0)
    DetectorDims(input_size=(16, 16))
    for size in ((0, 16), (16, 0), (8, 16)):
        with pytest.raises(ValueError, match=r"DetectorDims\.input_size"):
            DetectorDims(input_size=size)


# ------------------------------------------------------------------------------------------------- DG settings
def test_dpa_ranges_zero_and_pairs():
    assert DPAConfig(pitch_range=0.0, yaw_range=0.0, roll_range=0.0).ranges() == ((0.0, 0.0),) * 3
    assert DPAConfig(pitch_range=(-0.01, 0.03)).ranges()[1] == (-0.01, 0.03)
    with pytest.raises(ValueError, match=r"DPAConfig\.pitch_range: expected a number or a list of 2 numbers"):
        DPAConfig(pitch_range=(0.0, 0.01, 0.02))  # the typing engine, at construction
    # a config edited after construction: ranges() (what the augmentation draws from) checks again
    for name, bad in (("pitch_range", (0.0, 0.01, 0.02)), ("yaw_range", ("a", "b")), ("roll_range", (True, 0.1))):
        d = DPAConfig()
        setattr(d, name, bad)
        with pytest.raises(TypeError, match=rf"^DPAConfig\.{name} must be a float or a \(lo, hi\) pair"):
            d.ranges()
    with pytest.raises(ValueError, match=r"^DPAConfig\.pitch_range must be a finite non-negative"):
        DPAConfig(pitch_range=-0.01)


def test_difl_non_negative_lambda_and_threshold_counts():
    DIFLConfig(grl_lambda=0.0)  # the gradient reversal off: a valid ablation
    with pytest.raises(ValueError, match=r"DIFLConfig\.grl_lambda"):
        DIFLConfig(grl_lambda=-0.1)
    DIFLConfig(thresholds=tuple(float(i) for i in range(1, MAX_DIFL_THRESHOLDS + 1)))  # exactly the maximum
    with pytest.raises(ValueError, match=rf"at most {MAX_DIFL_THRESHOLDS} thresholds, got {MAX_DIFL_THRESHOLDS + 1}"):
        DIFLConfig(thresholds=tuple(float(i) for i in range(1, MAX_DIFL_THRESHOLDS + 2)))
    DIFLConfig(uniform=(500.0, 700.0, MAX_DIFL_THRESHOLDS - 1))
    with pytest.raises(ValueError, match=rf"\(K <= {MAX_DIFL_THRESHOLDS - 1}\), got K = {MAX_DIFL_THRESHOLDS}"):
        DIFLConfig(uniform=(500.0, 700.0, MAX_DIFL_THRESHOLDS))


def test_uniform_thresholds_edges():
    assert uniform_thresholds(500.0, 700.0, 1) == (500.0, 700.0)
    for k in (0, True, 2.5, "2"):
        with pytest.raises(ValueError, match=r"K \(number of sub-intervals\) must be an int >= 1"):
            uniform_thresholds(500.0, 700.0, k)
    with pytest.raises(ValueError, match=r"^need finite alpha < beta, got alpha=700.0, beta=500.0$"):
        uniform_thresholds(700.0, 500.0, 2)


def test_difl_threshold_errors_name_what_is_missing():
    with pytest.raises(ValueError, match=r"^DIFLConfig\.thresholds is null \(the training rig's\) and no rig"):
        DIFLConfig().resolved_thresholds(None)
    with pytest.raises(ValueError, match=r"^DIFL thresholds must be at least one finite number, strictly "
                                         r"increasing, got \(2\.0, 1\.0\)$"):
        DIFLConfig().resolved_thresholds((2.0, 1.0))
