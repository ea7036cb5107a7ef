"""A showroom: annotated-object templates on an empty ground plane, for looking at what the renderer draws.

``python -m dgbev_warp.data.synth.showroom [--distance 30] [--width 352] [--out showroom.png]`` renders every
variant of the vehicle categories at ``distance`` metres from a front camera, at yaws 0° (seen from behind), 90°
(front to the left), 180° (seen from the front), 270° and 45°, at the given input width (352 = the CPU Table 1
input of a nuScenes camera), one strip per (category, yaw), scaled up 3× with nearest-neighbour sampling.

Convention:
    global frame = the camera car's ego frame: x forward, y left, z up, ground at z = 0. The camera sits at
    (0, 0, 1.6) looking along +x with nuScenes CAM_FRONT's focal length (1266 px at 1600 px wide) scaled to the
    image width; object yaw is about +z from +x, so yaw 0 shows an object's back.
"""
from __future__ import annotations

import argparse
import math

import numpy as np

from . import meshes as M
from .world import Scene, _MeshBuilder, _palette

VEHICLES = ("vehicle.car", "vehicle.truck", "vehicle.bus.rigid", "vehicle.trailer")


def showroom_scene(objects, seed: int = 0, palette=None) -> Scene:
    """A :class:`Scene` of ``objects`` = ``[(category, variant, x, y, yaw), ...]`` (class-mean sizes, centres on the
    ground) on a grey ground plane under a fixed sun. ``palette``: one ``[N_PARTS, 3]`` palette for every object
    (default: drawn per object as the world draws it)."""
    rng = np.random.default_rng(seed)
    sb = _MeshBuilder()
    sb.boxes([[0.0, 0.0, -0.05]], [[400.0, 400.0, 0.1]], [0.0], [0.18, 0.18, 0.19], M.MAT_ASPHALT)
    sv, sf, sc, sm = sb.build()
    db, vobj, cats, sizes, yaws, cens = _MeshBuilder(), [], [], [], [], []
    for i, (cat, variant, x, y, yaw) in enumerate(objects):
        tpl = M.templates(cat)[variant]
        size = np.array(M.CLASS_MEAN_SIZE[cat], np.float64)
        pal = _palette(rng, cat) if palette is None else np.asarray(palette, np.float32)
        n0 = db.n
        db.add(tpl.vertices * size, tpl.faces, pal[tpl.parts], M.PART_MATERIAL[tpl.parts])
        vobj.append(np.full(db.n - n0, i, np.int32))
        cats.append(cat), sizes.append(size), yaws.append(float(yaw)), cens.append([x, y, size[2] / 2])
    dv, df, dc, dm = db.build()
    dvo = np.concatenate(vobj) if vobj else np.zeros(0, np.int32)
    n = len(objects)
    cens = np.array(cens, np.float64).reshape(n, 3)
    sun = np.array([0.4, 0.3, 0.8])
    return Scene(seed=seed, index=0, name="showroom", local2global=np.eye(4), layout={}, categories=cats,
                 sizes=np.array(sizes).reshape(n, 3), yaws=np.array(yaws), centers0=cens, velocities=np.zeros((n, 3)),
                 kinds=["lane"] * n, instance_tokens=[f"showroom-{i}" for i in range(n)], wrap=np.full((n, 2), np.nan),
                 centers0_local=cens.copy(), velocities_local=np.zeros((n, 3)), s_vertices=sv, s_faces=sf,
                 s_colors=sc, s_materials=sm, d_vertices=dv, d_vertex_object=dvo.astype(np.int32), d_faces=df,
                 d_colors=dc, d_materials=dm, d_face_object=dvo[df[:, 0]].astype(np.int32) if n else dvo,
                 ego_start=np.zeros(3), ego_velocity=np.zeros(3), ego_yaw=0.0, sun_dir=sun / np.linalg.norm(sun),
                 sun_color=np.array([1.0, 0.95, 0.9]), sky_zenith=np.array([0.3, 0.45, 0.8]),
                 sky_horizon=np.array([0.7, 0.75, 0.85]), ambient=0.3, start_timestamp=0)


def front_camera(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """``(K [3, 3], cam2world [4, 4])`` of the showroom camera (see the module's Convention)."""
    f = 1266.0 * width / 1600.0
    K = np.array([[f, 0.0, width / 2.0], [0.0, f, height * 0.55], [0.0, 0.0, 1.0]])
    c2w = np.eye(4)
    c2w[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # OpenCV camera axes in the frame
    c2w[:3, 3] = (0.0, 0.0, 1.6)
    return K, c2w


def render_showroom(objects, width: int = 352, height: int = 128, palette=None, supersample: int = 2):
    """``(rgb [H, W, 3] uint8, instance [H, W] int32)`` of :func:`showroom_scene` from :func:`front_camera`."""
    from .camera_render import render_camera

    K, c2w = front_camera(width, height)
    return render_camera(showroom_scene(objects, palette=palette), K, c2w, width, height, instance_ids=True,
                         supersample=supersample)


def main(argv=None) -> None:
    import cv2

    ap = argparse.ArgumentParser(prog="python -m dgbev_warp.data.synth.showroom", description=__doc__.split("\n")[0])
    ap.add_argument("--distance", type=float, default=30.0, help="metres from the camera (default 30)")
    ap.add_argument("--width", type=int, default=352, help="image width in pixels (default 352)")
    ap.add_argument("--out", default="showroom.png")
    a = ap.parse_args(argv)
    if not (math.isfinite(a.distance) and 5.0 <= a.distance <= 200.0):
        ap.error(f"--distance must be in [5, 200] metres, got {a.distance}")
    if not 64 <= a.width <= 4096:
        ap.error(f"--width must be in [64, 4096], got {a.width}")
    h = max(32, int(round(a.width * 128 / 352)))
    strips = []
    for cat in VEHICLES:
        n = len(M.templates(cat))
        spacing = 2.5 * M.CLASS_MEAN_SIZE[cat][0] if cat != "vehicle.car" else 6.0
        for yaw in (0, 90, 180, 270, 45):
            objs = [(cat, v, a.distance, (v - (n - 1) / 2) * spacing, math.radians(yaw)) for v in range(n)]
            strips.append(render_showroom(objs, a.width, h)[0])
    img = np.concatenate(strips, 0).repeat(3, 0).repeat(3, 1)
    cv2.imwrite(a.out, img[..., ::-1])
    print(f"wrote {a.out}: {len(VEHICLES)} categories x 5 yaws at {a.distance:g} m, {a.width} px wide (shown 3x)")


if __name__ == "__main__":
    main()
