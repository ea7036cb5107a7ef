"""The regressed heading angle (model/center_targets.py, docs/method.md): in the "ray" frame it is what the images
show, so it must not change when the whole scene turns or mirrors about the ego (the BEV augmentation, and the
symmetry between a car ahead seen from behind and a car behind seen from behind); the decode inverts it exactly; a
stored config from before the field existed keeps the frame it was trained with."""
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dgbev_warp.config import from_dict, get_preset, to_dict
from dgbev_warp.grid import BEVGrid
from dgbev_warp.model.center_targets import assign_targets, heading_code_angle, heading_from_code
from dgbev_warp.model.detector import DetectorConfig
from dgbev_warp.training.table1 import normalised_config

GRID = BEVGrid((-51.2, 51.2, 0.8), (-51.2, 51.2, 0.8), (-5.0, 3.0, 8.0))


def _wrap(a):
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def _codes(centers, yaws, heading_frame):
    gt = {"centers": torch.tensor(centers, dtype=torch.float64).float(), "sizes": torch.full((len(yaws), 3), 2.0),
          "yaws": torch.tensor(yaws).float(), "velocities": torch.zeros(len(yaws), 2),
          "labels": torch.zeros(len(yaws), dtype=torch.int64)}
    t = assign_targets([gt], GRID, 1, torch.device("cpu"), heading_frame=heading_frame)
    assert len(t["boxes"]) == len(yaws)  # every box is inside the grid
    return t["boxes"][:, 6:8].double().numpy()  # [M, 2] (sin, cos)


def _scene(rng, m=12):
    r = rng.uniform(3.0, 30.0, m)
    az = rng.uniform(-math.pi, math.pi, m)
    c = np.stack([r * np.cos(az), r * np.sin(az), rng.uniform(-1, 1, m)], 1)
    return c, rng.uniform(-math.pi, math.pi, m)


@pytest.mark.parametrize("seed", range(4))
def test_ray_codes_do_not_change_when_the_scene_turns_about_the_ego(seed):
    rng = np.random.default_rng(seed)
    c, yaw = _scene(rng)
    psi = rng.uniform(-math.pi, math.pi)
    R = np.array([[math.cos(psi), -math.sin(psi), 0], [math.sin(psi), math.cos(psi), 0], [0, 0, 1]])
    c2, yaw2 = c @ R.T, _wrap(yaw + psi)
    np.testing.assert_allclose(_codes(c2, yaw2, "ray"), _codes(c, yaw, "ray"), atol=2e-5)
    # the ego-frame code turns with the scene: the property above is not trivially true of any encoding
    assert np.abs(_codes(c2, yaw2, "ego") - _codes(c, yaw, "ego")).max() > 0.1


@pytest.mark.parametrize("seed", range(4))
def test_ray_codes_mirror_with_the_scene(seed):
    """A mirror y → -y (the BEV flip) negates the angle: sin changes sign, cos stays."""
    rng = np.random.default_rng(100 + seed)
    c, yaw = _scene(rng)
    c2, yaw2 = c * np.array([1.0, -1.0, 1.0]), -yaw
    a, b = _codes(c, yaw, "ray"), _codes(c2, yaw2, "ray")
    np.testing.assert_allclose(b[:, 0], -a[:, 0], atol=2e-5)
    np.testing.assert_allclose(b[:, 1], a[:, 1], atol=2e-5)


@settings(max_examples=60, deadline=None)
@given(rot=st.floats(-45.0, 45.0), scale=st.floats(0.9, 1.1), flip_x=st.booleans(), flip_y=st.booleans(),
       seed=st.integers(0, 2**16))
def test_the_bev_augmentation_keeps_the_ray_code_or_negates_it_once_per_flip(rot, scale, flip_x, flip_y, seed):
    """The production BEV augmentation (training/augment.py) on the boxes: rotation and scale move a box and its
    label together, so the ray code is unchanged; each flip negates it, while the image the features come from is not
    mirrored. That sign ambiguity is what the flip check of docs/results.md measures (the BEV flip quadruples the
    Oracle's axis error)."""
    from dgbev_warp.pipeline.augment import BEVAugParams

    c, yaw = _scene(np.random.default_rng(seed))
    aug = BEVAugParams(rotate_deg=rot, scale=scale, flip_x=flip_x, flip_y=flip_y)
    c2, _, yaw2, _ = aug.apply_to_boxes(c, np.ones((len(yaw), 3)), yaw, np.zeros((len(yaw), 2)))
    a, b = _codes(c, yaw, "ray"), _codes(c2, yaw2, "ray")
    sign = -1.0 if flip_x != flip_y else 1.0  # two flips are a rotation by pi: the code is kept
    np.testing.assert_allclose(b[:, 0], sign * a[:, 0], atol=5e-5)
    np.testing.assert_allclose(b[:, 1], a[:, 1], atol=5e-5)


def test_a_car_seen_from_behind_has_one_code_ahead_and_behind():
    """Ahead at (20, 0) heading +x and behind at (-20, 0) heading -x: both show their back to the cameras."""
    ray = _codes([[20.0, 0.0, 0.0], [-20.0, 0.0, 0.0]], [0.0, math.pi], "ray")
    np.testing.assert_allclose(ray[0], ray[1], atol=1e-6)
    ego = _codes([[20.0, 0.0, 0.0], [-20.0, 0.0, 0.0]], [0.0, math.pi], "ego")
    assert np.abs(ego[0] - ego[1]).max() > 1.9  # (0, 1) against (0, -1)


@settings(max_examples=300, deadline=None)
@given(yaw=st.floats(-10.0, 10.0), x=st.floats(-60.0, 60.0), y=st.floats(-60.0, 60.0),
       frame=st.sampled_from(["ray", "ego"]))
def test_decode_inverts_the_code_for_every_yaw_and_position(yaw, x, y, frame):
    a = heading_code_angle(yaw, x, y, frame)
    back = heading_from_code(np.arctan2(np.sin(a), np.cos(a)), x, y, frame)  # what the head regresses: sin, cos
    assert abs(_wrap(back - yaw)) < 1e-9
    ta = torch.tensor(a, dtype=torch.float64)
    t = heading_from_code(torch.atan2(torch.sin(ta), torch.cos(ta)),
                          torch.tensor(x, dtype=torch.float64), torch.tensor(y, dtype=torch.float64), frame)
    assert abs(_wrap(float(t) - yaw)) < 1e-9
    if frame == "ray":
        assert -math.pi <= float(t) < math.pi


def test_unknown_heading_frame_is_refused_by_name():
    with pytest.raises(ValueError, match="heading_frame"):
        DetectorConfig(heading_frame="polar")
    with pytest.raises(ValueError, match="heading_frame"):
        heading_code_angle(0.0, 1.0, 1.0, "world")
    cfg = get_preset("lyft2nus")
    cfg.model.heading_frame = "yaw"
    with pytest.raises(ValueError, match="model.heading_frame"):
        cfg.validate()


def test_a_stored_config_without_the_key_keeps_the_ego_frame_it_was_trained_with():
    d = to_dict(get_preset("lyft2nus"))
    assert d["model"]["heading_frame"] == "ray"  # what a new run trains with
    del d["model"]["heading_frame"]
    assert from_dict(d, stored=True).model.heading_frame == "ego"
    assert from_dict(d).model.heading_frame == "ray"  # a user's config file takes today's default
    assert normalised_config(d)["model"]["heading_frame"] == "ego"  # Table 1 never mixes the two in one cell
    d["model"]["heading_frame"] = "ray"
    assert from_dict(d, stored=True).model.heading_frame == "ray"


def test_resuming_or_evaluating_an_ego_checkpoint_under_a_ray_config_is_refused(tmp_path):
    """A checkpoint whose config predates the key was trained in the ego frame: resuming or evaluating it with a
    config that regresses the ray frame would decode every yaw wrongly, so both checks name the key."""
    from dgbev_warp.training.trainer import check_eval, check_resume

    saved = to_dict(get_preset("lyft2nus"))
    del saved["model"]["heading_frame"]
    cfg = get_preset("lyft2nus")  # heading_frame = "ray"
    with pytest.raises(ValueError, match="model.heading_frame"):
        check_eval(saved, cfg, tmp_path / "old.pt")
    ck = {"config": saved, "global_batch": cfg.train.batch_size, "model": {}, "optimizer": {}, "scheduler": {},
          "step": 1, "rng": {}}
    with pytest.raises(ValueError, match="model.heading_frame"):
        check_resume(ck, cfg, 1, tmp_path / "old.pt", tmp_path)
    cfg.model.heading_frame = "ego"  # the frame it was trained in: accepted
    check_eval(saved, cfg, tmp_path / "old.pt")
    check_resume(ck, cfg, 1, tmp_path / "old.pt", tmp_path)
