"""CAM-Convs (Fácil et al., CVPR 2019): camera-aware maps concatenated to the features a depth decoder convolves.

Six maps per camera at the feature resolution, computed from the camera the network is given (the original
intrinsics ``K`` and the image augmentation ``img_aug``, so a resize, crop, flip or rotation of the input moves
them with the image content):

* centred coordinates ``cc``: the cell centre's offset from the principal point in network-input pixels, along the
  input's own axes, divided by half the input width (so a 704-wide and a 352-wide input give the same range);
* field of view ``fov``: ``atan(x / z)`` and ``atan(y / z)`` of the cell centre's viewing ray in the camera frame
  (radians; a longer focal length gives a narrower range);
* normalised coordinates ``nc``: the cell centre in ``[-1, 1]`` across the input image (CoordConv's maps).

Where they enter (docs/method.md): the DepthNet's input, beside the stride-16 image features. The paper compares
against CAM-Convs without saying where; the DepthNet is this detector's depth decoder, which is where Fácil et al.
put them (the decoder of a depth network).

Convention:
    ``intrinsics [B, N, 3, 3]`` of the ORIGINAL image (OpenCV axes), ``img_aug [B, N, 3, 3]`` original px → input
    px (integer coordinates at pixel centres); feature cell ``(i, j)`` of stride ``s`` has its centre at input pixel
    ``(s·j + (s-1)/2, s·i + (s-1)/2)``. Output ``[B*N, 6, fH, fW]``: ``cc_x, cc_y, fov_x, fov_y, nc_x, nc_y``.
"""
from __future__ import annotations

import torch

__all__ = ["CAM_CONV_CHANNELS", "cam_conv_maps"]

CAM_CONV_CHANNELS = 6


def cam_conv_maps(intrinsics: torch.Tensor, img_aug: torch.Tensor, feat_hw: tuple[int, int], stride: int) -> torch.Tensor:
    """The six CAM-Conv maps (module docstring) of every camera: ``[B*N, 6, fH, fW]`` float32."""
    B, N = intrinsics.shape[:2]
    fH, fW = feat_hw
    H_in, W_in = fH * stride, fW * stride
    dev = intrinsics.device
    P = (img_aug.double() @ intrinsics.double()).reshape(B * N, 3, 3)  # camera -> input pixels  [BN, 3, 3]
    v = torch.arange(fH, device=dev, dtype=torch.float64) * stride + (stride - 1) / 2.0
    u = torch.arange(fW, device=dev, dtype=torch.float64) * stride + (stride - 1) / 2.0
    vv, uu = torch.meshgrid(v, u, indexing="ij")  # [fH, fW]
    pix = torch.stack([uu, vv, torch.ones_like(uu)], -1).reshape(-1, 3)  # [fH*fW, 3]
    rays = torch.linalg.solve(P[:, None], pix[None, :, :, None].expand(B * N, -1, 3, 1))[..., 0]  # [BN, fH*fW, 3]
    z = rays[..., 2].clamp(min=1e-9)
    fov = torch.stack([torch.atan(rays[..., 0] / z), torch.atan(rays[..., 1] / z)], 1)  # [BN, 2, fH*fW]
    pp = P[:, :, 2] / P[:, 2:3, 2]  # principal point in input pixels (the optical axis' image)  [BN, 3]
    cc = (pix[None, :, :2] - pp[:, None, :2]).permute(0, 2, 1) / (W_in / 2.0)  # [BN, 2, fH*fW]
    nc = torch.stack([2.0 * uu / (W_in - 1) - 1.0, 2.0 * vv / (H_in - 1) - 1.0], 0).reshape(1, 2, -1).expand(B * N, 2, -1)
    return torch.cat([cc, fov, nc], 1).reshape(B * N, CAM_CONV_CHANNELS, fH, fW).float()
