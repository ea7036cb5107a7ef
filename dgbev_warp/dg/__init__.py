"""DG-BEV's three components, each switchable: intrinsics-decoupled depth (:mod:`.idd`), dynamic perspective
augmentation (:mod:`.dpa`, with :mod:`.homography`) and domain-invariant feature learning (:mod:`.difl`).
See ``docs/method.md`` for the reading of the paper each one implements."""
from dgbev_warp.dg.difl import (DIFLConfig, DIFLHead, DomainClassifier, ce_domain_loss, focal_domain_loss, grad_reverse,
                                grl_lambda, ordinal_domain_loss, pseudo_domain_labels, uniform_thresholds)
from dgbev_warp.dg.dpa import DPAConfig, DPAResult, DPAStats, DynamicPerspectiveAugmentation, box_bottom_points
from dgbev_warp.dg.homography import euler_from_rotation, fit_homographies, fit_homography, rotation_from_euler
from dgbev_warp.dg.idd import (DEFAULT_F_REF, REFERENCE_WIDTH, DepthBins, depth_scale_from_intrinsics,
                               effective_pixel_size, equivalent_focal, reference_focal)

__all__ = [
    "DEFAULT_F_REF", "DepthBins", "depth_scale_from_intrinsics",
    "effective_pixel_size", "equivalent_focal", "REFERENCE_WIDTH", "reference_focal",
    "DPAConfig", "DPAResult", "DPAStats", "DynamicPerspectiveAugmentation", "box_bottom_points",
    "euler_from_rotation", "fit_homographies", "fit_homography", "rotation_from_euler",
    "DIFLConfig", "DIFLHead", "DomainClassifier", "ce_domain_loss", "focal_domain_loss",
    "grad_reverse", "grl_lambda", "ordinal_domain_loss", "pseudo_domain_labels", "uniform_thresholds",
]
