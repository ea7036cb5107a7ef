"""Typed experiment configuration: dataclasses, named presets and command-line overrides.

A run is fully described by one :class:`ExperimentConfig`; the resolved config is written into every run folder
(``config.json``) and can be loaded back with :func:`load_config` (JSON, or YAML). Modules: :mod:`.schema` (the
dataclasses), :mod:`.validation` (value checks), :mod:`.coercion` (the typing engine), :mod:`.presets`,
:mod:`.overrides` (``section.key=value``) and :mod:`.io` (dicts and files).
"""
from ..constants import DATASETS, METHODS, REFERENCE_WIDTH
from .io import STORED_DEFAULTS, from_dict, load_config, save_config, stored_config_defaults, to_dict
from .overrides import apply_override
from .presets import PRESETS, apply_method, get_preset
from .schema import (DataConfig, DIFLOptions, DPAOptions, ExperimentConfig, IDDConfig, ModelConfig, RunRigs,
                     TrainConfig)

__all__ = ["DATASETS", "REFERENCE_WIDTH", "STORED_DEFAULTS", "from_dict", "load_config", "save_config",
           "stored_config_defaults", "to_dict", "apply_override", "PRESETS", "apply_method", "get_preset", "DataConfig",
           "DIFLOptions", "DPAOptions", "ExperimentConfig", "IDDConfig", "ModelConfig", "RunRigs", "TrainConfig",
           "METHODS"]
