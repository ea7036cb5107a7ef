"""Lyft writer/reader round trip on tiny hand-built samples, checked through our reader AND lyft-dataset-sdk."""
import json

import numpy as np
import pytest

from dgbev_warp.data.formats.lyft_writer import lyft_attributes, write_lyft
from dgbev_warp.data.formats.toy import toy_rig, toy_samples
from dgbev_warp.data.readers import open_dataset
from image_checks import MIN_LUMA_PSNR, luma_psnr

SPLITS = {"toy-a": "train", "toy-b": "val"}
LYFT_OF = {"vehicle.car": "car", "vehicle.truck": "truck", "human.pedestrian.adult": "pedestrian",
           "vehicle.trailer": "other_vehicle", "vehicle.bicycle": "bicycle"}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("lyft")
    rig = toy_rig(("CAM_FRONT", "CAM_BACK"))
    src = [s for s, _ in toy_samples(rig)]
    images = [im for _, im in toy_samples(rig)]  # camera name -> source RGB image, per sample
    write_lyft(root, toy_samples(rig), SPLITS, rig)
    return root, rig, src, images


def test_layout_and_sdk(written):
    from lyft_dataset_sdk.lyftdataset import LyftDataset

    root, _, src, _ = written
    assert (root / "train_data" / "sample.json").is_file()
    assert any((root / "train_images").glob("*.jpeg")) and any((root / "train_lidar").glob("*.bin"))
    assert json.loads((root / "split.json").read_text()) == {"train": ["toy-a"], "val": ["toy-b"]}
    lyft = LyftDataset(data_path=str(root), json_path=str(root / "train_data"), verbose=False)
    assert len(lyft.sample) == len(src)
    cats = {a["category_name"] for a in lyft.sample_annotation}
    assert cats == {"car", "truck", "pedestrian", "other_vehicle", "bicycle"}  # barrier dropped, trailer mapped
    pc_path = lyft.get_sample_data_path(lyft.sample[0]["data"]["LIDAR_TOP"])
    assert pc_path.is_file()


def test_round_trip(written):
    from lyft_dataset_sdk.lyftdataset import LyftDataset

    root, _, src, images = written
    lyft = LyftDataset(data_path=str(root), json_path=str(root / "train_data"), verbose=False)
    for split, offset in (("train", 0), ("val", 3)):
        reader = open_dataset(root, split)
        assert reader.dataset == "lyft" and len(reader) == 3 and reader.classes == ["vehicle"]
        for k in range(3):
            out, ref = reader[k], src[offset + k]
            assert out.scene == ref.scene and out.timestamp == ref.timestamp
            np.testing.assert_allclose(out.ego2global, ref.ego2global, atol=1e-6)
            assert [c.name for c in out.cameras] == [c.name for c in ref.cameras]
            for co, cr in zip(out.cameras, ref.cameras):
                np.testing.assert_allclose(co.intrinsics, cr.intrinsics, atol=1e-6)
                np.testing.assert_allclose(co.sensor2ego, cr.sensor2ego, atol=1e-6)
                img = co.load_image()
                assert img.shape == (cr.height, cr.width, 3)
                psnr = luma_psnr(img, images[offset + k][cr.name])
                assert psnr >= MIN_LUMA_PSNR, f"{out.token} {co.name}: luma PSNR {psnr:.1f} dB"
            idx = [i for i, c in enumerate(ref.boxes.categories) if c in LYFT_OF]
            assert out.boxes.categories == [LYFT_OF[ref.boxes.categories[i]] for i in idx]
            np.testing.assert_allclose(out.boxes.centers, ref.boxes.centers[idx], atol=1e-6)
            np.testing.assert_allclose(out.boxes.sizes, ref.boxes.sizes[idx], atol=1e-6)
            np.testing.assert_allclose(np.angle(np.exp(1j * (out.boxes.yaws - ref.boxes.yaws[idx]))), 0, atol=1e-6)
            np.testing.assert_allclose(out.boxes.velocities, ref.boxes.velocities[idx], atol=1e-6)
            np.testing.assert_array_equal(out.boxes.num_lidar_pts, ref.boxes.num_lidar_pts[idx])
            np.testing.assert_array_equal(out.boxes.num_radar_pts, ref.boxes.num_radar_pts[idx])  # incl. radar-only
            anns = [lyft.get("sample_annotation", t) for t in lyft.get("sample", out.token)["anns"]]
            assert [a["num_radar_pts"] for a in anns] == list(out.boxes.num_radar_pts)
            speeds = [float(np.hypot(*v)) if np.all(np.isfinite(v)) else 0.0 for v in ref.boxes.velocities[idx]]
            assert out.boxes.attributes == [(lyft_attributes(c, s) or [""])[0]
                                            for c, s in zip(out.boxes.categories, speeds)]
            # paper mapping: only Lyft 'car' is a vehicle
            assert list(out.boxes.labels) == [0 if c == "car" else -1 for c in out.boxes.categories]
            np.testing.assert_allclose(out.lidar_points, ref.lidar_points, atol=1e-4)
            assert lyft.get("sample", out.token)["timestamp"] == ref.timestamp


def test_bad_inputs(written, tmp_path):
    import shutil

    root, _, _, _ = written
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    # corrupt JPEG: load_image names the file
    reader = open_dataset(copy, "train")
    cam = reader[1].cameras[0]
    cam.image_path.write_bytes(b"not a jpeg")
    with pytest.raises(ValueError, match=cam.image_path.name):
        cam.load_image()
    # missing image: the reader (and load_image of a frame read before) names the file
    victim = reader[0].cameras[1]
    victim.image_path.unlink()
    with pytest.raises(FileNotFoundError, match=victim.image_path.name):
        reader[0]
    with pytest.raises(FileNotFoundError, match=victim.image_path.name):
        victim.load_image()
    (copy / "split.json").unlink()
    assert len(open_dataset(copy, "train")) == 6  # no split file: train = every scene
    with pytest.raises(ValueError, match="split.json"):
        open_dataset(copy, "val")
    (copy / "train_data" / "ego_pose.json").unlink()
    with pytest.raises(FileNotFoundError, match="ego_pose.json"):
        open_dataset(copy, "train", fmt="lyft")
    with pytest.raises(ValueError, match="no known format"):
        open_dataset(tmp_path, "train")
