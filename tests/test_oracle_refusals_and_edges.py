"""Documented refusals and edge rules of the user-facing modules, each stated from its documentation:

* rig files (``rig_file``'s docstring, ``docs/rigs.md``): every error is a ``ValueError`` naming the file, the camera
  and the field — checked here as the whole ``rig file F, camera 'C', field X: ...`` prefix, for the errors the
  first table of ``test_rig_files.py`` leaves out (lengths, missing keys, unknown nested keys, reversed ranges);
* per-camera membership (``per_camera``'s convention): the image is the closed ``[-0.5, W - 0.5] × [-0.5, H - 0.5]``,
  a centre at depth 0 is outside without a warning; the reports use the given range and only those;
* strict JSON (``exports``): NaN and infinities are ``null``, numpy scalars plain numbers;
* run folders (``run_folder``): ``--overwrite`` removes exactly the run's outputs (a linked folder is unlinked, its
  target kept), a lock is released when its process exits, nested run folders are created;
* inference (``infer``): non-finite camera matrices and non-uint8 tensors are refused naming the entry;
* checkpoints: RNG states that are not what ``rng_state`` returns are refused naming the entry;
* Table 1 files: the table's title, ``-`` for an undefined number, bad cell rows named with their value.
"""
import copy
import json
import math
import os
import re
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

from dgbev_warp.data.synth.rig_file import rig_from_document


def _cam(name="CAM_FRONT", **kw):
    c = {"name": name, "width": 800, "height": 450, "intrinsics": {"fx": 600.0, "fy": 610.0, "cx": 399.5, "cy": 224.5},
         "translation": [1.5, 0.0, 1.4], "yaw_pitch_roll_deg": [0.0, 0.0, 0.0]}
    c.update(kw)
    return c


def _doc(**kw):
    d = {"name": "my_car", "cameras": [_cam(), _cam("CAM_LEFT", yaw_pitch_roll_deg=[90.0, 0.0, 0.0])]}
    d.update(kw)
    return d


def _without(d, key):
    d = copy.deepcopy(d)
    del d[key]
    return d


REFUSED = [
    (_doc(cameras=[_cam(translation=[1.0, 1.4])]), "camera 'CAM_FRONT', field translation: expected a list of 3 numbers"),
    (_doc(cameras=[_cam(translation="1.0 0 1.4")]), "camera 'CAM_FRONT', field translation: expected a list of 3"),
    (_doc(cameras=[_without(_cam(), "yaw_pitch_roll_deg") | {"quaternion": [1.0, 0.0, 0.0]}]),
     "camera 'CAM_FRONT', field quaternion: expected a list of 4 numbers"),
    (_doc(cameras=[_without(_cam(), "yaw_pitch_roll_deg") | {"quaternion": [1.0, 0.0, 0.0, 0.0, 0.0]}]),
     "camera 'CAM_FRONT', field quaternion: expected a list of 4 numbers"),
    (_doc(cameras=[_cam(yaw_pitch_roll_deg=[0.0, 1.0])]),
     "camera 'CAM_FRONT', field yaw_pitch_roll_deg: expected a list of 3 numbers"),
    (_doc(cameras=[_without(_cam(), "width")]), "camera 'CAM_FRONT', field width: missing$"),
    (_doc(cameras=[_without(_cam(), "translation")]), "camera 'CAM_FRONT', field translation: missing$"),
    (_doc(cameras=[_cam(intrinsics={"fx": 1.0, "fy": 1.0, "cx": 1.0, "cy": 1.0, "skew": 0.0})]),
     "camera 'CAM_FRONT', field intrinsics.skew: unknown key; expected some of fx, fy, cx, cy"),
    (_doc(cameras=[_cam(intrinsics=[600.0, 600.0, 399.5, 224.5])]),
     "camera 'CAM_FRONT', field intrinsics: expected a mapping"),
    (_doc(training={"input_size": [256]}), r"field training.input_size: expected \[H, W\], got \[256\]"),
    (_doc(training={"input_size": 256}), r"field training.input_size: expected \[H, W\], got 256"),
    (_doc(training={"resize_delta": [0.2, -0.1]}), r"field training.resize_delta: need lo <= hi, got \[0.2, -0.1\]"),
    (_doc(training={"resize_delta": [0.1]}), "field training.resize_delta: expected a list of 2 numbers"),
    (_doc(training={"idd_depth_range": [0.0, 10.0]}), r"field training.idd_depth_range: need 0 < lo < hi"),
    (_doc(training={"difl_thresholds": []}), "field training.difl_thresholds: need at least one positive"),
    (_doc(training={"difl_thresholds": [-5.0, 600.0]}), "field training.difl_thresholds: need at least one positive"),
    (_doc(lidar={"beams": 0}), r"field lidar.beams: expected an integer in \[1, 4096\], got 0"),
    (_doc(lidar={"min_range": 80.0}), "field lidar.min_range: need 0 < min_range < max_range"),
    (_doc(lidar={"translation": [0.0, 0.0, -1.0]}), r"field lidar.translation\[2\]: the LiDAR is below the ground"),
    (_doc(lidar={"upper_deg": -40.0}), "field lidar.upper_deg: must be above lidar.lower_deg"),
    (_doc(lidar={"name": "LIDAR TOP"}), "field lidar.name: expected a name of letters"),
    (_doc(lidar={"spin": 10}), "field lidar.spin: unknown key"),
    (_doc(cameras="CAM_FRONT"), "field cameras: expected a list of 1 to 8 cameras, got 'CAM_FRONT'"),
    (_doc(cameras=[_cam(width=0)]), r"camera 'CAM_FRONT', field width: expected an integer in \[1, 16384\], got 0"),
    (_doc(cameras=[_cam(height=True)]), "camera 'CAM_FRONT', field height: expected an integer, got True"),
    (_doc(cameras=[_cam(intrinsics={"fx": True, "fy": 1.0, "cx": 1.0, "cy": 1.0})]),
     "camera 'CAM_FRONT', field intrinsics.fx: expected a number, got True"),
    (_doc(cameras=["CAM_FRONT"]), r"camera '#0', field : expected a mapping"),
]


@pytest.mark.parametrize("doc,message", REFUSED, ids=[f"{i}-" + re.sub(r"[^A-Za-z0-9]+", "_", m)[:40]
                                                       for i, (_, m) in enumerate(REFUSED)])
def test_each_refusal_names_the_file_the_camera_and_the_field(doc, message):
    with pytest.raises(ValueError) as exc:
        rig_from_document(doc, "cars/my_car.yaml")
    assert re.match(r"rig file cars/my_car\.yaml, " + message, str(exc.value)), str(exc.value)


def test_lidar_fields_as_written():
    from pyquaternion import Quaternion

    q = Quaternion(axis=[0, 0, 1], angle=-1.5)
    rig = rig_from_document(_doc(lidar={"name": "LIDAR_ROOF", "translation": [0.5, 0.1, 2.0],
                                        "quaternion": list(q.elements), "beams": 4, "upper_deg": 5.0,
                                        "lower_deg": -25.0, "azimuth_steps": 90, "min_range": 0.5,
                                        "max_range": 55.0}))
    lid = rig.lidar
    assert lid.name == "LIDAR_ROOF"
    np.testing.assert_allclose(lid.sensor2ego[:3, :3], q.rotation_matrix, atol=1e-12)
    np.testing.assert_array_equal(lid.sensor2ego[:3, 3], [0.5, 0.1, 2.0])
    np.testing.assert_allclose(np.degrees(lid.inclinations), [5.0, -5.0, -15.0, -25.0], atol=1e-12)
    assert (lid.azimuth_steps, lid.max_range, lid.min_range) == (90, 55.0, 0.5)
    one = rig_from_document(_doc(lidar={"beams": 1, "upper_deg": -2.0, "lower_deg": -2.0})).lidar  # one beam
    np.testing.assert_allclose(np.degrees(one.inclinations), [-2.0])


# ---- per-camera membership ----------------------------------------------------------------------------------
CV = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _ego(uv, z, K):
    """Ego points that project to pixels ``uv`` at depth ``z`` of a camera at the origin looking along +x."""
    x = (np.asarray(uv, float) - K[:2, 2]) / [K[0, 0], K[1, 1]] * z
    return np.c_[x, np.full(len(x), z)] @ CV.T


def test_the_image_edges_belong_to_the_image_and_depth_zero_does_not():
    from dgbev_warp.eval.per_camera import centres_in_camera

    K = np.array([[100.0, 0, 49.5], [0, 100.0, 29.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = CV
    # exact pixels (binary fractions): the four edges in, a quarter pixel beyond each out
    uv = [[-0.5, 10.0], [99.5, 10.0], [20.0, -0.5], [20.0, 59.5], [-0.75, 10.0], [99.75, 10.0], [20.0, -0.75],
          [20.0, 59.75]]
    assert centres_in_camera(_ego(uv, 1.0, K), K, T, 100, 60).tolist() == [True] * 4 + [False] * 4
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a centre in the camera's plane: outside, no division warning
        assert centres_in_camera(np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0]]), K, T, 100, 60).tolist() == [False] * 2
    assert centres_in_camera(np.zeros((0, 3)), K, T, 100, 60).shape == (0,)


def _boxes(centers, **extra):
    n = len(centers)
    return {"sample_token": "s", "centers": np.asarray(centers, float), "sizes": np.tile([4.0, 1.8, 1.5], (n, 1)),
            "yaws": np.zeros(n), "velocities": np.zeros((n, 2)), "labels": np.zeros(n, np.int64), **extra}


def test_per_camera_reports_use_the_given_range():
    from dgbev_warp.eval.per_camera import per_camera_reports

    cam = {"name": "front", "intrinsics": np.array([[300.0, 0, 320.0], [0, 300.0, 180.0], [0, 0, 1]]),
           "sensor2ego": np.block([[CV, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]), "width": 640,
           "height": 360}
    gt = _boxes([[20.0, 0.0, 0.0], [50.5, 1.0, 0.0], [70.0, -2.0, 0.0]],
                attributes=["vehicle.parked", "vehicle.moving", "vehicle.parked"])
    pred = _boxes([[20.0, 0.0, 0.0]], scores=np.array([0.9]), attributes=["vehicle.parked"])
    meta = [{"sample_token": "s", "cameras": [cam]}]
    # within the default 50 m only the matched box counts: AP 1; within 100 m two of three are missed
    assert per_camera_reports([pred], [gt], meta, ["vehicle"])["front"]["mAP"] == pytest.approx(1.0)
    far = per_camera_reports([pred], [gt], meta, ["vehicle"], max_range=100.0)["front"]
    assert far["num_gt"] == 3 and far["mAP"] < 0.5
    assert per_camera_reports([], [], [], ["vehicle"]) == {}


# ---- strict JSON ----------------------------------------------------------------------------------------------
def test_strict_json_writes_null_for_non_finite_numbers_and_plain_numpy_numbers():
    from dgbev_warp.training.exports import finite_or_none, strict_json

    obj = {"a": float("nan"), "b": [float("inf"), 1.5, np.float32(-np.inf)], "c": (np.int64(3), np.float64(2.5)),
           "d": np.array([1.0, np.nan]), "e": None, "f": "x", "g": True}
    assert json.loads(strict_json(obj)) == {"a": None, "b": [None, 1.5, None], "c": [3, 2.5], "d": [1.0, None],
                                            "e": None, "f": "x", "g": True}
    out = finite_or_none(obj)
    assert type(out["c"][0]) is int and type(out["c"][1]) is float and out["g"] is True


# ---- run folders ----------------------------------------------------------------------------------------------
def test_overwrite_removes_exactly_the_runs_outputs(tmp_path):
    from dgbev_warp.training.run_folder import RUN_OUTPUTS, clear_run, holds_run

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")
    (run / "checkpoints").mkdir()
    (run / "checkpoints" / "last.pt").write_bytes(b"x")
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / "keep.txt").write_text("kept")
    (run / "predictions").symlink_to(target, target_is_directory=True)
    (run / "notes.txt").write_text("mine")
    assert holds_run(run) == ["config.json", "checkpoints", "predictions"]
    assert clear_run(run) == ["config.json", "checkpoints", "predictions"]
    assert sorted(p.name for p in run.iterdir()) == ["notes.txt"]
    assert (target / "keep.txt").read_text() == "kept"  # a linked folder is unlinked, not emptied
    assert holds_run(run) == [] and clear_run(run) == []
    assert holds_run(tmp_path / "absent") == [] and holds_run(run / "notes.txt") == []
    assert set(RUN_OUTPUTS) >= {"config.json", "checkpoints", "predictions", "metrics.json"}


def test_a_lock_goes_with_its_process_and_nested_folders_are_made(tmp_path):
    from dgbev_warp.training.run_folder import acquire_lock, release_lock

    lock = acquire_lock(tmp_path / "x" / "y" / "run")  # in this process: the folders are made
    assert lock == tmp_path / "x" / "y" / "run" / ".lock" and lock.is_file()
    release_lock(lock)
    folder = tmp_path / "a" / "b" / "run"
    code = ("import sys; from pathlib import Path; from dgbev_warp.training.run_folder import acquire_lock; "
            "lock = acquire_lock(Path(sys.argv[1])); print(lock.read_text().split()[0])")
    env = dict(os.environ, PYTHONPATH=os.getcwd() + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", code, str(folder)], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stderr == "" and int(r.stdout) > 0
    assert folder.is_dir() and not (folder / ".lock").exists()  # released at exit


# ---- inference input checks ----------------------------------------------------------------------------------
def test_inference_inputs_refused_naming_the_entry():
    from dgbev_warp.infer import _images, _matrices

    K = np.tile(np.eye(3), (3, 1, 1))
    K[2, 1, 1] = np.nan
    with pytest.raises(ValueError, match=r"^intrinsics\[2\] holds non-finite values$"):
        _matrices(K, 3, (3, 3), "intrinsics")
    T = np.tile(np.eye(4), (2, 1, 1))
    T[0, 0, 3] = np.inf
    with pytest.raises(ValueError, match=r"^cam2ego\[0\] holds non-finite values$"):
        _matrices(T, 2, (4, 4), "cam2ego")
    with pytest.raises(ValueError, match=r"intrinsics must be \[2, 3, 3\]"):
        _matrices(K, 2, (3, 3), "intrinsics")
    for bad in (torch.zeros(2, 3, 8, 8), torch.zeros(2, 4, 8, 8, dtype=torch.uint8), torch.zeros(3, 8, 8,
                                                                                                  dtype=torch.uint8)):
        with pytest.raises(ValueError, match=r"images as a tensor must be \[N, 3, H, W\] uint8"):
            _images(bad)
    with pytest.raises(ValueError, match=r"images\[1\] must be \[H, W, 3\] uint8 RGB"):
        _images([np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4, 3), np.float32)])
    got = _images(torch.arange(2 * 3 * 2 * 2, dtype=torch.uint8).reshape(2, 3, 2, 2))
    assert [g.shape for g in got] == [(3, 2, 2)] * 2 and got[1][0, 0, 0] == 12


# ---- RNG states -----------------------------------------------------------------------------------------------
def _rng():
    from dgbev_warp.training.checkpoint import rng_state

    return rng_state()


@pytest.mark.parametrize("entry,value,message", [
    ("torch", torch.zeros(5, dtype=torch.int32), r"entry 'torch' must be a 1-D uint8 tensor \(torch.get_rng_state\(\)\), "
                                                  r"got Tensor torch.int32 \[5\]$"),
    ("torch", [1, 2], r"entry 'torch' must be a 1-D uint8 tensor \(torch.get_rng_state\(\)\), got list  \[\]$"),
    ("numpy", "keys", r"entry 'numpy' must be \{keys: int64 tensor \[624\], pos: int, has_gauss: int, gauss: float\} "
                      r"\(numpy.random.get_state\(\)\)$"),
])
def test_rng_states_refused_naming_the_entry(entry, value, message):
    from dgbev_warp.training.checkpoint import check_rng_state

    st = _rng()
    st[entry] = value
    with pytest.raises(ValueError, match="^ck: " + message):
        check_rng_state(st, "ck")


@pytest.mark.parametrize("key,value", [("keys", torch.zeros(624, dtype=torch.int32)), ("keys", torch.zeros(623, dtype=torch.int64)),
                                       ("pos", 3.0), ("has_gauss", None), ("gauss", 1)])
def test_a_numpy_state_with_any_wrong_part_is_refused(key, value):
    from dgbev_warp.training.checkpoint import check_rng_state

    st = _rng()
    st["numpy"] = dict(st["numpy"], **{key: value})
    with pytest.raises(ValueError, match="entry 'numpy' must be"):
        check_rng_state(st, "ck")


def test_a_checkpoint_that_is_not_a_training_checkpoint_names_what_it_has(tmp_path):
    from dgbev_warp.training.checkpoint import check_training_checkpoint, load_training_checkpoint, save_checkpoint

    save_checkpoint(tmp_path / "w.pt", model={}, step=3)
    with pytest.raises(ValueError, match=r"it has \['model', 'step'\]\); --eval-only evaluates bare weights"):
        load_training_checkpoint(tmp_path / "w.pt")
    with pytest.raises(ValueError, match=r"it has list\); --eval-only"):
        check_training_checkpoint([1], tmp_path / "w.pt")


def test_a_training_checkpoint_loads_onto_the_device_asked_for(tmp_path, device):
    from dgbev_warp.training.checkpoint import load_training_checkpoint, save_checkpoint

    save_checkpoint(tmp_path / "t.pt", model={"w": torch.ones(3)}, optimizer={}, scheduler={}, step=1, rng=_rng())
    ck = load_training_checkpoint(tmp_path / "t.pt", map_location=device)
    assert ck["model"]["w"].device.type == device.type and ck["step"] == 1


# ---- Table 1 files -------------------------------------------------------------------------------------------
def test_table_files_carry_their_title_and_a_dash_for_undefined_numbers(tmp_path):
    from dgbev_warp.training import table1

    row = {"pair": "lyft2nus", "method": "dgbev", "seed": 0, "domain": "target", "map": 0.25, "mate": None,
           "mase": 0.5, "maoe": 0.75, "nds_star": 0.125, "steps": 4, "wall_s": 90.0, "device": "cpu", "commit": "c"}
    table1.write_table(tmp_path, [row], "tiny")
    md = (tmp_path / "table1.md").read_text().splitlines()
    assert md[0] == "# Table 1 on the synthetic cross-rig benchmark (tiny scale)"
    assert "| lyft2nus | dgbev | 0 | target | 0.250 | - | 0.500 | 0.750 | 0.125 | 4 | 1.5 | cpu | c |" in md
    bad = dict(row, wall_s=-1.0)
    with pytest.raises(ValueError, match=r"rows\[0\]\.wall_s must be a finite number >= 0, got -1\.0"):
        table1._check_cell({"rows": [bad]}, tmp_path / "cell.json", "lyft2nus", "dgbev", 0)


def _md_tables(text):
    """Every markdown table of ``text`` as (header cells, rows of cells); each row must have the header's count."""
    tables, cur = [], None
    for line in text.splitlines():
        if line.startswith("|"):
            assert line.endswith("|"), line
            cells = [c.strip() for c in line[1:-1].split("|")]
            if cur is None:
                cur = (cells, [])
            elif all(set(c) == {"-"} for c in cells):
                assert len(cells) == len(cur[0]) and not cur[1], line
            else:
                assert len(cells) == len(cur[0]), line
                cur[1].append(cells)
        elif cur is not None:
            tables.append(cur)
            cur = None
    if cur is not None:
        tables.append(cur)
    return tables


def _row(pair, method, seed, domain, nds, mp=0.5):
    return {"pair": pair, "method": method, "seed": seed, "domain": domain, "map": mp, "mate": 0.25, "mase": 0.125,
            "maoe": 0.375, "nds_star": nds, "steps": 8, "wall_s": 120.0, "device": "cpu", "commit": "c0ffee",
            "heading": {"tp": 7, "flip_rate": 0.25, "axis_err": 0.5} if domain == "target" else None,
            "train_heading": {"tp": 3, "flip_rate": 0.125, "axis_err": 0.0}}


def test_table_markdown_by_hand(tmp_path):
    from dgbev_warp.training import table1

    nds = {("lyft2nus", 0): {"oracle": 0.8, "source_only": 0.2, "dgbev": 0.4},
           ("nus2lyft", 0): {"oracle": 0.5, "source_only": 0.25, "dgbev": 0.45}}
    rows = []
    for (pair, seed), by in nds.items():
        for m, v in by.items():
            rows += [_row(pair, m, seed, "target", v), _row(pair, m, seed, "source", 0.9)]
    table1.write_table(tmp_path, rows, "tiny")
    assert len(_md_tables((tmp_path / "table1.md").read_text())) == 4  # no depth bands: an empty band table
    rows[0]["depth_abs_rel"] = {"0-20m": {"abs_rel": 0.125}, "20-40m": {"abs_rel": 0.25}}
    table1.write_table(tmp_path, rows, "tiny")
    text = (tmp_path / "table1.md").read_text()
    tables = _md_tables(text)
    main, bands, heading, spread = tables[0], tables[1], tables[-2], tables[-1]
    assert bands == (["pair", "method", "seed", "0-20m", "20-40m"], [["lyft2nus", "oracle", "0", "0.125", "0.250"]])
    assert main[0] == ["pair", "method", "seed", "domain", "mAP", "mATE", "mASE", "mAOE", "NDS*", "steps",
                       "wall (min)", "device", "commit"]
    assert main[1][0] == ["lyft2nus", "oracle", "0", "target", "0.500", "0.250", "0.125", "0.375", "0.800", "8",
                          "2.0", "cpu", "c0ffee"]
    assert len(main[1]) == 12
    assert spread[0] == ["pair", "method", "domain", "seeds", "NDS* mean", "NDS* min–max", "mAP mean", "mAP min–max"]
    assert heading[1][0] == ["lyft2nus", "oracle", "0", "7", "0.250", "0.500", "0.125"]
    assert len(heading[1]) == 6  # target rows only
    # target NDS* relative to the Oracle of the same pair and seed, by hand
    assert "* lyft2nus, seed 0: oracle 1.00, source_only 0.25, dgbev 0.50" in text
    assert "* nus2lyft, seed 0: oracle 1.00, source_only 0.50, dgbev 0.90" in text
    assert json.loads((tmp_path / "table1.json").read_text())["rows"] == rows


def test_ablation_and_flip_tables_hold_their_cells_in_order(tmp_path):
    from dgbev_warp.training import table1

    rows = []
    for m in ("dgbev", "idd_dpa", "oracle", "source_only", "idd", "dgbev_closed_form", "oracle_bevflip",
              "oracle_noflip", "dgbev_imgflip"):
        rows.append(_row("lyft2nus", m, 0, "target", 0.3))
    rows.append(_row("nus2lyft", "source_only", 0, "target", 0.3))  # no ablation cell of that pair: not in Table 2
    table1.write_table(tmp_path, rows, "tiny")
    t2 = json.loads((tmp_path / "table2.json").read_text())["rows"]
    assert [(r["pair"], r["method"]) for r in t2] == [("lyft2nus", m) for m in
                                                      ("source_only", "idd", "idd_dpa", "dgbev", "dgbev_closed_form")]
    flips = json.loads((tmp_path / "flips.json").read_text())["rows"]
    assert [r["method"] for r in flips] == ["oracle", "oracle_noflip", "oracle_bevflip", "dgbev", "dgbev_imgflip"]
    t1 = json.loads((tmp_path / "table1.json").read_text())["rows"]
    assert [r["method"] for r in t1] == ["dgbev", "oracle", "source_only", "source_only"]
    for stem in ("table2", "flips"):
        main = _md_tables((tmp_path / f"{stem}.md").read_text())[0]
        assert [r[1] for r in main[1]] == [r["method"] for r in (t2 if stem == "table2" else flips)]


def test_config_differences_of_a_key_neither_the_checkpoint_nor_the_defaults_know():
    from dgbev_warp.training.checkpoint import config_differences

    assert config_differences({"train": {}}, {"train": {"new_key": None}}, {"train": {}}) == \
        [("train.new_key", "(absent)", None)]
    assert config_differences({"a": 1}, {"a": 1, "b": 2}, {"b": 2}) == []  # the default stands in for the saved value
    assert config_differences({"a": [1, 2]}, {"a": (1, 2)}) == []


def test_a_damaged_checkpoint_names_both_digests(tmp_path):
    from dgbev_warp.training.checkpoint import load_checkpoint, save_checkpoint

    save_checkpoint(tmp_path / "c.pt", w=torch.ones(2))
    ck = torch.load(tmp_path / "c.pt", weights_only=True)
    ck["w"][0] = 5.0
    torch.save(ck, tmp_path / "c.pt")
    with pytest.raises(ValueError, match=r"\(sha256 [0-9a-f]{16}\.\.\., content [0-9a-f]{16}\.\.\.\); use another"):
        load_checkpoint(tmp_path / "c.pt")


def test_rng_state_holds_the_cuda_generators_where_there_is_a_gpu():
    from dgbev_warp.training.checkpoint import rng_state

    assert ("cuda" in rng_state()) == torch.cuda.is_available()


def test_keep_visible_takes_tensors_that_require_grad_and_keeps_their_device(device):
    from dgbev_warp.eval.visibility import keep_visible

    K = np.array([[100.0, 0, 49.5], [0, 100.0, 29.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = CV
    cam = {"intrinsics": K, "sensor2ego": T, "width": 100, "height": 60}
    centers = torch.tensor([[10.0, 0.0, 0.0], [-10.0, 0.0, 0.0]], device=device, requires_grad=True)
    boxes = {"centers": centers, "sizes": torch.ones(2, 3, device=device), "yaws": torch.zeros(2, device=device),
             "scores": torch.tensor([0.5, 0.7], device=device), "n": torch.tensor(3)}
    out = keep_visible(boxes, [cam])
    assert out["scores"].tolist() == [0.5] and out["scores"].device.type == device.type
    assert out["centers"].shape == (1, 3) and out["n"].item() == 3


@pytest.mark.parametrize("bins", [[2.0, 4.0, 6.0], [0.5, 0.75, 2.0, 10.0], [1.0, 1.25]])
def test_nearest_bin_edges_are_half_a_spacing_beyond_the_ends(bins):
    from dgbev_warp.model.depth_target import nearest_bin

    lo, hi = bins[0] - (bins[1] - bins[0]) / 2, bins[-1] + (bins[-1] - bins[-2]) / 2
    d = torch.tensor([lo - 1e-9, lo, (lo + bins[0]) / 2, hi - 1e-9, hi], dtype=torch.float64)
    assert nearest_bin(d, torch.tensor(bins, dtype=torch.float64)).tolist() == [-1, 0, 0, len(bins) - 1, -1]
    for bad in ([1.0], [2.0, 1.0], [[1.0, 2.0]]):
        with pytest.raises(ValueError, match=r"^depth_bins must be 1-D, strictly increasing, with at least 2 bins, "
                                             r"got \[\d+(, \d+)?\]$"):
            nearest_bin(d, torch.tensor(bad, dtype=torch.float64))


def test_checkpoint_content_that_is_not_plain_is_refused_naming_it():
    from dgbev_warp.training.checkpoint import payload_digest

    with pytest.raises(TypeError, match=r"^checkpoint content holds a set \(\{1\}\); a checkpoint holds tensors, numbers, "
                                        r"strings, None and dicts/lists/tuples of them only$"):
        payload_digest({"a": {1}})
    for view in (torch.zeros(1).expand(1000), torch.zeros(100).as_strided((200,), (0,)),
                 torch.zeros(10, dtype=torch.float64).as_strided((4, 4), (2, 1))):
        with pytest.raises(TypeError, match="larger than its storage"):
            payload_digest({"w": view})
    payload_digest({"w": torch.zeros(100).as_strided((50,), (2,))})  # a strided view inside its storage is fine
