"""Rig files: the built-in rigs as shipped files (same rigs as before), round trips, defaults, strict validation."""
import copy
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dgbev_warp.config import ExperimentConfig, apply_override
from dgbev_warp.data.synth.rig_file import load_rig_file, read_rig_document, rig_from_document, save_rig_file, \
    validate_rig_document
from dgbev_warp.data.synth.rig_settings import DEFAULT_F_REF, resolve_settings, RigSettings
from dgbev_warp.data.synth.rigs import EXAMPLES_DIR, RIGS, builtin_rig_file, get_rig, rig_digest

# rig_digest of the three rigs as rigs.py built them in code before they became rig files (commit bdccb99): the
# synthetic sets rendered then carry these digests in their folder names and manifests
DIGESTS_BEFORE_RIG_FILES = {"nuscenes": "8f1fc1d0e5b8", "lyft": "b6f1cce75878", "waymo": "f93cc657da2e"}
# the paper's per-dataset values (Implementation Details; supplement C and Table 6) that config.py held in tables
PAPER = {"nuscenes": ((256, 704), (-0.04, 0.18), 1600, (2.0, 90.0), (500.0, 550.0, 600.0, 650.0, 700.0, 750.0)),
         "lyft": ((384, 704), (-0.04, 0.18), 1224, (1.0, 90.0), (500.0, 550.0, 600.0, 650.0)),
         "waymo": ((320, 704), (-0.08, 0.08), 1920, (1.0, 60.0), (600.0, 650.0, 700.0, 750.0, 800.0, 850.0, 900.0))}


def _cam(name="CAM_FRONT", **kw):
    c = {"name": name, "width": 800, "height": 450, "intrinsics": {"fx": 600.0, "fy": 600.0, "cx": 399.5, "cy": 224.5},
         "translation": [1.5, 0.0, 1.4], "yaw_pitch_roll_deg": [0.0, 0.0, 0.0]}
    c.update(kw)
    return c


def _doc(**kw):
    d = {"name": "my_car", "cameras": [_cam(), _cam("CAM_LEFT", width=450, height=800,
                                                     intrinsics={"fx": 400.0, "fy": 400.0, "cx": 224.5, "cy": 399.5},
                                                     yaw_pitch_roll_deg=[90.0, 0.0, 0.0])]}
    d.update(kw)
    return d


@pytest.mark.parametrize("name", RIGS)
def test_builtin_rig_files_reproduce_the_rigs_and_the_papers_settings(name):
    rig = get_rig(name)
    assert rig_digest(name) == DIGESTS_BEFORE_RIG_FILES[name]
    assert rig.format == name and rig.name == name
    size, delta, native, bins, th = PAPER[name]
    s = rig.training
    assert (s.input_size, s.resize_delta, rig.native_width, s.idd_depth_range, s.difl_thresholds) == \
        (size, delta, native, bins, th)
    from dgbev_warp.dg.idd import DEFAULT_F_REF as IDD_F_REF

    assert DEFAULT_F_REF == IDD_F_REF == 400.0
    # the config's rig-keyed values come from the rig: the paper's multiplicative range at the native width
    lo, hi = delta
    assert rig.resize_range() == pytest.approx((1 + lo * native / 704, 1 + hi * native / 704), rel=1e-12)
    cfg = ExperimentConfig()
    assert cfg.input_size_for(name) == size


def test_sets_rendered_before_rig_files_are_reused(tmp_path):
    """A complete set whose manifest was written by the code that built rigs in Python is reused as it is."""
    from dgbev_warp.data.synth.cli import MANIFEST, ensure_synthetic_dataset
    from dgbev_warp.data.synth.world import WORLD_VERSION

    out = tmp_path / "set"
    out.mkdir()
    args = {"rig": "nuscenes", "format": "nuscenes", "scenes": 1, "val_scenes": 1, "samples_per_scene": 2,
            "scale": 0.05, "seed": 0, "rig_digest": DIGESTS_BEFORE_RIG_FILES["nuscenes"], "world": WORLD_VERSION}
    (out / MANIFEST).write_text(json.dumps({"args": args, "device": "cpu", "complete": True}))

    def generator(**kw):
        raise AssertionError("the set should have been reused, not rendered")

    assert ensure_synthetic_dataset("nuscenes", out, 1, 1, 2, 0.05, generator=generator) == out


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
@pytest.mark.parametrize("spec", list(RIGS) + ["example"])
def test_round_trip_is_exact(tmp_path, spec, suffix):
    path = builtin_rig_file(spec) if spec in RIGS else sorted(EXAMPLES_DIR.glob("*.yaml"))[0]
    doc = validate_rig_document(read_rig_document(path), path)
    out = save_rig_file(doc, tmp_path / f"copy{suffix}")
    again = validate_rig_document(read_rig_document(out), out)
    assert again == doc
    a, b = load_rig_file(path), load_rig_file(out)
    assert rig_digest(a) == rig_digest(b) and a.training == b.training and a.given_settings == b.given_settings


_finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)


@st.composite
def _docs(draw):
    n = draw(st.integers(1, 8))
    cams = []
    for i in range(n):
        # within the rig_settings bounds: aspect up to 5 (the derived input height), focal lengths of 60 to 1000
        # px at the 704-wide input (the derived IDD range and DIFL threshold count)
        w = draw(st.integers(16, 4000))
        h = draw(st.integers(max(16, w // 100), min(4000, 5 * w)))
        rot = draw(st.sampled_from(["yaw_pitch_roll_deg", "quaternion"]))
        cam = {"name": f"CAM_{i}", "width": w, "height": h,
               "intrinsics": {"fx": draw(st.floats(60.0, 1e3)) * w / 704, "fy": draw(st.floats(60.0, 1e3)) * w / 704,
                              "cx": draw(st.floats(-0.5, w - 0.5)), "cy": draw(st.floats(-0.5, h - 0.5))},
               "translation": [draw(_finite), draw(_finite), draw(st.floats(0.01, 5.0))]}
        if rot == "quaternion":
            q = np.array([draw(st.floats(-1, 1)) for _ in range(4)]) + np.array([1e-3, 0, 0, 0])
            cam[rot] = [float(v) for v in q / np.linalg.norm(q)]
        else:
            cam[rot] = [draw(st.floats(-180, 180)), draw(st.floats(-30, 30)), draw(st.floats(-10, 10))]
        cams.append(cam)
    return {"name": "random_rig", "cameras": cams}


@settings(max_examples=25, deadline=None)
@given(doc=_docs())
def test_round_trip_is_exact_for_any_valid_rig(tmp_path_factory, doc):
    doc = validate_rig_document(doc)
    for suffix in (".yaml", ".json"):
        p = save_rig_file(doc, tmp_path_factory.mktemp("rt") / f"r{suffix}")
        assert validate_rig_document(read_rig_document(p), p) == doc
        assert rig_digest(load_rig_file(p)) == rig_digest(rig_from_document(doc))


def test_defaults_derived_from_the_cameras_by_hand():
    # one 1600x900 camera, fx 1266: input 704 x 16·round(0.65·704·900/1600 / 16) = 704 x 256; resize offsets
    # (-0.04, 0.18) -> x[1 - 0.04·1600/704, 1 + 0.18·1600/704] = [0.90909, 1.40909]; f704 = 557.22 -> [506.6, 785.2]
    # -> thresholds 550..750; IDD: f_min = 557.22·0.90909 = 506.6 -> hi = max(60, 10·ceil(58·400/5066)) = 60
    doc = {"name": "one", "cameras": [_cam(width=1600, height=900, intrinsics={"fx": 1266.0, "fy": 1266.0,
                                                                               "cx": 800.0, "cy": 450.0})]}
    s = rig_from_document(doc).training
    assert s.input_size == (256, 704)
    assert s.resize_delta == (-0.04, 0.18)
    assert s.difl_thresholds == (550.0, 600.0, 650.0, 700.0, 750.0)
    assert s.idd_depth_range == (1.0, 60.0)
    # a wide camera (f704 = 200): bins must reach 58 m at f 200·0.909: hi = 10·ceil(58·400/(10·181.8)) = 130
    doc["cameras"][0]["intrinsics"].update(fx=200.0 * 1600 / 704)
    assert rig_from_document(doc).training.idd_depth_range == (1.0, 130.0)
    # portrait: 1080 wide, 1920 high -> 16·round(0.65·704·1920/1080 / 16) = 16·round(50.84) = 816
    port = {"name": "p", "cameras": [_cam(width=1080, height=1920, intrinsics={"fx": 900.0, "fy": 900.0,
                                                                              "cx": 539.5, "cy": 959.5})]}
    assert rig_from_document(port).training.input_size == (816, 704)
    # a given setting is kept, the others derived
    port["training"] = {"input_size": [512, 704]}
    r = rig_from_document(port)
    assert r.training.input_size == (512, 704) and r.given_settings == ("input_size",)
    assert r.training == resolve_settings(RigSettings(input_size=(512, 704)), r.cameras)


def _set(d, path, value):
    keys = path.split("/")
    for k in keys[:-1]:
        d = d[int(k)] if isinstance(d, list) else d[k]
    last = keys[-1]
    if value is _DELETE:
        del d[last]
    else:
        d[int(last) if isinstance(d, list) else last] = value


_DELETE = object()
BAD = [
    ("cameras/1/intrinsics/fx", float("nan"), "'CAM_LEFT', field intrinsics.fx: expected a finite number"),
    ("cameras/1/intrinsics/fy", float("inf"), "'CAM_LEFT', field intrinsics.fy: expected a finite number"),
    ("cameras/0/intrinsics/fx", 0.0, "'CAM_FRONT', field intrinsics.fx: a focal length must be positive"),
    ("cameras/1/intrinsics/fy", -400.0, "'CAM_LEFT', field intrinsics.fy: a focal length must be positive"),
    ("cameras/0/intrinsics/cx", 800.0, "'CAM_FRONT', field intrinsics.cx: principal point 800.0 is outside the image"),
    ("cameras/1/intrinsics/cy", -1.0, "'CAM_LEFT', field intrinsics.cy: principal point -1.0 is outside the image"),
    ("cameras/1/name", "CAM_FRONT", "'CAM_FRONT', field name: duplicate camera name"),
    ("cameras/0/translation", [1.5, 0.0, -0.2], "'CAM_FRONT', field translation[2]: the camera is below the ground"),
    ("cameras/1/translation", [1.0, 0.5, 0.0], "'CAM_LEFT', field translation[2]: the camera is below the ground"),
    ("cameras/0/yaw_pitch_roll_deg", _DELETE, "'CAM_FRONT', field rotation: give exactly one of"),
    ("cameras/0/rotation_matrix", [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "'CAM_FRONT', field rotation: give exactly one"),
    ("cameras/1/intrinsics/cx", "224.5", "'CAM_LEFT', field intrinsics.cx: expected a number"),
    ("cameras/1/width", 450.0, "'CAM_LEFT', field width: expected an integer"),
    ("cameras/0/focal", 600.0, "'CAM_FRONT', field focal: unknown key"),
    ("cameras/0/intrinsics/cy", _DELETE, "'CAM_FRONT', field intrinsics.cy: missing"),
    ("cameras/1/name", "CAM LEFT", "field name: expected a name of letters"),
    ("training", {"input_size": [250, 704]}, "field training.input_size[0]: must be a multiple of the network stride"),
    ("training", {"input_size": [1280, 704]}, "field training.input_size[0]: input height 1280 does not fit"),
    ("training", {"resize_delta": [-1.0, 0.1]}, "field training.resize_delta[0]: gives a resize factor <= 0"),
    ("training", {"idd_depth_range": [5.0, 2.0]}, "field training.idd_depth_range: need 0 < lo < hi"),
    ("training", {"difl_thresholds": [600.0, 500.0]}, "field training.difl_thresholds: need at least one positive"),
    ("training", {"input": [256, 704]}, "field training.input: unknown key"),
    ("cameras", [], "field cameras: expected a list of 1 to 8 cameras"),
    ("cameras", [_cam(f"C{i}") for i in range(9)], "field cameras: expected a list of 1 to 8 cameras, got 9"),
    ("format", "kitti", "field format: expected one of nuscenes, lyft, waymo"),
    ("format", "waymo", "'CAM_LEFT', field name: format waymo needs Waymo camera names"),
    ("name", "my car", "field name: expected a rig name"),
    ("lidar", {"quaternion": [1.0, 0.1, 0.0, 0.0]}, "field lidar.quaternion: not a unit quaternion"),
]


@pytest.mark.parametrize("path,value,message", BAD, ids=[b[0] + ":" + b[2][:30] for b in BAD])
def test_each_validation_error_names_the_camera_and_the_field(path, value, message):
    doc = _doc()
    if path == "format" and value == "waymo":
        doc["cameras"][0]["name"] = "FRONT"
    _set(doc, path, value if value is _DELETE else copy.deepcopy(value))
    with pytest.raises(ValueError) as exc:
        rig_from_document(doc, "my_car.yaml")
    assert "rig file my_car.yaml" in str(exc.value) and message in str(exc.value), str(exc.value)


@pytest.mark.parametrize("rotation,message", [
    ({"rotation_matrix": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.01]]}, "not a rotation"),
    ({"rotation_matrix": [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]}, "det -1"),  # a reflection
    ({"rotation_matrix": [[1.0, 0.0], [0.0, 1.0]]}, "expected 3 rows of 3 numbers"),
    ({"quaternion": [0.5, 0.5, 0.5, 0.6]}, "not a unit quaternion"),
    ({"quaternion": [0.0, 0.0, 0.0, 0.0]}, "not a unit quaternion"),
])
def test_a_rotation_that_is_not_orthonormal_is_refused(rotation, message):
    doc = _doc()
    del doc["cameras"][1]["yaw_pitch_roll_deg"]
    doc["cameras"][1].update(rotation)
    with pytest.raises(ValueError, match=f"camera 'CAM_LEFT', field (rotation_matrix|quaternion).*{message}"):
        rig_from_document(doc, "f.yaml")


def test_yaml_file_errors_and_numbers(tmp_path):
    p = tmp_path / "r.yaml"
    p.write_text("name: r\nname: s\ncameras: []\n")
    with pytest.raises(ValueError, match="duplicate key 'name'"):
        load_rig_file(p)
    # e-notation without a dot is a number in a rig file (plain YAML 1.1 would read the string '1e-5')
    doc = _doc()
    doc["cameras"][0]["translation"] = [1.5, "__E__", 1.4]
    text = json.dumps(doc).replace('"__E__"', "1e-5")
    p.write_text(text)  # JSON is YAML
    assert load_rig_file(p).cameras[0].sensor2ego[1, 3] == 1e-5
    with pytest.raises(ValueError, match="does not exist"):
        get_rig(tmp_path / "missing.yaml")
    with pytest.raises(ValueError, match="expected a .yaml, .yml or .json"):
        load_rig_file(_touch(tmp_path / "x.txt"))


def _touch(p):
    p.write_text("name: x")
    return p


def test_a_user_rig_may_not_take_a_builtin_name_with_other_cameras(tmp_path):
    doc = validate_rig_document(read_rig_document(builtin_rig_file("nuscenes")))
    same = save_rig_file(doc, tmp_path / "same.yaml")
    assert rig_digest(same) == DIGESTS_BEFORE_RIG_FILES["nuscenes"]  # an unchanged copy is the built-in rig
    doc["cameras"][0]["intrinsics"]["fx"] += 1.0
    other = save_rig_file(doc, tmp_path / "edited.yaml")
    with pytest.raises(ValueError, match="field name: 'nuscenes' is a built-in rig's name"):
        get_rig(other)


def test_config_takes_rig_files_for_source_and_target(tmp_path):
    p = save_rig_file(_doc(), tmp_path / "my_car.yaml")
    cfg = ExperimentConfig()
    apply_override(cfg, f"data.target={p}")
    apply_override(cfg, f"data.source={p}")
    cfg.validate()
    assert cfg.input_size_for(str(p)) == (816, 704)  # the portrait camera's default height
    lo, hi = get_rig(str(p)).resize_range()
    assert (lo, hi) == pytest.approx((1 - 0.04 * 800 / 704, 1 + 0.18 * 800 / 704))
    apply_override(cfg, f"data.target={tmp_path / 'nope.yaml'}")
    with pytest.raises(ValueError, match="data.target: rig file .*nope.yaml does not exist"):
        cfg.validate()
    bad = _doc()
    bad["cameras"][1]["intrinsics"]["fx"] = -1.0
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    apply_override(cfg, f"data.target={tmp_path / 'bad.json'}")
    with pytest.raises(ValueError, match=r"data.target: rig file .*bad.json, camera 'CAM_LEFT', field intrinsics.fx"):
        cfg.validate()


def test_dg_settings_come_from_the_training_rig(tmp_path):
    from dgbev_warp.pipeline.dg_hooks import DGHooks
    import torch

    doc = _doc(training={"idd_depth_range": [1.5, 40.0], "difl_thresholds": [450.0, 520.0]})
    p = save_rig_file(doc, tmp_path / "my_car.yaml")
    cfg = ExperimentConfig()
    cfg.data.source = str(p)
    cfg.idd.enabled = True
    hooks = DGHooks(cfg, get_rig(str(p)), torch.device("cpu"))
    assert hooks.depth_bins == (1.5, 40.0, cfg.model.depth_step)
    assert tuple(hooks.difl_thresholds) == (450.0, 520.0)
    assert math.isclose(get_rig(p).training.idd_depth_range[1], 40.0)


def test_the_schema_example_in_docs_rigs_md_is_a_valid_rig_file(tmp_path):
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "rigs.md").read_text()
    block = text.split("```yaml\n", 1)[1].split("```", 1)[0]
    (tmp_path / "doc.yaml").write_text(block)
    rig = load_rig_file(tmp_path / "doc.yaml")
    assert rig.name == "my_car" and [c.name for c in rig.cameras] == ["CAM_FRONT"]
    assert rig.training.input_size == (256, 704) and rig.lidar.inclinations.shape == (32,)
