"""The rig report (python -m dgbev_warp.data.synth.rigs show): fields of view, pitch and blind sectors on a hand-made
rig whose answers follow from its numbers."""
import math

import pytest

from dgbev_warp.data.synth.rig_file import rig_from_document
from dgbev_warp.data.synth.rig_report import blind_sectors, camera_rows, main

# two cameras at the ego origin, 1 m high, 1000 px wide with the principal point in the middle (cx = 499.5):
# FRONT fx = 500 -> half-angles atan(500/500) = 45 deg each side, hfov 90; BACK fx = 500/tan(30 deg) -> hfov 60,
# looking back. Covered azimuths: [-45, 45] and [150, 210]; blind: (45, 150) = 105 deg and (210, 315) = 105 deg.
HAND = {"name": "hand", "cameras": [
    {"name": "FRONT", "width": 1000, "height": 500, "intrinsics": {"fx": 500.0, "fy": 500.0, "cx": 499.5, "cy": 249.5},
     "translation": [0.0, 0.0, 1.0], "yaw_pitch_roll_deg": [0.0, 0.0, 0.0]},
    {"name": "BACK", "width": 1000, "height": 500,
     "intrinsics": {"fx": 500.0 / math.tan(math.radians(30)), "fy": 800.0, "cx": 499.5, "cy": 249.5},
     "translation": [0.0, 0.0, 1.0], "yaw_pitch_roll_deg": [180.0, 0.0, 0.0]}]}


def test_fov_focal_class_height_yaw_pitch_by_hand():
    doc = {**HAND, "cameras": [dict(c) for c in HAND["cameras"]]}
    doc["cameras"][1] = {**doc["cameras"][1], "yaw_pitch_roll_deg": [180.0, 10.0, 0.0],
                         "translation": [0.0, 0.0, 2.0]}
    rows = {r["camera"]: r for r in camera_rows(rig_from_document(doc), thresholds=(300.0, 352.0, 400.0))}
    assert rows["FRONT"]["hfov"] == pytest.approx(90.0, abs=1e-9)
    assert rows["BACK"]["hfov"] == pytest.approx(60.0, abs=1e-9)
    assert rows["FRONT"]["f704"] == pytest.approx(352.0)  # 500 * 704 / 1000
    assert rows["FRONT"]["class"] == 2  # #{t <= 352} of (300, 352, 400): a tie goes to the class above
    assert rows["BACK"]["class"] == 3  # 609.7 px
    assert rows["BACK"]["pitch"] == pytest.approx(10.0) and rows["FRONT"]["pitch"] == pytest.approx(0.0, abs=1e-12)
    assert abs(rows["BACK"]["yaw"]) == pytest.approx(180.0) and rows["FRONT"]["yaw"] == pytest.approx(0.0)
    assert rows["BACK"]["height"] == 2.0 and rows["FRONT"]["size"] == "1000x500"


def test_blind_sectors_by_hand():
    sec = blind_sectors(rig_from_document(HAND))
    assert len(sec) == 2
    (a0, a1, aw), (b0, b1, bw) = sec
    # 0.5 deg steps: the first blind azimuth after 45 and the last before 150 (a boundary sample may go either way)
    assert 45.0 <= a0 <= 45.5 and 149.5 <= a1 <= 150.0 and aw == pytest.approx(a1 - a0 + 0.5)
    assert 210.0 <= b0 <= 210.5 and 314.5 <= b1 <= 315.0 and 104.0 <= bw <= 106.0
    # the back camera alone: one sector across 0 deg, from 210 round to 150, reported whole (first > last)
    (c0, c1, cw), = blind_sectors(rig_from_document({**HAND, "cameras": HAND["cameras"][1:]}))
    assert 210.0 <= c0 <= 210.5 and 149.5 <= c1 <= 150.0 and 299.0 <= cw <= 301.0
    # coverage is horizontal: 3 m high cameras with a 11 deg vertical field of view have the same blind sectors
    high = [{**c, "height": 100, "translation": [0.0, 0.0, 3.0], "intrinsics": {**c["intrinsics"], "cy": 49.5}}
            for c in HAND["cameras"]]
    assert blind_sectors(rig_from_document({**HAND, "cameras": high})) == sec
    front_only = rig_from_document({**HAND, "cameras": HAND["cameras"][:1]})
    (d0, d1, dw), = blind_sectors(front_only)
    assert 45.0 <= d0 <= 45.5 and 314.5 <= d1 <= 315.0 and 269.0 <= dw <= 271.0


def test_show_prints_and_draws(tmp_path, capsys):
    from dgbev_warp.data.synth.rig_file import save_rig_file

    p = save_rig_file(HAND, tmp_path / "hand.yaml")
    png = tmp_path / "pic.png"
    assert main(["show", str(p), "--against", "nuscenes", "--png", str(png)]) == 0
    out = capsys.readouterr().out
    assert "rig hand: 2 cameras" in out and "rig nuscenes: 6 cameras" in out and "CAM_BACK" in out
    assert "blind sectors within 50 m" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(SystemExit, match="does not exist"):
        main(["show", str(tmp_path / "none.yaml")])
