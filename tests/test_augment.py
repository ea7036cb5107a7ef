import math

import numpy as np
import pytest

from dgbev_warp.pipeline.augment import BEVAugParams, ImageAugParams, resize_matrix, sample_image_aug


def test_resize_about_pixel_centres_maps_image_extent_to_image_extent():
    # A 100-px-wide image resized by 0.5 becomes 50 px wide: its left edge (-0.5) maps to -0.5, right edge to 49.5.
    a = resize_matrix(0.5)
    left = a @ np.array([-0.5, -0.5, 1.0])
    right = a @ np.array([99.5, 99.5, 1.0])
    assert left[:2] == pytest.approx([-0.5, -0.5]) and right[:2] == pytest.approx([49.5, 49.5])


def test_test_time_aug_keeps_bottom_and_centre():
    p = sample_image_aug(None, (900, 1600), (256, 704), (0.9, 1.4), 5.4, True)
    a = p.matrix((256, 704))
    bottom_centre = a @ np.array([799.5, 899.5, 1.0])
    assert bottom_centre[0] == pytest.approx(351.5) and bottom_centre[1] == pytest.approx(255.5)
    assert not p.flip and p.rotate_deg == 0.0


def test_random_aug_stays_in_range_and_is_seeded():
    rng = np.random.default_rng(3)
    ps = [sample_image_aug(rng, (900, 1600), (256, 704), (0.9, 1.4), 5.4, True) for _ in range(200)]
    base = 704 / 1600
    assert all(base * 0.9 <= p.resize <= base * 1.4 for p in ps)
    assert min(p.resize for p in ps) < base * 0.95 and max(p.resize for p in ps) > base * 1.35
    assert all(abs(p.rotate_deg) <= 5.4 for p in ps)
    assert 40 < sum(p.flip for p in ps) < 160
    again = sample_image_aug(np.random.default_rng(3), (900, 1600), (256, 704), (0.9, 1.4), 5.4, True)
    assert again == ps[0]


def test_flip_is_an_involution_on_the_input_image():
    p = ImageAugParams(1.0, (0.0, 0.0), True, 0.0)
    a = p.matrix((10, 20))
    assert (a @ a) == pytest.approx(np.eye(3))
    assert (a @ np.array([0.0, 3.0, 1.0]))[:2] == pytest.approx([19.0, 3.0])


@pytest.mark.parametrize("params", [BEVAugParams(30.0, 1.05, False, False), BEVAugParams(-12.0, 0.95, True, False),
                                    BEVAugParams(5.0, 1.0, False, True), BEVAugParams(170.0, 1.02, True, True)])
def test_bev_aug_boxes_agree_with_the_matrix(params):
    rng = np.random.default_rng(0)
    centers = rng.uniform(-30, 30, (5, 3))
    sizes = rng.uniform(1, 5, (5, 3))
    yaws = rng.uniform(-math.pi, math.pi, 5)
    vel = rng.uniform(-5, 5, (5, 2))
    c2, s2, y2, v2 = params.apply_to_boxes(centers, sizes, yaws, vel)
    m = params.matrix()
    # the point one half-length ahead of each box along its heading must map to the same point of the new box
    tips = centers + np.stack([np.cos(yaws), np.sin(yaws), np.zeros(5)], 1) * sizes[:, :1] / 2
    tips2 = c2 + np.stack([np.cos(y2), np.sin(y2), np.zeros(5)], 1) * s2[:, :1] / 2
    assert tips @ m[:3, :3].T == pytest.approx(tips2, abs=1e-9)
    assert c2 == pytest.approx(centers @ m[:3, :3].T)
    assert v2 == pytest.approx(vel @ m[:2, :2].T)
    assert np.all(np.abs(y2) <= math.pi + 1e-12)
