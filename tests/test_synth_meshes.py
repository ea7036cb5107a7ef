"""Object templates show their heading: lamps at the ends, a side profile that is not its own mirror image, and
front and rear views that differ in a render at the CPU Table 1 input size."""
import math

import cv2
import numpy as np
import pytest

from dgbev_warp.data.synth import meshes as M
from dgbev_warp.data.synth.showroom import render_showroom

FRONT_LIT = ("vehicle.car", "vehicle.truck", "vehicle.bus.rigid")  # headlights at the front
TAIL_LIT = FRONT_LIT + ("vehicle.trailer",)  # red lights at the back


def _face_x(t: M.Template, part: int) -> np.ndarray:
    return t.vertices[t.faces[t.parts == part]].mean(1)[:, 0]  # face centroids' x, unit box


def _side_silhouette(t: M.Template, n: int = 128) -> np.ndarray:
    """The template seen from its side (projected onto x-z), rasterised: ``[n, n]`` bool, columns along +x."""
    img = np.zeros((n, n), np.uint8)
    for tri in np.round((t.vertices[t.faces][:, :, [0, 2]] + 0.5) * (n - 1) * 16).astype(np.int32):
        cv2.fillConvexPoly(img, tri, 1, shift=4)
    return img[::-1].astype(bool)  # row 0 = top


@pytest.mark.parametrize("cat", TAIL_LIT)
def test_lamps_sit_at_their_ends(cat):
    for i, t in enumerate(M.templates(cat)):
        tail = _face_x(t, M.PART_TAILLIGHT)
        assert tail.size and (tail < -0.45).all(), (cat, i, "tail lights must be on the rear face")
        if cat in FRONT_LIT:
            head = _face_x(t, M.PART_HEADLIGHT)
            assert head.size and (head > 0.45).all(), (cat, i, "headlights must be on the front face")


@pytest.mark.parametrize("cat", ("vehicle.car", "vehicle.truck", "vehicle.trailer"))
def test_side_profile_is_not_its_mirror_image(cat):
    for i, t in enumerate(M.templates(cat)):
        s = _side_silhouette(t)
        m = s[:, ::-1]
        iou = (s & m).sum() / (s | m).sum()
        assert iou < 0.9, (cat, i, iou)


def test_cars_have_a_hood_lower_than_the_back():
    """A car's silhouette top a tenth of its length behind the front face is lower than at the same distance from the
    rear face (hood against trunk, hatch or bed walls), by at least 5 % of its height."""
    for i, t in enumerate(M.templates("vehicle.car")):
        s = _side_silhouette(t)
        top = lambda col: s.shape[0] - np.argmax(s[:, col])  # noqa: E731  height of the highest filled row
        n = s.shape[1]
        front, rear = top(int(0.9 * n)), top(int(0.1 * n))
        assert front < rear - 0.05 * n, (i, front, rear)


@pytest.mark.parametrize("cat", TAIL_LIT)
def test_front_and_rear_views_differ_at_30_m(cat):
    """Rendered at 30 m at the CPU Table 1 input width (352 px, nuScenes front focal length), with a grey body:
    the rear view shows red tail-light pixels on the object, the front view none."""
    palette = np.full((M.N_PARTS, 3), 0.45, np.float32)
    palette[M.PART_GLASS], palette[M.PART_TYRE], palette[M.PART_DARK] = 0.05, 0.02, 0.05
    palette[M.PART_HEADLIGHT], palette[M.PART_TAILLIGHT] = (0.9, 0.9, 0.8), (0.6, 0.02, 0.02)
    for variant in range(len(M.templates(cat))):
        reds = {}
        for name, yaw in (("rear", 0.0), ("front", math.pi)):
            rgb, inst = render_showroom([(cat, variant, 30.0, 0.0, yaw)], palette=palette)
            px = rgb[inst == 0].astype(np.int64)
            assert len(px) > 50, (cat, variant, name, "object not in view")
            reds[name] = int(((px[:, 0] > 60) & (px[:, 0] > 2 * px[:, 1]) & (px[:, 0] > 2 * px[:, 2])).sum())
        assert reds["rear"] >= 2 and reds["front"] == 0, (cat, variant, reds)


def test_each_template_is_modelled_at_its_nominal_size(monkeypatch):
    """A template's parts are built in metres at the builder's nominal length, width and height, then normalised to
    the unit box (the annotation box). The parts must span that nominal box (93–106 % of it on each axis: a walking
    pedestrian's stride reaches 6 % past its length) and stand on the ground, or normalising would squash the
    object: a part sticking out would shrink everything else."""
    import inspect

    spans = []
    assemble = M._assemble

    def capture(pieces, normalise=True):
        v = np.concatenate([np.asarray(m.vertices, np.float64) for m, _ in pieces])
        spans.append((v.min(0), v.max(0)))
        return assemble(pieces, normalise)

    monkeypatch.setattr(M, "_assemble", capture)
    for cat, builders in M._TEMPLATES.items():
        for build in builders:
            spans.clear()
            build()
            (lo, hi), = spans
            f = getattr(build, "func", build)
            nominal = np.array([inspect.signature(f).parameters[k].default for k in ("L", "W", "H")], np.float64)
            ratio = (hi - lo) / nominal
            assert np.all((ratio >= 0.93) & (ratio <= 1.06)), (cat, getattr(build, "keywords", {}), ratio)
            assert -0.01 <= lo[2] <= 0.04, (cat, "stands on the ground", lo[2])
            np.testing.assert_allclose((lo[:2] + hi[:2]) / 2, 0.0, atol=0.2 * nominal[:2].max(), err_msg=cat)
