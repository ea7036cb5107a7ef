"""python -m dgbev_warp.viz.batch: the network input drawn back, with boxes projected by the batch's own matrices."""
from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import torch

from dgbev_warp.pipeline.batch import IMAGENET_MEAN, IMAGENET_STD
from dgbev_warp.viz.batch import input_cameras, input_images, main


def _rot_z(a: float) -> np.ndarray:
    m = np.eye(4)
    m[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return m


def test_input_images_undo_the_batch_normalisation():
    rng = np.random.default_rng(0)
    x = rng.integers(0, 256, (2, 5, 7, 3), dtype=np.uint8)  # [N, H, W, 3]
    mean, std = torch.tensor(IMAGENET_MEAN)[:, None, None], torch.tensor(IMAGENET_STD)[:, None, None]
    normalised = (torch.from_numpy(x).permute(0, 3, 1, 2).float() / 255.0 - mean) / std  # as BatchBuilder.finish
    back = input_images(normalised)
    assert back.dtype == np.uint8 and back.flags.c_contiguous
    np.testing.assert_array_equal(back, x)


def test_input_cameras_map_an_augmented_ego_point_to_its_network_pixel():
    """A point of the unaugmented ego frame lands, in the network input, at img_aug @ K @ ego->camera; the batch's
    boxes are in the augmented ego frame (bev_aug applied): the tool's matrices must map bev_aug @ p to that pixel."""
    rng = np.random.default_rng(1)
    K = np.array([[400.0, 0, 320], [0, 400.0, 180], [0, 0, 1]])
    img_aug = np.array([[0.5, 0.02, -12.0], [-0.01, 0.5, -30.0], [0, 0, 1]])
    s2e = _rot_z(0.3) @ np.array([[0, 0, 1, 1.5], [-1, 0, 0, 0.1], [0, -1, 0, 1.6], [0, 0, 0, 1.0]])
    bev_aug = _rot_z(-0.4) * np.r_[1.05, 1.05, 1.05, 1][:, None]
    bev_aug[3, 3] = 1.0
    batch = SimpleNamespace(img_aug=torch.tensor(img_aug)[None, None], intrinsics=torch.tensor(K)[None, None],
                            sensor2ego=torch.tensor(s2e)[None, None], bev_aug=torch.tensor(bev_aug)[None])
    Kn, cam_to_aug = input_cameras(batch, 0)
    for _ in range(20):
        cam = np.r_[rng.uniform(-3, 3, 2), rng.uniform(4, 40), 1.0]  # in front of the camera
        p_ego = s2e @ cam
        expected = img_aug @ K @ cam[:3]
        expected = expected[:2] / expected[2]
        p_aug = bev_aug @ p_ego
        c = np.linalg.inv(cam_to_aug[0]) @ p_aug
        got = Kn[0] @ c[:3]
        np.testing.assert_allclose(got[:2] / got[2], expected, rtol=0, atol=1e-6)


def test_the_cli_draws_a_dgbev_batch_with_its_boxes(tmp_path):
    out = tmp_path / "viz"
    sets = ["data.synth_scale=0.1", "data.input_scale=0.25", "data.synth_scenes=1", "data.synth_val_scenes=1",
            "data.synth_samples_per_scene=2", f"data.synth_dir={tmp_path / 'synth'}", "train.batch_size=2",
            "train.device=cpu"]
    argv = ["--cfg", "cpu_smoke", "--method", "dgbev", "--out", str(out), "--samples", "2"]
    for s in sets:
        argv += ["--set", s]
    assert main(argv) == 0
    for b in range(2):
        img = cv2.imread(str(out / f"step0_sample{b}.png"))
        assert img is not None and img.ndim == 3 and img.shape[0] > 0
        assert (out / f"step0_sample{b}_bev.png").stat().st_size > 0
        # pure green (0, 255, 0) appears only where a box edge was drawn: the synthetic scenes put vehicles in view
        green = (img[..., 0] == 0) & (img[..., 1] == 255) & (img[..., 2] == 0)
        assert green.sum() > 20, f"sample {b}: no box drawn"
