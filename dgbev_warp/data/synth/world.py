"""Procedural driving scenes: road patch (straight road or intersection), street furniture, buildings, annotated
objects with constant-velocity trajectories, an ego car driving along a lane, and the scene's appearance.

Convention:
    * global frame: the scene's world frame, z up, ground at z = 0. Each scene is laid out in a *local* frame (main
      road along local +x, right-hand traffic: +x traffic on lanes with y < 0) and placed in the global frame by
      ``Scene.local2global`` (random yaw and offset), so ego poses are not trivially axis-aligned.
    * object boxes: geometric centre, size ``(l, w, h)``, yaw about +z from global +x; velocities are global m/s.
    * mesh vertices are global-frame metres; object meshes are stored in their object frame (x = heading) and posed
      by :meth:`Scene.object_poses`.
    * ego frame (per :mod:`dgbev_warp.data.sample`): x forward, y left, z up, origin on the ground under the rear axle.

Determinism: everything is drawn from ``numpy.random.SeedSequence([seed, index, stream])`` streams, so a scene
depends only on ``(seed, index)`` — never on the camera rig or on how many samples are rendered.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np

from . import meshes as M

# The version of what a scene (seed, index) renders to: object templates, palettes, layout rules. It names rendered
# sets (with the rig digest), so a set rendered from another world is never reused.
WORLD_VERSION = 2
SCENE_DURATION_S = 20.0  # nuScenes-like 20 s scenes: 40 keyframes at 2 Hz
SAMPLE_PERIOD_US = 500_000
ROAD_X = (-150.0, 450.0)  # local extent of the main road (and the wrap-around range of its traffic)
CROSS_Y = (-220.0, 220.0)
ANNOTATED_CATEGORIES = M.CATEGORIES


@dataclass
class Scene:
    seed: int
    index: int
    name: str
    local2global: np.ndarray  # [4, 4]
    layout: dict  # local-frame road description (lane width, lanes, road rectangles, intersection)
    # annotated objects
    categories: list[str]
    sizes: np.ndarray  # [M, 3] (l, w, h)
    yaws: np.ndarray  # [M] global yaw
    centers0: np.ndarray  # [M, 3] global centre at t = 0
    velocities: np.ndarray  # [M, 3] global m/s (constant)
    kinds: list[str]  # "lane" | "parked" | "cross" | "sidewalk" | "furniture" | "zone"
    instance_tokens: list[str]
    wrap: np.ndarray  # [M, 2] local-x wrap range (lo, hi) of movers on the main road / sidewalks, NaN = no wrap
    centers0_local: np.ndarray  # [M, 3]
    velocities_local: np.ndarray  # [M, 3]
    # static mesh (global)
    s_vertices: np.ndarray  # [Vs, 3] float64
    s_faces: np.ndarray  # [Fs, 3] int32
    s_colors: np.ndarray  # [Fs, 3] float32 linear RGB
    s_materials: np.ndarray  # [Fs] int32
    # dynamic mesh (object frames)
    d_vertices: np.ndarray  # [Vd, 3] float64, object frame, already scaled to the box size
    d_vertex_object: np.ndarray  # [Vd] int32
    d_faces: np.ndarray  # [Fd, 3] int32
    d_colors: np.ndarray  # [Fd, 3] float32
    d_materials: np.ndarray  # [Fd] int32
    d_face_object: np.ndarray  # [Fd] int32
    # ego
    ego_start: np.ndarray  # [3] global rear-axle position at t = 0
    ego_velocity: np.ndarray  # [3] global m/s
    ego_yaw: float  # global
    # appearance
    sun_dir: np.ndarray  # [3] unit vector towards the sun
    sun_color: np.ndarray  # [3]
    sky_zenith: np.ndarray  # [3]
    sky_horizon: np.ndarray  # [3]
    ambient: float
    start_timestamp: int  # µs

    @property
    def num_objects(self) -> int:
        return len(self.categories)

    def timestamp(self, k: int) -> int:
        return self.start_timestamp + k * SAMPLE_PERIOD_US

    def object_poses(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Global box centres ``[M, 3]`` and yaws ``[M]`` at time ``t`` seconds after the scene start."""
        p = self.centers0_local + self.velocities_local * t
        lo, hi = self.wrap[:, 0], self.wrap[:, 1]
        w = ~np.isnan(lo)
        p[w, 0] = lo[w] + np.mod(p[w, 0] - lo[w], hi[w] - lo[w])
        c = p @ self.local2global[:3, :3].T + self.local2global[:3, 3]
        return c, self.yaws.copy()

    def ego2global(self, t: float) -> np.ndarray:
        T = np.eye(4)
        c, s = math.cos(self.ego_yaw), math.sin(self.ego_yaw)
        T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
        T[:3, 3] = self.ego_start + self.ego_velocity * t
        return T

    def dynamic_vertices(self, t: float) -> np.ndarray:
        """Posed object-mesh vertices ``[Vd, 3]`` (global) at time ``t`` (NumPy reference of the Warp pose kernel)."""
        c, yaw = self.object_poses(t)
        o = self.d_vertex_object
        cy, sy = np.cos(yaw[o]), np.sin(yaw[o])
        v = self.d_vertices
        return np.stack([cy * v[:, 0] - sy * v[:, 1], sy * v[:, 0] + cy * v[:, 1], v[:, 2]], 1) + c[o]

    def to_trimesh(self, t: float):
        """The whole scene at time ``t`` as one trimesh (static faces first, then object faces)."""
        import trimesh

        v = np.concatenate([self.s_vertices, self.dynamic_vertices(t)])
        f = np.concatenate([self.s_faces, self.d_faces + len(self.s_vertices)])
        return trimesh.Trimesh(v, f, process=False)


# ---------------------------------------------------------------------------------------------------------------
class _MeshBuilder:
    def __init__(self):
        self.v, self.f, self.c, self.m, self.n = [], [], [], [], 0

    def add(self, verts, faces, colors, mats):
        self.v.append(np.asarray(verts, np.float64))
        self.f.append(np.asarray(faces, np.int64) + self.n)
        self.c.append(np.asarray(colors, np.float32).reshape(-1, 3))
        self.m.append(np.asarray(mats, np.int32).reshape(-1))
        self.n += len(verts)

    def boxes(self, centers, sizes, yaws, colors, mat):
        """Axis boxes (local frame) given as centres [K,3], sizes [K,3], yaws [K], colours [K,3]."""
        centers, sizes = np.atleast_2d(centers), np.atleast_2d(sizes)
        K = len(centers)
        if K == 0:
            return
        ub = M.unit_box()
        yaws = np.broadcast_to(np.asarray(yaws, np.float64), (K,))
        v = ub.vertices[None] * sizes[:, None]  # [K, 8, 3]
        c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
        v = np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1], v[..., 2]], -1) + centers[:, None]
        f = ub.faces[None] + 8 * np.arange(K)[:, None, None]
        nf = len(ub.faces)
        col = np.repeat(np.broadcast_to(np.asarray(colors, np.float32), (K, 3)), nf, 0)
        mats = np.repeat(np.broadcast_to(np.asarray(mat, np.int32), (K,)), nf)
        self.add(v.reshape(-1, 3), f.reshape(-1, 3), col, mats)

    def template(self, tpl, scale, yaw, pos, part_colors, part_mats):
        v = tpl.vertices * scale
        c, s = math.cos(yaw), math.sin(yaw)
        v = np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1], v[:, 2]], 1) + pos
        self.add(v, tpl.faces, np.asarray(part_colors, np.float32)[tpl.parts], np.asarray(part_mats, np.int32)[tpl.parts])

    def build(self):
        if not self.v:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32), np.zeros((0,), np.int32)
        return np.concatenate(self.v), np.concatenate(self.f).astype(np.int32), np.concatenate(self.c), np.concatenate(self.m)


def _rng(seed: int, index: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), int(stream)]))


def _token(*parts) -> str:
    return hashlib.sha1("/".join(str(p) for p in parts).encode()).hexdigest()[:32]


def _intervals_overlap(a0, a1, intervals) -> bool:
    return any(a0 < b1 and b0 < a1 for b0, b1 in intervals)


def _sample_size(rng, cat) -> np.ndarray:
    mean = np.array(M.CLASS_MEAN_SIZE[cat])
    return mean * np.clip(1.0 + 0.07 * rng.standard_normal(3), 0.82, 1.18)


_CAR_COLORS = np.array([[0.8, 0.8, 0.8], [0.02, 0.02, 0.02], [0.25, 0.25, 0.27], [0.5, 0.5, 0.52], [0.45, 0.03, 0.02], [0.03, 0.08, 0.3], [0.6, 0.55, 0.4], [0.1, 0.2, 0.08]])


def _palette(rng, cat) -> np.ndarray:
    p = np.zeros((M.N_PARTS, 3), np.float32)
    if cat in ("vehicle.car", "vehicle.trailer", "vehicle.truck", "vehicle.motorcycle"):
        body = _CAR_COLORS[rng.integers(len(_CAR_COLORS))] * rng.uniform(0.85, 1.15)
    elif cat == "vehicle.bus.rigid":
        body = rng.uniform(0.1, 0.8, 3)
    else:
        body = rng.uniform(0.05, 0.7, 3)
    p[M.PART_BODY] = np.clip(body, 0, 1)
    p[M.PART_GLASS] = (0.04, 0.05, 0.07)
    p[M.PART_TYRE] = (0.02, 0.02, 0.02)
    p[M.PART_HEADLIGHT] = (0.9, 0.9, 0.8)
    p[M.PART_TAILLIGHT] = (0.6, 0.02, 0.02)
    p[M.PART_DARK] = (0.05, 0.05, 0.05)
    p[M.PART_SKIN] = np.array([0.6, 0.4, 0.3]) * rng.uniform(0.3, 1.2)
    p[M.PART_TOP] = rng.uniform(0.02, 0.7, 3)
    p[M.PART_BOTTOM] = rng.uniform(0.02, 0.35, 3)
    p[M.PART_ORANGE] = (0.85, 0.3, 0.02)
    p[M.PART_WHITE] = (0.85, 0.85, 0.85)
    p[M.PART_METAL] = np.clip(rng.uniform(0.35, 0.7) * np.ones(3), 0, 1)
    return np.clip(p, 0.0, 1.0)


def _choose(rng, weights: dict) -> str:
    cats = list(weights)
    p = np.array([weights[c] for c in cats], np.float64)
    return cats[rng.choice(len(cats), p=p / p.sum())]


# ---------------------------------------------------------------------------------------------------------------
def build_scene(seed: int = 0, index: int = 0) -> Scene:
    """Build scene ``index`` of the world with ``seed`` (deterministic; independent of any camera rig)."""
    for name, v in (("seed", seed), ("index", index)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 0:
            raise ValueError(f"build_scene: {name} must be a non-negative int, got {v!r}")
    rl = _rng(seed, index, 0)  # layout
    ro = _rng(seed, index, 1)  # objects
    ra = _rng(seed, index, 2)  # appearance / colours
    rs = _rng(seed, index, 3)  # static furniture

    X0, X1 = ROAD_X
    lw = rl.uniform(3.2, 3.7)
    n_r, n_l = int(rl.integers(1, 3)), int(rl.integers(1, 3))
    park_r = 2.8 if rl.random() < 0.8 else 0.0
    park_l = 2.8 if rl.random() < 0.6 else 0.0
    # construction zone on a (widened, 4 m) parking strip: barriers along the lane edge, a construction vehicle
    # flush with the kerb, cones tapering in ahead of it
    zone = None
    sides_with_parking = [s_ for s_, p_ in ((-1, park_r), (1, park_l)) if p_ > 0]
    if sides_with_parking and rl.random() < 0.5:
        zs = sides_with_parking[int(rl.integers(len(sides_with_parking)))]
        zone = (zs, float(rl.uniform(15.0, 200.0)), 0.0)
        zone = (zs, zone[1], zone[1] + float(rl.uniform(15.0, 35.0)))
        if zs < 0:
            park_r = 4.0
        else:
            park_l = 4.0
    half_r, half_l = n_r * lw + park_r, n_l * lw + park_l
    sw_r, sw_l = rl.uniform(3.0, 5.0), rl.uniform(3.0, 5.0)
    kerb_h = 0.15
    inter = rl.random() < 0.5
    xc = float(rl.uniform(40.0, 200.0)) if inter else None
    lwc = rl.uniform(3.2, 3.6)
    hc = lwc  # cross road: one lane per direction
    cross_span = [(xc - hc - 1.0, xc + hc + 1.0)] if inter else []
    cross_block = [(xc - hc - max(sw_r, sw_l) - 2.0, xc + hc + max(sw_r, sw_l) + 2.0)] if inter else []
    density = rl.uniform(0.5, 1.0)
    if zone and _intervals_overlap(zone[1], zone[2], cross_block):
        zone = (zone[0], cross_block[0][1] + 5.0, cross_block[0][1] + 5.0 + (zone[2] - zone[1]))

    road_rects = [(X0, X1, -half_r, half_l)]
    if inter:
        road_rects.append((xc - hc, xc + hc, CROSS_Y[0], CROSS_Y[1]))

    # ---- appearance
    overcast = ra.random() < 0.25
    sun_el = math.radians(ra.uniform(12.0, 70.0))
    sun_az = ra.uniform(-math.pi, math.pi)
    sun_dir_local = np.array([math.cos(sun_el) * math.cos(sun_az), math.cos(sun_el) * math.sin(sun_az), math.sin(sun_el)])
    warm = 1.0 - sun_el / math.radians(90)
    sun_color = np.array([1.0, 0.95 - 0.2 * warm, 0.88 - 0.35 * warm]) * (ra.uniform(0.9, 1.3) if not overcast else ra.uniform(0.25, 0.45))
    if overcast:
        g = ra.uniform(0.45, 0.7)
        sky_zenith = np.array([g, g, g * 1.05])
        sky_horizon = np.array([g, g, g]) * 1.15
        ambient = ra.uniform(0.6, 0.8)
    else:
        sky_zenith = np.array([0.08, 0.2, 0.6]) * ra.uniform(0.7, 1.3, 3)
        sky_horizon = np.array([0.6, 0.7, 0.85]) * ra.uniform(0.85, 1.1, 3)
        ambient = ra.uniform(0.3, 0.45)

    # ---- static geometry (local frame)
    sb = _MeshBuilder()
    ground_col = np.array([0.1, 0.14, 0.05]) * ra.uniform(0.7, 1.3, 3)
    sb.boxes([(150.0, 0.0, -0.07)], [(1800.0, 1800.0, 0.1)], 0.0, ground_col, M.MAT_GRASS)
    asphalt = np.full(3, ra.uniform(0.07, 0.13)) * ra.uniform(0.95, 1.05, 3)
    sb.boxes([((X0 + X1) / 2, (half_l - half_r) / 2, -0.05)], [(X1 - X0, half_r + half_l, 0.1)], 0.0, asphalt, M.MAT_ASPHALT)
    if inter:
        sb.boxes([(xc, 0.0, -0.05)], [(2 * hc, CROSS_Y[1] - CROSS_Y[0], 0.1)], 0.0, asphalt, M.MAT_ASPHALT)
    walk_col = np.full(3, ra.uniform(0.28, 0.45))

    def x_segments(a0, a1, holes):
        segs, cur = [], a0
        for h0, h1 in sorted(holes):
            if h0 > cur:
                segs.append((cur, min(h0, a1)))
            cur = max(cur, h1)
        if cur < a1:
            segs.append((cur, a1))
        return segs

    walk_holes = [(xc - hc, xc + hc)] if inter else []
    for (a, b) in x_segments(X0, X1, walk_holes):
        for y0, y1 in ((-half_r - sw_r, -half_r), (half_l, half_l + sw_l)):
            sb.boxes([((a + b) / 2, (y0 + y1) / 2, (kerb_h - 0.05) / 2)], [(b - a, y1 - y0, kerb_h + 0.05)], 0.0, walk_col, M.MAT_SIDEWALK)
    if inter:
        sw = max(sw_r, sw_l)
        for x0_, x1_ in ((xc - hc - sw, xc - hc), (xc + hc, xc + hc + sw)):
            for y0, y1 in ((CROSS_Y[0], -half_r), (half_l, CROSS_Y[1])):
                sb.boxes([((x0_ + x1_) / 2, (y0 + y1) / 2, (kerb_h - 0.05) / 2)], [(x1_ - x0_, y1 - y0, kerb_h + 0.05)], 0.0, walk_col, M.MAT_SIDEWALK)

    # markings (thin boxes 1 cm above the asphalt)
    white, yellow = np.array([0.75, 0.75, 0.72]), np.array([0.75, 0.55, 0.05])
    mark_holes = [(xc - hc - 0.5, xc + hc + 0.5)] if inter else []

    def line(y, width, color, dashed):
        for a, b in x_segments(X0, X1, mark_holes):
            if dashed:
                starts = np.arange(a, b - 3.0, 9.0)
                if len(starts) == 0:
                    continue
                cx = starts + 1.5
                sb.boxes(np.stack([cx, np.full_like(cx, y), np.full_like(cx, 0.005)], 1), np.tile([3.0, width, 0.01], (len(cx), 1)), 0.0, color, M.MAT_MARKING)
            else:
                sb.boxes([((a + b) / 2, y, 0.005)], [(b - a, width, 0.01)], 0.0, color, M.MAT_MARKING)

    line(0.12, 0.1, yellow, False)
    line(-0.12, 0.1, yellow, False)
    for k in range(1, n_r):
        line(-k * lw, 0.12, white, True)
    for k in range(1, n_l):
        line(k * lw, 0.12, white, True)
    line(-n_r * lw, 0.12, white, False)
    line(n_l * lw, 0.12, white, False)
    if inter:
        sb.boxes([(xc - hc - 2.0, -n_r * lw / 2, 0.005), (xc + hc + 2.0, n_l * lw / 2, 0.005)], [(0.4, n_r * lw, 0.01), (0.4, n_l * lw, 0.01)], 0.0, white, M.MAT_MARKING)
        for y0, y1 in ((CROSS_Y[0], -half_r - 1.0), (half_l + 1.0, CROSS_Y[1])):
            sb.boxes([(xc, (y0 + y1) / 2, 0.005)], [(0.12, y1 - y0, 0.01)], 0.0, yellow, M.MAT_MARKING)

    # buildings along the main road
    def building_row(y_start, side):
        x = X0 + rs.uniform(0, 10)
        while x < X1:
            L = rs.uniform(8, 28)
            if not _intervals_overlap(x, x + L, cross_block):
                D, H = rs.uniform(8, 20), rs.uniform(4, 28)
                setback = rs.uniform(0.3, 4.0)
                yc = y_start + side * (setback + D / 2)
                col = rs.uniform(0.15, 0.6, 3) * np.array([1.0, 0.95, 0.85])
                sb.boxes([(x + L / 2, yc, H / 2)], [(L, D, H)], 0.0, col, M.MAT_BUILDING)
            x += L + rs.uniform(0.0, 8.0)

    building_row(-half_r - sw_r, -1)
    building_row(half_l + sw_l, +1)
    if inter:  # buildings along the cross street
        for sx in (-1, 1):
            y = half_l + sw_l + 22.0
            while y < 150:
                L, D, H = rs.uniform(8, 25), rs.uniform(8, 18), rs.uniform(4, 25)
                col = rs.uniform(0.15, 0.6, 3)
                for sy in (-1, 1):
                    sb.boxes([(xc + sx * (hc + max(sw_r, sw_l) + 1.0 + D / 2), sy * (y + L / 2), H / 2)], [(D, L, H)], 0.0, col, M.MAT_BUILDING)
                y += L + rs.uniform(1.0, 8.0)

    # ---- annotated objects (local frame)
    cats, sizes, yaws, cen, vel, kinds, wraps = [], [], [], [], [], [], []

    def add_obj(cat, size, yaw, x, y, z_surf, v=(0.0, 0.0), kind="lane", wrap=(np.nan, np.nan)):
        cats.append(cat)
        sizes.append(size)
        yaws.append(yaw)
        cen.append((x, y, z_surf + size[2] / 2))
        vel.append((v[0], v[1], 0.0))
        kinds.append(kind)
        wraps.append(wrap)

    def pack(a0, a1, gap_mean, gap_min, weights, keep_clear=(), along_idx=0, rng=ro):
        """1D packing along a lane: yields (centre, category, size)."""
        out = []
        x = a0 + rng.exponential(gap_mean)
        while True:
            cat = _choose(rng, weights)
            size = _sample_size(rng, cat)
            L = size[along_idx]
            if x + L > a1:
                break
            if not _intervals_overlap(x, x + L, keep_clear):
                out.append((x + L / 2, cat, size))
            x += L + gap_min + rng.exponential(gap_mean)
        return out

    lane_weights = {"vehicle.car": 0.72, "vehicle.truck": 0.09, "vehicle.bus.rigid": 0.06, "vehicle.motorcycle": 0.06, "vehicle.construction": 0.02, "vehicle.trailer": 0.03}
    ego_lane = int(ro.integers(0, n_r))
    ego_speed = float(ro.uniform(3.0, 11.0)) if ro.random() < 0.9 else 0.0
    lanes = []
    for side, n in ((-1, n_r), (+1, n_l)):
        for k in range(n):
            y = side * (k + 0.5) * lw
            direction = -side  # right side (y < 0) drives +x
            is_ego = side == -1 and k == ego_lane
            speed = ego_speed if is_ego else (float(ro.uniform(2.0, 13.0)) if ro.random() < 0.85 else 0.0)
            lanes.append(dict(y=y, dir=direction, speed=speed))
            keep = [(-7.0, 12.0)] if is_ego else []
            if speed == 0.0:
                keep = keep + cross_span
            wrap = (X0, X1) if speed > 0 else (np.nan, np.nan)
            for xm, cat, size in pack(X0, X1 - 3.0, 24.0 / density, 3.0 if speed == 0 else 5.0, lane_weights, keep):
                add_obj(cat, size, 0.0 if direction > 0 else math.pi, xm, y + ro.uniform(-0.2, 0.2), 0.0, (direction * speed, 0.0), "lane", wrap)

    park_weights = {"vehicle.car": 0.82, "vehicle.truck": 0.07, "vehicle.trailer": 0.04, "vehicle.construction": 0.02, "vehicle.bus.rigid": 0.01}
    for side, n, p in ((-1, n_r, park_r), (1, n_l, park_l)):
        if p == 0:
            continue
        y = side * (n * lw + p / 2)
        holes = cross_block + ([(zone[1] - 2, zone[2] + 2)] if zone and zone[0] == side else [])
        for xm, cat, size in pack(X0, X1, 16.0 / density, 1.0, park_weights, holes):
            kerb = side * (n * lw + p)  # parked flush with the kerb (wide vehicles stick out into the lane)
            add_obj(cat, size, (0.0 if side < 0 else math.pi) + ro.uniform(-0.04, 0.04), xm, kerb - side * (size[1] / 2 + ro.uniform(0.1, 0.3)), 0.0, kind="parked")
    if zone:
        zs, za, zb = zone
        y_edge = zs * ((n_r if zs < 0 else n_l) * lw)  # lane edge line
        for xb in np.arange(za, zb - 2.7, 2.7):
            size = _sample_size(ro, "movable_object.barrier")
            add_obj("movable_object.barrier", size, math.pi / 2, xb + 1.35, y_edge + zs * 0.35, 0.0, kind="zone")
        for j, xcn in enumerate(np.arange(za - 9.0, za - 0.5, 3.0)):
            size = _sample_size(ro, "movable_object.trafficcone")
            add_obj("movable_object.trafficcone", size, ro.uniform(-math.pi, math.pi), xcn, y_edge + zs * (1.6 - 0.45 * j), 0.0, kind="zone")
        size = _sample_size(ro, "vehicle.construction")
        kerb = zs * (half_r if zs < 0 else half_l)
        add_obj("vehicle.construction", size, 0.0 if zs < 0 else math.pi, (za + zb) / 2, kerb - zs * (size[1] / 2 + 0.05), 0.0, kind="zone")

    # cross street: queue waiting at the red light on the approach lanes, a few leaving
    if inter:
        for sy in (-1, 1):
            edge = half_r if sy < 0 else half_l
            a0 = edge + 3.0
            heading = math.pi / 2 if sy < 0 else -math.pi / 2  # approaching the main road
            xlane = xc + (lwc / 2 if sy < 0 else -lwc / 2)
            for ym, cat, size in pack(a0, 120.0, 9.0 / density, 1.5, {"vehicle.car": 0.85, "vehicle.truck": 0.08, "vehicle.bus.rigid": 0.04, "vehicle.motorcycle": 0.03}):
                add_obj(cat, size, heading + ro.uniform(-0.03, 0.03), xlane + ro.uniform(-0.15, 0.15), sy * ym, 0.0, kind="cross")
            xlane2 = xc - (lwc / 2 if sy < 0 else -lwc / 2)
            v = float(ro.uniform(4.0, 9.0))
            for ym, cat, size in pack(a0 + 5.0, 120.0, 30.0 / density, 8.0, {"vehicle.car": 0.9, "vehicle.truck": 0.1}):
                add_obj(cat, size, heading + math.pi, xlane2, sy * ym, 0.0, (0.0, sy * v), "cross")

    # sidewalks: walking pedestrians in two opposite streams, standing people near the facades, furniture strip
    s_tree, s_light = [], []
    for side, half, sw in ((-1, half_r, sw_r), (1, half_l, sw_l)):
        kerb_y = side * half
        for frac, d in ((0.45, +1), (0.75, -1)):
            v = float(ro.uniform(0.8, 1.6)) * d
            for xm, cat, size in pack(X0, X1, 32.0 / density, 1.0, {"human.pedestrian.adult": 1.0}):
                add_obj(cat, size, 0.0 if d > 0 else math.pi, xm, kerb_y + side * (sw * frac + ro.uniform(-0.25, 0.25)), kerb_h, (v, 0.0), "sidewalk", (X0, X1))
        for xm, cat, size in pack(X0, X1, 70.0 / density, 1.0, {"human.pedestrian.adult": 1.0}, cross_span):
            add_obj(cat, size, ro.uniform(-math.pi, math.pi), xm, kerb_y + side * (sw - 0.6), kerb_h, kind="sidewalk")
        # furniture strip 0.8 m from the kerb: trees, street lights (static) and parked bicycles (annotated)
        x = X0 + rs.uniform(0, 5)
        while x < X1:
            r = rs.random()
            if not _intervals_overlap(x - 2.5, x + 2.5, cross_block):
                if r < 0.45:
                    s_tree.append((x, kerb_y + side * 0.9, rs.uniform(0.7, 1.4)))
                elif r < 0.6:
                    s_light.append((x, kerb_y + side * 0.5, -side * math.pi / 2))
                elif r < 0.68:
                    for j in range(int(rs.integers(1, 4))):
                        size = _sample_size(ro, "vehicle.bicycle")
                        add_obj("vehicle.bicycle", size, side * math.pi / 2 + rs.uniform(-0.1, 0.1), x + 0.8 * j, kerb_y + side * 1.0, kerb_h, kind="furniture")
            x += rs.uniform(6.0, 14.0)

    trunk_col = np.array([0.1, 0.06, 0.03])
    for x, y, s in s_tree:
        leaf = np.array([0.05, 0.16, 0.04]) * ra.uniform(0.6, 1.5, 3)
        sb.template(M.tree(), s, rs.uniform(0, 6.28), (x, y, kerb_h), [trunk_col, leaf], [M.MAT_DEFAULT, M.MAT_FOLIAGE])
    for x, y, yaw in s_light:
        sb.template(M.street_light(), 1.0, yaw, (x, y, kerb_h), [(0.25, 0.25, 0.27), (0.85, 0.85, 0.8)], [M.MAT_PAINT, M.MAT_PAINT])

    # ---- to the global frame
    theta = float(rl.uniform(-math.pi, math.pi))
    offset = np.array([rl.uniform(-300, 300), rl.uniform(-300, 300), 0.0])
    Rg = np.array([[math.cos(theta), -math.sin(theta), 0.0], [math.sin(theta), math.cos(theta), 0.0], [0.0, 0.0, 1.0]])
    l2g = np.eye(4)
    l2g[:3, :3], l2g[:3, 3] = Rg, offset

    sv, sf, sc, sm = sb.build()
    sv = sv @ Rg.T + offset

    Mn = len(cats)
    sizes_a = np.array(sizes, np.float64).reshape(Mn, 3)
    yaws_l = np.array(yaws, np.float64).reshape(Mn)
    cen_l = np.array(cen, np.float64).reshape(Mn, 3)
    vel_l = np.array(vel, np.float64).reshape(Mn, 3)

    db = _MeshBuilder()
    vobj = []
    for i, cat in enumerate(cats):
        tpls = M.templates(cat)
        tpl = tpls[int(ra.integers(len(tpls)))]
        pal = _palette(ra, cat)
        n0 = db.n
        db.add(tpl.vertices * sizes_a[i], tpl.faces, pal[tpl.parts], M.PART_MATERIAL[tpl.parts])
        vobj.append(np.full(db.n - n0, i, np.int32))
    if Mn:
        dv, df, dc, dm = db.build()
        dvo = np.concatenate(vobj)
        dfo = dvo[df[:, 0]]
    else:
        dv, df, dc, dm = np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32), np.zeros(0, np.int32)
        dvo, dfo = np.zeros(0, np.int32), np.zeros(0, np.int32)

    ego_start = Rg @ np.array([0.0, -(ego_lane + 0.5) * lw, 0.0]) + offset
    ego_vel = Rg @ np.array([ego_speed, 0.0, 0.0])

    layout = dict(lane_width=lw, lanes_right=n_r, lanes_left=n_l, park_right=park_r, park_left=park_l, half_right=half_r, half_left=half_l,
                  sidewalk_right=sw_r, sidewalk_left=sw_l, kerb_height=kerb_h, intersection_x=xc, cross_half_width=hc if inter else None,
                  road_rects=road_rects, lanes=lanes, ego_lane=ego_lane, zone=zone, density=density)

    return Scene(
        seed=int(seed), index=int(index), name=f"synth-{int(seed)}-{int(index):05d}", local2global=l2g, layout=layout,
        categories=cats, sizes=sizes_a, yaws=np.mod(yaws_l + theta + math.pi, 2 * math.pi) - math.pi,
        centers0=cen_l @ Rg.T + offset, velocities=vel_l @ Rg.T, kinds=kinds,
        instance_tokens=[_token("instance", seed, index, i) for i in range(Mn)],
        wrap=np.array(wraps, np.float64).reshape(Mn, 2), centers0_local=cen_l, velocities_local=vel_l,
        s_vertices=sv, s_faces=sf, s_colors=sc, s_materials=sm,
        d_vertices=dv, d_vertex_object=dvo.astype(np.int32), d_faces=df, d_colors=dc, d_materials=dm, d_face_object=dfo.astype(np.int32),
        ego_start=ego_start, ego_velocity=ego_vel, ego_yaw=theta,
        sun_dir=Rg @ sun_dir_local, sun_color=sun_color, sky_zenith=sky_zenith, sky_horizon=sky_horizon, ambient=float(ambient),
        start_timestamp=1_600_000_000_000_000 + (int(seed) % 1000) * 10**12 + int(index) * 60_000_000,
    )
