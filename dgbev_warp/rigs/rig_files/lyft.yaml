# Lyft rig: the 1224 x 1024 camera type the DG-BEV paper lists for Lyft (supplement, Table 6). Intrinsics
# (f ~ 880 px, undistorted pinhole) and poses are SYNTHESISED within the published facts (mounts 1.65-1.68 m,
# yaws 0 / +-60 / +-120 / 180 deg); no public copy of Lyft's calibrated_sensor records was found. docs/rigs.md.
# Training settings: the paper's Lyft input size 704 x 384, resize offsets [-0.04, 0.18] at 1224 wide,
# IDD bins [1, 90] and DIFL thresholds 500-650 px (supplement C).
name: lyft
format: lyft
cameras:
- name: CAM_FRONT
  width: 1224
  height: 1024
  intrinsics: {fx: 881.2, fy: 881.2, cx: 612.4, cy: 511.7}
  translation: [1.62, 0.01, 1.675]
  yaw_pitch_roll_deg: [0.0, -0.3, 0.0]
- name: CAM_FRONT_RIGHT
  width: 1224
  height: 1024
  intrinsics: {fx: 879.6, fy: 879.6, cx: 614.1, cy: 515.2}
  translation: [1.5, -0.46, 1.666]
  yaw_pitch_roll_deg: [-60.0, -0.2, 0.0]
- name: CAM_FRONT_LEFT
  width: 1224
  height: 1024
  intrinsics: {fx: 883.0, fy: 883.0, cx: 609.8, cy: 509.9}
  translation: [1.5, 0.47, 1.668]
  yaw_pitch_roll_deg: [60.0, -0.1, 0.0]
- name: CAM_BACK
  width: 1224
  height: 1024
  intrinsics: {fx: 880.4, fy: 880.4, cx: 611.0, cy: 512.8}
  translation: [0.1, 0.0, 1.652]
  yaw_pitch_roll_deg: [180.0, -0.4, 0.0]
- name: CAM_BACK_LEFT
  width: 1224
  height: 1024
  intrinsics: {fx: 878.9, fy: 878.9, cx: 615.6, cy: 510.4}
  translation: [1.1, 0.48, 1.66]
  yaw_pitch_roll_deg: [120.0, 0.1, 0.0]
- name: CAM_BACK_RIGHT
  width: 1224
  height: 1024
  intrinsics: {fx: 882.5, fy: 882.5, cx: 610.3, cy: 513.6}
  translation: [1.1, -0.48, 1.658]
  yaw_pitch_roll_deg: [-120.0, 0.2, 0.0]
lidar:
  name: LIDAR_TOP
  translation: [0.943713, 0.0, 1.84023]
  quaternion: [0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817]
  beams: 32
  upper_deg: 10.67
  lower_deg: -30.67
  azimuth_steps: 1024
  min_range: 1.0
  max_range: 70.0
training:
  input_size: [384, 704]
  resize_delta: [-0.04, 0.18]
  idd_depth_range: [1.0, 90.0]
  difl_thresholds: [500.0, 550.0, 600.0, 650.0]
