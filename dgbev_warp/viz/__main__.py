"""``python -m dgbev_warp.viz RUN_DIR [--samples 4] [--out DIR] [--score-thr S] [--domain NAME]``

Reads every ``RUN_DIR/predictions/<domain>.pt`` (see :mod:`dgbev_warp.viz.io`) and writes, for the first ``--samples``
samples of each domain, one PNG per camera (original image with projected GT boxes in green and predictions in red)
and one BEV PNG, under ``OUT/<domain>/`` (default ``OUT = RUN_DIR/viz``). Which predictions: with ``--score-thr S``
those with score >= S; by default the sample's K highest-scoring ones, K = its number of GT boxes (at least 1), so
that a weak model's boxes (a smoke run scores below any fixed threshold) are shown too; the BEV title says which.
A camera whose image file is missing is skipped with a message; the BEV plot is still written.

Convention: boxes in the ego frame; intrinsics refer to the original image (see dgbev_warp.viz.draw).
"""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np

from dgbev_warp.viz.draw import GT_COLOR, PRED_COLOR, draw_bev, draw_boxes_on_image
from dgbev_warp.viz.io import load_predictions


def _np(boxes: dict, keep: np.ndarray | None = None) -> dict:
    out = {k: np.asarray(boxes[k], np.float64) for k in ("centers", "sizes", "yaws")}
    if "scores" in boxes:
        out["scores"] = np.asarray(boxes["scores"], np.float64)
    if keep is not None:
        out = {k: v[keep] for k, v in out.items()}
    return out


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def select_predictions(pred: dict, gt: dict, score_thr: float | None) -> tuple[dict, str]:
    """The predictions to draw (module docstring) and a caption saying which."""
    p, n_gt = _np(pred), len(np.asarray(gt["centers"]).reshape(-1, 3))
    if "scores" not in p:
        return p, "all predictions"
    if score_thr is not None:
        if isinstance(score_thr, bool) or not isinstance(score_thr, (int, float)) or not 0.0 <= score_thr <= 1.0:
            raise ValueError(f"score_thr must be a number in [0, 1] (or None: the top K), got {score_thr!r}")
        return _np(pred, p["scores"] >= score_thr), f"score >= {score_thr}"
    k = max(1, n_gt)
    keep = np.argsort(-p["scores"], kind="stable")[:k]
    low = f", lowest {p['scores'][keep].min():.2f}" if keep.size else ""
    return _np(pred, keep), f"top {k} by score{low}"


def render_sample(pred: dict, gt: dict, meta: dict, out_dir: Path, prefix: str, score_thr: float | None = None,
                  max_range: float = 50.0) -> list[Path]:
    """Camera PNGs and a BEV PNG for one sample; returns the written paths. ``score_thr``: see the module
    docstring (None: the top K by score)."""
    import cv2

    from dgbev_warp.data.sample import CameraFrame

    p, which = select_predictions(pred, gt, score_thr)
    g = _np(gt)
    written = []
    out_dir.mkdir(parents=True, exist_ok=True)
    for cam in meta.get("cameras", []):
        frame = CameraFrame(name=cam["name"], image_path=Path(cam["image_path"]),
                            intrinsics=np.asarray(cam["intrinsics"], np.float64),
                            sensor2ego=np.asarray(cam["sensor2ego"], np.float64), timestamp=0,
                            width=int(cam.get("width", 0)), height=int(cam.get("height", 0)))
        try:
            img = frame.load_image()
        except (FileNotFoundError, ValueError) as exc:
            print(f"viz: skipping {prefix} {frame.name}: {exc}", file=sys.stderr)
            continue
        draw_boxes_on_image(img, p["centers"], p["sizes"], p["yaws"], frame.intrinsics, frame.sensor2ego, PRED_COLOR)
        draw_boxes_on_image(img, g["centers"], g["sizes"], g["yaws"], frame.intrinsics, frame.sensor2ego, GT_COLOR)
        path = out_dir / f"{prefix}_{_safe(frame.name)}.png"
        if not cv2.imwrite(str(path), img[:, :, ::-1]):
            raise OSError(f"could not write {path}")
        written.append(path)
    written.append(draw_bev(out_dir / f"{prefix}_bev.png", g, p, max_range=max_range,
                            title=f"{meta['sample_token']}  (GT green, pred red: {which})"))
    return written


def render_file(pred_file: Path, out_dir: Path, samples: int = 4, score_thr: float | None = None) -> list[Path]:
    data = load_predictions(pred_file)
    written = []
    n = min(samples, len(data["samples_meta"]))
    for i in range(n):
        meta = data["samples_meta"][i]
        prefix = f"{i:04d}_{_safe(meta['sample_token'])}"
        written += render_sample(data["predictions"][i], data["ground_truth"][i], meta, out_dir, prefix, score_thr)
    return written


def _score(text: str) -> float:
    """--score-thr: a score in [0, 1] (NaN would draw nothing)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a score in [0, 1], got {text!r}") from None
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"must be a score in [0, 1], got {text!r}")
    return v


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dgbev_warp.viz", description=__doc__.split("\n\n")[1])
    ap.add_argument("run_dir", type=Path, help="training run directory holding predictions/<domain>.pt")
    ap.add_argument("--samples", type=int, default=4, help="samples to draw per domain (default 4)")
    ap.add_argument("--out", type=Path, default=None, help="output directory (default RUN_DIR/viz)")
    ap.add_argument("--score-thr", type=_score, default=None,
                    help="draw predictions with score >= this (default: each sample's K best, K = its GT box count)")
    ap.add_argument("--domain", action="append", default=None, help="only these domains (repeatable)")
    args = ap.parse_args(argv)
    if args.samples < 1:
        ap.error("--samples must be >= 1")
    pred_dir = args.run_dir / "predictions"
    files = sorted(pred_dir.glob("*.pt"))
    if args.domain:
        files = [f for f in files if f.stem in set(args.domain)]
    if not files:
        ap.error(f"no predictions files found in {pred_dir}" + (f" for domains {args.domain}" if args.domain else ""))
    out = args.out if args.out is not None else args.run_dir / "viz"
    for f in files:
        try:
            written = render_file(f, out / f.stem, args.samples, args.score_thr)
        except (ValueError, OSError) as exc:  # a damaged or hand-edited predictions file, named by load_predictions
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(f"{f.stem}: wrote {len(written)} images to {out / f.stem}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
