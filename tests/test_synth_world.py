"""Synthetic world: determinism, rig independence, object sizes, placement on roads/sidewalks, density, sequences."""
import math

import numpy as np
import pytest

from dgbev_warp.data.sample import Sample
from dgbev_warp.data.synth.generate import generate_samples
from dgbev_warp.data.synth.meshes import CATEGORIES, CLASS_MEAN_SIZE
from dgbev_warp.data.synth.world import build_scene

VEHICLES = {"vehicle.car", "vehicle.truck", "vehicle.bus.rigid", "vehicle.trailer", "vehicle.construction", "vehicle.motorcycle"}


def _local(scene):
    theta = math.atan2(scene.local2global[1, 0], scene.local2global[0, 0])
    yaw_l = (scene.yaws - theta + math.pi) % (2 * math.pi) - math.pi
    return scene.centers0_local, yaw_l


def test_build_scene_is_deterministic():
    a, b, c = build_scene(3, 1), build_scene(3, 1), build_scene(3, 2)
    for f in ("centers0", "sizes", "yaws", "velocities", "s_vertices", "s_faces", "s_colors", "d_vertices", "d_colors", "sun_dir"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    assert a.categories == b.categories and a.instance_tokens == b.instance_tokens
    assert a.num_objects != c.num_objects or not np.allclose(a.centers0, c.centers0)
    with pytest.raises(ValueError, match="seed"):
        build_scene(-1, 0)
    with pytest.raises(ValueError, match="index"):
        build_scene(0, 1.5)


def test_object_sizes_near_class_means_and_meshes_fill_boxes():
    sizes = {c: [] for c in CATEGORIES}
    for i in range(6):
        s = build_scene(0, i)
        for cat, size in zip(s.categories, s.sizes):
            sizes[cat].append(size)
        # every object's mesh lies in its box and touches all six faces (tight bounds)
        v = s.d_vertices
        for o in range(0, s.num_objects, 7):
            vo = v[s.d_vertex_object == o]
            assert np.allclose(vo.max(0), s.sizes[o] / 2, atol=1e-6) and np.allclose(vo.min(0), -s.sizes[o] / 2, atol=1e-6)
    seen = 0
    for cat, lst in sizes.items():
        if len(lst) >= 4:
            seen += 1
            mean = np.mean(lst, 0)
            assert np.all(np.abs(mean / np.array(CLASS_MEAN_SIZE[cat]) - 1) < 0.08), (cat, mean)
            assert np.all(np.abs(np.array(lst) / np.array(CLASS_MEAN_SIZE[cat]) - 1) <= 0.19), cat
    assert seen >= 5
    assert {"vehicle.car", "human.pedestrian.adult"} <= {c for c, l in sizes.items() if l}


def test_vehicles_on_road_aligned_pedestrians_on_sidewalks():
    n_checked = 0
    for i in range(6):
        s = build_scene(1, i)
        lay = s.layout
        c, yaw = _local(s)
        for k, cat in enumerate(s.categories):
            l, w, h = s.sizes[k]
            if cat in VEHICLES:
                on_main = lay["road_rects"][0]
                cross = lay["road_rects"][1] if len(lay["road_rects"]) > 1 else None
                if cross is not None and cross[0] <= c[k, 0] <= cross[1] and not (-lay["half_right"] <= c[k, 1] <= lay["half_left"]):
                    # on the cross street: heading along +-y, inside its lanes
                    assert abs(abs(yaw[k]) - math.pi / 2) < 0.06, (cat, yaw[k])
                    assert cross[0] - 0.2 <= c[k, 0] - w / 2 and c[k, 0] + w / 2 <= cross[1] + 0.2
                else:
                    assert abs(math.sin(yaw[k])) < 0.06, (cat, yaw[k])
                    assert on_main[2] - 0.3 <= c[k, 1] - w / 2 and c[k, 1] + w / 2 <= on_main[3] + 0.3, (cat, c[k], lay["half_right"], lay["half_left"])
                    if s.kinds[k] == "lane":  # centred on a lane
                        off = (abs(c[k, 1]) / lay["lane_width"]) % 1.0
                        assert abs(off - 0.5) < 0.25 / lay["lane_width"] + 1e-6, (c[k, 1], lay["lane_width"])
                assert c[k, 2] == pytest.approx(h / 2, abs=1e-6)  # standing on the asphalt (z = 0)
                n_checked += 1
            elif cat == "human.pedestrian.adult":
                y = c[k, 1]
                on_right = -lay["half_right"] - lay["sidewalk_right"] <= y <= -lay["half_right"]
                on_left = lay["half_left"] <= y <= lay["half_left"] + lay["sidewalk_left"]
                assert on_right or on_left, (y, lay["half_right"], lay["half_left"])
                assert c[k, 2] == pytest.approx(lay["kerb_height"] + h / 2, abs=1e-6)
    assert n_checked > 50


def test_object_density_within_50m():
    counts = []
    for i in range(8):
        s = build_scene(0, i)
        for t in (0.0, 10.0):
            cen, _ = s.object_poses(t)
            e = s.ego2global(t)[:3, 3]
            counts.append(int((np.hypot(cen[:, 0] - e[0], cen[:, 1] - e[1]) < 50.0).sum()))
    assert 10 <= np.median(counts) <= 40, counts
    assert min(counts) >= 5 and max(counts) <= 60, counts


def test_generate_samples_fields_sequence_and_velocities():
    out = list(generate_samples(rig="nuscenes", scenes=1, samples_per_scene=3, scale=0.02, seed=0, device="cpu"))
    assert len(out) == 3
    for k, (s, imgs) in enumerate(out):
        assert isinstance(s, Sample) and s.dataset == "nuscenes" and s.scene == "synth-0-00000"
        assert [c.name for c in s.cameras] == list(imgs)
        for cam in s.cameras:
            assert imgs[cam.name].shape == (cam.height, cam.width, 3) and imgs[cam.name].dtype == np.uint8
            assert cam.timestamp == s.timestamp and str(cam.image_path) == "."
        b = s.boxes
        assert set(b.categories) <= set(CATEGORIES) and np.all(b.labels == -1)
        assert b.centers.shape == (len(b), 3) and b.velocities.shape == (len(b), 2) and len(b.instance_ids) == len(b)
        assert b.num_lidar_pts.shape == (len(b),) and b.num_lidar_pts.sum() > 0
        assert s.lidar_points.dtype == np.float32 and s.lidar_points.shape[1] == 4 and len(s.lidar_points) > 1000
        assert s.prev == (out[k - 1][0].token if k else "") and s.next == (out[k + 1][0].token if k < 2 else "")
    assert out[1][0].timestamp - out[0][0].timestamp == 500_000
    assert len({s.token for s, _ in out}) == 3
    # velocities (ego axes) match the displacement in the global frame between consecutive samples
    s0, s1 = out[0][0], out[1][0]
    pos1 = {iid: s1.ego2global[:3, :3] @ c + s1.ego2global[:3, 3] for iid, c in zip(s1.boxes.instance_ids, s1.boxes.centers)}
    n = 0
    for iid, c, v in zip(s0.boxes.instance_ids, s0.boxes.centers, s0.boxes.velocities):
        if iid in pos1:
            g0 = s0.ego2global[:3, :3] @ c + s0.ego2global[:3, 3]
            vg = s0.ego2global[:2, :2] @ v
            assert np.allclose((pos1[iid][:2] - g0[:2]) / 0.5, vg, atol=1e-6)
            n += 1
    assert n > 10
    with pytest.raises(ValueError, match="samples_per_scene"):
        next(generate_samples(samples_per_scene=41))
    with pytest.raises(ValueError, match="unknown rig"):
        next(generate_samples(rig="argo"))


def test_world_identical_across_rigs():
    per_rig = {}
    for rig in ("nuscenes", "lyft", "waymo"):
        per_rig[rig] = list(generate_samples(rig=rig, scenes=1, samples_per_scene=2, scale=0.02, seed=5, device="cpu", first_scene=2))
    ref = per_rig["nuscenes"]
    for rig, out in per_rig.items():
        assert [c.name for c in out[0][0].cameras] == [c.name for c in __import__("dgbev_warp.data.synth.rigs", fromlist=["get_rig"]).get_rig(rig).cameras]
        for (s, _), (r, _) in zip(out, ref):
            assert s.dataset == rig and s.scene == r.scene and s.timestamp == r.timestamp
            assert np.allclose(s.ego2global, r.ego2global)
            g = s.boxes.centers @ s.ego2global[:3, :3].T + s.ego2global[:3, 3]
            gr = r.boxes.centers @ r.ego2global[:3, :3].T + r.ego2global[:3, 3]
            assert s.boxes.instance_ids == r.boxes.instance_ids and np.allclose(g, gr) and np.allclose(s.boxes.sizes, r.boxes.sizes)
            assert np.array_equal(s.boxes.num_lidar_pts, r.boxes.num_lidar_pts)
            if rig != "nuscenes":
                assert s.token != r.token


def test_surface_colours_and_the_sky_are_reflectances_in_range_clear_and_overcast():
    """Every face's colour is a reflectance in [0, 1] (a surface reflects no more light than it gets) and the sky's
    zenith and horizon are RGB colours in [0, 1], over scenes that include overcast ones (a grey sky) and clear ones."""
    overcast = clear = 0
    for i in range(10):
        s = build_scene(0, i)
        for name in ("s_colors", "d_colors"):
            c = getattr(s, name)
            assert c.ndim == 2 and c.shape[1] == 3 and np.isfinite(c).all(), name
            assert c.min() >= 0.0 and c.max() <= 1.0, (name, i, float(c.min()), float(c.max()))
        for name in ("sky_zenith", "sky_horizon"):
            c = np.asarray(getattr(s, name), np.float64)
            assert c.shape == (3,) and np.isfinite(c).all() and 0.0 <= c.min() and c.max() <= 1.0, (name, i, c)
        grey = np.ptp(s.sky_zenith) < 0.1
        overcast, clear = overcast + grey, clear + (not grey)
    assert overcast >= 1 and clear >= 1, (overcast, clear)


def test_the_road_has_one_or_two_lanes_each_way_in_every_combination():
    counts = {(build_scene(0, i).layout["lanes_right"], build_scene(0, i).layout["lanes_left"]) for i in range(12)}
    assert counts == {(1, 1), (1, 2), (2, 1), (2, 2)}, counts


def test_rotated_scenery_boxes_are_rigid_rotations_of_their_axis_boxes():
    """The static scene's boxes (``_MeshBuilder.boxes``): each box's corners are its axis-aligned box of that size,
    turned by its yaw about z and moved to its centre (a rotation matrix applied here)."""
    from dgbev_warp.data.synth import meshes as M
    from dgbev_warp.data.synth.world import _MeshBuilder

    rng = np.random.default_rng(3)
    centers, sizes = rng.uniform(-20, 20, (4, 3)), rng.uniform(0.5, 6, (4, 3))
    yaws = np.array([0.0, 0.4, -1.3, 2.9])
    mb = _MeshBuilder()
    mb.boxes(centers, sizes, yaws, np.full((4, 3), 0.5), 0)
    v = mb.v[0].reshape(4, 8, 3)
    for k in range(4):
        c, s = math.cos(yaws[k]), math.sin(yaws[k])
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        want = (M.unit_box().vertices * sizes[k]) @ R.T + centers[k]
        np.testing.assert_allclose(v[k], want, atol=1e-9)
