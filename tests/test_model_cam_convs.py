"""CAM-Convs maps by hand, under a flip, and wired into the detector the camconvs method builds."""
import math

import numpy as np
import pytest
import torch

from dgbev_warp.config import apply_method, get_preset
from dgbev_warp.model.cam_convs import CAM_CONV_CHANNELS, cam_conv_maps
from dgbev_warp.pipeline.augment import ImageAugParams

K = torch.tensor([[[[800.0, 0.0, 790.0], [0.0, 780.0, 460.0], [0.0, 0.0, 1.0]]]])  # [1, 1, 3, 3]
ORIG_HW, IN_HW, S = (900, 1600), (128, 352), 16


def _aug(flip=False, rot=0.0, resize=0.22, crop=(0.0, 70.0)):
    return torch.tensor(ImageAugParams(resize, crop, flip, rot).matrix(IN_HW))[None, None].float()


def test_maps_by_hand_after_resize_and_crop():
    r, (x0, y0) = 0.22, (0.0, 70.0)
    m = cam_conv_maps(K, _aug(), (IN_HW[0] // S, IN_HW[1] // S), S)[0].double()  # [6, fH, fW]
    for i, j in ((0, 0), (3, 10), (7, 21)):
        u_in, v_in = S * j + (S - 1) / 2, S * i + (S - 1) / 2
        u, v = (u_in + x0 + 0.5) / r - 0.5, (v_in + y0 + 0.5) / r - 0.5  # back through crop and resize
        fov_x, fov_y = math.atan((u - 790.0) / 800.0), math.atan((v - 460.0) / 780.0)
        pu, pv = (790.0 + 0.5) * r - 0.5 - x0, (460.0 + 0.5) * r - 0.5 - y0  # principal point in input pixels
        want = [(u_in - pu) / (IN_HW[1] / 2), (v_in - pv) / (IN_HW[1] / 2), fov_x, fov_y,
                2 * u_in / (IN_HW[1] - 1) - 1, 2 * v_in / (IN_HW[0] - 1) - 1]
        assert m[:, i, j].tolist() == pytest.approx(want, abs=1e-5), (i, j)


def test_a_flip_mirrors_the_rays_and_the_offsets():
    """The flipped input shows the same rays mirrored: fov maps mirror, the centred offsets mirror and change sign,
    the normalised coordinates stay where they are."""
    fhw = (IN_HW[0] // S, IN_HW[1] // S)
    a = cam_conv_maps(K, _aug(), fhw, S)[0]
    b = cam_conv_maps(K, _aug(flip=True), fhw, S)[0]
    torch.testing.assert_close(b[2:4], a[2:4].flip(-1), atol=1e-6, rtol=0)
    torch.testing.assert_close(b[0], -a[0].flip(-1), atol=1e-6, rtol=0)
    torch.testing.assert_close(b[1], a[1].flip(-1), atol=1e-6, rtol=0)
    torch.testing.assert_close(b[4:], a[4:], atol=0, rtol=0)


def test_a_longer_focal_length_narrows_the_field_of_view_maps():
    fhw = (IN_HW[0] // S, IN_HW[1] // S)
    K2 = K.clone()
    K2[..., 0, 0] *= 2
    K2[..., 1, 1] *= 2
    a, b = cam_conv_maps(K, _aug(), fhw, S)[0], cam_conv_maps(K2, _aug(), fhw, S)[0]
    assert b[2].abs().max() < a[2].abs().max() and b[3].abs().max() < a[3].abs().max()
    torch.testing.assert_close(a[[0, 1, 4, 5]], b[[0, 1, 4, 5]])


def test_the_camconvs_method_builds_a_detector_that_uses_the_maps():
    from dgbev_warp.model.detector import BEVDepthDetector, DetectorConfig, DetectorDims

    cfg = apply_method(get_preset("lyft2nus"), "camconvs")
    assert cfg.model.cam_convs and not (cfg.idd.enabled or cfg.dpa.enabled or cfg.difl.enabled)
    assert cfg.train_dataset == "lyft"
    assert not apply_method(get_preset("lyft2nus"), "source_only").model.cam_convs
    det = BEVDepthDetector(DetectorConfig(backbone="resnet18", backbone_width=8, neck_channels=16,
                                          depthnet_channels=16, context_channels=8, bev_channels=16,
                                          bev_neck_channels=8, head_channels=8, cam_convs=True),
                           DetectorDims(input_size=(64, 176), depth_bins=(2.0, 42.0, 4.0)))
    assert det.depthnet.reduce_conv[0].in_channels == 16 + CAM_CONV_CHANNELS
    B, N = 1, 2
    Kb = K.expand(B, N, 3, 3).clone()
    s2e = torch.eye(4).expand(B, N, 4, 4).clone()
    s2e[..., :3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    aug = torch.tensor(ImageAugParams(0.11, (0.0, 35.0), False, 0.0).matrix((64, 176)))[None, None].float().expand(B, N, 3, 3)
    seen = {}
    det.depthnet.reduce_conv.register_forward_hook(lambda mod, inp, out: seen.update(x=inp[0]))
    out = det(torch.randn(B, N, 3, 64, 176), Kb, s2e, aug.clone(), torch.eye(4)[None])
    assert out["depth_logits"].shape[:2] == (B, N)
    # the DepthNet's input is the image features with the six maps of the cameras as given after them
    torch.testing.assert_close(seen["x"][:, 16:], cam_conv_maps(Kb, aug, (4, 11), 16))
