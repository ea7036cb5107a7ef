"""nuScenes writer/reader round trip on tiny hand-built samples, checked through our reader AND nuscenes-devkit."""
import json

import numpy as np
import pytest

from dgbev_warp.data.formats.classes import ClassMap
from dgbev_warp.data.formats.nuscenes_writer import nuscenes_attributes, write_nuscenes
from dgbev_warp.data.formats.toy import toy_rig, toy_samples
from dgbev_warp.data.readers import open_dataset
from image_checks import MIN_LUMA_PSNR, luma_psnr

SPLITS = {"toy-a": "train", "toy-b": "val"}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("nus")
    rig = toy_rig(("CAM_FRONT", "CAM_BACK_LEFT"))
    src = [s for s, _ in toy_samples(rig)]
    images = [im for _, im in toy_samples(rig)]  # camera name -> source RGB image, per sample
    write_nuscenes(root, toy_samples(rig), SPLITS, rig)
    return root, rig, src, images


def _match(out, src_sample):
    """Indices into the source boxes of the reader's boxes (by category order: one box per category)."""
    return [src_sample.boxes.categories.index(c) for c in out.boxes.categories]


def test_devkit_loads_and_splits(written):
    from nuscenes.nuscenes import NuScenes
    from nuscenes.utils.splits import create_splits_scenes

    root, _, src, _ = written
    nusc = NuScenes("v1.0-trainval", str(root), verbose=False)
    assert len(nusc.sample) == len(src) and len(nusc.scene) == 2
    splits = create_splits_scenes()
    by_split = {s["name"]: ("train" if s["name"] in splits["train"] else "val" if s["name"] in splits["val"] else "?")
                for s in nusc.scene}
    assert sorted(by_split.values()) == ["train", "val"]
    for name in ("attribute", "visibility", "map", "log", "instance"):
        assert len(getattr(nusc, name)) > 0
    # linked lists: first sample of each scene has no prev, walking next visits nbr_samples samples
    for scene in nusc.scene:
        tok, n = scene["first_sample_token"], 0
        assert nusc.get("sample", tok)["prev"] == ""
        while tok:
            n += 1
            tok = nusc.get("sample", tok)["next"]
        assert n == scene["nbr_samples"] == 3
    # LiDAR file: 5 float32 per point, in the sensor frame
    sd = nusc.get("sample_data", nusc.sample[0]["data"]["LIDAR_TOP"])
    raw = np.fromfile(root / sd["filename"], np.float32)
    assert sd["filename"].endswith(".pcd.bin") and raw.size % 5 == 0 and raw.size // 5 == len(src[0].lidar_points)


def test_round_trip_through_reader_and_devkit(written):
    from nuscenes.nuscenes import NuScenes

    root, rig, src, images = written
    train = open_dataset(root, "train", classes="nuscenes10")
    val = open_dataset(root, "val")
    assert train.dataset == "nuscenes" and len(train) == 3 and len(val) == 3
    assert train.camera_names == ["CAM_FRONT", "CAM_BACK_LEFT"]
    assert val.classes == ["vehicle"]
    nusc = NuScenes("v1.0-trainval", str(root), verbose=False)
    for reader, offset in ((train, 0), (val, 3)):
        for k in range(3):
            out, ref = reader[k], src[offset + k]
            assert out.timestamp == ref.timestamp and out.dataset == "nuscenes"
            np.testing.assert_allclose(out.ego2global, ref.ego2global, atol=1e-6)
            for cam_out, cam_ref in zip(out.cameras, ref.cameras):
                assert cam_out.name == cam_ref.name and cam_out.timestamp == cam_ref.timestamp
                np.testing.assert_allclose(cam_out.intrinsics, cam_ref.intrinsics, atol=1e-6)
                np.testing.assert_allclose(cam_out.sensor2ego, cam_ref.sensor2ego, atol=1e-6)
                img = cam_out.load_image()
                assert img.shape == (cam_ref.height, cam_ref.width, 3)
                psnr = luma_psnr(img, images[offset + k][cam_ref.name])
                assert psnr >= MIN_LUMA_PSNR, f"{out.token} {cam_out.name}: luma PSNR {psnr:.1f} dB"
            idx = _match(out, ref)
            b, r = out.boxes, ref.boxes
            np.testing.assert_allclose(b.centers, r.centers[idx], atol=1e-6)
            np.testing.assert_allclose(b.sizes, r.sizes[idx], atol=1e-6)
            dyaw = np.angle(np.exp(1j * (b.yaws - r.yaws[idx])))
            np.testing.assert_allclose(dyaw, 0.0, atol=1e-6)
            np.testing.assert_allclose(b.velocities, r.velocities[idx], atol=1e-6)
            np.testing.assert_array_equal(b.num_lidar_pts, r.num_lidar_pts[idx])
            np.testing.assert_array_equal(b.num_radar_pts, r.num_radar_pts[idx])  # radar-only boxes included
            speeds = [float(np.hypot(*v)) if np.all(np.isfinite(v)) else 0.0 for v in r.velocities[idx]]
            want = [(nuscenes_attributes(c, s) or [""])[0] for c, s in zip(b.categories, speeds)]
            assert b.attributes == want
            np.testing.assert_allclose(out.lidar_points, ref.lidar_points, atol=1e-4)  # float32 storage
            # devkit view of the same sample: global box = ego2global applied to our ego box
            rec = nusc.get("sample", out.token)
            assert rec["timestamp"] == ref.timestamp
            for tok, c in zip(rec["anns"], b.centers):
                box = nusc.get_box(tok)
                np.testing.assert_allclose(box.center, ref.ego2global[:3, :3] @ c + ref.ego2global[:3, 3], atol=1e-6)
            # the devkit's evaluation point count (load_gt: num_lidar_pts + num_radar_pts) = ours
            assert [nusc.get("sample_annotation", t)["num_lidar_pts"] + nusc.get("sample_annotation", t)["num_radar_pts"]
                    for t in rec["anns"]] == list(b.num_lidar_pts + b.num_radar_pts)
    # labels follow the class map: nuscenes10 vs the paper's single vehicle class
    s_train = train[0]
    assert list(s_train.boxes.labels) == [train.classes.index(x) for x in
                                          ("car", "truck", "pedestrian", "barrier", "trailer", "bicycle")]
    s_val = val[0]
    assert list(s_val.boxes.labels) == [0, 0, -1, -1, 0, -1]
    # instance ids are consistent over time
    assert train[0].boxes.instance_ids[0] == train[2].boxes.instance_ids[0]


def test_custom_class_map(written):
    root, _, _, _ = written
    reader = open_dataset(root, "train", classes=ClassMap(("person",), {"human.pedestrian.adult": "person"}))
    assert list(reader[0].boxes.labels) == [-1, -1, 0, -1, -1, -1]


def test_bad_inputs(written, tmp_path):
    root, rig, _, _ = written
    with pytest.raises(ValueError, match="split"):
        open_dataset(root, "nope")
    with pytest.raises(ValueError, match="classes"):
        open_dataset(root, "train", classes="nope")
    with pytest.raises(IndexError):
        open_dataset(root, "train")[3]
    # corrupt JPEG: load_image names the file
    reader = open_dataset(root, "train")
    cam = reader[1].cameras[0]
    data = cam.image_path.read_bytes()
    cam.image_path.write_bytes(b"not a jpeg")
    try:
        with pytest.raises(ValueError, match=str(cam.image_path.name)):
            cam.load_image()
    finally:
        cam.image_path.write_bytes(data)
    # missing image / missing table in a copy
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    reader = open_dataset(copy, "train")
    victim = reader[0].cameras[1].image_path
    victim.unlink()
    with pytest.raises(FileNotFoundError, match=victim.name):
        reader[0]
    (copy / "v1.0-trainval" / "visibility.json").unlink()
    with pytest.raises(FileNotFoundError, match="visibility.json"):
        open_dataset(copy, "train")
    # writer: scene without a split, image of the wrong size
    with pytest.raises(ValueError, match="toy-b"):
        write_nuscenes(tmp_path / "w1", toy_samples(rig), {"toy-a": "train"}, rig)
    bad = ((s, {k: v[:-1] for k, v in im.items()}) for s, im in toy_samples(rig))
    with pytest.raises(ValueError, match="CAM_FRONT"):
        write_nuscenes(tmp_path / "w2", bad, SPLITS, rig)


def test_attributes_and_visibility_plausible(written):
    root, _, _, _ = written
    anns = json.loads((root / "v1.0-trainval" / "sample_annotation.json").read_text())
    attrs = {a["token"]: a["name"] for a in json.loads((root / "v1.0-trainval" / "attribute.json").read_text())}
    vis = {v["token"] for v in json.loads((root / "v1.0-trainval" / "visibility.json").read_text())}
    assert all(a["visibility_token"] in vis for a in anns)
    names = {attrs[t] for a in anns for t in a["attribute_tokens"]}
    assert "vehicle.moving" in names and "cycle.with_rider" in names
    assert all(len(a["rotation"]) == 4 and len(a["size"]) == 3 and "num_radar_pts" in a for a in anns)
