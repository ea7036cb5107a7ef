"""DG-BEV's three components, each switchable: intrinsics-decoupled depth (:mod:`.idd`), dynamic perspective
augmentation (:mod:`.dpa`, with :mod:`.homography`) and domain-invariant feature learning (:mod:`.difl`), with their
torch-free settings in :mod:`.settings` (what the experiment config's ``dpa`` and ``difl`` sections are).
See ``docs/method.md`` for the reading of the paper each one implements.

The names below are imported on first use, so that importing :mod:`.settings` (the config does) loads no torch.
"""
import importlib

_EXPORTS = {
    "dgbev_warp.dg.settings": ("DPAConfig", "DIFLConfig", "uniform_thresholds"),
    "dgbev_warp.dg.difl": ("DIFLHead", "DomainClassifier", "ce_domain_loss", "focal_domain_loss", "grad_reverse",
                           "grl_lambda", "ordinal_domain_loss", "pseudo_domain_labels"),
    "dgbev_warp.dg.dpa": ("DPAResult", "DPAStats", "DynamicPerspectiveAugmentation", "box_bottom_points"),
    "dgbev_warp.dg.homography": ("euler_from_rotation", "fit_homographies", "fit_homography", "rotation_from_euler"),
    "dgbev_warp.dg.idd": ("DEFAULT_F_REF", "REFERENCE_WIDTH", "DepthBins", "depth_scale_from_intrinsics",
                          "effective_pixel_size", "equivalent_focal", "reference_focal"),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = list(_WHERE)


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'dgbev_warp.dg' has no attribute {name!r}")
