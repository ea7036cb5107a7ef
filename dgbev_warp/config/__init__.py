"""Typed experiment configuration: dataclasses, named presets and command-line overrides.

A run is fully described by one :class:`ExperimentConfig`; the resolved config is written into every run folder
(``config.json``) and can be loaded back with :func:`load_config` (JSON, or YAML). Its ``model``, ``dpa`` and
``difl`` sections are the detector's and DG-BEV's settings classes (:class:`DetectorConfig`, :class:`DPAConfig`,
:class:`DIFLConfig`). Modules: :mod:`.schema` (the dataclasses), :mod:`.validation` (value checks),
:mod:`.presets` and :mod:`.table_presets` (the Table 1 matrix), :mod:`.overrides` (``section.key=value``), :mod:`.io` (dicts and files) and :mod:`.compat`; the
typing engine is :mod:`dgbev_warp.typed_fields`.
"""
from ..constants import DATASETS, METHODS, REFERENCE_WIDTH
from .io import STORED_DEFAULTS, from_dict, load_config, save_config, stored_config_defaults, to_dict
from .overrides import apply_override
from .presets import PRESETS, apply_method, get_preset
from .schema import (DataConfig, DetectorConfig, DIFLConfig, DPAConfig, ExperimentConfig, IDDConfig, RunRigs,
                     TrainConfig)
from .table_presets import TABLE_PRESETS

PRESETS.update(TABLE_PRESETS)  # table1_<scale>_<pair>: the cells of Table 1 (table_presets)

__all__ = ["DATASETS", "REFERENCE_WIDTH", "STORED_DEFAULTS", "from_dict", "load_config", "save_config",
           "stored_config_defaults", "to_dict", "apply_override", "PRESETS", "apply_method", "get_preset", "DataConfig",
           "DetectorConfig", "DIFLConfig", "DPAConfig", "ExperimentConfig", "IDDConfig", "RunRigs", "TrainConfig",
           "METHODS"]
