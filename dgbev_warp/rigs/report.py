"""``python -m dgbev_warp.rigs show RIG [--against RIG] [--source RIG] [--png PATH]``: a rig report.

Per camera: the focal length in pixels of the paper's 704-wide input (``fx · 704 / W``), its DIFL pseudo-domain
class under the source rig's thresholds (``#{k : t_k ≤ f}``, as ``dg.difl.pseudo_domain_labels``), mount height,
yaw, pitch and horizontal field of view; then the blind sectors around the car within 50 m; and a top-down PNG of
the camera frusta over a 50 m circle (a second rig drawn dashed with ``--against``).

Convention:
    * yaw: heading of the optical axis about ego +z from +x (left positive); pitch: positive looks down (the angle of
      the optical axis below the horizontal); both in degrees.
    * horizontal field of view: the angle between the rays through the image's left and right borders at the
      principal row, ``atan((cx + 0.5) / fx) + atan((W - 0.5 - cx) / fx)`` (pixel centres are integers).
    * coverage (horizontal): an azimuth ``a`` (about the ego origin, counter-clockwise from ego +x, steps of
      :data:`AZIMUTH_STEP_DEG`) is covered when at every range ``r`` of :data:`RANGES` (5 to 50 m) some camera sees
      the point ``(r cos a, r sin a, z_cam)`` at that camera's own mount height, i.e. the point projects into its
      image with positive depth (the vertical field of view enters only through pitch and roll); a blind sector
      is a maximal run of uncovered azimuths, reported as its first and last azimuth and its width
      (``count · step``).
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from ..constants import REFERENCE_WIDTH

AZIMUTH_STEP_DEG = 0.5
RANGES = np.arange(5.0, 50.0 + 1e-9, 0.5)  # metres
REPORT_RADIUS = 50.0


def horizontal_fov_deg(cam) -> float:
    K = cam.intrinsics
    fx, cx = float(K[0, 0]), float(K[0, 2])
    return math.degrees(math.atan((cx + 0.5) / fx) + math.atan((cam.width - 0.5 - cx) / fx))


def pitch_deg(cam) -> float:
    """Angle of the optical axis below the horizontal (positive = looking down)."""
    f = cam.sensor2ego[:3, 2]
    return math.degrees(math.asin(max(-1.0, min(1.0, -float(f[2])))))


def focal_704(cam) -> float:
    return float(cam.intrinsics[0, 0]) * REFERENCE_WIDTH / cam.width


def pseudo_domain(f: float, thresholds) -> int:
    return int(sum(1 for t in thresholds if t <= f))


def coverage(rig, step_deg: float = AZIMUTH_STEP_DEG) -> tuple[np.ndarray, np.ndarray]:
    """``(azimuths [A] degrees in [0, 360), covered [A] bool)`` (module docstring)."""
    from .rig import centres_in_camera

    az = np.arange(0.0, 360.0, step_deg)  # [A]
    a = np.radians(az)
    xy = np.stack([np.cos(a)[:, None] * RANGES[None], np.sin(a)[:, None] * RANGES[None]], -1).reshape(-1, 2)
    seen = np.zeros(len(xy), bool)  # [A*R]
    for cam in rig.cameras:
        pts = np.concatenate([xy, np.full((len(xy), 1), cam.mount_height)], 1)  # [A*R, 3] at the camera's height
        seen |= centres_in_camera(pts, cam.intrinsics, cam.sensor2ego, cam.width, cam.height)
    return az, seen.reshape(len(a), len(RANGES)).all(1)


def blind_sectors(rig, step_deg: float = AZIMUTH_STEP_DEG) -> list[tuple[float, float, float]]:
    """``[(first, last, width)]`` degrees of each blind sector; a sector across 0° is one sector
    (``first > last``); the whole circle blind is ``(0, 360 - step, 360)``."""
    az, cov = coverage(rig, step_deg)
    if not cov.any():
        return [(0.0, 360.0 - step_deg, 360.0)]
    start = int(np.argmax(cov))  # a covered azimuth: runs are cut there, so a run across 0 deg stays whole
    order = (np.arange(len(az)) + start) % len(az)
    out, run = [], []
    for i in order:
        if not cov[i]:
            run.append(i)
        elif run:
            out.append((float(az[run[0]]), float(az[run[-1]]), len(run) * step_deg))
            run = []
    if run:
        out.append((float(az[run[0]]), float(az[run[-1]]), len(run) * step_deg))
    return sorted(out)


def camera_rows(rig, thresholds) -> list[dict]:
    rows = []
    for cam in rig.cameras:
        f = focal_704(cam)
        rows.append({"camera": cam.name, "size": f"{cam.width}x{cam.height}", "f704": f,
                     "class": pseudo_domain(f, thresholds), "height": cam.mount_height,
                     "yaw": math.degrees(cam.yaw), "pitch": pitch_deg(cam), "hfov": horizontal_fov_deg(cam)})
    return rows


def report_text(rig, source) -> str:
    th = source.training.difl_thresholds
    lines = [f"rig {rig.name}: {len(rig.cameras)} cameras, format {rig.format}; pseudo-domain classes under "
             f"{source.name}'s DIFL thresholds {list(th)} (0..{len(th)})",
             f"{'camera':<20} {'size':>10} {'f@704':>7} {'class':>5} {'height':>6} {'yaw':>7} {'pitch':>6} "
             f"{'hfov':>6}"]
    for r in camera_rows(rig, th):
        lines.append(f"{r['camera']:<20} {r['size']:>10} {r['f704']:7.1f} {r['class']:>5d} {r['height']:6.2f} "
                     f"{r['yaw']:7.1f} {r['pitch']:6.1f} {r['hfov']:6.1f}")
    sec = blind_sectors(rig)
    if sec:
        txt = ", ".join(f"{a:.1f}..{b:.1f} deg ({w:.1f} deg)" for a, b, w in sec)
        lines.append(f"blind sectors within {REPORT_RADIUS:g} m (azimuth from ego +x, left positive): {txt}")
    else:
        lines.append(f"blind sectors within {REPORT_RADIUS:g} m: none (every azimuth seen from 5 to 50 m)")
    s = rig.training
    lines.append(f"training settings: input {s.input_size[1]}x{s.input_size[0]}, resize offsets {list(s.resize_delta)}"
                 f" at native width {rig.native_width}, IDD bins {list(s.idd_depth_range)}, DIFL thresholds "
                 f"{list(s.difl_thresholds)}" + (f" (from the rig file: {', '.join(rig.given_settings)})"
                                                 if rig.given_settings else " (all derived from the cameras)"))
    return "\n".join(lines)


def draw(rigs: list, path: Path) -> Path:
    """Top-down PNG: ego frame (x up the page, y to the left), the 50 m circle, each camera's frustum to 50 m."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 7))
    t = np.linspace(0, 2 * np.pi, 361)
    ax.plot(-REPORT_RADIUS * np.sin(t), REPORT_RADIUS * np.cos(t), color="0.6", lw=0.8)
    ax.add_patch(plt.Rectangle((-0.95, -1.0), 1.9, 4.8, color="0.3"))  # a car, rear axle at the origin
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ri, rig in enumerate(rigs):
        style = "-" if ri == 0 else "--"
        for ci, cam in enumerate(rig.cameras):
            K = cam.intrinsics
            fx, cx = float(K[0, 0]), float(K[0, 2])
            half = [math.atan((cx + 0.5) / fx), -math.atan((cam.width - 0.5 - cx) / fx)]  # left, right of the axis
            c = cam.sensor2ego[:2, 3]
            yaw = cam.yaw
            pts = [c] + [c + REPORT_RADIUS * np.array([math.cos(yaw + h), math.sin(yaw + h)]) for h in half] + [c]
            pts = np.array(pts)
            col = colours[(ci + 3 * ri) % len(colours)]
            ax.plot(-pts[:, 1], pts[:, 0], style, color=col, lw=1.2,
                    label=f"{rig.name} {cam.name}" if len(rig.cameras) <= 8 else None)
            ax.fill(-pts[:, 1], pts[:, 0], color=col, alpha=0.08 if ri == 0 else 0.0)
    ax.set_aspect("equal")
    lim = REPORT_RADIUS * 1.1
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_xlabel("-y (m, right of the car)")
    ax.set_ylabel("x (m, ahead)")
    ax.set_title(" vs ".join(r.name for r in rigs) + f": camera frusta to {REPORT_RADIUS:g} m")
    ax.legend(fontsize=7, loc="upper right")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def main(argv=None) -> int:
    from .registry import get_rig

    p = argparse.ArgumentParser(prog="python -m dgbev_warp.rigs", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("show", help="print a rig report and draw its frusta")
    s.add_argument("rig", help="a built-in rig (nuscenes, lyft, waymo) or a rig file")
    s.add_argument("--against", help="a second rig, reported and drawn dashed over the first")
    s.add_argument("--source", help="the rig whose DIFL thresholds classify the cameras (default: --against, else "
                                    "the rig itself)")
    s.add_argument("--png", type=Path, help="where to write the picture (default <rig name>_rig.png, or "
                                            "<rig>_vs_<against>_rig.png)")
    a = p.parse_args(argv)
    try:
        rig = get_rig(a.rig)
        other = get_rig(a.against) if a.against else None
        source = get_rig(a.source) if a.source else (other or rig)
    except ValueError as exc:
        raise SystemExit(f"error: {exc}")
    print(report_text(rig, source))
    if other is not None:
        print()
        print(report_text(other, source))
    png = a.png or Path(f"{rig.name}_vs_{other.name}_rig.png" if other else f"{rig.name}_rig.png")
    print(f"picture: {draw([rig] + ([other] if other else []), png)}")
    return 0
