"""Hostile rig and config files: bounded reading (alias expansion, sizes, long integers), duplicate keys in YAML and
JSON, keys that are not names, merge keys, UTF-8, directories, names with a newline, Waymo names that alias one
camera, extreme intrinsics and aspects refused before anything is rendered (naming file, camera, field and the
limit), the rig digest over every rendered field, and two different rigs of one name."""
import json
import time

import pytest

from dgbev_warp.config import ExperimentConfig, apply_override, load_config
from dgbev_warp.data.synth.rig_file import load_rig_file, read_rig_document, save_rig_file, validate_rig_document
from dgbev_warp.data.synth.rig_settings import MAX_DIFL_THRESHOLDS, MAX_IDD_DEPTH, MAX_INPUT_SIDE
from dgbev_warp.data.synth.rigs import get_rig, rig_digest
from dgbev_warp.doc_files import MAX_NODES


def _cam(name="CAM_FRONT", **kw):
    c = {"name": name, "width": 800, "height": 450, "intrinsics": {"fx": 600.0, "fy": 600.0, "cx": 399.5, "cy": 224.5},
         "translation": [1.5, 0.0, 1.4], "yaw_pitch_roll_deg": [0.0, 0.0, 0.0]}
    c.update(kw)
    return c


def _doc(**kw):
    d = {"name": "probe", "cameras": [_cam()]}
    d.update(kw)
    return d


def _bomb(levels: int) -> str:
    lines = ['a0: &a0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    for i in range(1, levels + 1):
        refs = ",".join([f"*a{i - 1}"] * 9)
        lines.append(f"a{i}: &a{i} [{refs}]")
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("levels", [6, 9])
def test_an_alias_bomb_is_refused_quickly_with_a_short_message_naming_the_limit(tmp_path, levels):
    p = tmp_path / "bomb.yaml"
    p.write_text("name: probe\ncameras: []\n" + _bomb(levels))
    t0 = time.perf_counter()
    with pytest.raises(ValueError) as exc:
        get_rig(p)
    msg = str(exc.value)
    assert time.perf_counter() - t0 < 5
    assert str(p) in msg and str(MAX_NODES) in msg and len(msg) < 1000, msg[:300]
    cfg = tmp_path / "bomb_cfg.yaml"
    cfg.write_text("name: x\n" + _bomb(levels).replace("a0:", "note:", 1))
    with pytest.raises(ValueError) as exc:
        load_config(cfg)
    assert str(cfg) in str(exc.value) and len(str(exc.value)) < 1000


def test_a_recursive_alias_is_refused(tmp_path):
    p = tmp_path / "rec.yaml"
    p.write_text("name: probe\ncameras: &c [*c]\n")
    with pytest.raises(ValueError, match=r"rec\.yaml.*recursive alias"):
        read_rig_document(p)


def test_a_huge_value_in_an_error_is_abbreviated():
    with pytest.raises(ValueError) as exc:
        validate_rig_document(_doc(cameras="x" * 1_000_000), "r.yaml")
    assert "field cameras" in str(exc.value) and len(str(exc.value)) < 1000


@pytest.mark.parametrize("fx", [1e9, 1e15, 1e-300, 5e-324])
def test_extreme_focal_lengths_are_refused_naming_file_camera_field_and_range(fx):
    doc = _doc(cameras=[_cam(intrinsics={"fx": fx, "fy": fx, "cx": 399.5, "cy": 224.5})])
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=r"rig file r\.yaml, camera 'CAM_FRONT', field intrinsics\.fx: .*must be in "
                                         r"\[1, 100000\] px"):
        get_rig_doc(doc)
    assert time.perf_counter() - t0 < 2


def get_rig_doc(doc, path="r.yaml"):
    from dgbev_warp.data.synth.rig_file import rig_from_document

    return rig_from_document(doc, path)


def test_derived_settings_beyond_their_bounds_are_refused_naming_the_limit():
    # a 1 x 16384 camera derives an input millions of pixels high
    doc = _doc(cameras=[_cam(width=1, height=16384, intrinsics={"fx": 1.0, "fy": 1.0, "cx": 0.0, "cy": 8000.0})])
    with pytest.raises(ValueError, match=rf"camera 'CAM_FRONT', field height: .*at most {MAX_INPUT_SIDE} px"):
        get_rig_doc(doc)
    # ... and with an explicit input size its image at the input width would still be millions of pixels high
    doc["training"] = {"input_size": [256, 704]}
    with pytest.raises(ValueError, match=r"camera 'CAM_FRONT', field height: .*resized to the input width 704"):
        get_rig_doc(doc)
    # a wide-angle camera (f704 = 10 px) derives IDD bins beyond the limit; the rig's own range is taken
    wide = _cam(intrinsics={"fx": 800 * 10 / 704, "fy": 800 * 10 / 704, "cx": 399.5, "cy": 224.5})
    with pytest.raises(ValueError, match=rf"camera 'CAM_FRONT', field intrinsics\.fx: .*at most {MAX_IDD_DEPTH:g}"):
        get_rig_doc(_doc(cameras=[wide]))
    assert get_rig_doc(_doc(cameras=[wide], training={"idd_depth_range": [1.0, 90.0]})).training.idd_depth_range \
        == (1.0, 90.0)
    # a long lens derives more DIFL thresholds than the limit
    tele = _cam(intrinsics={"fx": 90000.0, "fy": 90000.0, "cx": 399.5, "cy": 224.5})
    with pytest.raises(ValueError, match=rf"field training\.difl_thresholds: .*at most {MAX_DIFL_THRESHOLDS}"):
        get_rig_doc(_doc(cameras=[tele], training={"idd_depth_range": [1.0, 90.0]}))
    with pytest.raises(ValueError, match=rf"field training\.idd_depth_range: need 0 < lo < hi <= {MAX_IDD_DEPTH:g}"):
        get_rig_doc(_doc(training={"idd_depth_range": [1.0, 1e300]}))
    with pytest.raises(ValueError, match=rf"training\.difl_thresholds: at most {MAX_DIFL_THRESHOLDS}"):
        get_rig_doc(_doc(training={"difl_thresholds": [float(i + 1) for i in range(10**5)]}))


def test_a_camera_kilometres_away_is_refused():
    with pytest.raises(ValueError, match=r"camera 'CAM_FRONT', field translation\[0\]: .*within 1000 m"):
        get_rig_doc(_doc(cameras=[_cam(translation=[1e300, 0.0, 1.4])]))


def test_long_integers_are_refused_naming_the_file(tmp_path):
    big = "9" * 400
    p = tmp_path / "big.yaml"
    p.write_text(json.dumps(_doc()).replace("600.0", big, 1))
    with pytest.raises(ValueError, match=r"big\.yaml.*400 digits") as exc:
        load_rig_file(p)
    assert len(str(exc.value)) < 1000
    pj = tmp_path / "big.json"
    pj.write_text(json.dumps(_doc()).replace("600.0", big, 1))
    with pytest.raises(ValueError, match=r"big\.json.*400 digits"):
        load_rig_file(pj)
    with pytest.raises(ValueError, match=r"field intrinsics\.fx: expected a finite number"):
        get_rig_doc(_doc(cameras=[_cam(intrinsics={"fx": 10**400, "fy": 600.0, "cx": 399.5, "cy": 224.5})]))
    for suffix in ("yaml", "json"):
        c = tmp_path / f"big_cfg.{suffix}"
        c.write_text(f'{{"train": {{"lr": {big}}}}}')
        with pytest.raises(ValueError, match=rf"big_cfg\.{suffix}.*400 digits"):
            load_config(c)
    from dgbev_warp.config import from_dict

    with pytest.raises(ValueError, match=r"train\.lr: expected a finite number"):
        from_dict({"train": {"lr": 10**400}})
    with pytest.raises(ValueError, match=r"train\.steps: expected an integer of at most 64 bits"):
        from_dict({"train": {"steps": 10**30}})


def test_keys_that_are_not_names_are_refused(tmp_path):
    p = tmp_path / "k.yaml"
    p.write_text("name: probe\n? [a, b]\n: 1\ncameras: []\n")
    with pytest.raises(ValueError, match=r"k\.yaml: a mapping key is a list, line 2"):
        read_rig_document(p)
    c = tmp_path / "k_cfg.yaml"
    c.write_text("? {a: 1}\n: 1\n")
    with pytest.raises(ValueError, match=r"config file .*k_cfg\.yaml: a mapping key is a mapping"):
        load_config(c)


def test_merge_keys_merge_and_duplicate_keys_are_still_refused(tmp_path):
    p = tmp_path / "m.yaml"
    p.write_text("""name: probe
cameras:
  - &front
    name: CAM_FRONT
    width: 800
    height: 450
    intrinsics: {fx: 600.0, fy: 600.0, cx: 399.5, cy: 224.5}
    translation: [1.5, 0.0, 1.4]
    yaw_pitch_roll_deg: [0.0, 0.0, 0.0]
  - <<: *front
    name: CAM_BACK
    yaw_pitch_roll_deg: [180.0, 0.0, 0.0]
""")
    rig = load_rig_file(p)
    assert [c.name for c in rig.cameras] == ["CAM_FRONT", "CAM_BACK"]
    assert rig.cameras[1].width == 800 and rig.cameras[1].yaw == pytest.approx(3.141592653589793)
    p.write_text(p.read_text() + "    name: CAM_REAR\n")
    with pytest.raises(ValueError, match=r"m\.yaml: duplicate key 'name', line 13"):
        load_rig_file(p)


def test_duplicate_keys_in_json_rig_files_and_in_config_files_are_refused(tmp_path):
    p = tmp_path / "d.json"
    p.write_text('{"name": "probe", "cameras": [], "name": "other"}')
    with pytest.raises(ValueError, match=r"rig file .*d\.json: duplicate key 'name'"):
        load_rig_file(p)
    for suffix, text in (("json", '{"train": {"lr": 0.1, "lr": 0.2}}'), ("yaml", "train:\n  lr: 0.1\n  lr: 0.2\n")):
        c = tmp_path / f"d_cfg.{suffix}"
        c.write_text(text)
        with pytest.raises(ValueError, match=rf"config file .*d_cfg\.{suffix}: duplicate key 'lr'"):
            load_config(c)


def test_bad_utf8_and_a_directory_are_named(tmp_path):
    p = tmp_path / "u.yaml"
    p.write_bytes(b"name: pr\xffobe\ncameras: []\n")
    with pytest.raises(ValueError, match=r"rig file .*u\.yaml is not UTF-8 text"):
        load_rig_file(p)
    d = tmp_path / "dir.yaml"
    d.mkdir()
    with pytest.raises(ValueError, match=r"rig file .*dir\.yaml is a directory"):
        get_rig(d)
    with pytest.raises(ValueError, match=r"rig file .*dir\.yaml is a directory"):
        load_rig_file(d)
    with pytest.raises(ValueError, match=r"config file .*dir\.yaml is a directory"):
        load_config(d)


@pytest.mark.parametrize("where", ["rig", "camera", "lidar"])
def test_names_with_a_trailing_newline_are_refused(where):
    doc = _doc()
    if where == "rig":
        doc["name"] = "probe\n"
    elif where == "camera":
        doc["cameras"][0]["name"] = "CAM_FRONT\n"
    else:
        doc["lidar"] = {"name": "LIDAR_TOP\n"}
    with pytest.raises(ValueError, match="field (name|lidar.name): expected a"):
        validate_rig_document(doc, "r.yaml")


def test_a_run_name_with_a_trailing_newline_is_refused():
    from dgbev_warp.training.run_folder import check_name

    with pytest.raises(ValueError, match="config key name must be a plain name"):
        check_name("run\n")


def test_waymo_names_that_alias_one_camera_are_refused():
    doc = _doc(format="waymo", cameras=[_cam("FRONT"), _cam("CAM_FRONT"), _cam("front"),
                                        _cam("SIDE_LEFT", yaw_pitch_roll_deg=[90.0, 0.0, 0.0])])
    with pytest.raises(ValueError, match=r"camera 'CAM_FRONT', field name: names the same Waymo camera as camera "
                                         r"'FRONT'"):
        validate_rig_document(doc, "w.yaml")
    doc["cameras"] = [_cam("front"), _cam("cam_side_left")]  # case and prefix as camera_enum reads them
    assert [c["name"] for c in validate_rig_document(doc, "w.yaml")["cameras"]] == ["front", "cam_side_left"]


@pytest.mark.parametrize("field,value", [("max_range", 120.0), ("azimuth_steps", 2048), ("min_range", 0.5),
                                         ("name", "LIDAR_ROOF")])
def test_the_rig_digest_covers_every_rendered_lidar_field(tmp_path, field, value):
    a = save_rig_file(_doc(), tmp_path / "a.yaml")
    b = save_rig_file(_doc(lidar={field: value}), tmp_path / "b.yaml")
    assert get_rig(b).lidar.__getattribute__(field) == value
    assert rig_digest(a) != rig_digest(b)
    same = save_rig_file(_doc(lidar={"max_range": 70.0}), tmp_path / "c.yaml")  # the default, spelled out
    assert rig_digest(same) == rig_digest(a)


def test_source_and_target_rigs_with_one_name_are_refused(tmp_path):
    a = save_rig_file(_doc(), tmp_path / "a.yaml")
    b = save_rig_file(_doc(cameras=[_cam(width=640, height=480, intrinsics={"fx": 500.0, "fy": 500.0, "cx": 319.5,
                                                                             "cy": 239.5})]), tmp_path / "b.yaml")
    cfg = ExperimentConfig()
    apply_override(cfg, f"data.source={a}")
    apply_override(cfg, f"data.target={b}")
    with pytest.raises(ValueError, match=r"different rigs with the same name 'probe'"):
        cfg.validate()
    copy = save_rig_file(_doc(), tmp_path / "copy.yaml")  # the same rig in another file: one domain
    apply_override(cfg, f"data.target={copy}")
    cfg.validate()


def test_an_input_scale_beyond_the_input_limit_is_refused():
    cfg = ExperimentConfig()
    apply_override(cfg, "data.input_scale=1e6")
    with pytest.raises(ValueError, match=rf"data\.input_scale .*at most {MAX_INPUT_SIDE} px"):
        cfg.validate()


def test_long_names_and_keys_are_refused_with_short_messages():
    for doc in (_doc(name="p" * 65), _doc(cameras=[_cam("C" * 65)])):
        with pytest.raises(ValueError, match=r"field name: expected a (rig )?name .*\(at most 64\)"):
            validate_rig_document(doc, "r.yaml")
    with pytest.raises(ValueError, match="unknown key") as exc:
        validate_rig_document({**_doc(), "k" * 100_000: 1}, "r.yaml")
    assert len(str(exc.value)) < 1000


def test_a_fifo_and_a_wide_camera_are_named_for_what_they_are(tmp_path):
    import os

    os.mkfifo(tmp_path / "f.yaml")
    with pytest.raises(ValueError, match=r"rig file .*f\.yaml is not a regular file"):
        get_rig(tmp_path / "f.yaml")
    doc = _doc(cameras=[_cam(width=16384, height=1, intrinsics={"fx": 16384.0, "fy": 16384.0, "cx": 8000.0,
                                                                   "cy": 0.0})])
    with pytest.raises(ValueError, match=r"camera 'CAM_FRONT', field width: .*0\.04\d* px high"):
        get_rig_doc(doc)


def test_a_camera_image_beyond_the_render_limit_is_refused_before_rendering(tmp_path):
    from dgbev_warp.data.synth.cli import MAX_RENDER_PIXELS, ensure_synthetic_dataset

    big = save_rig_file(_doc(cameras=[_cam(width=8192, height=8192, intrinsics={"fx": 8000.0, "fy": 8000.0,
                                                                                "cx": 4000.0, "cy": 4000.0})]),
                        tmp_path / "big.yaml")
    with pytest.raises(ValueError, match=rf"camera 'CAM_FRONT': 8192x8192 at scale 1 .*at most {MAX_RENDER_PIXELS}"):
        ensure_synthetic_dataset(str(big), tmp_path / "out", 1, 1, 1, 1.0, progress=False)
    assert not (tmp_path / "out").exists()


def test_writing_a_rig_in_the_waymo_format_refuses_names_that_alias_one_camera(tmp_path):
    from dgbev_warp.data.synth.cli import ensure_synthetic_dataset

    rig = save_rig_file(_doc(cameras=[_cam("CAM_FRONT"), _cam("FRONT", yaw_pitch_roll_deg=[10.0, 0.0, 0.0])]),
                        tmp_path / "two_fronts.yaml")  # a nuScenes-format rig: both names are fine there
    with pytest.raises(ValueError, match=r"two_fronts\.yaml, camera 'FRONT', field name: names the same Waymo camera"):
        ensure_synthetic_dataset(str(rig), tmp_path / "out", 1, 1, 1, 0.05, progress=False, format="waymo")
    assert not (tmp_path / "out").exists()
