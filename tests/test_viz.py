"""Visualisation: projected box edges land on the pixels computed by hand, files and sizes, predictions file I/O."""
import cv2
import numpy as np
import pytest
import torch

from dgbev_warp.viz.__main__ import main
from dgbev_warp.viz.draw import box_corners, draw_boxes_on_image, project_edges
from dgbev_warp.viz.io import load_predictions, save_predictions

W, H = 320, 240
K = np.array([[200.0, 0.0, 160.0], [0.0, 200.0, 120.0], [0.0, 0.0, 1.0]])
# front camera 1.5 m ahead of the ego origin, 1.6 m up, looking along ego +x:
# ego x = cam z, ego y = −cam x, ego z = −cam y
S2E = np.eye(4)
S2E[:3, :3] = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]
S2E[:3, 3] = [1.5, 0.0, 1.6]

# GT box: centre (10, 0, 1.05), l=4, w=2, h=1.5, yaw 0. Its rear bottom edge runs from (8, −1, 0.3) to (8, 1, 0.3):
# camera coords (x, y, z) = (±1, 1.3, 6.5) → v = 120 + 200·1.3/6.5 = 160, u = 160 ± 200/6.5 = 160 ± 30.8
GT = dict(centers=[[10.0, 0.0, 1.05]], sizes=[[4.0, 2.0, 1.5]], yaws=[0.0], labels=[0])
GT_EDGE_PIXEL = (160, 160)  # (row v, column u)
# predicted box: centre (16.5, 3, 1.05), rear bottom edge at x = 14.5, y in [2, 4], z = 0.3:
# camera (−2..−4, 1.3, 13) → v = 120 + 200·1.3/13 = 140, u = 160 − 200·(2..4)/13 = 129.2 .. 98.5
PRED = dict(centers=[[16.5, 3.0, 1.05], [30.0, -5.0, 1.0]], sizes=[[4.0, 2.0, 1.5]] * 2, yaws=[0.0, 0.5],
            scores=[0.9, 0.05], labels=[0, 0])
PRED_EDGE_PIXEL = (140, 115)


def _image(tmp_path):
    img = np.random.default_rng(0).integers(0, 200, (H, W, 3), dtype=np.uint8)  # never pure 255 green/red
    path = tmp_path / "cam_front.png"
    assert cv2.imwrite(str(path), img)
    return img, path


def test_box_corners_geometry():
    c = box_corners([[1.0, 2.0, 3.0]], [[4.0, 2.0, 1.0]], [np.pi / 2])[0]
    # yaw 90°: the length runs along ego y; front corners (0, 1) at y = 2 + 2
    assert np.allclose(c[[0, 1], 1], 4.0) and np.allclose(c[[2, 3], 1], 0.0)
    assert np.allclose(c[:4, 2], 2.5) and np.allclose(c[4:, 2], 3.5)
    assert np.allclose(np.sort(c[:, 0]), [0, 0, 0, 0, 2, 2, 2, 2])


def test_projected_edge_pixels_are_green_and_red():
    img = np.random.default_rng(0).integers(0, 200, (H, W, 3), dtype=np.uint8)
    orig = img.copy()
    draw_boxes_on_image(img, PRED["centers"], PRED["sizes"], PRED["yaws"], K, S2E, (255, 0, 0))
    draw_boxes_on_image(img, GT["centers"], GT["sizes"], GT["yaws"], K, S2E, (0, 255, 0))
    assert tuple(img[GT_EDGE_PIXEL]) == (0, 255, 0)
    assert tuple(img[PRED_EDGE_PIXEL]) == (255, 0, 0)
    # far from every edge the image is untouched; the GT box interior (between its edges) too
    for rc in ((5, 5), (230, 310), (150, 160)):
        assert tuple(img[rc]) == tuple(orig[rc])


def test_edges_behind_camera_are_clipped():
    # a box entirely behind the camera projects to nothing
    assert project_edges(box_corners([[-10.0, 0, 1]], [[4.0, 2, 1.5]], [0.0]), K, S2E) == []
    # a 20 m long box straddling the camera: edges are cut at the near plane, the visible parts are drawn
    corners = box_corners([[1.5, 0.0, 1.0]], [[20.0, 2.0, 1.0]], [0.0])
    segs = project_edges(corners, K, S2E)
    assert 0 < len(segs) < 12 + 1
    assert all(np.all(np.isfinite(np.concatenate(s))) for s in segs)
    img = np.zeros((H, W, 3), np.uint8)
    draw_boxes_on_image(img, [[1.5, 0.0, 1.0]], [[20.0, 2.0, 1.0]], [0.0], K, S2E, (0, 255, 0))
    assert (img[..., 1] == 255).any()


def _write_run(tmp_path, image_path):
    meta = [dict(sample_token="tok/0", cameras=[dict(name="CAM_FRONT", image_path=str(image_path), intrinsics=K,
                                                      sensor2ego=S2E, width=W, height=H),
                                                 dict(name="CAM_BACK", image_path=str(tmp_path / "missing.png"),
                                                      intrinsics=K, sensor2ego=S2E, width=W, height=H)])]
    preds = [dict(sample_token="tok/0", **{k: torch.tensor(v) for k, v in PRED.items()})]
    gts = [dict(sample_token="tok/0", **{k: torch.tensor(v) for k, v in GT.items()})]
    path = save_predictions(tmp_path / "run" / "predictions" / "nuscenes.pt", preds, gts, meta, class_names=["vehicle"])
    return path


def test_cli_writes_camera_and_bev_pngs(tmp_path, capsys):
    orig, image_path = _image(tmp_path)
    _write_run(tmp_path, image_path)
    out = tmp_path / "viz"
    assert main([str(tmp_path / "run"), "--samples", "4", "--out", str(out)]) == 0
    cam_png = out / "nuscenes" / "0000_tok_0_CAM_FRONT.png"
    bev_png = out / "nuscenes" / "0000_tok_0_bev.png"
    assert cam_png.is_file() and bev_png.is_file()
    assert not (out / "nuscenes" / "0000_tok_0_CAM_BACK.png").exists()  # its image is missing: skipped
    assert "skipping" in capsys.readouterr().err
    cam = cv2.imread(str(cam_png))  # BGR
    assert cam.shape == (H, W, 3)
    assert tuple(cam[GT_EDGE_PIXEL]) == (0, 255, 0)  # green in BGR too
    assert tuple(cam[PRED_EDGE_PIXEL]) == (0, 0, 255)  # red
    assert tuple(cam[5, 5]) == tuple(orig[5, 5])  # orig was written as BGR
    bev = cv2.imread(str(bev_png))
    assert bev.shape == (800, 800, 3)
    # the low-score prediction (0.05 < 0.3) is not drawn: a run with threshold 0 changes the camera image?
    # (its box at x = 30 m, y = −5 m projects right of centre)
    assert main([str(tmp_path / "run"), "--out", str(tmp_path / "viz0"), "--score-thr", "0"]) == 0
    cam0 = cv2.imread(str(tmp_path / "viz0" / "nuscenes" / "0000_tok_0_CAM_FRONT.png"))
    assert (cam0 != cam).any()


def test_cli_errors_without_predictions(tmp_path):
    with pytest.raises(SystemExit):
        main([str(tmp_path)])


def test_predictions_file_round_trip(tmp_path):
    _, image_path = _image(tmp_path)
    path = _write_run(tmp_path, image_path)
    raw = torch.load(path, weights_only=True)  # plain builtins + tensors only
    assert raw["version"] == 1
    data = load_predictions(path)
    assert data["class_names"] == ["vehicle"]
    p, g, m = data["predictions"][0], data["ground_truth"][0], data["samples_meta"][0]
    assert p["sample_token"] == g["sample_token"] == m["sample_token"] == "tok/0"
    assert torch.allclose(p["centers"], torch.tensor(PRED["centers"], dtype=torch.float32))
    assert p["labels"].dtype == torch.int64 and torch.isnan(p["velocities"]).all()
    assert torch.equal(m["cameras"][0]["intrinsics"], torch.tensor(K))
    # the loaded lists feed the evaluator directly
    from dgbev_warp.eval import evaluate_detections

    r = evaluate_detections(data["predictions"], data["ground_truth"], data["class_names"])
    assert r["counts"]["pred_evaluated"] == 2 and r["counts"]["gt_evaluated"] == 1


def test_save_predictions_validates(tmp_path):
    meta = [dict(sample_token="a", cameras=[])]
    good = dict(sample_token="a", **{k: torch.tensor(v) for k, v in PRED.items()})
    with pytest.raises(ValueError, match="one entry per sample"):
        save_predictions(tmp_path / "x.pt", [good], [], meta)
    with pytest.raises(ValueError, match="sample_token"):
        save_predictions(tmp_path / "x.pt", [dict(good, sample_token="b")], [dict(GT)], meta)
    with pytest.raises(ValueError, match="scores"):
        save_predictions(tmp_path / "x.pt", [{k: v for k, v in good.items() if k != "scores"}], [dict(GT)], meta)
    bad_cam = [dict(sample_token="a", cameras=[dict(name="C", image_path="x", intrinsics=np.eye(4), sensor2ego=S2E)])]
    with pytest.raises(ValueError, match="intrinsics"):
        save_predictions(tmp_path / "x.pt", [good], [dict(GT)], bad_cam)
    with pytest.raises(ValueError, match="not a dgbev_warp predictions file"):
        torch.save({"a": 1}, tmp_path / "y.pt")
        load_predictions(tmp_path / "y.pt")


def test_predictions_of_a_dataset_without_attributes_are_saved(tmp_path):
    # Waymo has no attributes: the trainer passes attributes=None for its GT (and predictions get none)
    meta = [dict(sample_token="a", cameras=[])]
    pred = dict(sample_token="a", **{k: torch.tensor(v) for k, v in PRED.items()}, attributes=None)
    gt = dict(sample_token="a", **GT, attributes=None)
    path = save_predictions(tmp_path / "waymo.pt", [pred], [gt], meta, class_names=["vehicle"])
    data = load_predictions(path)
    assert "attributes" not in data["ground_truth"][0] and "attributes" not in data["predictions"][0]
    assert torch.allclose(data["ground_truth"][0]["centers"], torch.tensor(GT["centers"]))


def _edited(tmp_path, edit):
    """A predictions file written by save_predictions, then edited by ``edit(raw)`` and saved with torch.save."""
    _, image_path = _image(tmp_path)
    path = _write_run(tmp_path, image_path)
    raw = torch.load(path, weights_only=True)
    edit(raw)
    torch.save(raw, path)
    return path


@pytest.mark.parametrize("edit, match", [
    (lambda r: r["samples"][0].pop("pred"), r"sample tok/0 \(samples\[0\]\) has no 'pred' boxes \(a sample without "
                                            r"predictions\)"),
    (lambda r: r["samples"][0]["pred"].update(scores=torch.ones(5)), r"sample tok/0 .*\['pred'\]\['scores'\] must "
                                                                     r"have shape \[2\]"),
    (lambda r: r["samples"][0]["cameras"][0].update(intrinsics=torch.eye(2)), r"\['cameras'\]\[0\]: intrinsics must "
                                                                               r"be \[3, 3\]"),
    (lambda r: r["samples"][0]["cameras"][0].update(width="wide"), r"\['cameras'\]\[0\]\['width'\] must be an int"),
    (lambda r: r["samples"][0]["gt"].update(centers="here"), r"sample tok/0 .*\['gt'\]\['centers'\] must be a tensor"),
    (lambda r: r["samples"].append(7), r"samples\[1\] must be a dict"),
    (lambda r: r.update(samples={"a": 1}), r"samples must be a list"),
    (lambda r: r["samples"][0].update(sample_token=None), r"samples\[0\]\['sample_token'\] must be a non-empty"),
])
def test_hostile_predictions_file_is_named(tmp_path, capsys, edit, match):
    path = _edited(tmp_path, edit)
    with pytest.raises(ValueError, match=match) as info:
        load_predictions(path)
    assert str(path) in str(info.value)
    assert main([str(tmp_path / "run"), "--out", str(tmp_path / "viz")]) == 2  # the CLI: one line, no traceback
    err = capsys.readouterr().err
    assert err.startswith("error: ") and str(path) in err and "Traceback" not in err


def test_truncated_predictions_file_is_named(tmp_path, capsys):
    _, image_path = _image(tmp_path)
    path = _write_run(tmp_path, image_path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"predictions file .*nuscenes\.pt could not be read: .*damaged or truncated"):
        load_predictions(path)
    assert main([str(tmp_path / "run")]) == 2 and "nuscenes.pt" in capsys.readouterr().err


def test_default_draws_a_weak_models_best_boxes(tmp_path):
    """A smoke model scores below any fixed threshold: by default the sample's best K (K = GT boxes) are drawn."""
    global PRED
    orig, image_path = _image(tmp_path)
    strong = PRED
    try:
        PRED = dict(strong, scores=[0.12, 0.05])  # both below the old fixed default of 0.3
        _write_run(tmp_path, image_path)
    finally:
        PRED = strong
    assert main([str(tmp_path / "run"), "--out", str(tmp_path / "viz")]) == 0
    cam = cv2.imread(str(tmp_path / "viz" / "nuscenes" / "0000_tok_0_CAM_FRONT.png"))
    assert tuple(cam[PRED_EDGE_PIXEL]) == (0, 0, 255)  # the 0.12 box (the best of 1 = the GT count) is drawn
    assert main([str(tmp_path / "run"), "--out", str(tmp_path / "viz3"), "--score-thr", "0.3"]) == 0
    cam3 = cv2.imread(str(tmp_path / "viz3" / "nuscenes" / "0000_tok_0_CAM_FRONT.png"))
    assert tuple(cam3[PRED_EDGE_PIXEL]) != (0, 0, 255)  # an explicit threshold still applies
