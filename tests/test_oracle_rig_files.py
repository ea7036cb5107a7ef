"""A rig file a user writes, against the numbers written in it.

The oracle is the YAML text of this file: every camera has its own ``fx != fy``, an off-centre principal point, its
own mount position and a rotation given each of the three ways (a quaternion read by pyquaternion, a rotation matrix
as written, yaw / pitch / roll composed here from the formula of ``docs/rigs.md``). The loaded rig, and the nuScenes
set rendered from the file and read back by the project's reader and by nuscenes-devkit, must carry those numbers
(at the render scale, by the pixel-centre rule of ``Rig.scaled``). The derived training settings are computed by hand
from the formulas of ``rig_settings``' docstring (``docs/rigs.md``) with the file's own ``resize_delta``.
"""
import math

import numpy as np
import pytest
from pyquaternion import Quaternion

from dgbev_warp.data.synth.rig_file import load_rig_file, rig_from_document

Q_SIDE = Quaternion(axis=[0.3, -0.2, 0.9], angle=1.9)  # any unit quaternion (w, x, y, z)
R_BACK = (Quaternion(axis=[0, 0, 1], angle=math.pi) * Quaternion(axis=[1, 1, 1], angle=0.0)).rotation_matrix @ \
    np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # looking backwards, as rows

# name, width, height, fx, fy, cx, cy, translation, rotation key, rotation value
CAMS = [
    ("CAM_FRONT", 640, 360, 500.0, 530.0, 300.0, 170.0, [1.6, 0.1, 1.5], "yaw_pitch_roll_deg", [3.0, 2.0, 1.0]),
    ("CAM_SIDE", 320, 480, 300.0, 280.0, 150.0, 250.0, [1.0, 0.6, 1.7], "quaternion", list(Q_SIDE.elements)),
    ("CAM_BACK", 800, 400, 410.0, 395.0, 420.0, 190.0, [-0.8, -0.05, 1.8], "rotation_matrix", R_BACK.tolist()),
]


def _yaml(training: str = "") -> str:
    lines = ["name: odd_car", "cameras:"]
    for name, w, h, fx, fy, cx, cy, t, key, rot in CAMS:
        lines += [f"  - name: {name}", f"    width: {w}", f"    height: {h}",
                  f"    intrinsics: {{fx: {fx!r}, fy: {fy!r}, cx: {cx!r}, cy: {cy!r}}}",
                  f"    translation: [{', '.join(repr(v) for v in t)}]",
                  f"    {key}: {[list(map(float, r)) for r in rot] if key == 'rotation_matrix' else list(map(float, rot))}"]
    return "\n".join(lines) + "\n" + training


def _ypr(yaw, pitch, roll):
    """docs/rigs.md: R = Rz(yaw) · [[0,0,1],[-1,0,0],[0,-1,0]] · Rx(pitch)^T · Rz(roll), angles in degrees."""
    y, p, r = np.radians([yaw, pitch, roll])
    rz = lambda a: np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])  # noqa: E731
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    return rz(y) @ np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]) @ rx.T @ rz(r)


def _written_rotation(key, rot):
    if key == "quaternion":
        return Quaternion(rot).rotation_matrix
    if key == "rotation_matrix":
        return np.array(rot)
    return _ypr(*rot)


@pytest.fixture(scope="module")
def rig_path(tmp_path_factory):
    p = tmp_path_factory.mktemp("rigfile") / "odd_car.yaml"
    p.write_text(_yaml())
    return p


def test_intrinsics_and_poses_are_the_numbers_in_the_file(rig_path):
    rig = load_rig_file(rig_path)
    assert [c.name for c in rig.cameras] == [c[0] for c in CAMS]
    for cam, (name, w, h, fx, fy, cx, cy, t, key, rot) in zip(rig.cameras, CAMS):
        assert (cam.width, cam.height) == (w, h)
        np.testing.assert_array_equal(cam.intrinsics, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        np.testing.assert_allclose(cam.sensor2ego[:3, :3], _written_rotation(key, rot), atol=1e-12)
        np.testing.assert_array_equal(cam.sensor2ego[:3, 3], t)
        np.testing.assert_array_equal(cam.sensor2ego[3], [0, 0, 0, 1])
    # the optical axis of the yaw/pitch/roll camera: heading 3 deg left of +x, 2 deg down
    axis = rig.cameras[0].sensor2ego[:3, 2]
    np.testing.assert_allclose(axis, [math.cos(math.radians(3)) * math.cos(math.radians(2)),
                                      math.sin(math.radians(3)) * math.cos(math.radians(2)),
                                      -math.sin(math.radians(2))], atol=1e-12)


@pytest.fixture(scope="module")
def rendered(rig_path, tmp_path_factory):
    from dgbev_warp.data.synth.cli import ensure_synthetic_dataset

    out = tmp_path_factory.mktemp("rigset") / "set"
    ensure_synthetic_dataset(str(rig_path), out, 1, 0, 1, 0.1, progress=False)
    return out


def _scaled(w, h, fx, fy, cx, cy, s):
    """Rig.scaled's rule by hand: W' = round(W s), sx = W'/W; cx' = sx (cx + 0.5) - 0.5 (pixel centres)."""
    w2, h2 = round(w * s), round(h * s)
    sx, sy = w2 / w, h2 / h
    return w2, h2, np.array([[sx * fx, 0, sx * (cx + 0.5) - 0.5], [0, sy * fy, sy * (cy + 0.5) - 0.5], [0, 0, 1]])


def test_the_rendered_set_carries_the_files_calibration(rendered):
    from nuscenes.nuscenes import NuScenes

    from dgbev_warp.data.readers import open_dataset

    reader = open_dataset(rendered, "train", fmt="nuscenes")
    sample = reader[0]
    nusc = NuScenes("v1.0-trainval", str(rendered), verbose=False)
    rec = nusc.sample[0]
    for name, w, h, fx, fy, cx, cy, t, key, rot in CAMS:
        w2, h2, K = _scaled(w, h, fx, fy, cx, cy, 0.1)
        R = _written_rotation(key, rot)
        cam = sample.camera(name)
        assert (cam.width, cam.height) == (w2, h2)
        np.testing.assert_allclose(cam.intrinsics, K, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(cam.sensor2ego[:3, :3], R, atol=1e-9)
        np.testing.assert_allclose(cam.sensor2ego[:3, 3], t, atol=1e-9)
        # the devkit's own tables
        sd = nusc.get("sample_data", rec["data"][name])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        assert (sd["width"], sd["height"]) == (w2, h2)
        np.testing.assert_allclose(cs["camera_intrinsic"], K, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(Quaternion(cs["rotation"]).rotation_matrix, R, atol=1e-9)
        np.testing.assert_allclose(cs["translation"], t, atol=1e-9)


def _doc(training=None, cams=None):
    cams = cams or [("CAM_A", 800, 450, 600.0), ("CAM_B", 450, 800, 380.0), ("CAM_C", 1200, 600, 700.0)]
    d = {"name": "hand", "cameras": [
        {"name": n, "width": w, "height": h, "intrinsics": {"fx": f, "fy": f * 1.05, "cx": w / 2 - 0.5,
                                                             "cy": h / 2 - 0.5},
         "translation": [1.0, 0.0, 1.5], "yaw_pitch_roll_deg": [90.0 * i, 0.0, 0.0]}
        for i, (n, w, h, f) in enumerate(cams)]}
    if training is not None:
        d["training"] = training
    return d


def test_input_height_is_checked_against_the_tallest_camera():
    # at the input width 704 the cameras are 450·704/800 = 396, 800·704/450 = 1251.6 and 600·704/1200 = 352 high:
    # an input 1248 high fits the portrait camera; 1264 fits none
    for h in (256, 400, 512, 1248):
        assert rig_from_document(_doc({"input_size": [h, 704]})).training.input_size == (h, 704)
    with pytest.raises(ValueError, match=r"input_size\[0\]"):
        rig_from_document(_doc({"input_size": [1264, 704]}))
    # at input width 352 the portrait camera is 625.8 high
    assert rig_from_document(_doc({"input_size": [624, 352]})).training.input_size == (624, 352)
    with pytest.raises(ValueError, match=r"input_size\[0\]"):
        rig_from_document(_doc({"input_size": [640, 352]}))
    # landscape cameras only: the tallest is 450·704/800 = 396 (400 does not fit, 384 does)
    land = [("CAM_A", 800, 450, 600.0), ("CAM_C", 1200, 600, 700.0)]
    assert rig_from_document(_doc({"input_size": [384, 704]}, land)).training.input_size == (384, 704)
    with pytest.raises(ValueError, match=r"input_size\[0\]"):
        rig_from_document(_doc({"input_size": [400, 704]}, land))


def _hand_settings(cams, delta):
    """rig_settings' docstring by hand: f704 = fx·704/W; the multiplicative range (1 + lo·Wn/704, 1 + hi·Wn/704) at
    the widest camera Wn; thresholds every 50 px in [median f704 · lo_m, median f704 · hi_m]; IDD hi =
    max(60, 10·ceil(58·400 / (10·f_min))) with f_min = the smallest f704 · lo_m; the input height
    16·round(0.65·704·max(h/w) / 16)."""
    f704 = sorted(f * 704 / w for _, w, _, f in cams)
    n = len(f704)
    med = f704[n // 2] if n % 2 else (f704[n // 2 - 1] + f704[n // 2]) / 2
    wn = max(w for _, w, _, _ in cams)
    lo_m, hi_m = 1 + delta[0] * wn / 704, 1 + delta[1] * wn / 704
    a, b = med * lo_m, med * hi_m
    th = tuple(float(k) for k in range(50 * math.ceil(a / 50), 50 * math.floor(b / 50) + 1, 50)) or \
        (float(round(med)),)
    hi = max(60, 10 * math.ceil(58 * 400 / (10 * min(f704) * lo_m)))
    aspect = max(h / w for _, w, h, _ in cams)
    return th, (1.0, float(hi)), (16 * round(0.65 * 704 * aspect / 16), 704)


@pytest.mark.parametrize("delta", [(-0.04, 0.18), (-0.2, 0.05), (0.0, 0.5), (-0.01, 0.01), (-0.3, -0.1)])
def test_derived_thresholds_and_depth_range_use_the_files_resize_delta(delta):
    cams = [("CAM_A", 800, 450, 600.0), ("CAM_B", 450, 800, 380.0), ("CAM_C", 1200, 600, 700.0)]
    th, bins, size = _hand_settings(cams, delta)
    s = rig_from_document(_doc({"resize_delta": list(delta)}, cams)).training
    assert s.resize_delta == delta
    assert s.difl_thresholds == pytest.approx(th)
    assert s.idd_depth_range == bins
    assert s.input_size == size
    if delta == (-0.2, 0.05):  # worked by hand: f704 = 528, 594.7, 410.7 -> median 528; Wn = 1200 ->
        # x[0.6591, 1.0852] -> [348.0, 573.0] -> 350 .. 550; f_min = 410.7·0.6591 = 270.7 -> hi = 10·ceil(8.57) = 90
        assert s.difl_thresholds == (350.0, 400.0, 450.0, 500.0, 550.0) and s.idd_depth_range == (1.0, 90.0)


def test_an_even_number_of_cameras_takes_the_mean_of_the_middle_two():
    # f704 = 528 and 410.7 -> median 469.3; Wn = 800 -> x[0.9545, 1.2045] -> [448.0, 565.3] -> 450, 500, 550
    cams = [("CAM_A", 800, 450, 600.0), ("CAM_B", 450, 800, 262.5)]
    th, bins, size = _hand_settings(cams, (-0.04, 0.18))
    assert th == (450.0, 500.0, 550.0)
    s = rig_from_document(_doc(None, cams)).training
    assert (s.difl_thresholds, s.idd_depth_range, s.input_size) == (th, bins, size)
    # a narrow range without a multiple of 50: one threshold at round(median f704)
    s = rig_from_document(_doc({"resize_delta": [-0.01, 0.01]}, [("CAM_A", 800, 450, 591.0)])).training
    assert s.difl_thresholds == (float(round(591.0 * 704 / 800)),)


def test_given_settings_are_kept_as_written(tmp_path):
    p = tmp_path / "r.yaml"
    p.write_text(_yaml("training:\n  input_size: [192, 352]\n  resize_delta: [-0.07, 0.11]\n"
                       "  idd_depth_range: [1.5, 77.0]\n  difl_thresholds: [333.0, 444.0]\n"))
    s = load_rig_file(p).training
    assert (s.input_size, s.resize_delta, s.idd_depth_range, s.difl_thresholds) == \
        ((192, 352), (-0.07, 0.11), (1.5, 77.0), (333.0, 444.0))
