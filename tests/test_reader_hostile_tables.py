"""nuScenes / Lyft tables edited to be wrong: the readers refuse them with an error naming the scene or sample, the
camera and the file, instead of looping forever, raising a raw ``KeyError`` or reading wrong geometry.

Each case edits one table of a copy of a tiny written dataset (the writers of ``dgbev_warp.data.formats``).
"""
from __future__ import annotations

import json
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest

from dgbev_warp.data.formats.lyft_writer import write_lyft
from dgbev_warp.data.formats.nuscenes_writer import write_nuscenes
from dgbev_warp.data.formats.toy import toy_rig, toy_samples
from dgbev_warp.data.readers import open_dataset
from dgbev_warp.rigs import get_rig

SPLITS = {"toy-a": "train", "toy-b": "val"}
TABLES = {"nuscenes": "v1.0-trainval", "lyft": "train_data"}


@pytest.fixture(scope="module", params=["nuscenes", "lyft"])
def written(request, tmp_path_factory):
    fmt = request.param
    root = tmp_path_factory.mktemp(fmt)
    rig = toy_rig(("CAM_FRONT", "CAM_BACK"))
    (write_nuscenes if fmt == "nuscenes" else write_lyft)(root, toy_samples(rig), SPLITS, rig)
    return fmt, root


def _copy(written, tmp_path) -> tuple[Path, Path]:
    fmt, root = written
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    return copy, copy / TABLES[fmt]


def _edit(table_dir: Path, name: str, fn) -> None:
    path = table_dir / f"{name}.json"
    rows = json.loads(path.read_text())
    fn(rows)
    path.write_text(json.dumps(rows))


@pytest.fixture(scope="module")
def reader(written, tmp_path_factory):
    """A reader over a copy of the dataset; cases edit its in-memory records (or files) and restore them."""
    fmt, root = written
    copy = tmp_path_factory.mktemp(f"{fmt}_copy") / "root"
    shutil.copytree(root, copy)
    return open_dataset(copy, "all")


@pytest.fixture
def cam_front_cs(reader):
    """The calibrated_sensor record (the devkit's own dict) of the first sample's CAM_FRONT, restored afterwards."""
    db = reader.db
    sd = db.get("sample_data", db.get("sample", reader._tokens[0])["data"]["CAM_FRONT"])
    cs = db.get("calibrated_sensor", sd["calibrated_sensor_token"])
    saved = dict(cs)
    yield cs
    cs.clear()
    cs.update(saved)


def test_sample_next_cycle_is_refused_not_looped(written, tmp_path):
    # a sample whose next points back to itself: the reader used to loop forever with memory growing. A timer
    # interrupts the (pure-Python) loop, so that a regression fails here instead of hanging the suite.
    copy, tables = _copy(written, tmp_path)
    samples = json.loads((tables / "sample.json").read_text())
    victim = samples[0]["token"]
    _edit(tables, "sample", lambda rows: [r.update(next=victim) for r in rows if r["token"] == victim])

    def timeout(signum, frame):
        raise TimeoutError("the reader did not return within 20 s on a sample.next cycle")

    old = signal.signal(signal.SIGALRM, timeout)
    signal.setitimer(signal.ITIMER_REAL, 20.0)
    try:
        with pytest.raises(ValueError, match=f"sample {victim} has next='{victim}', a sample already in the scene: "
                                             f"the next chain of .*sample.json is a cycle"):
            open_dataset(copy, "all")
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def test_unknown_next_token_names_scene_and_sample(written, tmp_path):
    copy, tables = _copy(written, tmp_path)
    samples = json.loads((tables / "sample.json").read_text())
    victim = samples[0]["token"]
    _edit(tables, "sample", lambda rows: [r.update(next="f" * 32) for r in rows if r["token"] == victim])
    with pytest.raises(ValueError, match=f"sample {victim} has next='{'f' * 32}', which is not a sample token of "
                                         f".*sample.json"):
        open_dataset(copy, "all")


@pytest.mark.parametrize("value,match", [
    (KeyError, "camera_intrinsic is missing"),
    ([[1000.0, 0.0], [0.0, 1000.0]], r"camera_intrinsic must be a 3x3 matrix, got shape \[2, 2\]"),
    ([[1000.0, 0, 50], [0, 1000, 40], [0, 0, float("nan")]], "camera_intrinsic must be finite"),
    ([[1000.0, 0, 50], [2000.0, 0, 100], [0, 0, 1]], "camera_intrinsic must be invertible"),
    ([[0.0] * 3] * 3, "camera_intrinsic must be invertible"),
    ([[1e20, 0, 50], [0, 1e20, 40], [0, 0, 1]], "is out of float32's range"),  # all-NaN geometry in training
])
def test_bad_intrinsic_names_sample_camera_and_file(reader, cam_front_cs, value, match):
    if value is KeyError:
        del cam_front_cs["camera_intrinsic"]
    else:
        cam_front_cs["camera_intrinsic"] = value
    with pytest.raises(ValueError, match=match) as info:
        reader[0]
    msg = str(info.value)
    assert f"sample {reader._tokens[0]} camera CAM_FRONT" in msg and "calibrated_sensor.json" in msg


@pytest.mark.parametrize("rotation,match", [
    ([0.0, 0.0, 0.0, 0.0], "must have unit norm"),
    ([2.0, 0.0, 0.0, 0.0], "must have unit norm"),
    ([1.0, 0.0, float("nan"), 0.0], "must be finite"),
    ([1.0, 0.0, 0.0], "must be 4 numbers"),
])
def test_bad_rotation_quaternion_is_refused(reader, cam_front_cs, rotation, match):
    # a zero quaternion used to become an all-zero rotation (every camera point at the camera centre)
    cam_front_cs["rotation"] = rotation
    with pytest.raises(ValueError, match=f"camera CAM_FRONT: calibrated_sensor .* rotation quaternion .*{match}"):
        reader[0]


def test_truncated_lidar_file_is_named(reader):
    db = reader.db
    token = reader._tokens[0]
    lidar = reader._resolve(db.get("sample_data", db.get("sample", token)["data"]["LIDAR_TOP"])["filename"])
    data = lidar.read_bytes()
    lidar.write_bytes(data[:-7])
    try:
        with pytest.raises(ValueError, match=f"{reader.dataset} sample {token} LIDAR_TOP: LiDAR file .*{lidar.name} "
                                             f"has {len(data) - 7} bytes"):
            reader[0]
    finally:
        lidar.write_bytes(data)


def test_image_of_another_size_than_its_record(reader):
    # the intrinsics are for the recorded size: an image stored at half size would put every point off by 2x
    import cv2

    cam = reader[0].cameras[0]
    data = cam.image_path.read_bytes()
    img = cam.load_image()
    small = cv2.resize(np.ascontiguousarray(img[:, :, ::-1]), (cam.width // 2, cam.height // 2))
    ok, buf = cv2.imencode(".jpg", small)
    assert ok
    cam.image_path.write_bytes(buf.tobytes())
    try:
        with pytest.raises(ValueError, match=f"camera {cam.name}: image file .*{cam.image_path.name} is "
                                             f"{cam.width // 2}x{cam.height // 2} pixels but its record says "
                                             f"{cam.width}x{cam.height}"):
            cam.load_image()
    finally:
        cam.image_path.write_bytes(data)


def test_good_tables_still_read(reader):
    # the fixtures restored every edit: the copy reads as written
    s = reader[0]
    assert len(s.cameras) == 2 and all(c.load_image().shape == (c.height, c.width, 3) for c in s.cameras)


def test_an_empty_split_is_named_not_an_index_error(tmp_path):
    import torch

    from dgbev_warp.config import get_preset
    from dgbev_warp.training.data_setup import build_domain

    rig = toy_rig(("CAM_FRONT", "CAM_BACK"))
    write_lyft(tmp_path, toy_samples(rig), {"toy-a": "train", "toy-b": "train"}, rig)  # split.json: "val": []
    cfg = get_preset("nus2lyft")
    cfg.data.target_root = str(tmp_path)
    with pytest.raises(ValueError, match=rf"the val split of the lyft data at {tmp_path} holds no samples"):
        build_domain(cfg, get_rig("lyft"), "val", torch.device("cpu"), log=lambda *a: None)
