"""Rig table: camera names, resolutions, focal lengths, mount heights and yaws as published; scaling formula."""
import math

import numpy as np
import pytest

from dgbev_warp.data.synth.rigs import RIGS, CameraSpec, LidarSpec, Rig, get_rig, scale_intrinsics

NUS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]
YAW = {"CAM_FRONT": 0, "CAM_FRONT_RIGHT": -1, "CAM_FRONT_LEFT": 1, "CAM_BACK": 2, "CAM_BACK_LEFT": 1.5, "CAM_BACK_RIGHT": -1.5}


def _yaw_deg(cam):
    return math.degrees(cam.yaw)


def _angdiff(a, b):
    return abs((a - b + 180.0) % 360.0 - 180.0)


def test_known_rigs_and_unknown_name():
    assert set(RIGS) == {"nuscenes", "lyft", "waymo"}
    with pytest.raises(ValueError, match="nuscenes"):
        get_rig("kitti")
    r = get_rig("nuscenes")
    assert isinstance(r, Rig) and isinstance(r.cameras[0], CameraSpec) and isinstance(r.lidar, LidarSpec)


def test_nuscenes_table():
    r = get_rig("nuscenes")
    assert [c.name for c in r.cameras] == NUS
    want = {"CAM_FRONT": 0, "CAM_FRONT_RIGHT": -55, "CAM_FRONT_LEFT": 55, "CAM_BACK": 180, "CAM_BACK_LEFT": 110, "CAM_BACK_RIGHT": -110}
    for c in r.cameras:
        assert (c.width, c.height) == (1600, 900)
        fx = c.intrinsics[0, 0]
        assert (800 < fx < 820) if c.name == "CAM_BACK" else (1256 <= fx <= 1273), (c.name, fx)
        assert 1.45 <= c.mount_height <= 1.62, c.name
        assert _angdiff(_yaw_deg(c), want[c.name]) < 3.0, (c.name, _yaw_deg(c))


def test_lyft_table():
    r = get_rig("lyft")
    assert [c.name for c in r.cameras] == NUS
    want = {"CAM_FRONT": 0, "CAM_FRONT_RIGHT": -60, "CAM_FRONT_LEFT": 60, "CAM_BACK": 180, "CAM_BACK_LEFT": 120, "CAM_BACK_RIGHT": -120}
    for c in r.cameras:
        assert (c.width, c.height) == (1224, 1024)  # the paper's Lyft resolution (supplement, Table 6)
        assert 875 <= c.intrinsics[0, 0] <= 885
        assert 1.64 <= c.mount_height <= 1.69
        assert _angdiff(_yaw_deg(c), want[c.name]) < 3.0


def test_waymo_table():
    r = get_rig("waymo")
    assert [c.name for c in r.cameras] == ["FRONT", "FRONT_LEFT", "FRONT_RIGHT", "SIDE_LEFT", "SIDE_RIGHT"]
    want = {"FRONT": 0, "FRONT_LEFT": 44, "FRONT_RIGHT": -44, "SIDE_LEFT": 90, "SIDE_RIGHT": -90}
    for c in r.cameras:
        assert (c.width, c.height) == ((1920, 886) if c.name.startswith("SIDE") else (1920, 1280))
        # the issue quotes f 2055-2067; the real SIDE_RIGHT record of the tutorial segment has f = 2054.80
        assert 2054 <= c.intrinsics[0, 0] <= 2067
        assert abs(c.mount_height - 2.115) < 0.01
        assert _angdiff(_yaw_deg(c), want[c.name]) < 3.0
    # no rear coverage
    assert all(math.cos(c.yaw) > -0.1 for c in r.cameras)


@pytest.mark.parametrize("name", ["nuscenes", "lyft", "waymo"])
def test_poses_are_rigid_and_lidar(name):
    r = get_rig(name)
    for c in r.cameras:
        R = c.sensor2ego[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0.999
        # OpenCV camera: image "down" (cam +y) points roughly to ego -z
        assert R[2, 1] < -0.95
        assert c.intrinsics[0, 2] == pytest.approx(c.width / 2, rel=0.05)
        if name == "waymo" and c.name.startswith("SIDE"):
            # Waymo's 1920x886 side images are the lower part of a 1280-row sensor: the principal point sits
            # ~250 rows from the top (the real calibration), not at the image centre.
            assert 0.2 * c.height < c.intrinsics[1, 2] < 0.35 * c.height, (c.name, c.intrinsics[1, 2])
        else:
            assert c.intrinsics[1, 2] == pytest.approx(c.height / 2, rel=0.15)
    li = r.lidar
    assert li.inclinations.shape == (32,) and li.azimuth_steps == 1024
    assert abs(li.sensor2ego[2, 3] - 1.84) < 0.01
    assert math.degrees(li.inclinations.max()) == pytest.approx(10.67, abs=0.01)
    assert math.degrees(li.inclinations.min()) == pytest.approx(-30.67, abs=0.01)


def test_scaled_is_pixel_centre_correct():
    r = get_rig("nuscenes")
    s = r.scaled(0.5)
    for c0, c1 in zip(r.cameras, s.cameras):
        assert (c1.width, c1.height) == (800, 450)
        # a 3D point projects to u' = 0.5 (u + 0.5) - 0.5 in the scaled image
        p = np.array([0.7, -0.3, 9.0])
        u0 = c0.intrinsics @ p
        u1 = c1.intrinsics @ p
        u0, u1 = u0[:2] / u0[2], u1[:2] / u1[2]
        assert np.allclose(u1, 0.5 * (u0 + 0.5) - 0.5)
        assert np.array_equal(c1.sensor2ego, c0.sensor2ego)
    # the pixel-edge corner (-0.5, -0.5) stays the corner; non-integer sizes use the exact per-axis ratio
    K = scale_intrinsics(np.eye(3), 0.25, 0.5)
    assert np.allclose(K @ [-0.5, -0.5, 1.0], [-0.5, -0.5, 1.0])
    w = get_rig("waymo").scaled(0.1)
    side = w.camera("SIDE_LEFT")
    assert (side.width, side.height) == (192, 89)
    assert side.intrinsics[1, 1] == pytest.approx(get_rig("waymo").camera("SIDE_LEFT").intrinsics[1, 1] * 89 / 886)
    with pytest.raises(ValueError, match="factor"):
        r.scaled(0.0)
    with pytest.raises(ValueError, match="factor"):
        r.scaled(float("nan"))


def test_waymo_axes_match_waymo_pinhole_model():
    """Our OpenCV-axes pose must project vehicle-frame points as Waymo's own (undistorted) model does:
    p_cam = inv(extrinsic) p_vehicle in Waymo camera axes (x forward, y left, z up), then
    u = c_u - f_u y / x, v = c_v - f_v z / x."""
    rng = np.random.default_rng(0)
    to_waymo_cam = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # OpenCV cam -> Waymo cam axes
    for c in get_rig("waymo").cameras:
        T_cv = c.sensor2ego
        # the Waymo extrinsic this pose was built from (Waymo camera -> vehicle)
        T_w = np.eye(4)
        T_w[:3, :3] = T_cv[:3, :3] @ to_waymo_cam.T
        T_w[:3, 3] = T_cv[:3, 3]
        fu, fv, cu, cv = c.intrinsics[0, 0], c.intrinsics[1, 1], c.intrinsics[0, 2], c.intrinsics[1, 2]
        # points 5-40 m in front of the camera, in the vehicle frame
        d = rng.uniform(5.0, 40.0, 16)
        lat = rng.uniform(-0.3, 0.3, (16, 2))
        pw_cam = np.stack([d, d * lat[:, 0], d * lat[:, 1]], 1)  # [16, 3] Waymo camera axes
        p_veh = pw_cam @ T_w[:3, :3].T + T_w[:3, 3]
        u_w = cu - fu * pw_cam[:, 1] / pw_cam[:, 0]
        v_w = cv - fv * pw_cam[:, 2] / pw_cam[:, 0]
        p_cv = (p_veh - T_cv[:3, 3]) @ T_cv[:3, :3]  # [16, 3] OpenCV camera
        uvw = p_cv @ c.intrinsics.T
        assert np.all(p_cv[:, 2] > 0)
        assert np.allclose(uvw[:, 0] / uvw[:, 2], u_w, atol=1e-6) and np.allclose(uvw[:, 1] / uvw[:, 2], v_w, atol=1e-6)
        # the Waymo camera x-axis (optical axis) of FRONT is the recorded extrinsic's first column
        if c.name == "FRONT":
            assert np.allclose(T_w[:3, 0], [0.9998926849887427, 0.006042236521329663, -0.013345781499156929])
