"""CenterPoint head: shapes, target assignment → decode round trip, circle NMS, Gaussian radius/drawing."""
import math

import pytest
import torch

from dgbev_warp.grid import BEVGrid
from dgbev_warp.model.center_decode import circle_nms, decode_heads
from dgbev_warp.model.center_head import CenterHead
from dgbev_warp.model.center_targets import assign_targets, draw_gaussian, gaussian_radius

GRID = BEVGrid((-16.0, 16.0, 0.5), (-8.0, 8.0, 0.5), (-5.0, 3.0, 8.0))  # 64 × 32


def _gt():
    return {
        "centers": torch.tensor([[3.3, -2.1, 0.8], [-10.7, 5.9, -0.4], [14.1, 0.2, 1.1], [40.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
        "sizes": torch.tensor([[4.5, 1.9, 1.6], [0.7, 0.6, 1.8], [10.0, 2.8, 3.5], [4.0, 2.0, 1.5], [4.0, 2.0, 1.5]]),
        "yaws": torch.tensor([0.3, -2.9, 1.7, 0.0, 0.0]),
        "velocities": torch.tensor([[5.0, -1.0], [float("nan"), float("nan")], [-0.5, 0.25], [0.0, 0.0], [0.0, 0.0]]),
        "labels": torch.tensor([0, 1, 0, 0, 2]),  # box 3 lies outside the grid, box 4 has an unknown class
    }


def test_head_shapes(device):
    head = CenterHead(16, num_classes=3, with_velocity=True, shared_channels=8, head_conv=8).to(device)
    out = head(torch.randn(2, 16, GRID.ny, GRID.nx, device=device))
    assert {k: tuple(v.shape[1:2]) for k, v in out.items()} == {"heatmap": (3,), "reg": (2,), "height": (1,), "dim": (3,), "rot": (2,), "vel": (2,)}
    assert all(v.shape[0] == 2 and v.shape[2:] == (GRID.ny, GRID.nx) for v in out.values())
    assert "vel" not in CenterHead(16, 1, with_velocity=False).to(device)(torch.randn(1, 16, 4, 4, device=device))


@pytest.mark.parametrize("heading_frame", ["ray", "ego"])
def test_targets_decode_round_trip(device, heading_frame):
    gt = _gt()
    t = assign_targets([gt], GRID, num_classes=2, device=device, heading_frame=heading_frame)
    assert t["heatmap"].shape == (1, 2, GRID.ny, GRID.nx)
    assert t["batch"].tolist() == [0, 0, 0]  # only the three boxes in the grid with a known class
    assert int((t["heatmap"] == 1).sum()) == 3
    # perfect head outputs: confident peaks at the assigned cells, regression maps holding the target codes
    Y, X = GRID.ny, GRID.nx
    heads = {"heatmap": torch.full((1, 2, Y * X), -10.0, device=device)}
    heads["heatmap"][0, t["labels"], t["index"]] = 10.0
    for name, sl in (("reg", slice(0, 2)), ("height", slice(2, 3)), ("dim", slice(3, 6)), ("rot", slice(6, 8)), ("vel", slice(8, 10))):
        m = torch.zeros(1, sl.stop - sl.start, Y * X, device=device)
        m[0, :, t["index"]] = t["boxes"][:, sl].T
        heads[name] = m
    heads = {k: v.reshape(1, -1, Y, X) for k, v in heads.items()}
    dets = decode_heads(heads, GRID, score_threshold=0.5, max_per_sample=10, nms_radius=0.5,
                        heading_frame=heading_frame)[0]
    assert len(dets["scores"]) == 3
    keep = [0, 1, 2]
    order = [int(torch.argmin((gt["centers"][keep, :2].to(device) - c[:2]).norm(dim=1))) for c in dets["centers"]]
    assert sorted(order) == keep
    for i, j in enumerate(order):
        assert torch.allclose(dets["centers"][i].cpu(), gt["centers"][j], atol=1e-4)  # exact: offsets are regressed
        assert torch.allclose(dets["sizes"][i].cpu(), gt["sizes"][j], rtol=1e-4)
        dyaw = (dets["yaws"][i].cpu() - gt["yaws"][j] + math.pi) % (2 * math.pi) - math.pi
        assert abs(float(dyaw)) < 1e-4
        assert int(dets["labels"][i]) == int(gt["labels"][j])
        if j == 1:  # NaN velocity → no target (0) and masked
            assert not bool(t["vel_valid"][t["labels"] == 1])
        else:
            assert torch.allclose(dets["velocities"][i].cpu(), gt["velocities"][j], atol=1e-5)


def test_targets_validate_input():
    gt = _gt()
    with pytest.raises(ValueError, match="sizes"):
        assign_targets([{**gt, "sizes": gt["sizes"][:, :2]}], GRID, 2, torch.device("cpu"))
    with pytest.raises(ValueError, match="velocities"):
        assign_targets([{k: v for k, v in gt.items() if k != "velocities"}], GRID, 2, torch.device("cpu"))
    with pytest.raises(ValueError, match="sizes finite and > 0"):
        assign_targets([{**gt, "sizes": -gt["sizes"]}], GRID, 2, torch.device("cpu"))


def test_circle_nms_suppresses_near_duplicates_keeps_distant():
    xy = torch.tensor([[0.0, 0.0], [0.3, 0.1], [5.0, 5.0], [5.2, 5.0], [-8.0, 1.0], [0.0, 1.5]])
    scores = torch.tensor([0.6, 0.9, 0.4, 0.3, 0.8, 0.5])
    keep = circle_nms(xy, scores, radius=1.0)
    assert keep.tolist() == [1, 4, 5, 2]  # 0 (near 1) and 3 (near 2) suppressed; 5 is 1.5 m away from 0/1: kept
    assert circle_nms(xy, scores, radius=2.0).tolist() == [1, 4, 2]
    assert circle_nms(xy[:0], scores[:0], 1.0).numel() == 0


def test_decode_nms_removes_duplicate_peaks_per_class(device):
    Y, X = GRID.ny, GRID.nx
    heads = {"heatmap": torch.full((1, 2, Y, X), -10.0, device=device)}
    heads["heatmap"][0, 0, 10, 20] = 3.0
    heads["heatmap"][0, 0, 10, 21] = 2.0  # 0.5 m away, same class → suppressed
    heads["heatmap"][0, 1, 10, 21] = 1.0  # same place, other class → kept
    heads["heatmap"][0, 0, 25, 50] = 1.5  # far away → kept
    for name, c in (("reg", 2), ("height", 1), ("dim", 3), ("rot", 2)):
        heads[name] = torch.zeros(1, c, Y, X, device=device)
    dets = decode_heads(heads, GRID, score_threshold=0.1, nms_radius=1.0)[0]
    assert dets["labels"].tolist() == [0, 0, 1]
    assert torch.allclose(dets["centers"][:, :2].cpu(), torch.tensor([[-6.0, -3.0], [9.0, 4.5], [-5.5, -3.0]]))
    assert torch.isnan(dets["velocities"]).all()
    assert (dets["scores"][:-1] >= dets["scores"][1:]).all()
    assert len(decode_heads(heads, GRID, score_threshold=0.1, max_per_sample=2, nms_radius=1.0)[0]["scores"]) == 2


def test_gaussian_radius_and_draw():
    r = gaussian_radius(4.0, 10.0, 0.1)
    assert 0 < r < 10
    assert gaussian_radius(8.0, 20.0, 0.1) == pytest.approx(2 * r)  # scale-equivariant
    heat = torch.zeros(9, 9)
    draw_gaussian(heat, 1, 4, 2)
    assert heat[4, 1] == 1.0 and heat.argmax() == 4 * 9 + 1
    assert heat[4, 4] == 0.0 and 0 < heat[4, 3] < heat[4, 2] < 1
    assert torch.allclose(heat, heat.flip(0))  # symmetric about the centre row


def test_targets_of_an_empty_batch_and_float_labels():
    """A batch of no samples gets empty targets of the documented shapes; labels that are not int64 are refused,
    naming the sample, the key and the dtype."""
    t = assign_targets([], GRID, 2, torch.device("cpu"))
    assert t["heatmap"].shape == (0, 2, GRID.ny, GRID.nx)
    for k, dt in (("batch", torch.int64), ("index", torch.int64), ("labels", torch.int64), ("vel_valid", torch.bool)):
        assert t[k].shape == (0,) and t[k].dtype == dt, k
    assert t["boxes"].shape[0] == 0 and t["boxes"].dtype == torch.float32
    g = _gt()
    g["labels"] = g["labels"].float()
    with pytest.raises(TypeError, match=r"^gt\[0\]\['labels'\] must be int64, got torch.float32"):
        assign_targets([g], GRID, 2, torch.device("cpu"))
