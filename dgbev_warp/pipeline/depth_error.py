"""Depth error of the predicted depth distribution at LiDAR pixels, by distance band (a diagnostic of evaluation).

Convention:
    the predicted metric depth of a feature cell is the expectation of its depth distribution, ``Σ_k p_k · v_k ·
    scale`` (``v_k`` the bin values, ``scale`` the camera's IDD depth scale or 1 with metric bins); the reference is
    the cell's LiDAR target bin lifted the same way (``v_target · scale``, within half a bin of the min-pooled LiDAR
    depth). The error of a cell is ``|pred − ref| / ref`` (abs-rel); cells are grouped by ``ref`` in metres.
"""
from __future__ import annotations

import torch

BANDS = (0.0, 10.0, 20.0, 30.0, 40.0, 50.0, float("inf"))


def _band_name(lo: float, hi: float) -> str:
    return f"{lo:g}-{hi:g}m" if hi != float("inf") else f">={lo:g}m"


class DepthErrorBands:
    """Accumulates abs-rel depth error per distance band over evaluation batches."""

    def __init__(self, bands: tuple[float, ...] = BANDS):
        self.bands = bands
        self.sum = torch.zeros(len(bands) - 1, dtype=torch.float64)
        self.count = torch.zeros(len(bands) - 1, dtype=torch.int64)

    @torch.no_grad()
    def add(self, depth_logits: torch.Tensor, targets: torch.Tensor | None, bin_values: torch.Tensor,
            depth_scale: torch.Tensor | None) -> None:
        """``depth_logits [B, N, D, fH, fW]``, ``targets [B, N, fH, fW]`` (bin index, −1 = none), ``bin_values [D]``,
        ``depth_scale [B, N]`` or None."""
        if targets is None:
            return
        prob = depth_logits.float().softmax(2)  # [B, N, D, fH, fW]
        v = bin_values.to(prob.device, torch.float32)
        pred = (prob * v[None, None, :, None, None]).sum(2)  # [B, N, fH, fW] in bin units
        valid = targets >= 0
        ref = v[targets.clamp(min=0)]  # [B, N, fH, fW]
        if depth_scale is not None:
            sc = depth_scale.float()[..., None, None]
            pred, ref = pred * sc, ref * sc
        pred, ref = pred[valid].double().cpu(), ref[valid].double().cpu()
        err = (pred - ref).abs() / ref
        idx = torch.bucketize(ref, torch.tensor(self.bands[1:-1], dtype=torch.float64), right=True)
        self.sum += torch.zeros_like(self.sum).index_add_(0, idx, err)
        self.count += torch.bincount(idx, minlength=len(self.sum))

    def result(self) -> dict:
        """``{band: {"abs_rel": mean or None, "cells": count}}`` plus ``"all"``."""
        out = {}
        for i, (lo, hi) in enumerate(zip(self.bands[:-1], self.bands[1:])):
            c = int(self.count[i])
            out[_band_name(lo, hi)] = {"abs_rel": float(self.sum[i] / c) if c else None, "cells": c}
        c = int(self.count.sum())
        out["all"] = {"abs_rel": float(self.sum.sum() / c) if c else None, "cells": c}
        return out
