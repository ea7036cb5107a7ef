"""Velocity-chosen attributes for heads without an attribute branch, and their effect on mAAE / NDS."""
import numpy as np
import pytest

from dgbev_warp.eval.attributes import MOVING_SPEED, vehicle_attributes
from dgbev_warp.eval.metrics import EvalConfig, evaluate_detections


def test_speed_threshold_and_datasets():
    v = np.array([[0.0, 0.0], [MOVING_SPEED * 0.9, 0.0], [0.0, -MOVING_SPEED * 1.1], [3.0, 4.0]])
    assert vehicle_attributes("nuscenes", v, 4) == ["vehicle.parked", "vehicle.parked", "vehicle.moving",
                                                    "vehicle.moving"]
    assert vehicle_attributes("lyft", v[:1], 1) == ["object_action_parked"]
    assert vehicle_attributes("nuscenes", None, 2) == ["vehicle.parked"] * 2  # no velocity head
    assert vehicle_attributes("nuscenes", np.zeros((0, 2)), 0) == []


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="dataset"):
        vehicle_attributes("waymo", None, 1)
    with pytest.raises(ValueError, match="velocities"):
        vehicle_attributes("nuscenes", np.zeros((3, 2)), 2)


def test_attribute_error_follows_the_velocity_rule():
    # two GT cars, one moving and one parked; predictions on top of them with velocities that pick the attributes
    gt = {"sample_token": "s", "centers": [[10.0, 0, 0], [20.0, 5, 0]], "sizes": [[4.5, 1.9, 1.7]] * 2,
          "yaws": [0.0, 0.0], "velocities": [[5.0, 0.0], [0.0, 0.0]], "labels": [0, 0],
          "attributes": ["vehicle.moving", "vehicle.parked"]}

    def report(pred_vel):
        pred = {**{k: gt[k] for k in ("sample_token", "centers", "sizes", "yaws", "labels")},
                "scores": [0.9, 0.8], "velocities": pred_vel,
                "attributes": vehicle_attributes("nuscenes", np.asarray(pred_vel), 2)}
        return evaluate_detections([pred], [gt], ["vehicle"], EvalConfig(with_velocity=True, with_attributes=True))

    right, wrong = report([[5.0, 0.0], [0.0, 0.0]]), report([[0.0, 0.0], [5.0, 0.0]])
    assert right["mAAE"] == pytest.approx(0.0) and wrong["mAAE"] == pytest.approx(1.0)
    assert right["NDS"] > wrong["NDS"]
    assert right["NDS_star"] == pytest.approx(wrong["NDS_star"])  # NDS* ignores velocity and attributes
