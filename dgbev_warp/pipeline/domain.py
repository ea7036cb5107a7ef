"""One domain's data as the pipeline uses it: the rig, its samples and what the detector's head depends on."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..rigs import Rig


@dataclass
class DomainData:
    name: str  # the domain as the config names it: "nuscenes" | "lyft" | "waymo" | a rig file path
    root: Path
    dataset: object  # a DetectionDataset (pipeline.dataset); None where only the class names are needed
    class_names: list[str]
    has_velocity: bool
    synthetic: bool
    format: str = ""  # dataset format of root: "nuscenes" | "lyft" | "waymo"
    label: str = ""  # the rig's name (tables, file names)
    rig: Rig | None = None  # the domain's rig, resolved once by the run (ExperimentConfig.resolve_rigs)
