"""Object and street-furniture mesh templates built with trimesh.

Convention:
    A template lives in its object frame: x along the heading (front = +x), y left, z up. Object templates are
    normalised so their axis-aligned bounds are exactly ``[-0.5, 0.5]^3``; multiplying the vertices by the box size
    ``(l, w, h)`` gives a mesh whose tight bounds are the annotated box (centred on the box's geometric centre).
    Every face carries a *part* index (see ``PART_*``) that a per-object palette turns into a colour and material.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import trimesh

# parts: the palette slot a face takes its colour/material from
PART_BODY, PART_GLASS, PART_TYRE, PART_HEADLIGHT, PART_TAILLIGHT, PART_DARK, PART_SKIN, PART_TOP, PART_BOTTOM, PART_ORANGE, PART_WHITE, PART_METAL = range(12)
N_PARTS = 12

# materials: shading / LiDAR reflectivity class of a face (kernels/raycast.py reads them); MAT_LAMP faces are lit
# (head and tail lights on, as daytime running lights are): their colour shows whatever the sun does
MAT_DEFAULT, MAT_ASPHALT, MAT_MARKING, MAT_SIDEWALK, MAT_GRASS, MAT_FOLIAGE, MAT_GLASS, MAT_PAINT, MAT_BUILDING, MAT_RETRO, MAT_LAMP = range(11)
N_MATERIALS = 11
# LiDAR reflectivity per material (fraction of 255 at normal incidence)
MATERIAL_REFLECTIVITY = np.array([0.25, 0.08, 0.55, 0.2, 0.15, 0.12, 0.05, 0.35, 0.18, 0.9, 0.9], dtype=np.float32)

# the material of every part
PART_MATERIAL = np.array(
    [MAT_PAINT, MAT_GLASS, MAT_DEFAULT, MAT_LAMP, MAT_LAMP, MAT_DEFAULT, MAT_DEFAULT, MAT_DEFAULT, MAT_DEFAULT, MAT_RETRO, MAT_RETRO, MAT_PAINT],
    dtype=np.int32,
)


@dataclass(frozen=True)
class Template:
    vertices: np.ndarray  # [V, 3] float64
    faces: np.ndarray  # [F, 3] int64
    parts: np.ndarray  # [F] int32


def _box(extents, center, part, pitch: float = 0.0):
    m = trimesh.creation.box(extents=extents)
    T = np.eye(4)
    if pitch:
        T = trimesh.transformations.rotation_matrix(pitch, [0, 1, 0]) @ T
    T[:3, 3] = center
    m.apply_transform(T)
    return m, part


def _wheel(radius, width, center, part=PART_TYRE, sections=10):
    m = trimesh.creation.cylinder(radius=radius, height=width, sections=sections)
    m.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [1, 0, 0]))  # axis along y
    m.apply_translation(center)
    return m, part


def _sphere(radius, center, part, subdivisions=1):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    m.apply_translation(center)
    return m, part


def _assemble(pieces, normalise: bool = True) -> Template:
    verts, faces, parts, off = [], [], [], 0
    for m, part in pieces:
        verts.append(np.asarray(m.vertices, dtype=np.float64))
        faces.append(np.asarray(m.faces, dtype=np.int64) + off)
        parts.append(np.full(len(m.faces), part, dtype=np.int32))
        off += len(m.vertices)
    v = np.concatenate(verts)
    if normalise:
        lo, hi = v.min(0), v.max(0)
        v = (v - (lo + hi) / 2) / (hi - lo)
    return Template(v, np.concatenate(faces), np.concatenate(parts))


def _prism(profile_xz, width, part, y_center=0.0):
    """A convex side-profile polygon ``[(x, z), ...]`` (object frame, metres) extruded across ``width`` in y."""
    pts = np.asarray(profile_xz, np.float64)
    v = np.concatenate([np.column_stack([pts[:, 0], np.full(len(pts), y_center + s * width / 2), pts[:, 1]])
                        for s in (-1.0, 1.0)])
    return trimesh.Trimesh(vertices=v).convex_hull, part


def _lamp_pair(x, half_gap, y_size, z, z_size, part, depth=0.06):
    """Two lamps (headlights / tail lights) mirrored about y = 0, their outer faces at ``x``."""
    cx = x - np.sign(x) * depth / 2
    return [_box((depth, y_size, z_size), (cx, s * half_gap, z), part) for s in (1, -1)]


def _wheels(xs, W, r, width):
    return [_wheel(r, width, (x, s * (W / 2 - width / 2), r)) for x in xs for s in (1, -1)]


def _car(L=4.6, W=1.9, H=1.5, body="sedan") -> Template:
    """Passenger cars whose side profile shows the heading: a hood lower than the roof, a raked windscreen, the cabin
    set back from the centre, and the rear a trunk (sedan), a near-vertical hatch (hatchback / SUV) or an open bed
    (pickup). Large white headlights and a dark grille at the front, wide red tail lights at the back."""
    x0, x1 = -L / 2, L / 2
    r = 0.33 if body in ("sedan", "hatchback") else 0.38
    clear = 0.22 if body in ("sedan", "hatchback") else 0.3
    hood = {"sedan": 0.80, "hatchback": 0.82, "suv": 0.98, "pickup": 0.92}[body] * H / 1.5
    belt = {"sedan": 0.98, "hatchback": 0.98, "suv": 1.12, "pickup": 1.12}[body] * H / 1.5
    shield = {"sedan": 0.17, "hatchback": 0.20, "suv": 0.25, "pickup": 0.25}[body] * L  # windscreen base
    p = []
    if body == "pickup":
        cab_rear = -0.12 * L
        p.append(_prism([(x1, clear), (x1, hood - 0.1), (x1 - 0.04 * L, hood), (shield, belt), (cab_rear, belt),
                         (cab_rear, clear)], W - 0.04, PART_BODY))
        p.append(_prism([(shield + 0.02 * L, belt - 0.02), (shield - 0.16 * L, H), (cab_rear + 0.02 * L, H),
                         (cab_rear + 0.02 * L, belt - 0.02)], W * 0.86, PART_GLASS))
        p.append(_box((0.2 * L, W * 0.88, 0.05), (cab_rear + 0.12 * L, 0, H - 0.025), PART_BODY))
        bed_top = belt - 0.05
        p.append(_box((cab_rear - x0, W - 0.04, bed_top - hood + 0.2), (0.5 * (x0 + cab_rear), 0,
                                                                        hood - 0.2 + 0.5 * (bed_top - hood + 0.2)), PART_DARK))
        p.append(_box((cab_rear - x0, W - 0.04, hood - 0.2 - clear), (0.5 * (x0 + cab_rear), 0,
                                                                      clear + 0.5 * (hood - 0.2 - clear)), PART_BODY))
        for s in (1, -1):  # bed walls and the tailgate
            p.append(_box((cab_rear - x0, 0.06, bed_top - hood + 0.2), (0.5 * (x0 + cab_rear), s * (W / 2 - 0.05),
                                                                         hood - 0.2 + 0.5 * (bed_top - hood + 0.2)), PART_BODY))
        p.append(_box((0.06, W - 0.04, bed_top - clear), (x0 + 0.03, 0, 0.5 * (bed_top + clear)), PART_BODY))
    else:
        rear_top = {"sedan": belt - 0.04, "hatchback": belt, "suv": belt}[body]
        p.append(_prism([(x1, clear), (x1, hood - 0.1), (x1 - 0.03 * L, hood), (shield, belt), (x0 + 0.02 * L, rear_top),
                         (x0, rear_top - 0.06), (x0, clear + 0.05)], W - 0.04, PART_BODY))
        roof_front = shield - (0.19 if body == "sedan" else 0.17) * L
        roof_rear = {"sedan": -0.25 * L, "hatchback": x0 + 0.1 * L, "suv": x0 + 0.06 * L}[body]
        glass_rear = {"sedan": -0.38 * L, "hatchback": x0 + 0.03 * L, "suv": x0 + 0.02 * L}[body]
        p.append(_prism([(shield + 0.02 * L, belt - 0.03), (roof_front, H - 0.05), (roof_rear, H - 0.05),
                         (glass_rear, belt - 0.03)], W * 0.86, PART_GLASS))
        p.append(_box((roof_front - roof_rear, W * 0.88, 0.05), (0.5 * (roof_front + roof_rear), 0, H - 0.025),
                      PART_BODY))
    # front: headlights at the corners, a dark grille between them; back: wide red tail lights
    p += _lamp_pair(x1 + 0.01, W / 2 - 0.25, 0.42, hood - 0.16, 0.16, PART_HEADLIGHT)
    p.append(_box((0.05, W * 0.4, 0.2), (x1 - 0.015, 0, hood - 0.25), PART_DARK))
    tz = (belt if body == "pickup" else rear_top) - 0.2
    p += _lamp_pair(x0 - 0.01, W / 2 - 0.2, 0.38, tz, 0.16, PART_TAILLIGHT)
    p += _wheels((0.33 * L, -0.29 * L), W, r, 0.22)
    return _assemble(p)


def _truck(L=6.9, W=2.5, H=2.8, body="box") -> Template:
    """Rigid trucks with the cab at the front: a box truck (cargo box taller than the cab, behind it) or a flatbed /
    tipper (a low load bed behind a cab that is the tallest part). Windscreen, headlights and a dark bumper at the
    front; red lights at the rear."""
    x0, x1 = -L / 2, L / 2
    r, cab = 0.48, 2.1
    cab_h = H * (0.82 if body == "box" else 1.0)
    p = [
        _prism([(x1, 0.45), (x1, cab_h * 0.55), (x1 - 0.25, cab_h), (x1 - cab, cab_h), (x1 - cab, 0.45)], W, PART_BODY),
        _prism([(x1 + 0.01, cab_h * 0.58), (x1 - 0.23, cab_h - 0.08), (x1 - 0.6, cab_h - 0.08), (x1 - 0.6, cab_h * 0.58)],
               W * 0.9, PART_GLASS),
        _box((0.08, W * 0.96, 0.3), (x1 - 0.03, 0, 0.6), PART_DARK),  # bumper
        _box((L - cab, W * 0.7, 0.3), (x0 + (L - cab) / 2, 0, 0.75), PART_DARK),  # chassis
    ]
    if body == "box":
        p.append(_box((L - cab - 0.15, W, H - 1.0), (x0 + (L - cab - 0.15) / 2, 0, 1.0 + (H - 1.0) / 2), PART_METAL))
    else:
        p.append(_box((L - cab - 0.15, W, 0.25), (x0 + (L - cab - 0.15) / 2, 0, 1.15), PART_BODY))  # bed floor
        for s in (1, -1):
            p.append(_box((L - cab - 0.15, 0.08, 0.6), (x0 + (L - cab - 0.15) / 2, s * (W / 2 - 0.04), 1.55), PART_BODY))
        p.append(_box((0.08, W, 0.6), (x0 + 0.04, 0, 1.55), PART_BODY))
    p += _lamp_pair(x1 + 0.01, W / 2 - 0.3, 0.35, 0.95, 0.2, PART_HEADLIGHT)
    p += _lamp_pair(x0 - 0.01, W / 2 - 0.25, 0.3, 0.9, 0.2, PART_TAILLIGHT)
    p += _wheels((x1 - 1.2, -0.2 * L, -0.36 * L), W, r, 0.3)
    return _assemble(p)


def _bus(L=11.0, W=2.9, H=3.5, raked=False) -> Template:
    """Buses: a tall windscreen over the whole front with a destination sign above it, the passenger door on the
    right (kerb) side near the front, side windows that stop before the engine bay at the back, a small rear window
    and red lights. ``raked``: a coach front that leans back."""
    x0, x1 = -L / 2, L / 2
    r = 0.5
    lean = 0.5 if raked else 0.08
    p = [
        _prism([(x1, 0.35), (x1, 0.95), (x1 - lean, H), (x0, H), (x0, 0.35)], W - 0.06, PART_BODY),
        _prism([(x1 + 0.02, 1.0), (x1 - lean + 0.02, H - 0.45), (x1 - lean - 0.2, H - 0.45), (x1 - 0.2, 1.0)], W * 0.94,
               PART_GLASS),  # windscreen
        _prism([(x1 - lean * (H - 0.4 - 0.95) / (H - 0.95) + 0.02, H - 0.42), (x1 - lean + 0.02, H - 0.08),
                (x1 - lean - 0.3, H - 0.08), (x1 - 0.3, H - 0.42)], W * 0.7, PART_ORANGE),  # destination sign
        _box((L - 2.2 - lean, W, 1.1), (x0 + 1.6 + (L - 2.2 - lean) / 2 - 0.4, 0, H - 1.2), PART_GLASS),  # side windows
        _box((1.1, 0.06, H - 0.9), (x1 - lean - 1.0, -W / 2, 0.35 + (H - 0.9) / 2), PART_GLASS),  # door, right side
        _box((0.06, W * 0.6, 0.7), (x0 - 0.01, 0, H - 0.9), PART_GLASS),  # rear window
        _box((0.06, W * 0.8, 0.5), (x0 - 0.01, 0, 1.2), PART_DARK),  # engine grille
    ]
    p += _lamp_pair(x1 + 0.02, W / 2 - 0.35, 0.4, 0.7, 0.2, PART_HEADLIGHT)
    p += _lamp_pair(x0 - 0.02, W / 2 - 0.2, 0.25, 0.8, 0.45, PART_TAILLIGHT)
    p += _wheels((x1 - 2.6, x0 + 3.0), W, r, 0.3)
    return _assemble(p)


def _trailer(L=12.0, W=2.9, H=3.9, body="box") -> Template:
    """Semi-trailers: a drawbar / kingpin and landing legs at the front, the axles at the rear, red lights on the rear
    face; a closed box with a chamfered top front edge, or a flatbed carrying a container set back on it."""
    x0, x1 = -L / 2, L / 2
    r = 0.5
    deck = 1.2
    p = [
        _box((L - 1.5, W * 0.6, 0.2), (-0.5, 0, deck - 0.1), PART_DARK),  # chassis rails
        _box((0.9, 0.2, 0.2), (x1 - 0.45, 0, deck - 0.1), PART_DARK),  # drawbar at the front
        _box((0.15, W * 0.7, 0.15), (x1 - 2.5, 0, 0.35), PART_DARK),  # landing-leg foot bar
    ]
    for s in (1, -1):
        p.append(_box((0.12, 0.12, deck - 0.3), (x1 - 2.5, s * W * 0.33, 0.3 + (deck - 0.3) / 2), PART_METAL))
    if body == "box":
        p.append(_prism([(x1 - 0.9, deck), (x1 - 0.9, H - 0.5), (x1 - 1.4, H), (x0, H), (x0, deck)], W, PART_BODY))
    else:
        p.append(_box((L - 0.9, W, 0.25), (x0 + (L - 0.9) / 2, 0, deck + 0.125), PART_METAL))
        p.append(_box((L * 0.55, W * 0.98, H - deck - 0.4), (x0 + L * 0.55 / 2 + 0.1, 0, deck + 0.25 + (H - deck - 0.4) / 2),
                      PART_BODY))
    p += _lamp_pair(x0 - 0.01, W / 2 - 0.2, 0.3, deck + 0.05, 0.25, PART_TAILLIGHT)
    p += _wheels((-0.26 * L, -0.36 * L), W, r, 0.3)
    return _assemble(p)


def _construction(L=6.4, W=2.8, H=3.2) -> Template:
    r = 0.7
    p = [
        _box((L * 0.55, W * 0.9, 1.2), (-0.15 * L, 0, 0.5 + 0.6), PART_ORANGE),
        _box((1.4, 1.3, H - 1.7), (-0.15 * L, 0.2, 1.7 + (H - 1.7) / 2), PART_GLASS),
        _box((1.5, 1.4, 0.08), (-0.15 * L, 0.2, H - 0.04), PART_ORANGE),
        _box((L * 0.42, 0.35, 0.35), (0.22 * L, 0, 1.6), PART_ORANGE, pitch=0.35),
        _box((0.6, W * 0.95, 0.7), (L / 2 - 0.3, 0, 0.6), PART_DARK),  # bucket
    ]
    for x in (0.05 * L, -0.33 * L):
        for s in (1, -1):
            p.append(_wheel(r, 0.45, (x, s * (W / 2 - 0.23), r)))
    return _assemble(p)


def _pedestrian(L=0.7, W=0.7, H=1.8) -> Template:
    # mid-stride: legs and arms swing along x, so the natural bounds are close to the class-mean box
    p = [
        _box((0.18, 0.16, 0.84), (0.13, 0.11, 0.42), PART_BOTTOM, pitch=-0.38),
        _box((0.18, 0.16, 0.84), (-0.13, -0.11, 0.42), PART_BOTTOM, pitch=0.38),
        _box((0.3, 0.46, 0.66), (0.0, 0.0, 0.8 + 0.33), PART_TOP),
        _box((0.12, 0.1, 0.62), (-0.12, 0.29, 1.12), PART_TOP, pitch=0.45),
        _box((0.12, 0.1, 0.62), (0.12, -0.29, 1.12), PART_TOP, pitch=-0.45),
        _sphere(0.13, (0.0, 0.0, 1.67), PART_SKIN),
    ]
    return _assemble(p)


def _bicycle(L=1.7, W=0.6, H=1.3) -> Template:
    r = 0.34
    p = [
        _wheel(r, 0.05, (0.52, 0, r), sections=12),
        _wheel(r, 0.05, (-0.52, 0, r), sections=12),
        _box((1.0, 0.06, 0.06), (0, 0, 0.62), PART_BODY),
        _box((0.06, 0.06, 0.55), (-0.22, 0, 0.62), PART_BODY, pitch=-0.3),
        _box((0.06, 0.06, 0.6), (0.42, 0, 0.75), PART_BODY, pitch=0.3),
        _box((0.25, 0.12, 0.06), (-0.28, 0, 0.92), PART_DARK),  # saddle
        _box((0.06, W, 0.05), (0.5, 0, H - 0.03), PART_METAL),  # handlebar sets the width
        _box((0.06, 0.06, H - 0.75), (0.5, 0, 0.75 + (H - 0.75) / 2), PART_METAL),
    ]
    return _assemble(p)


def _motorcycle(L=2.1, W=0.8, H=1.5) -> Template:
    r = 0.32
    p = [
        _wheel(r, 0.14, (0.7, 0, r), sections=12),
        _wheel(r, 0.16, (-0.7, 0, r), sections=12),
        _box((1.3, 0.36, 0.42), (0.0, 0, 0.62), PART_BODY),
        _box((0.5, 0.3, 0.12), (-0.35, 0, 0.88), PART_DARK),
        _box((0.06, W, 0.05), (0.55, 0, 1.05), PART_METAL),
        # rider
        _box((0.32, 0.4, 0.55), (-0.2, 0, 1.1), PART_TOP),
        _sphere(0.14, (-0.12, 0, H - 0.14), PART_DARK),
    ]
    return _assemble(p)


def _barrier(L=0.5, W=2.5, H=1.0) -> Template:
    p = [
        _box((0.12, W, 0.45), (0, 0, H - 0.25), PART_WHITE),
        _box((0.13, W * 0.96, 0.12), (0, 0, H - 0.25), PART_ORANGE),
        _box((L, 0.1, 0.1), (0, W / 2 - 0.2, 0.05), PART_DARK),
        _box((L, 0.1, 0.1), (0, -W / 2 + 0.2, 0.05), PART_DARK),
        _box((0.08, 0.08, H - 0.5), (0, W / 2 - 0.2, (H - 0.5) / 2), PART_METAL),
        _box((0.08, 0.08, H - 0.5), (0, -W / 2 + 0.2, (H - 0.5) / 2), PART_METAL),
    ]
    return _assemble(p)


def _cone(L=0.4, W=0.4, H=1.1) -> Template:
    body = trimesh.creation.cone(radius=0.16, height=H - 0.04, sections=12)
    body.apply_translation((0, 0, 0.04))
    stripe = trimesh.creation.cylinder(radius=0.105, height=0.1, sections=12)
    stripe.apply_translation((0, 0, H * 0.55))
    p = [(body, PART_ORANGE), (stripe, PART_WHITE), _box((L, W, 0.04), (0, 0, 0.02), PART_DARK)]
    return _assemble(p)


# nuScenes category -> template builders (variants drawn uniformly)
_TEMPLATES = {
    "vehicle.car": tuple(functools.partial(_car, body=b) for b in ("sedan", "hatchback", "suv", "pickup")),
    "vehicle.truck": (functools.partial(_truck, body="box"), functools.partial(_truck, body="flatbed")),
    "vehicle.bus.rigid": (functools.partial(_bus, raked=False), functools.partial(_bus, raked=True)),
    "vehicle.trailer": (functools.partial(_trailer, body="box"), functools.partial(_trailer, body="flatbed")),
    "vehicle.construction": (_construction,),
    "human.pedestrian.adult": (_pedestrian,),
    "vehicle.bicycle": (_bicycle,),
    "vehicle.motorcycle": (_motorcycle,),
    "movable_object.barrier": (_barrier,),
    "movable_object.trafficcone": (_cone,),
}
CATEGORIES: tuple[str, ...] = tuple(_TEMPLATES)

# class means (l, w, h) in metres, around the nuScenes training-set means
CLASS_MEAN_SIZE: dict[str, tuple[float, float, float]] = {
    "vehicle.car": (4.6, 1.9, 1.7),
    "vehicle.truck": (6.9, 2.5, 2.8),
    "vehicle.bus.rigid": (11.0, 2.9, 3.5),
    "vehicle.trailer": (12.0, 2.9, 3.9),
    "vehicle.construction": (6.4, 2.8, 3.2),
    "human.pedestrian.adult": (0.7, 0.7, 1.8),
    "vehicle.bicycle": (1.7, 0.6, 1.3),
    "vehicle.motorcycle": (2.1, 0.8, 1.5),
    "movable_object.barrier": (0.5, 2.5, 1.0),
    "movable_object.trafficcone": (0.4, 0.4, 1.1),
}


@functools.lru_cache(maxsize=None)
def templates(category: str) -> tuple[Template, ...]:
    """The unit-box templates of a nuScenes category (raises ``ValueError`` for unknown categories)."""
    if category not in _TEMPLATES:
        raise ValueError(f"unknown object category {category!r}; known: {', '.join(CATEGORIES)}")
    return tuple(build() for build in _TEMPLATES[category])


@functools.lru_cache(maxsize=None)
def unit_box() -> Template:
    """Unit cube ``[-0.5, 0.5]^3`` (trimesh box) for buildings, sidewalks and markings."""
    m = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return Template(np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64), np.zeros(len(m.faces), np.int32))


@functools.lru_cache(maxsize=None)
def tree() -> Template:
    """Tree in metres (not normalised): trunk cylinder (part 0) and crown sphere (part 1), base at the origin, 1 m tall
    trunk-to-crown unit proportions scaled by the caller."""
    trunk = trimesh.creation.cylinder(radius=0.15, height=3.0, sections=8)
    trunk.apply_translation((0, 0, 1.5))
    crown = trimesh.creation.icosphere(subdivisions=1, radius=1.8)
    crown.apply_scale((1.0, 1.0, 1.2))
    crown.apply_translation((0, 0, 4.2))
    return _assemble([(trunk, 0), (crown, 1)], normalise=False)


@functools.lru_cache(maxsize=None)
def street_light() -> Template:
    """Street light in metres: 7 m pole (part 0) with an arm and lamp head (part 1) pointing along +x."""
    pole = trimesh.creation.cylinder(radius=0.09, height=7.0, sections=8)
    pole.apply_translation((0, 0, 3.5))
    arm, _ = _box((1.6, 0.1, 0.1), (0.8, 0, 6.9), 0)
    head, _ = _box((0.5, 0.25, 0.12), (1.5, 0, 6.85), 1)
    return _assemble([(pole, 0), (arm, 0), (head, 1)], normalise=False)
