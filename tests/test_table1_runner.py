"""The Table 1 runner: cells train, evaluate on source and target, write the table files, and a stopped run
continues where it stopped (finished cells are not re-run)."""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from dgbev_warp.training import table1
from dgbev_warp.training.table1_report import cell_curve

KEYS = {"pair", "method", "seed", "domain", "map", "mate", "mase", "maoe", "nds_star", "steps", "wall_s", "device",
        "commit"}


@pytest.fixture()
def synth_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the synthetic sets go to ./data_cache of the test's folder
    return tmp_path


def test_table_runs_resumes_and_writes_its_files(synth_dir):
    out = synth_dir / "t1"
    # a budget already spent: the first cell stops at its first check, checkpoint-free, and the run says so
    assert table1.run_table("tiny", ["lyft2nus"], [0], ["source_only", "dgbev"], out, budget_s=1e-9,
                            log=lambda *a: None) == 4
    assert not (out / "lyft2nus-source_only-s0" / "cell.json").exists()
    assert table1.run_table("tiny", ["lyft2nus"], [0], ["source_only"], out, log=lambda *a: None) == 0
    first = out / "lyft2nus-source_only-s0" / "cell.json"
    stamp = first.stat().st_mtime_ns
    assert table1.run_table("tiny", ["lyft2nus"], [0], ["source_only", "dgbev"], out, log=lambda *a: None) == 0
    assert first.stat().st_mtime_ns == stamp  # the finished cell was read back, not trained again
    rows = json.loads((out / "table1.json").read_text())["rows"]
    assert [(r["method"], r["domain"]) for r in rows] == [("source_only", "source"), ("source_only", "target"),
                                                         ("dgbev", "source"), ("dgbev", "target")]
    for r in rows:
        assert KEYS <= set(r) and r["steps"] == 2 and r["device"] == "cpu" and 0.0 <= r["nds_star"] <= 1.0
    cell = json.loads((out / "lyft2nus-dgbev-s0" / "cell.json").read_text())
    assert [c["step"] for c in cell["curve"]] == [1, 2]
    hist = cell["pseudo_domain_histogram"]
    assert len(hist) == len(cell["difl_thresholds"]) + 1 and sum(hist) == 2 * 6  # 2 steps x 1 sample x 6 cameras
    assert (out / "table1.md").read_text().count("| lyft2nus |") >= 4
    assert (out / "table1_curves.png").stat().st_size > 1000
    # a finished cell's curve comes from its cell.json: committed cells carry no cell_state.json
    (out / "lyft2nus-dgbev-s0" / "cell_state.json").unlink(missing_ok=True)
    assert cell_curve(out, ("lyft2nus", "dgbev", 0)) == cell["curve"]
    assert cell_curve(out, ("lyft2nus", "oracle", 0)) == []
    # a finished cell's curve is checked as an unfinished one's: a list of {step, target_nds_star} points
    done = out / "lyft2nus-dgbev-s0" / "cell.json"
    for bad in ([{"step": "1", "target_nds_star": 0.1}], {"step": 1}, [{"step": 1}]):
        broken = dict(cell, curve=bad)
        done.write_text(json.dumps(broken))
        with pytest.raises(ValueError, match=r"cell\.json: curve must be a list"):
            cell_curve(out, ("lyft2nus", "dgbev", 0))
    done.write_text(json.dumps(cell))


def test_unknown_arguments_are_rejected_before_training(synth_dir):
    with pytest.raises(ValueError, match="pairs"):
        table1.run_table("tiny", ["lyft2kitti"], [0], ["dgbev"], synth_dir / "x", log=lambda *a: None)
    with pytest.raises(ValueError, match="methods"):
        table1.run_table("tiny", ["lyft2nus"], [0], ["best"], synth_dir / "x", log=lambda *a: None)
    with pytest.raises(ValueError, match="scale"):
        table1.scale_config("lyft2nus", "dgbev", 0, "huge")
    assert not (synth_dir / "x").exists() or not any((synth_dir / "x").iterdir())


def test_rows_carry_the_heading_diagnostic_and_old_cells_get_it_from_their_predictions(synth_dir):
    out = synth_dir / "t1"
    assert table1.run_table("tiny", ["lyft2nus"], [0], ["source_only"], out, log=lambda *a: None) == 0
    done = out / "lyft2nus-source_only-s0" / "cell.json"
    cell = json.loads(done.read_text())
    fresh = [r["heading"] for r in cell["rows"]]
    assert all(set(h) == {"tp", "flip_rate", "axis_err", "yaw_err"} for h in fresh)
    for r in cell["rows"]:  # a cell finished before the diagnostic existed
        del r["heading"]
    done.write_text(json.dumps(cell))
    assert table1.run_table("tiny", ["lyft2nus"], [0], ["source_only"], out, log=lambda *a: None) == 0
    again = [r["heading"] for r in json.loads(done.read_text())["rows"]]
    assert json.dumps(again) == json.dumps(fresh)  # the same numbers, recomputed from predictions/*.pt
    assert "heading swapped" in (out / "table1.md").read_text()


def test_collect_writes_the_tables_of_finished_cells_and_trains_nothing(synth_dir):
    out = synth_dir / "t1"
    with pytest.raises(ValueError, match="no finished cell"):
        table1.collect_table("tiny", out, log=lambda *a: None)
    # a pair with the Waymo rig (no attributes, five cameras) end to end
    assert table1.run_table("tiny", ["nus2waymo"], [1], ["source_only"], out, log=lambda *a: None) == 0
    (out / "table1.json").unlink()
    (out / "lyft2nus-dgbev-s0").mkdir()  # a cell that never finished: left alone
    (out / "notes").mkdir()
    (out / "notes" / "cell.json").write_text("{}")  # not a cell folder: left out
    assert table1.collect_table("tiny", out, log=lambda *a: None) == 0
    rows = json.loads((out / "table1.json").read_text())["rows"]
    assert [(r["pair"], r["method"], r["seed"], r["domain"]) for r in rows] == [
        ("nus2waymo", "source_only", 1, "source"), ("nus2waymo", "source_only", 1, "target")]
    assert not any((out / "lyft2nus-dgbev-s0").iterdir())
    assert (out / "table1.md").read_text().startswith("# Table 1 on the synthetic cross-rig benchmark (tiny scale)")
    with pytest.raises(ValueError, match="another configuration"):  # the cells are checked against the scale
        table1.collect_table("cpu", out, log=lambda *a: None)


def test_a_model_two_cells_share_is_trained_once_and_evaluates_as_if_trained(synth_dir):
    key = lambda p, m: table1.training_key(table1.scale_config(p, m, 0, "tiny")[0])
    assert key("nus2lyft", "oracle") == key("lyft2nus", "source_only")  # both train on the Lyft rig, no DG
    assert key("nus2waymo", "dgbev") == key("nus2lyft", "dgbev")
    assert key("lyft2nus", "oracle") != key("lyft2nus", "source_only")
    assert key("lyft2nus", "dgbev") != key("lyft2nus", "source_only")
    assert table1.training_key(table1.scale_config("nus2lyft", "oracle", 1, "tiny")[0]) != key("nus2lyft", "oracle")
    shared, alone = synth_dir / "shared", synth_dir / "alone"
    assert table1.run_table("tiny", ["lyft2nus"], [0], ["source_only"], shared, log=lambda *a: None) == 0
    assert table1.run_table("tiny", ["nus2lyft"], [0], ["oracle"], shared, log=lambda *a: None) == 0
    reused = json.loads((shared / "nus2lyft-oracle-s0" / "cell.json").read_text())
    assert reused["model_from"] == "lyft2nus-source_only-s0"
    assert not (shared / "nus2lyft-oracle-s0" / "checkpoints" / "last.pt").exists()  # nothing trained
    assert table1.run_table("tiny", ["nus2lyft"], [0], ["oracle"], alone, log=lambda *a: None) == 0
    trained = json.loads((alone / "nus2lyft-oracle-s0" / "cell.json").read_text())
    assert trained["model_from"] is None
    for a, b in zip(reused["rows"], trained["rows"]):
        assert (a["domain"], a["map"], a["mate"], a["nds_star"]) == (b["domain"], b["map"], b["mate"], b["nds_star"])
    assert reused["pseudo_domain_histogram"] == trained["pseudo_domain_histogram"]
    assert "the model of lyft2nus-source_only-s0" in (shared / "table1.md").read_text()


def test_rows_record_the_commit_the_process_started_with():
    import re
    import subprocess

    from dgbev_warp.training.table1 import _commit

    c = _commit()
    assert re.fullmatch(r"[0-9a-f]{7,40}(\+modified)?|unknown", c), c
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    if head:  # a git checkout (CI's clean clone is one): the short HEAD, marked when tracked files differ
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True).stdout.strip()
        assert c == head + ("+modified" if dirty else "")
    assert _commit() is c  # asked once per process


@pytest.mark.parametrize("method", sorted(table1.FLIP_METHODS))
def test_a_flip_cell_is_its_method_with_only_its_flips_switched(method):
    from dataclasses import asdict

    def flat(d, prefix=""):
        for k, v in d.items():
            yield from flat(v, f"{prefix}{k}.") if isinstance(v, dict) else [(f"{prefix}{k}", v)]

    base, want_flip, want_bev = {"oracle_noflip": ("oracle", False, False), "oracle_imgflip": ("oracle", True, False),
                                 "oracle_bevflip": ("oracle", False, True),
                                 "source_only_imgflip": ("source_only", True, False),
                                 "dgbev_imgflip": ("dgbev", True, False)}[method]  # what the names promise
    oracle = dict(flat(asdict(table1.scale_config("lyft2nus", base, 0, "cpu")[0])))
    cell = dict(flat(asdict(table1.scale_config("lyft2nus", method, 0, "cpu")[0])))
    assert oracle["data.flip"] is True and oracle["data.bev_flip"] is True
    assert (cell["data.flip"], cell["data.bev_flip"]) == (want_flip, want_bev)
    assert {k for k in oracle if oracle[k] != cell[k]} == {k for k, v in (("data.flip", want_flip),
                                                                         ("data.bev_flip", want_bev)) if not v}
    key = lambda m: table1.training_key(table1.scale_config("lyft2nus", m, 0, "cpu")[0])
    assert key(method) != key(base)  # a flip cell trains its own model
    assert table1.parse_cells(f"lyft2nus-{method}-s1") == [("lyft2nus", method, 1)]


def _row(method, domain, nds, seed=0):
    return {"pair": "lyft2nus", "method": method, "seed": seed, "domain": domain, "map": 0.1, "mate": 0.5,
            "mase": 0.2, "maoe": 0.3, "nds_star": nds, "steps": 10, "wall_s": 60.0, "device": "cpu", "commit": "x",
            "model_from": None}


def test_the_table_files_name_each_group_of_cells_once(tmp_path):
    rows = [_row(m, d, n) for m, n in (("oracle", 0.4), ("source_only", 0.2), ("dgbev", 0.3), ("idd", 0.25),
                                       ("dgbev_imgflip", 0.35), ("oracle_noflip", 0.5)) for d in ("source", "target")]
    table1.write_table(tmp_path, rows, "tiny")
    methods = lambda stem: [r["method"] for r in json.loads((tmp_path / f"{stem}.json").read_text())["rows"]]
    assert methods("table1") == ["oracle", "oracle", "source_only", "source_only", "dgbev", "dgbev"]
    assert methods("table2") == ["source_only", "idd", "dgbev"] * 2  # source rows, then target rows
    # each flip cell beside the method it varies, that method first; source only has no flip cell here
    assert methods("flips") == ["oracle", "oracle_noflip", "dgbev", "dgbev_imgflip"] * 2
    t1 = (tmp_path / "table1.md").read_text()
    assert "* lyft2nus, seed 0: oracle 1.00, source_only 0.50, dgbev 0.75" in t1
    # Table 2 has no Oracle row: no heading over an empty list of ratios
    assert "relative to Oracle" not in (tmp_path / "table2.md").read_text()
    assert ("* lyft2nus, seed 0: oracle 1.00, dgbev 0.75, oracle_noflip 1.25, dgbev_imgflip 0.87"
            in (tmp_path / "flips.md").read_text())


@pytest.mark.parametrize("scale", ["cpu", "gpu"])
def test_a_table_cell_is_one_train_run_call(scale):
    """``train/run.py --cfg table1_<scale>_<pair> --method M --set train.seed=S`` trains exactly the cell the table
    runner trains (one training key), for every pair and Table 1 method."""
    from dgbev_warp.training.cli import build_config, parse_args

    for pair in table1.PAIRS:
        for method in table1.TABLE_METHODS:
            for seed in (0, 1):
                args = parse_args(["--cfg", f"table1_{scale}_{pair}", "--method", method, "--set",
                                   f"train.seed={seed}"])
                cfg = build_config(args)
                cfg = cfg[0] if isinstance(cfg, tuple) else cfg
                want = table1.scale_config(pair, method, seed, scale)[0]
                assert table1.training_key(cfg) == table1.training_key(want), (pair, method, seed)
                assert cfg.name == want.name == f"table1_{scale}_{pair}"


def test_table_presets_are_listed_and_refuse_unknown_cells():
    from dgbev_warp.config import PRESETS
    from dgbev_warp.config.table_presets import cell_config

    assert {f"table1_{s}_{p}" for s in ("cpu", "gpu") for p in table1.PAIRS} <= set(PRESETS)
    with pytest.raises(ValueError, match="unknown pair 'lyft2kitti'"):
        cell_config("lyft2kitti", "dgbev", 0, "gpu")
    with pytest.raises(ValueError, match="--scale must be one of"):
        cell_config("lyft2nus", "dgbev", 0, "huge")
    with pytest.raises(ValueError, match="unknown method 'dgbev2'"):
        cell_config("lyft2nus", "dgbev2", 0, "gpu")
