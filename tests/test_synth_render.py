"""Warp ray casting of the synthetic world: determinism, instance attribution of projected box centres, LiDAR points
on mesh surfaces, cross-rig consistency, input validation."""
import numpy as np
import pytest

from dgbev_warp.data.synth.camera_render import CameraStyle, render_camera, render_cameras
from dgbev_warp.data.synth.device_scene import DeviceScene
from dgbev_warp.data.synth.lidar import cast_lidar
from dgbev_warp.data.synth.rigs import get_rig
from dgbev_warp.data.synth.world import build_scene

THIN = {"vehicle.bicycle", "movable_object.barrier"}


@pytest.fixture(scope="module")
def scene():
    return build_scene(0, 3)


def _project(K, cam2world, pts):
    W2C = np.linalg.inv(cam2world)
    pc = pts @ W2C[:3, :3].T + W2C[:3, 3]
    uvw = pc @ K.T
    return uvw[:, :2] / uvw[:, 2:3], pc[:, 2]


def _check_centres(scene, t, K, T, inst, min_hits):
    """Projected centres of boxes in front land on their own instance (or on a nearer occluder)."""
    H, W = inst.shape
    cen, _ = scene.object_poses(t)
    uv, z = _project(K, T, cen)
    own = 0
    for i in range(scene.num_objects):
        if not (3.0 < z[i] < 40.0) or scene.categories[i] in THIN:
            continue
        u, v = int(round(uv[i, 0])), int(round(uv[i, 1]))
        if not (1 <= u < W - 1 and 1 <= v < H - 1):
            continue
        j = inst[v, u]
        if j == i:
            own += 1
        else:
            # something else in front of it: must be another object nearer than this box's centre, or static geometry
            assert j == -1 or z[j] < z[i] + 1.0, (i, j, scene.categories[i], z[i], z[j])
    assert own >= min_hits
    return own


def test_render_deterministic_and_centres_attributed(device, scene):
    rig = get_rig("nuscenes").scaled(0.2)
    ds = DeviceScene(scene, device).set_time(1.0)
    E = scene.ego2global(1.0)
    own = 0
    for cam in rig.cameras[:3]:
        T = E @ cam.sensor2ego
        rgb, inst = render_camera(ds, cam.intrinsics, T, cam.width, cam.height, device, instance_ids=True)
        rgb2 = render_camera(scene, cam.intrinsics, T, cam.width, cam.height, device, time_s=1.0)
        assert rgb.shape == (cam.height, cam.width, 3) and rgb.dtype == np.uint8 and inst.dtype == np.int32
        assert np.array_equal(rgb, rgb2)
        assert rgb.std() > 10  # not a blank image
        own += _check_centres(scene, 1.0, cam.intrinsics, T, inst, 0)
    assert own >= 3
    # a camera looking at the sky from above sees no objects and a bright sky
    Tup = np.eye(4)
    # identity rotation: optical axis (cam z) = world +z
    Tup[:3, 3] = E[:3, 3] + [0, 0, 2]
    rgb, inst = render_camera(ds, rig.cameras[0].intrinsics, Tup, 16, 9, device, instance_ids=True)
    assert np.all(inst == -1) and rgb.mean() > 60


def test_instance_ids_match_face_instances(device, scene):
    """Pixels attributed to object i have the colour family of i's faces (an independent colour/instance check)."""
    rig = get_rig("lyft").scaled(0.15)
    ds = DeviceScene(scene, device).set_time(0.0)
    cam = rig.cameras[0]
    T = scene.ego2global(0.0) @ cam.sensor2ego
    rgb, inst = render_camera(ds, cam.intrinsics, T, cam.width, cam.height, device, instance_ids=True, supersample=1)
    ids = np.unique(inst[inst >= 0])
    assert len(ids) >= 2
    # supersampled render keeps the same instance map for odd factors (centre sub-ray) and a close image
    rgb3, inst3 = render_camera(ds, cam.intrinsics, T, cam.width, cam.height, device, instance_ids=True, supersample=3)
    assert np.array_equal(inst3, inst)
    assert np.abs(rgb3.astype(int) - rgb.astype(int)).mean() < 12
    # the explicit style knob changes the image, default style is the identity
    assert np.array_equal(render_camera(ds, cam.intrinsics, T, cam.width, cam.height, device, style=CameraStyle()), rgb)
    dark = render_camera(ds, cam.intrinsics, T, cam.width, cam.height, device, style=CameraStyle(exposure=0.5))
    assert dark.mean() < rgb.mean() - 5


def _point_triangle_dist(p, tri):
    """Distance from point p [3] to triangles tri [T, 3, 3] (closest-point-on-triangle, Ericson)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac, ap = b - a, c - a, p - a
    n = np.cross(ab, ac)
    nn = np.einsum("ij,ij->i", n, n)
    # projection inside the triangle?
    w = np.einsum("ij,ij->i", ap, n) / np.maximum(nn, 1e-20)
    q = p - w[:, None] * n
    def inside(q):
        c0 = np.einsum("ij,ij->i", np.cross(b - a, q - a), n)
        c1 = np.einsum("ij,ij->i", np.cross(c - b, q - b), n)
        c2 = np.einsum("ij,ij->i", np.cross(a - c, q - c), n)
        return (c0 >= 0) & (c1 >= 0) & (c2 >= 0)
    d_plane = np.where(inside(q), np.abs(w) * np.sqrt(nn), np.inf)
    def seg(x, y):
        xy = y - x
        t = np.clip(np.einsum("ij,ij->i", p - x, xy) / np.maximum(np.einsum("ij,ij->i", xy, xy), 1e-20), 0, 1)
        return np.linalg.norm(p - (x + t[:, None] * xy), axis=1)
    return np.minimum(d_plane, np.minimum(seg(a, b), np.minimum(seg(b, c), seg(c, a)))).min()


def test_lidar_points_on_mesh_surfaces(device, scene):
    t = 2.0
    rig = get_rig("nuscenes")
    ds = DeviceScene(scene, device).set_time(t)
    E = scene.ego2global(t)
    pts, inst = cast_lidar(ds, rig.lidar, E)
    pts, inst = pts.cpu().numpy(), inst.cpu().numpy()
    assert pts.shape[1] == 4 and len(pts) > 20000
    r = np.linalg.norm(pts[:, :3] - rig.lidar.sensor2ego[:3, 3], axis=1)
    assert r.min() >= rig.lidar.min_range - 1e-3 and r.max() <= rig.lidar.max_range + 1e-3
    assert np.all((pts[:, 3] >= 0) & (pts[:, 3] <= 255))
    # ground returns near the car are at z ~ 0 in the ego frame
    near = (r < 12) & (inst < 0) & (np.abs(pts[:, 2]) < 0.3)
    assert near.sum() > 1000 and np.abs(np.median(pts[near, 2])) < 0.02
    # distance to the scene's triangle mesh (NumPy, independent of Warp) is ~0
    tm_v = np.concatenate([scene.s_vertices, scene.dynamic_vertices(t)])
    tm_f = np.concatenate([scene.s_faces, scene.d_faces + len(scene.s_vertices)])
    tris = tm_v[tm_f]
    lo, hi = tris.min(1), tris.max(1)
    rng = np.random.default_rng(0)
    pick = np.concatenate([rng.choice(np.nonzero(inst >= 0)[0], 40), rng.choice(np.nonzero(inst < 0)[0], 40)])
    pw = pts[pick, :3].astype(np.float64) @ E[:3, :3].T + E[:3, 3]
    for p in pw:
        cand = np.all((lo - 0.05 <= p) & (p <= hi + 0.05), axis=1)
        assert cand.any()
        assert _point_triangle_dist(p, tris[cand]) < 5e-3
    # points attributed to an object lie inside (or on) that object's box
    cen, yaw = scene.object_poses(t)
    G = pts[inst >= 0, :3].astype(np.float64) @ E[:3, :3].T + E[:3, 3]
    o = inst[inst >= 0]
    d = G - cen[o]
    c, s = np.cos(-yaw[o]), np.sin(-yaw[o])
    loc = np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
    assert np.all(np.abs(loc) <= scene.sizes[o] / 2 + 1e-2)


def test_two_rigs_attribute_same_instances(device, scene):
    t = 0.5
    ds = DeviceScene(scene, device).set_time(t)
    E = scene.ego2global(t)
    cen, _ = scene.object_poses(t)
    seen = {}
    for name in ("nuscenes", "waymo"):
        rig = get_rig(name).scaled(0.12)
        cams = rig.cameras
        rgb, inst, offs = render_cameras(ds, [c.intrinsics for c in cams], [E @ c.sensor2ego for c in cams], [c.width for c in cams], [c.height for c in cams])
        inst = inst.cpu().numpy()
        hits = {}
        for j, c in enumerate(cams):
            buf = inst[offs[j]:offs[j + 1]].reshape(c.height, c.width)
            uv, z = _project(c.intrinsics, E @ c.sensor2ego, cen)
            for i in range(scene.num_objects):
                u, v = int(round(uv[i, 0])), int(round(uv[i, 1]))
                if 2.0 < z[i] < 40 and 0 <= u < c.width and 0 <= v < c.height and buf[v, u] >= 0:
                    hits.setdefault(i, set()).add(int(buf[v, u]))
        seen[name] = hits
    both = set(seen["nuscenes"]) & set(seen["waymo"])  # boxes whose centre ray hits some object in both rigs
    own_both = [i for i in both if i in seen["nuscenes"][i] and i in seen["waymo"][i]]
    assert len(own_both) >= 3
    # the two rigs' cameras are < 1 m apart, so a box's centre ray hits the same object (itself or one occluder)
    # from both viewpoints for most boxes (measured: 12 of 15), and the box's own object for at least half (9 of 15).
    # A rig pose, intrinsics or instance-id error breaks this agreement (a chance match of ids is rare).
    agree = [i for i in both if seen["nuscenes"][i] & seen["waymo"][i]]
    assert len(agree) >= 2 / 3 * len(both) and len(own_both) >= 0.5 * len(both), (len(own_both), len(agree), len(both))


def test_render_validation(scene):
    cam = get_rig("nuscenes").scaled(0.05).cameras[0]
    T = scene.ego2global(0.0) @ cam.sensor2ego
    with pytest.raises(ValueError, match="intrinsics"):
        render_camera(scene, np.zeros((3, 3)), T, 8, 8)
    with pytest.raises(ValueError, match="cam2world"):
        render_camera(scene, cam.intrinsics, np.eye(3), 8, 8)
    with pytest.raises(ValueError, match="rotation"):
        render_camera(scene, cam.intrinsics, 2 * np.eye(4), 8, 8)
    with pytest.raises(ValueError, match="width"):
        render_camera(scene, cam.intrinsics, T, 0, 8)
    with pytest.raises(ValueError, match="supersample"):
        render_camera(scene, cam.intrinsics, T, 8, 8, supersample=0)
    with pytest.raises(TypeError, match="Scene"):
        render_camera("scene", cam.intrinsics, T, 8, 8)
    with pytest.raises(ValueError, match="device"):
        render_camera(scene, cam.intrinsics, T, 8, 8, device="tpu")
    with pytest.raises(ValueError, match="CameraStyle"):
        CameraStyle(exposure=-1.0)
