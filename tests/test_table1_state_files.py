"""The Table 1 runner's state files: a kill after a checkpoint loses no step's labels or curve points, and a
truncated or edited ``cell.json`` / ``cell_state.json`` is an error naming the file, as are bad seeds and budgets
(before anything trains)."""
from __future__ import annotations

import json
import math

import pytest

from dgbev_warp.training import table1
from dgbev_warp.training.trainer import Trainer

quiet = dict(log=lambda *a: None)


@pytest.fixture(scope="module")
def data_home(tmp_path_factory):
    """One folder for the module's synthetic sets (./data_cache): rendered once, read by every test here."""
    return tmp_path_factory.mktemp("table1_state")


@pytest.fixture()
def synth_dir(data_home, tmp_path):
    import os

    old = os.getcwd()
    os.chdir(data_home)
    try:
        yield tmp_path
    finally:
        os.chdir(old)


class _Killed(BaseException):
    """Stands for a kill -9: nothing after it runs (not an Exception, so no handler of the runner sees it)."""


def test_a_kill_after_a_checkpoint_loses_no_labels_or_curve_points(synth_dir, monkeypatch):
    out = synth_dir / "t1"
    real = Trainer.evaluate

    def killed_at_the_first_curve_point(self, *a, **k):  # the chunk trained and checkpointed (last.pt), then a kill
        raise _Killed()

    monkeypatch.setattr(Trainer, "evaluate", killed_at_the_first_curve_point)
    with pytest.raises(_Killed):
        table1.run_table("tiny", ["lyft2nus"], [0], ["source_only"], out, **quiet)
    cell_dir = out / "lyft2nus-source_only-s0"
    assert (cell_dir / "checkpoints" / "last.pt").is_file() and not (cell_dir / "cell.json").exists()
    monkeypatch.setattr(Trainer, "evaluate", real)
    assert table1.run_table("tiny", ["lyft2nus"], [0], ["source_only"], out, **quiet) == 0
    cell = json.loads((cell_dir / "cell.json").read_text())
    assert [c["step"] for c in cell["curve"]] == [1, 2]  # the curve point of the killed chunk is there
    assert sum(cell["pseudo_domain_histogram"]) == 2 * 6  # every step's 6 cameras counted once: 2 steps x 1 sample

    # a finished cell's file edited or truncated: named, not printed
    done = cell_dir / "cell.json"
    text = done.read_text()
    edited = json.loads(text)
    edited["rows"][1]["nds_star"] = "0.99 (trust me)"
    done.write_text(json.dumps(edited))
    with pytest.raises(ValueError, match=r"cell\.json: rows\[1\]\.nds_star must be a finite number or null"):
        table1.run_table("tiny", ["lyft2nus"], [0], ["source_only"], out, **quiet)
    edited = json.loads(text)
    edited["rows"][0]["seed"] = 7
    done.write_text(json.dumps(edited))
    with pytest.raises(ValueError, match=r"rows\[0\]\.seed is 7, but the cell folder is lyft2nus-source_only-s0"):
        table1.collect_table("tiny", out, **quiet)
    done.write_text(text[: len(text) // 2])
    with pytest.raises(ValueError, match=rf"{done} is not valid JSON"):
        table1.run_table("tiny", ["lyft2nus"], [0], ["source_only"], out, **quiet)
    done.write_text("[]")
    with pytest.raises(ValueError, match=rf"{done} must hold a JSON object"):
        table1.collect_table("tiny", out, **quiet)


@pytest.mark.parametrize("state,match", [
    ('{"wall_s": 0.0, "curve": [], "labels": [5], "step": 0}', r"labels has 1 counts but the run has \d+ pseudo"),
    ('{"wall_s": 0.0, "curve": [], "lab', r"cell_state\.json is not valid JSON"),
    ('{"wall_s": 0.0, "curve": [], "labels": [1.5, 2], "step": 0}', r"labels must be null or a list of counts"),
    ('{"wall_s": -1, "curve": [], "labels": null, "step": 0}', r"wall_s must be a finite number >= 0"),
    ('{"wall_s": 0, "curve": {}, "labels": null, "step": 0}', r"curve must be a list"),
])
def test_a_bad_cell_state_file_is_named(synth_dir, state, match):
    # a label vector of the wrong length used to be broadcast-added to the run's counts
    cell_dir = synth_dir / "t1" / "lyft2nus-source_only-s0"
    cell_dir.mkdir(parents=True)
    (cell_dir / "cell_state.json").write_text(state)
    with pytest.raises(ValueError, match=match) as info:
        table1.run_table("tiny", ["lyft2nus"], [0], ["source_only"], synth_dir / "t1", **quiet)
    assert "cell_state.json" in str(info.value)
    assert not (cell_dir / "cell.json").exists()


@pytest.mark.parametrize("seeds,budget,match", [
    ([0, -1], None, r"--seeds: a seed must be an int >= 0, got -1"),
    ([0, 2**32], None, r"train\.seed must be an integer in \[0, 2\*\*32\)"),
    ([0], 0.0, r"--budget-s must be a positive number of seconds"),
    ([0], math.nan, r"--budget-s must be a positive number of seconds"),
    ([0], -5.0, r"--budget-s must be a positive number of seconds"),
])
def test_bad_seeds_and_budgets_are_refused_before_anything_trains(synth_dir, seeds, budget, match):
    out = synth_dir / "t1"
    with pytest.raises(ValueError, match=match):
        table1.run_table("tiny", ["lyft2nus"], seeds, ["source_only"], out, budget_s=budget, **quiet)
    assert not out.exists()  # no cell trained, nothing written
