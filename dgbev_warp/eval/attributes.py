"""Box attributes for models without an attribute head: chosen from the predicted velocity.

The detector has no attribute branch (nor has BEVDepth's CenterHead). To report the devkit's mAAE — and with it the
official NDS — on datasets whose boxes carry attributes (nuScenes, Lyft), each predicted vehicle gets the dataset's
"moving" attribute when its predicted speed exceeds ``MOVING_SPEED`` and its "parked" attribute otherwise; a model
without a velocity head gets "parked" everywhere. This is the rule mmdetection3d applies to nuScenes predictions of
heads without attributes (threshold 0.2 m/s); it can never predict "stopped", which bounds AAE from below on real
nuScenes. The DG-BEV paper's NDS* leaves AVE and AAE out entirely (docs/evaluation.md).

Convention: velocities ``[K, 2]`` in the ego frame (m/s); only the benchmark's single ``vehicle`` class is evaluated.
"""
from __future__ import annotations

import numpy as np

MOVING_SPEED = 0.2  # m/s
# dataset -> (moving, parked) attribute names of its vehicles
VEHICLE_ATTRIBUTES = {
    "nuscenes": ("vehicle.moving", "vehicle.parked"),
    "lyft": ("object_action_driving_straight_forward", "object_action_parked"),
}


def vehicle_attributes(dataset: str, velocities: np.ndarray | None, count: int) -> list[str]:
    """Attribute names for ``count`` predicted vehicles of ``dataset`` from their velocities ``[count, 2]`` (or None)."""
    if dataset not in VEHICLE_ATTRIBUTES:
        raise ValueError(f"dataset must be one of {sorted(VEHICLE_ATTRIBUTES)} (datasets with attributes), got {dataset!r}")
    moving, parked = VEHICLE_ATTRIBUTES[dataset]
    if velocities is None:
        return [parked] * count
    v = np.asarray(velocities, np.float64).reshape(-1, 2)
    if v.shape[0] != count:
        raise ValueError(f"velocities must have shape [{count}, 2], got {list(np.shape(velocities))}")
    speed = np.hypot(v[:, 0], v[:, 1])
    return [moving if s > MOVING_SPEED else parked for s in speed]
