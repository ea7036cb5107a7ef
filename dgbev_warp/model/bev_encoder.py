"""ResNet-18-style BEV backbone + SECOND-FPN-style neck (BEVDepth's BEV encoder layout).

Convention:
    input and output are BEV maps ``[B, C, Y, X]`` on the same grid (row = y cell, column = x cell); the output keeps
    the input resolution. Trunk: 7×7 stride-2 stem, then three BasicBlock stages at strides 2, 4, 8 of the BEV grid
    with widths ``base, 2·base, 4·base``; neck: the input and the three stage outputs are each brought back to full
    resolution (1×1 conv or transposed conv with kernel = stride), BN-ReLU'd to ``neck_channels`` and concatenated,
    so ``out_channels = 4 · neck_channels``.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from dgbev_warp.model.resnet import BasicBlock

__all__ = ["BEVEncoder"]


def _stage(cin: int, cout: int, n: int, stride: int) -> nn.Sequential:
    down = None
    if stride != 1 or cin != cout:
        down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride, bias=False), nn.BatchNorm2d(cout))
    return nn.Sequential(BasicBlock(cin, cout, stride, down), *[BasicBlock(cout, cout) for _ in range(n - 1)])


def _up(cin: int, cout: int, stride: int) -> nn.Sequential:
    conv = nn.Conv2d(cin, cout, 1, bias=False) if stride == 1 else nn.ConvTranspose2d(cin, cout, stride, stride=stride, bias=False)
    return nn.Sequential(conv, nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class BEVEncoder(nn.Module):
    """``forward(bev [B, C_in, Y, X]) -> [B, 4·neck_channels, Y, X]``."""

    def __init__(self, in_channels: int, base_channels: int = 160, blocks: tuple[int, int, int] = (2, 2, 2), neck_channels: int = 64):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(in_channels, base_channels, 7, stride=2, padding=3, bias=False),
                                  nn.BatchNorm2d(base_channels), nn.ReLU(inplace=True))
        widths = [base_channels, base_channels * 2, base_channels * 4]
        self.stages = nn.ModuleList()
        cin = base_channels
        for i, (w, n) in enumerate(zip(widths, blocks)):
            self.stages.append(_stage(cin, w, n, 1 if i == 0 else 2))
            cin = w
        self.ups = nn.ModuleList([_up(c, neck_channels, s) for c, s in zip([in_channels] + widths, [1, 2, 4, 8])])
        self.out_channels = 4 * neck_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
            # the pooling's channels_last BEV as contiguous NCHW: on an AVX-512 CPU with two threads, torch 2.13's
            # bfloat16 backward of these layers on a channels_last input corrupts the heap (the process aborts);
            # NCHW, fp32 and one thread do not (tests/test_model_detector.py::test_bf16_autocast_forward_loss_backward)
            x = x.contiguous()
        size = x.shape[-2:]
        feats = [x]
        y = self.stem(x)  # [B, base, Y/2, X/2]
        for stage in self.stages:
            y = stage(y)  # strides 2, 4, 8
            feats.append(y)
        outs = []
        for f, up in zip(feats, self.ups):
            o = up(f)
            if o.shape[-2:] != size:  # grids not divisible by 8
                o = F.interpolate(o, size=size, mode="bilinear", align_corners=False)
            outs.append(o)
        return torch.cat(outs, 1)  # [B, 4*neck, Y, X]
