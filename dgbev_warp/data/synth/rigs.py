"""Camera rigs (intrinsics + camera-to-ego poses) and the spinning LiDAR of the synthetic world.

Convention:
    * ego frame: x forward, y left, z up (metres), origin on the ground under the rear axle.
    * camera frame: OpenCV (x right, y down, z forward); ``sensor2ego`` maps camera -> ego
      (``p_ego = R p_cam + t``).
    * LiDAR frame: x/y horizontal, z up; a beam of inclination ``el`` (radians, positive up) at azimuth ``az``
      (counter-clockwise from LiDAR +x) has direction ``(cos el cos az, cos el sin az, sin el)``;
      ``sensor2ego`` maps LiDAR -> ego.
    * intrinsics map camera coordinates to pixels of the (native or scaled) image; integer pixel coordinates are
      pixel centres.

Calibration sources are listed in ``docs/rigs.md``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class CameraSpec:
    name: str
    width: int
    height: int
    intrinsics: np.ndarray  # [3, 3] float64
    sensor2ego: np.ndarray  # [4, 4] float64, camera (OpenCV axes) -> ego

    @property
    def yaw(self) -> float:
        """Heading of the optical axis in the ego frame (radians about +z from +x)."""
        f = self.sensor2ego[:3, 2]
        return math.atan2(f[1], f[0])

    @property
    def mount_height(self) -> float:
        return float(self.sensor2ego[2, 3])


@dataclass(frozen=True)
class LidarSpec:
    name: str
    sensor2ego: np.ndarray  # [4, 4] float64, LiDAR -> ego
    inclinations: np.ndarray  # [n_beams] float64, radians, positive up
    azimuth_steps: int = 1024
    max_range: float = 70.0
    min_range: float = 1.0


@dataclass(frozen=True)
class Rig:
    name: str
    cameras: list[CameraSpec]
    lidar: LidarSpec
    scale: float = 1.0  # scale relative to the native resolution

    def camera(self, name: str) -> CameraSpec:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(f"rig {self.name}: no camera named {name!r}; it has {[c.name for c in self.cameras]}")

    def scaled(self, factor: float) -> "Rig":
        """The rig with every image resized by ``factor`` (relative to this rig's sizes).

        New sizes are ``W' = max(1, round(W * factor))`` (same for ``H``); the exact per-axis scales
        ``sx = W'/W``, ``sy = H'/H`` are used so the image borders map onto each other, and because integer pixel
        coordinates are pixel centres the principal point moves as ``cx' = sx (cx + 0.5) - 0.5``
        (``cy' = sy (cy + 0.5) - 0.5``); ``fx' = sx fx``, ``fy' = sy fy``, skew scales with ``sx``.
        """
        if not (isinstance(factor, (int, float)) and math.isfinite(factor) and factor > 0):
            raise ValueError(f"Rig.scaled: factor must be a positive finite number, got {factor!r}")
        cams = []
        for cam in self.cameras:
            w2 = max(1, int(round(cam.width * factor)))
            h2 = max(1, int(round(cam.height * factor)))
            cams.append(replace(cam, width=w2, height=h2, intrinsics=scale_intrinsics(cam.intrinsics, w2 / cam.width, h2 / cam.height)))
        return replace(self, cameras=cams, scale=self.scale * float(factor))


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Pixel-centre-correct resize of intrinsics: ``u' = sx (u + 0.5) - 0.5``, ``v' = sy (v + 0.5) - 0.5``."""
    S = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return S @ np.asarray(K, dtype=np.float64)


def quat_to_rot(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``(w, x, y, z)`` (nuScenes / pyquaternion order)."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


# OpenCV camera looking along ego +x: cam x (right) = ego -y, cam y (down) = ego -z, cam z (forward) = ego +x.
_CAM_FORWARD_X = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def camera_rotation(yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """camera -> ego rotation of a camera with heading ``yaw`` (about ego +z), ``pitch`` (positive = looking down)
    and ``roll`` (about the optical axis)."""
    y, p, r = (math.radians(a) for a in (yaw_deg, pitch_deg, roll_deg))
    Rz = np.array([[math.cos(y), -math.sin(y), 0.0], [math.sin(y), math.cos(y), 0.0], [0.0, 0.0, 1.0]])
    # pitch about camera x (looking down = optical axis towards +y_cam = ego -z)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(p), -math.sin(p)], [0.0, math.sin(p), math.cos(p)]])
    Rr = np.array([[math.cos(r), -math.sin(r), 0.0], [math.sin(r), math.cos(r), 0.0], [0.0, 0.0, 1.0]])
    return Rz @ _CAM_FORWARD_X @ Rx.T @ Rr


def K_of(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


# Velodyne HDL-32E (nuScenes LIDAR_TOP): 32 beams from +10.67 deg to -30.67 deg, 1.33 deg apart.
HDL32E_INCLINATIONS = np.radians(np.linspace(10.67, -30.67, 32))


def _lidar(translation, quat_wxyz) -> LidarSpec:
    return LidarSpec("LIDAR_TOP", pose(quat_to_rot(quat_wxyz), translation), HDL32E_INCLINATIONS.copy(), 1024, 70.0, 1.0)


# The same LIDAR_TOP (nuScenes n015 calibration) on every rig: the camera rig is the only domain shift.
_LIDAR_TOP = ((0.943713, 0.0, 1.84023), (0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817))


def _nuscenes() -> Rig:
    # calibrated_sensor records of nuScenes log n015-2018-07-24 (v1.0-mini scene-0061): translation, rotation (w,x,y,z), K.
    rec = [
        ("CAM_FRONT", (1.70079118954, 0.0159456324149, 1.51095763913), (0.4998015430569128, -0.5030316162024876, 0.4997798114386805, -0.49737083824542755), (1266.417203046554, 816.2670197447984, 491.50706579294757)),
        ("CAM_FRONT_RIGHT", (1.5508477543, -0.493404796419, 1.49574800619), (0.2060347966337182, -0.2026940577919598, 0.6824507824531167, -0.6713610884174485), (1260.8474446004698, 807.968244525554, 495.3344268742088)),
        ("CAM_FRONT_LEFT", (1.52387798135, 0.494631336551, 1.50932822144), (0.6757265034669446, -0.6736266522251881, 0.21214015046209478, -0.21122827103904068), (1272.5979470598488, 826.6154927353808, 479.75165386361925)),
        ("CAM_BACK", (0.0283260309358, 0.00345136761476, 1.57910346144), (0.5037872666382278, -0.49740249788611096, -0.4941850223835201, 0.5045496097725578), (809.2209905677063, 829.2196003259838, 481.77842384512485)),
        ("CAM_BACK_LEFT", (1.03569100218, 0.484795032713, 1.59097014818), (0.6924185592174665, -0.7031619420114925, -0.11648342771943819, 0.11203317912370753), (1256.7414812095406, 792.1125740759628, 492.7757465151356)),
        ("CAM_BACK_RIGHT", (1.0148780988, -0.480568219723, 1.56239545128), (0.12280980120078765, -0.132400842670559, -0.7004305821388234, 0.690496031265798), (1259.5137405846733, 807.2529053838625, 501.19579884916527)),
    ]
    cams = [CameraSpec(n, 1600, 900, K_of(f, f, cx, cy), pose(quat_to_rot(q), t)) for n, t, q, (f, cx, cy) in rec]
    return Rig("nuscenes", cams, _lidar(*_LIDAR_TOP))


def _lyft() -> Rig:
    # Lyft Level 5 cameras of the resolution the DG-BEV paper lists for Lyft (supplement, Table 6: 1224 x 1024), with
    # focal lengths near 880 px (f ~ 507 px at the paper's 704-wide input, which the paper's Lyft pseudo-domain
    # thresholds 500-650 bracket under its random resize). Undistorted pinhole. No public copy of the
    # calibrated_sensor records was found: intrinsics and poses are SYNTHESISED within the published facts
    # (mounts 1.65-1.68 m, yaws 0/+-60/+-120/180 deg); docs/rigs.md says how they were chosen.
    rec = [
        ("CAM_FRONT", (1.62, 0.01, 1.675), 0.0, -0.3, (881.2, 881.2, 612.4, 511.7)),
        ("CAM_FRONT_RIGHT", (1.50, -0.46, 1.666), -60.0, -0.2, (879.6, 879.6, 614.1, 515.2)),
        ("CAM_FRONT_LEFT", (1.50, 0.47, 1.668), 60.0, -0.1, (883.0, 883.0, 609.8, 509.9)),
        ("CAM_BACK", (0.10, 0.00, 1.652), 180.0, -0.4, (880.4, 880.4, 611.0, 512.8)),
        ("CAM_BACK_LEFT", (1.10, 0.48, 1.660), 120.0, 0.1, (878.9, 878.9, 615.6, 510.4)),
        ("CAM_BACK_RIGHT", (1.10, -0.48, 1.658), -120.0, 0.2, (882.5, 882.5, 610.3, 513.6)),
    ]
    cams = [CameraSpec(n, 1224, 1024, K_of(fx, fy, cx, cy), pose(camera_rotation(yaw, pitch), t)) for n, t, yaw, pitch, (fx, fy, cx, cy) in rec]
    return Rig("lyft", cams, _lidar(*_LIDAR_TOP))


def _waymo() -> Rig:
    # Waymo Open Dataset v1 camera_calibrations of segment 11004685739714500220_2300_000_2320_000 (the official
    # tutorial frame), used verbatim: intrinsic (f_u, f_v, c_u, c_v) and the top three rows of the row-major
    # extrinsic.transform (see docs/rigs.md for the sources). Lens distortion (k1, k2, p1, p2, k3) is not modelled.
    # Waymo's extrinsic maps the Waymo camera frame (x forward = optical axis, y left, z up) to the vehicle frame,
    # whose origin is the rear-axle centre on the ground -- the same as our ego frame, so translations (and the
    # ~2.115 m mount heights) are used as they are. The OpenCV camera -> Waymo camera axes map is _CAM_FORWARD_X
    # (cv x right = -y, cv y down = -z, cv z forward = +x), hence R_cv->ego = R_waymo @ _CAM_FORWARD_X.
    rec = [
        ("FRONT", 1920, 1280, (2055.556149361639, 2055.556149361639, 939.6574698861468, 641.0721821943271),
         (0.9998926849887427, -0.005993208400016058, 0.0133678704017097, 1.5389142447125008,
          0.006042236521329663, 0.9999751560547995, -0.003630241176497072, -0.02363394083934774,
          -0.013345781499156929, 0.003710623431877962, 0.999904056092345, 2.115270572975561)),
        ("FRONT_LEFT", 1920, 1280, (2063.7008688972, 2063.7008688972, 970.7315379934879, 639.9082229848484),
         (0.7163508489464225, -0.6976495294008019, 0.011251459486630241, 1.492930189258495,
          0.6976096514642995, 0.7164356249377603, 0.007795479709391459, 0.09192224912318936,
          -0.01349945915947628, 0.0022648282231656253, 0.9999063131891514, 2.1152105284507554)),
        ("FRONT_RIGHT", 1920, 1280, (2056.0892196793116, 2056.0892196793116, 935.743715862858, 624.4064324983569),
         (0.716582596758835, 0.6975019454936628, -0.000646571666883216, 1.490324906589904,
          -0.6974986018023605, 0.71657554968999, -0.0038964176163232226, -0.09385927001229258,
          -0.002254441420230414, 0.003243087887177829, 0.9999921999069986, 2.1154927516413125)),
        ("SIDE_LEFT", 1920, 886, (2066.834902319412, 2066.834902319412, 952.8608233319966, 249.49859488407833),
         (0.0012964074354981448, -0.9999536359093453, 0.009541769198720481, 1.4314958432756546,
          0.9997854749192748, 0.0014933173193322094, 0.020658512623705133, 0.11128578863910166,
          -0.020671803699754576, 0.009512940400541162, 0.9997410567225569, 2.115330824237742)),
        ("SIDE_RIGHT", 1920, 886, (2054.797701053215, 2054.797701053215, 972.7435431831157, 242.4987260630087),
         (-0.00192725729868321, 0.9999977777956348, -0.000854449001917361, 1.428371747589099,
          -0.9999943442124861, -0.0019296044058050511, -0.00275466329645372, -0.11149205023810704,
          -0.002756305923587554, 0.0008491352243918596, 0.9999958408648639, 2.1156692490324467)),
    ]
    cams = []
    for n, w, h, (fu, fv, cu, cv), ext in rec:
        T = np.asarray(ext, dtype=np.float64).reshape(3, 4)  # [3, 4] Waymo camera -> vehicle
        cams.append(CameraSpec(n, w, h, K_of(fu, fv, cu, cv), pose(T[:, :3] @ _CAM_FORWARD_X, T[:, 3])))
    return Rig("waymo", cams, _lidar(*_LIDAR_TOP))


_BUILDERS = {"nuscenes": _nuscenes, "lyft": _lyft, "waymo": _waymo}
RIGS: tuple[str, ...] = tuple(_BUILDERS)


def get_rig(name: str) -> Rig:
    """The native-resolution rig ``name`` (one of :data:`RIGS`); use ``.scaled(s)`` for smaller images."""
    if not isinstance(name, str) or name not in _BUILDERS:
        raise ValueError(f"unknown rig {name!r}; known rigs: {', '.join(RIGS)}")
    return _BUILDERS[name]()


def rig_digest(name: str) -> str:
    """A short digest of rig ``name``'s camera and LiDAR specs (sizes, intrinsics, poses): names a rendered set."""
    import hashlib

    r = get_rig(name)
    h = hashlib.sha256()
    for cam in r.cameras:
        h.update(f"{cam.name}:{cam.width}x{cam.height}".encode())
        h.update(np.ascontiguousarray(cam.intrinsics, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(cam.sensor2ego, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(r.lidar.sensor2ego, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(r.lidar.inclinations, dtype=np.float64).tobytes())
    return h.hexdigest()[:12]
