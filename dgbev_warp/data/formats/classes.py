"""Dataset category -> benchmark class mappings.

The DG-BEV paper (Wang et al., "Towards Domain Generalization for Multi-view 3D Object Detection in Bird-Eye-View",
CVPR 2023, Sec. 4.1 "Evaluation Metrics") evaluates cross-domain detection on ONE class, vehicle: "the `car', `truck',
`construction vehicle', `bus', and `trailer' of nuScenes, the `vehicle' of Waymo and the `car' of Lyft". That is the
default mapping here (``"vehicle"``). ``"nuscenes10"`` is the standard 10-class nuScenes detection benchmark (the paper
reports the source-domain average over these 10 classes), following the category grouping of the nuScenes detection
challenge (Caesar et al., CVPR 2020).

Convention:
    a reader's ``labels`` are indices into ``ClassMap.classes``; a category not in ``ClassMap.mapping`` gets -1
    (kept in the sample, not evaluated).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dgbev_warp.constants import DATASETS


@dataclass(frozen=True)
class ClassMap:
    classes: tuple[str, ...]  # benchmark class names, label = index
    mapping: dict = field(default_factory=dict)  # dataset category name -> benchmark class name

    def __post_init__(self):
        bad = {c: k for c, k in self.mapping.items() if k not in self.classes}
        if bad:
            raise ValueError(f"ClassMap.mapping maps to classes not in ClassMap.classes {self.classes}: {bad}")

    def label(self, category: str) -> int:
        k = self.mapping.get(category)
        return -1 if k is None else self.classes.index(k)

    def labels(self, categories) -> np.ndarray:
        return np.asarray([self.label(c) for c in categories], dtype=np.int64).reshape(-1)


_NUSCENES_VEHICLE = ("vehicle.car", "vehicle.truck", "vehicle.construction", "vehicle.bus.rigid", "vehicle.bus.bendy",
                     "vehicle.trailer")

_NUSCENES10 = {
    "vehicle.car": "car",
    "vehicle.truck": "truck",
    "vehicle.construction": "construction_vehicle",
    "vehicle.bus.rigid": "bus",
    "vehicle.bus.bendy": "bus",
    "vehicle.trailer": "trailer",
    "movable_object.barrier": "barrier",
    "vehicle.motorcycle": "motorcycle",
    "vehicle.bicycle": "bicycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
}
NUSCENES10_CLASSES = ("car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle", "bicycle",
                      "pedestrian", "traffic_cone")

CLASS_MAPS: dict[str, dict[str, ClassMap]] = {
    "vehicle": {
        "nuscenes": ClassMap(("vehicle",), {c: "vehicle" for c in _NUSCENES_VEHICLE}),
        "lyft": ClassMap(("vehicle",), {"car": "vehicle"}),
        "waymo": ClassMap(("vehicle",), {"TYPE_VEHICLE": "vehicle"}),
    },
    "nuscenes10": {
        "nuscenes": ClassMap(NUSCENES10_CLASSES, dict(_NUSCENES10)),
    },
}

# Synthetic world (nuScenes category names) -> other datasets' own category names; None = not written.
SYNTH_TO_LYFT = {
    "vehicle.car": "car",
    "vehicle.truck": "truck",
    "vehicle.bus.rigid": "bus",
    "vehicle.bus.bendy": "bus",
    "vehicle.trailer": "other_vehicle",
    "vehicle.construction": "other_vehicle",
    "vehicle.emergency.ambulance": "emergency_vehicle",
    "vehicle.emergency.police": "emergency_vehicle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "vehicle.bicycle": "bicycle",
    "vehicle.motorcycle": "motorcycle",
    "animal": "animal",
    "movable_object.barrier": None,
    "movable_object.trafficcone": None,
}
LYFT_CATEGORIES = ("car", "truck", "bus", "other_vehicle", "emergency_vehicle", "pedestrian", "bicycle", "motorcycle",
                   "animal")

WAYMO_TYPES = {0: "TYPE_UNKNOWN", 1: "TYPE_VEHICLE", 2: "TYPE_PEDESTRIAN", 3: "TYPE_SIGN", 4: "TYPE_CYCLIST"}
SYNTH_TO_WAYMO = {
    **{c: "TYPE_VEHICLE" for c in _NUSCENES_VEHICLE},
    "vehicle.emergency.ambulance": "TYPE_VEHICLE",
    "vehicle.emergency.police": "TYPE_VEHICLE",
    "human.pedestrian.adult": "TYPE_PEDESTRIAN",
    "human.pedestrian.child": "TYPE_PEDESTRIAN",
    "human.pedestrian.construction_worker": "TYPE_PEDESTRIAN",
    "human.pedestrian.police_officer": "TYPE_PEDESTRIAN",
    "vehicle.bicycle": "TYPE_CYCLIST",
    "vehicle.motorcycle": "TYPE_CYCLIST",
    "movable_object.barrier": None,
    "movable_object.trafficcone": None,
}


def get_class_map(classes, dataset: str) -> ClassMap:
    """Resolve ``classes`` (a :class:`ClassMap` or a name in :data:`CLASS_MAPS`) for ``dataset``."""
    if isinstance(classes, ClassMap):
        return classes
    if not isinstance(classes, str):
        raise TypeError(f"classes must be a ClassMap or one of {sorted(CLASS_MAPS)}, got {type(classes).__name__}")
    if classes not in CLASS_MAPS:
        raise ValueError(f"classes={classes!r} is unknown; expected a ClassMap or one of {sorted(CLASS_MAPS)}")
    if dataset not in CLASS_MAPS[classes]:
        raise ValueError(f"classes={classes!r} has no mapping for dataset {dataset!r}; it covers "
                         f"{sorted(CLASS_MAPS[classes])} (pass a ClassMap for others)")
    return CLASS_MAPS[classes][dataset]
