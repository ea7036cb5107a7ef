# van4: an example rig nobody trained for (docs/rigs.md, "A rig nobody trained for"). A high-roof delivery van with
# four cameras, each unlike the built-in rigs: a 1920x1080 front camera (f = 1300 px: 477 px at 704 wide), two
# portrait 1080x1440 side cameras (f = 480 px: 313 px at 704 wide) and a wide 1600x900 rear camera (f = 700 px:
# 308 px at 704 wide), mounted 2.35-2.60 m high and pitched down 3-8 degrees. Invented, not measured.
# No training settings: every one is derived from the cameras (rig_settings).
name: van4
cameras:
- name: CAM_FRONT
  width: 1920
  height: 1080
  intrinsics: {fx: 1300.0, fy: 1300.0, cx: 959.5, cy: 539.5}
  translation: [3.6, 0.0, 2.45]
  yaw_pitch_roll_deg: [0.0, 3.0, 0.0]
- name: CAM_SIDE_LEFT
  width: 1080
  height: 1440
  intrinsics: {fx: 480.0, fy: 480.0, cx: 539.5, cy: 719.5}
  translation: [2.2, 1.0, 2.6]
  yaw_pitch_roll_deg: [90.0, 8.0, 0.0]
- name: CAM_SIDE_RIGHT
  width: 1080
  height: 1440
  intrinsics: {fx: 480.0, fy: 480.0, cx: 539.5, cy: 719.5}
  translation: [2.2, -1.0, 2.6]
  yaw_pitch_roll_deg: [-90.0, 8.0, 0.0]
- name: CAM_BACK
  width: 1600
  height: 900
  intrinsics: {fx: 700.0, fy: 700.0, cx: 799.5, cy: 449.5}
  translation: [-1.2, 0.0, 2.35]
  yaw_pitch_roll_deg: [180.0, 5.0, 0.0]
