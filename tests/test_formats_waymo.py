"""Waymo v2 parquet writer/reader round trip, camera-frame conversion and range-image conventions."""
import numpy as np
import pytest

from dgbev_warp.data.formats import waymo_common as wc
from dgbev_warp.data.formats.toy import toy_rig, toy_samples
from dgbev_warp.data.formats.waymo_writer import write_waymo
from dgbev_warp.data.readers import open_dataset
from image_checks import MIN_LUMA_PSNR, luma_psnr

SPLITS = {"toy-a": "train", "toy-b": "val"}
CAMS = ("FRONT", "SIDE_LEFT", "FRONT_RIGHT")


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("waymo")
    rig = toy_rig(CAMS)
    src = [s for s, _ in toy_samples(rig)]
    images = [im for _, im in toy_samples(rig)]  # camera name -> source RGB image, per sample
    write_waymo(root, toy_samples(rig), SPLITS, rig)
    return root, rig, src, images


def test_v2_columns(written):
    import pyarrow.parquet as pq

    root, _, _, _ = written
    for comp in wc.COMPONENTS:
        assert (root / "training" / comp / "toy-a.parquet").is_file()
        assert (root / "validation" / comp / "toy-b.parquet").is_file()
    t = pq.read_table(root / "training" / "camera_calibration" / "toy-a.parquet")
    for col in ("key.segment_context_name", "key.camera_name", "[CameraCalibrationComponent].intrinsic.f_u",
                "[CameraCalibrationComponent].extrinsic.transform"):
        assert col in t.column_names
    assert sorted(t.column("key.camera_name").to_pylist()) == [1, 3, 4]  # FRONT, FRONT_RIGHT, SIDE_LEFT
    b = pq.read_table(root / "training" / "lidar_box" / "toy-a.parquet")
    for col in ("key.laser_object_id", "[LiDARBoxComponent].box.center.x", "[LiDARBoxComponent].box.heading",
                "[LiDARBoxComponent].type"):
        assert col in b.column_names
    assert set(b.column("[LiDARBoxComponent].type").to_pylist()) == {1, 2, 4}
    li = pq.read_table(root / "training" / "lidar" / "toy-a.parquet").to_pylist()[0]
    assert li["key.laser_name"] == 1 and li["[LiDARComponent].range_image_return1.shape"] == [8, 64, 4]


def test_camera_frame_conversion():
    # an OpenCV camera looking straight ahead (z_cv = +x ego, x_cv = -y ego, y_cv = -z ego) is Waymo identity
    s2e = np.eye(4)
    s2e[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    s2e[:3, 3] = [1.5, 0.1, 2.0]
    ext = wc.extrinsic_from_sensor2ego(s2e)
    np.testing.assert_allclose(ext[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(ext[:3, 3], [1.5, 0.1, 2.0])
    # a camera looking left: Waymo camera +x (forward) must be ego +y
    s2e_left = np.eye(4)
    s2e_left[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]
    np.testing.assert_allclose(wc.extrinsic_from_sensor2ego(s2e_left)[:3, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(wc.sensor2ego_from_extrinsic(wc.extrinsic_from_sensor2ego(s2e_left)), s2e_left)
    with pytest.raises(ValueError, match="FRONT"):
        wc.camera_enum("CAM_BACK")
    assert wc.camera_enum("CAM_FRONT_LEFT") == 2 and wc.camera_enum("SIDE_RIGHT") == 5


def test_range_image_layout():
    W, incl = 8, np.array([-0.2, 0.0, 0.1])
    ext = np.eye(4)
    az = wc.column_azimuths(W, ext)
    # Waymo: column c has azimuth pi * (1 - (2c + 1) / W): column 0 just left of straight behind, decreasing
    np.testing.assert_allclose(az, np.pi * np.array([7, 5, 3, 1, -1, -3, -5, -7]) / 8)
    a_fwd, a_left = az[W // 2], az[1]  # slightly right of ahead; left-behind
    pts = np.array([[10.0 * np.cos(a_fwd), 10.0 * np.sin(a_fwd), 0.0, 0.5],  # level beam (row 1)
                    [5.0 * np.cos(a_left), 5.0 * np.sin(a_left), 5.0 * np.tan(0.1), 0.25],  # top beam (row 0)
                    [20.0 * np.cos(a_fwd), 20.0 * np.sin(a_fwd), 0.0, 0.1]])  # behind point 0, same cell: hidden
    ri = wc.points_to_range_image(pts, incl, W, ext)
    assert ri[1, W // 2, 0] == pytest.approx(10.0) and ri[1, W // 2, 1] == pytest.approx(0.5)
    assert ri[0, 1, 0] == pytest.approx(np.hypot(5.0, 5.0 * np.tan(0.1)))
    assert (ri[:, :, 0] > 0).sum() == 2
    back = wc.range_image_to_points(ri, incl, ext)
    np.testing.assert_allclose(back[np.argsort(back[:, 3])], pts[[1, 0]], atol=1e-5)
    # a laser yawed by +90 deg: columns stay vehicle-frame azimuths
    ext_yaw = np.eye(4)
    ext_yaw[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    ri_yaw = wc.points_to_range_image(pts, incl, W, ext_yaw)
    np.testing.assert_array_equal(ri_yaw[:, :, 0] > 0, ri[:, :, 0] > 0)


def test_round_trip(written):
    import pyarrow.parquet as pq

    root, _, src, images = written
    for split, offset in (("train", 0), ("val", 3)):
        reader = open_dataset(root, split)
        assert reader.dataset == "waymo" and len(reader) == 3
        assert reader.camera_names == ["FRONT", "FRONT_RIGHT", "SIDE_LEFT"]
        for k in range(3):
            out, ref = reader[k], src[offset + k]
            assert out.timestamp == ref.timestamp and out.scene == ref.scene
            np.testing.assert_allclose(out.ego2global, ref.ego2global, atol=1e-6)
            for co in out.cameras:
                cr = ref.camera(co.name)
                np.testing.assert_allclose(co.intrinsics, cr.intrinsics, atol=1e-6)
                np.testing.assert_allclose(co.sensor2ego, cr.sensor2ego, atol=1e-6)
                assert (co.width, co.height) == (cr.width, cr.height)
                img = co.load_image()
                assert img.shape == (cr.height, cr.width, 3)
                psnr = luma_psnr(img, images[offset + k][co.name])
                assert psnr >= MIN_LUMA_PSNR, f"{out.token} {co.name}: luma PSNR {psnr:.1f} dB"
            idx = [i for i, c in enumerate(ref.boxes.categories) if c != "movable_object.barrier"]
            b = out.boxes
            np.testing.assert_allclose(b.centers, ref.boxes.centers[idx], atol=1e-6)
            np.testing.assert_allclose(b.sizes, ref.boxes.sizes[idx], atol=1e-6)
            np.testing.assert_allclose(b.yaws, ref.boxes.yaws[idx], atol=1e-6)
            np.testing.assert_allclose(b.velocities, ref.boxes.velocities[idx], atol=1e-6)
            assert b.instance_ids == [ref.boxes.instance_ids[i] for i in idx]
            # num_lidar_points_in_box is the only point count: no radar, so the point filter is LiDAR-only
            np.testing.assert_array_equal(b.num_lidar_pts, ref.boxes.num_lidar_pts[idx])
            assert b.num_radar_pts is None
            assert list(b.labels) == [0 if c == "TYPE_VEHICLE" else -1 for c in b.categories]
            a = out.lidar_points[np.lexsort(out.lidar_points.T[:3])]
            r = ref.lidar_points[np.lexsort(ref.lidar_points.T[:3])]
            np.testing.assert_allclose(a, r, atol=1e-4)  # toy points sit on cell centres; float32 storage
    # without speed columns the velocity is NaN
    p = root / "training" / "lidar_box" / "toy-a.parquet"
    t = pq.read_table(p)
    keep = [c for c in t.column_names if ".speed." not in c]
    pq.write_table(t.select(keep), p)
    try:
        assert np.isnan(open_dataset(root, "train")[0].boxes.velocities).all()
    finally:
        pq.write_table(t, p)


def test_bad_inputs(written, tmp_path):
    import shutil

    root, _, _, _ = written
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    (copy / "validation" / "vehicle_pose" / "toy-b.parquet").unlink()
    with pytest.raises(FileNotFoundError, match="vehicle_pose"):
        open_dataset(copy, "val")
    with pytest.raises(ValueError, match="camera_image"):
        open_dataset(copy, "test", fmt="waymo")
    (copy / "training" / "lidar_calibration" / "toy-a.parquet").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="lidar_calibration"):
        open_dataset(copy, "train")[0]


def test_bad_images(written, tmp_path):
    """A corrupt JPEG inside camera_image/<context>.parquet is reported against that file, frame and camera (not only
    against the reader's image cache copy); so is a cache file that disappeared."""
    import re
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    root, _, src, _ = written
    copy = tmp_path / "copy"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns("_dgbev_image_cache"))
    p = copy / "training" / "camera_image" / "toy-a.parquet"
    t = pq.read_table(p)
    col = wc.CAM_IMG + "image"
    data = t.column(col).to_pylist()
    row = 4  # some camera of some frame other than the first
    ts, enum = t.column(wc.K + "frame_timestamp_micros")[row].as_py(), t.column(wc.K + "camera_name")[row].as_py()
    name = wc.CAMERA_NAMES[enum]
    data[row] = b"garbage"
    i = t.column_names.index(col)
    pq.write_table(t.set_column(i, t.schema.field(i), pa.array(data, type=t.schema.field(i).type)), p)
    reader = open_dataset(copy, "train")
    sample = reader[[s.timestamp for s in src].index(ts)]
    assert sample.timestamp == ts
    cam = sample.camera(name)
    origin = rf"camera_image[/\\]toy-a\.parquet, frame {ts}, camera {name}"
    with pytest.raises(ValueError, match=origin) as err:
        cam.load_image()
    assert cam.image_path.name in str(err.value)  # the cache copy is still named too
    for other in sample.cameras:  # the other cameras of that frame are fine
        if other.name != name:
            assert other.load_image().shape == (other.height, other.width, 3)
    # a cache file removed after the sample was read: FileNotFoundError naming the cache file and the origin
    ok = sample.cameras[0] if sample.cameras[0].name != name else sample.cameras[1]
    ok.image_path.unlink()
    with pytest.raises(FileNotFoundError, match=re.escape(ok.image_path.name)) as err:
        ok.load_image()
    assert re.search(rf"camera_image[/\\]toy-a\.parquet, frame {ts}, camera {ok.name}", str(err.value))


@pytest.mark.parametrize("value, match", [(float("nan"), "camera_intrinsic must be finite"),
                                          (0.0, "camera_intrinsic must be invertible")])
def test_bad_focal_length_names_context_camera_and_file(written, tmp_path, value, match):
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    root = written[0]
    copy = tmp_path / "copy"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns("_dgbev_image_cache"))
    p = copy / "training" / "camera_calibration" / "toy-a.parquet"
    t = pq.read_table(p)
    col = wc.CAM_CAL + "intrinsic.f_u"
    vals = t.column(col).to_pylist()
    vals[0] = value
    i = t.column_names.index(col)
    pq.write_table(t.set_column(i, t.schema.field(i), pa.array(vals, type=t.schema.field(i).type)), p)
    name = wc.CAMERA_NAMES[t.column(wc.K + "camera_name")[0].as_py()]
    with pytest.raises(ValueError, match=rf"waymo context toy-a camera {name}: .*camera_calibration.toy-a\.parquet: "
                                         rf"{match}"):
        open_dataset(copy, "train")[0]
