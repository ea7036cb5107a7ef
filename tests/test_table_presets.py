"""The Table 1 matrix as presets (dgbev_warp.config.table_presets) against an independent record: every cell's
config (scales cpu, gpu and tiny, the four pairs, every cell method, seed 1) as the matrix code wrote it before the
presets existed, in the config layout of that time (tests/fixtures/stored_table_cells.json.gz). A knob of a scale or
a method variant that moves changes the cell's training key, the name or the learning-curve schedule."""
from __future__ import annotations

import gzip
import json
from pathlib import Path

import pytest

from dgbev_warp.training import table1

STORED = json.loads(gzip.decompress((Path(__file__).parent / "fixtures" / "stored_table_cells.json.gz").read_bytes()))


def _cell(key: str) -> tuple[str, str, int, str]:
    """``pair-method-sSEED@scale`` -> (pair, method, seed, scale)."""
    cell, scale = key.split("@")
    rest, seed = cell.rsplit("-s", 1)
    pair, method = rest.split("-", 1)
    return pair, method, int(seed), scale


def test_the_record_covers_the_matrix():
    cells = {(p, m, 1, s) for p in table1.PAIRS for m in table1.ALL_METHODS for s in ("cpu", "gpu", "tiny")}
    recorded = {_cell(k) for k in STORED}
    assert recorded == cells  # a cell method added to the matrix needs its record here too
    assert len(STORED) == 144


@pytest.mark.parametrize("key", sorted(STORED))
def test_each_cell_is_the_recorded_experiment(key):
    pair, method, seed, scale = _cell(key)
    cfg, sched = table1.scale_config(pair, method, int(seed), scale)
    stored = STORED[key]
    assert table1.training_key(cfg) == table1.training_key(stored["config"]), key
    assert table1.experiment(cfg) == table1.experiment(stored["config"]), key  # the evaluated domains too
    assert cfg.name == stored["config"]["name"] and cfg.train.seed == int(seed)
    assert (sched.curve_every, sched.curve_samples) == (stored["curve_every"], stored["curve_samples"])
    assert cfg.train.device == stored["config"]["train"]["device"]  # (not part of the key: the scale's device)
