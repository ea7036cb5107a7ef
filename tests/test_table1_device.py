"""The Table 1 runner on another device than its scale's: the device is not part of a cell's experiment (a cell
trained on one device is collected, shared and resumed under another), anything else still is; cells split into
shares for processes side by side keep a model's cells together; the budget is looked at between checkpoints."""
from __future__ import annotations

import json

import pytest

from dgbev_warp.training import table1, table1_runner
from dgbev_warp.training.trainer import Trainer

quiet = dict(log=lambda *a: None)


@pytest.fixture()
def synth_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the synthetic sets go to ./data_cache of the test's folder
    return tmp_path


class _Killed(BaseException):
    """Stands for a kill -9: nothing after it runs (not an Exception, so no handler of the runner sees it)."""


def test_a_cell_resumes_and_is_collected_under_another_device_but_not_another_config(synth_dir, monkeypatch):
    out = synth_dir / "t1"
    cell_dir = out / "lyft2nus-source_only-s0"
    real = Trainer.evaluate

    def killed(self, *a, **k):  # step 1 trained and checkpointed on "cpu", then a kill at its curve point
        raise _Killed()

    monkeypatch.setattr(Trainer, "evaluate", killed)
    with pytest.raises(_Killed):
        table1.run_table("tiny", ["lyft2nus"], [0], ["source_only"], out, device="cpu", **quiet)
    assert (cell_dir / "checkpoints" / "last.pt").is_file() and not (cell_dir / "cell.json").exists()
    monkeypatch.setattr(Trainer, "evaluate", real)
    # continued under another device string (auto: the CPU here): the checkpoint of "cpu" resumes
    assert table1.run_table("tiny", ["lyft2nus"], [0], ["source_only"], out, device="auto", **quiet) == 0
    done = cell_dir / "cell.json"
    cell = json.loads(done.read_text())
    assert cell["config"]["train"]["device"] == "auto"
    assert [c["step"] for c in cell["curve"]] == [1, 2] and sum(cell["pseudo_domain_histogram"]) == 2 * 6
    assert all(r["device"] == "cpu" and r["steps"] == 2 for r in cell["rows"])  # the device that ran it

    # a finished cell trained on a GPU: read back by a table run and collected with the scale's own device
    cell["config"]["train"]["device"] = "cuda:1"
    for r in cell["rows"]:
        r["device"] = "cuda:1 (NVIDIA H100 80GB HBM3)"
    done.write_text(json.dumps(cell))
    stamp = done.stat().st_mtime_ns
    assert table1.run_table("tiny", ["lyft2nus"], [0], ["source_only"], out, **quiet) == 0
    assert done.stat().st_mtime_ns == stamp  # read back, not trained again
    assert table1.collect_table("tiny", out, **quiet) == 0
    assert "| cuda:1 (NVIDIA H100 80GB HBM3) |" in (out / "table1.md").read_text()
    # the model it trained serves a cell run on another device (nus2lyft's Oracle trains on Lyft too)
    assert table1.run_table("tiny", ["nus2lyft"], [0], ["oracle"], out, device="cpu", **quiet) == 0
    shared = json.loads((out / "nus2lyft-oracle-s0" / "cell.json").read_text())
    assert shared["model_from"] == "lyft2nus-source_only-s0"

    # anything else that differs is another experiment: refused, naming the key
    cell["config"]["train"]["lr"] *= 2
    done.write_text(json.dumps(cell))
    with pytest.raises(ValueError, match=r"another configuration .*\(train\.lr differ"):
        table1.collect_table("tiny", out, **quiet)
    with pytest.raises(ValueError, match=r"train\.lr differ"):
        table1.run_table("tiny", ["lyft2nus"], [0], ["source_only"], out, device="cpu", **quiet)


def test_a_bad_device_is_refused_before_anything_is_written(synth_dir):
    for bad in ("gpu", "cuda:x", "", 0):
        with pytest.raises(ValueError, match=r"--device must be auto, cpu, cuda or cuda:N"):
            table1.run_table("tiny", ["lyft2nus"], [0], ["source_only"], synth_dir / "x", device=bad, **quiet)
    assert not (synth_dir / "x").exists()


def test_the_budget_is_looked_at_between_checkpoints_inside_a_curve_chunk(synth_dir, monkeypatch):
    real_scale_config = table1.scale_config

    def scale_config(*a, **kw):  # one curve chunk of 4 steps, a checkpoint every 2
        cfg, _ = real_scale_config(*a, **kw)
        cfg.train.steps, cfg.train.ckpt_every = 4, 2
        return cfg.validate(), table1.Schedule(curve_every=4, curve_samples=1)

    monkeypatch.setattr(table1_runner, "scale_config", scale_config)  # where a cell takes its config

    real_time, ahead = table1.time.time, [0.0]
    real_train = Trainer.train

    def train(self, *a, **kw):  # an hour passes with every training call: the budget is spent after the first one
        out = real_train(self, *a, **kw)
        ahead[0] += 3600.0
        return out

    monkeypatch.setattr(table1.time, "time", lambda: real_time() + ahead[0])
    monkeypatch.setattr(Trainer, "train", train)
    out = synth_dir / "t1"
    assert table1.run_table("tiny", ["lyft2nus"], [0], ["dgbev"], out, budget_s=60.0, **quiet) == 4
    state = json.loads((out / "lyft2nus-dgbev-s0" / "cell_state.json").read_text())
    assert state["step"] == 2 and state["curve"] == [] and sum(state["labels"]) == 2 * 6  # stopped at step 2 of 4
    assert table1.run_table("tiny", ["lyft2nus"], [0], ["dgbev"], out, budget_s=1e6, **quiet) == 0
    cell = json.loads((out / "lyft2nus-dgbev-s0" / "cell.json").read_text())
    assert [c["step"] for c in cell["curve"]] == [4]  # no curve point at the checkpoint step
    assert sum(cell["pseudo_domain_histogram"]) == 4 * 6  # every step's 6 cameras counted once
    assert all(r["steps"] == 4 for r in cell["rows"])


def test_shares_keep_a_models_cells_together_in_priority_order():
    cells = [(p, m, s) for s in (0, 1) for p in table1.PAIRS for m in table1.TABLE_METHODS]
    cells += [("lyft2nus", m, s) for s in (0, 1) for m in ("idd", "idd_dpa")]
    key = {c: table1.training_key(table1.scale_config(*c, "cpu")[0]) for c in cells}
    for n in (1, 4, 6, 40):
        shares = table1.worker_shares("cpu", cells, n)
        assert len(shares) == n and sorted(c for s in shares for c in s) == sorted(cells)  # disjoint, complete
        where = {key[c]: i for i, s in enumerate(shares) for c in s}
        assert all(where[key[c]] == i for i, s in enumerate(shares) for c in s)  # one model: one share
        for s in shares:  # the priority order of the list, model by model
            firsts = [c for j, c in enumerate(s) if key[c] not in {key[x] for x in s[:j]}]
            assert firsts == sorted(firsts, key=cells.index)
        models = [len({key[c] for c in s}) for s in shares]
        assert max(models) - min(models) <= 1  # the models are spread evenly
    assert len({key[c] for c in cells}) == 22  # 3 rigs x 3 methods x 2 seeds + 2 ablations x 2 seeds
    with pytest.raises(ValueError, match="workers must be an int >= 1"):
        table1.worker_shares("cpu", cells, 0)


def test_cell_lists_name_their_bad_entries():
    assert table1.parse_cells("lyft2nus-dgbev-s0, nus2waymo-idd_dpa-s12,") == [("lyft2nus", "dgbev", 0),
                                                                            ("nus2waymo", "idd_dpa", 12)]
    for bad, match in (("lyft2nus-dgbev-0", "'lyft2nus-dgbev-0' is not <pair>-<method>-s<seed>"),
                       ("lyft2kitti-dgbev-s0", "lyft2kitti"), ("lyft2nus-best-s0", "lyft2nus-best-s0"),
                       ("lyft2nus-dgbev-s0,lyft2nus-dgbev-s0", "named twice"), (" , ", "at least one")):
        with pytest.raises(ValueError, match=f"--cells.*{match}"):
            table1.parse_cells(bad)
