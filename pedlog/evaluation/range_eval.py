"""Range accuracy on KITTI-format data: flat-ground, height-prior and fused range against the labels' 3D positions.

    python -m pedlog.evaluation.range_eval --kitti DIR [--detections FILE | --use-labels] [--json]

Truth: range = hypot(x, z) of a Pedestrian label's location (the bottom centre of its 3D box in camera coordinates).
Camera: fx = P2[0,0], cx = P2[0,2], fy = P2[1,1], cy = P2[1,2], mounted 1.65 m above the road with pitch 0 (KITTI's
nominal rig). Pedestrians with a true range of 5-30 m are scored, by distance band.

- Label boxes: the feet are the bottom centre of the 2D box (the soles), the head is the top centre (the top of the
  head), so the ankle and head-point offsets are 0.
- Detector boxes (when pedlog.perception.detector and its model are available, or from --detections): matched one to one to the
  pedestrian labels at IoU >= 0.5 (Hungarian), with the detector's head point and ankles and their usual offsets.
  --detections FILE is JSON: {"000000": [{"xyxy": [x1, y1, x2, y2], "score": s, "parts": [[hx, hy], [lx, ly],
  [rx, ry]]}, ...], ...} keyed by image stem. --use-labels scores the label boxes only.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from pedlog.cmdline import add_verifier_options, verifier_choice
from pedlog.errors import InputError, PedlogError
from pedlog.evaluation.common import kitti_label_lines, read_kitti_calib
from pedlog.perception.boxes import iou_matrix
from pedlog.perception.geometry import ANKLE_HEIGHT_M, HEAD_POINT_BELOW_TOP_M, estimate_range
from pedlog.types import CameraModel, Detections, Mounting

KITTI_HEIGHT_M = 1.65
BANDS = ((5.0, 10.0), (10.0, 15.0), (15.0, 20.0), (20.0, 30.0), (5.0, 30.0))
ESTIMATES = ("ground", "height", "fused")
MATCH_IOU = 0.5


@dataclass
class KittiFrame:
    """One labelled image: its path, size, camera and pedestrian labels (boxes (n, 4) px, true ranges (n,) m)."""

    stem: str
    image: Path
    size: tuple[int, int]  # (width, height)
    camera: CameraModel
    boxes: np.ndarray
    ranges: np.ndarray


def _read_pedestrians(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Return the Pedestrian boxes (n, 4) and true ranges hypot(x, z) (n,) of a KITTI label_2 file."""
    boxes, ranges = [], []
    for n, line, f in kitti_label_lines(path):
        if f[0] != "Pedestrian":
            continue
        if len(f) < 15:
            msg = f"{path}:{n}: a KITTI label line needs 15 fields (type ... x1 y1 x2 y2 h w l x y z ry), got {len(f)}"
            raise InputError(msg)
        try:
            box = [float(v) for v in f[4:8]]
            x, z = float(f[11]), float(f[13])
        except ValueError as err:
            msg = f"{path}:{n}: a box or location field is not a number: {line.strip()!r}"
            raise InputError(msg) from err
        boxes.append(box)
        ranges.append(math.hypot(x, z))
    return np.array(boxes, dtype=np.float64).reshape(-1, 4), np.array(ranges, dtype=np.float64)


def load_frames(root: Path) -> list[KittiFrame]:
    """Load the labelled frames of a KITTI-format folder (image_2/, label_2/, calib/)."""
    for sub in ("image_2", "label_2", "calib"):
        if not (root / sub).is_dir():
            msg = f"{root}: no {sub}/ folder; --kitti needs a KITTI object folder with image_2/, label_2/ and calib/"
            raise InputError(msg)
    frames = []
    for label in sorted((root / "label_2").glob("*.txt")):
        stem = label.stem
        image = next((p for e in (".png", ".jpg", ".jpeg") if (p := root / "image_2" / (stem + e)).exists()), None)
        if image is None:
            msg = f"{label}: no image {stem}.png or {stem}.jpg in {root / 'image_2'}"
            raise InputError(msg)
        calib = root / "calib" / f"{stem}.txt"
        p2 = read_kitti_calib(calib)
        gray = cv2.imread(str(image), cv2.IMREAD_GRAYSCALE)  # only the size is needed here
        if gray is None:
            msg = f"{image}: not a readable image"
            raise InputError(msg)
        size = (int(gray.shape[1]), int(gray.shape[0]))
        camera = CameraModel(
            width=size[0],
            height=size[1],
            fx=float(p2[0, 0]),
            fy=float(p2[1, 1]),
            cx=float(p2[0, 2]),
            cy=float(p2[1, 2]),
            source=str(calib),
        )
        boxes, ranges = _read_pedestrians(label)
        frames.append(KittiFrame(stem, image, size, camera, boxes, ranges))
    if not frames:
        msg = f"{root / 'label_2'}: no label files (*.txt)"
        raise InputError(msg)
    return frames


def label_detections(boxes: np.ndarray) -> Detections:
    """Turn label boxes (n, 4) into Detections: head = top centre, both feet = bottom centre."""
    xc = (boxes[:, 0] + boxes[:, 2]) / 2
    head = np.stack([xc, boxes[:, 1]], axis=1)
    feet = np.stack([xc, boxes[:, 3]], axis=1)
    return Detections(boxes, np.ones(len(boxes)), np.stack([head, feet, feet], axis=1))


def match(det_boxes: np.ndarray, truth_boxes: np.ndarray, min_iou: float = MATCH_IOU) -> list[tuple[int, int]]:
    """Return one-to-one (detection, truth) index pairs with IoU >= min_iou, by the Hungarian method."""
    if len(det_boxes) == 0 or len(truth_boxes) == 0:
        return []
    iou = iou_matrix(det_boxes, truth_boxes)
    rows, cols = linear_sum_assignment(-iou)
    return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if iou[r, c] >= min_iou]


def _estimates(dets: Detections) -> dict[str, np.ndarray]:
    return {"ground": dets.extra["range_ground_m"], "height": dets.extra["range_height_m"], "fused": dets.range_m}


def summarise(truth: np.ndarray, est: dict[str, np.ndarray]) -> list[dict[str, object]]:
    """Return one row per distance band: count and median / mean relative error of each estimate."""
    rows = []
    for lo, hi in BANDS:
        sel = (truth >= lo) & (truth < hi)
        row: dict[str, object] = {"band": f"{lo:g}-{hi:g} m", "n": int(sel.sum())}
        for name in ESTIMATES:
            rel = np.abs(est[name][sel] - truth[sel]) / truth[sel]
            ok = np.isfinite(rel)
            row[name] = {
                "n": int(ok.sum()),
                "median": float(np.median(rel[ok])) if ok.any() else math.nan,
                "mean": float(np.mean(rel[ok])) if ok.any() else math.nan,
            }
        rows.append(row)
    return rows


def evaluate_labels(frames: list[KittiFrame]) -> list[dict[str, object]]:
    """Score the range of the label boxes themselves."""
    truth, est = [], {k: [] for k in ESTIMATES}
    for fr in frames:
        dets = label_detections(fr.boxes)
        dets = estimate_range(dets, fr.camera, Mounting(KITTI_HEIGHT_M), fr.size, foot_height_m=0.0, head_offset_m=0.0)
        truth.append(fr.ranges)
        for k, v in _estimates(dets).items():
            est[k].append(v)
    return summarise(np.concatenate(truth), {k: np.concatenate(v) for k, v in est.items()})


def _load_detection_file(path: Path) -> dict[str, Detections]:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        msg = f"--detections {path}: cannot read it as JSON ({err})"
        raise InputError(msg) from err
    out = {}
    try:
        for stem, items in data.items():
            out[stem] = Detections(
                np.array([d["xyxy"] for d in items], dtype=np.float32).reshape(-1, 4),
                np.array([d.get("score", 1.0) for d in items], dtype=np.float32),
                np.array([d["parts"] for d in items], dtype=np.float32).reshape(-1, 3, 2),
            )
    except (AttributeError, KeyError, TypeError, ValueError) as err:
        msg = f"--detections {path}: expected {{stem: [{{xyxy, score, parts}}, ...]}}, failed at {err!r}"
        raise InputError(msg) from err
    return out


def run_detector(
    frames: list[KittiFrame], model: Path | None = None, threshold: float | None = None,
    verifier: Path | str | None = "auto",
) -> tuple[dict[str, Detections] | None, str]:
    """Run pedlog's detector on every frame; return (None, why) when it is not available."""
    try:
        from pedlog.perception.detector import Detector  # optional: another stage, maybe without its model here
    except ImportError as err:
        return None, f"pedlog.perception.detector not importable ({err})"
    try:
        detector = Detector(model_path=model, threshold=threshold, verifier=verifier)
    except (PedlogError, OSError) as err:
        return None, f"detector not available ({err})"
    out = {}
    for fr in frames:
        bgr = cv2.imread(str(fr.image), cv2.IMREAD_COLOR)
        out[fr.stem] = detector.detect(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    return out, f"pedlog.perception.detector {detector.name}"


def evaluate_detections(frames: list[KittiFrame], found: dict[str, Detections]) -> tuple[list[dict[str, object]], int]:
    """Score the range of detector boxes matched to the labels; return the rows and the number of labels in 5-30 m."""
    truth, est = [], {k: [] for k in ESTIMATES}
    labels_in_range = 0
    for fr in frames:
        labels_in_range += int(((fr.ranges >= 5) & (fr.ranges < 30)).sum())
        dets = found.get(fr.stem, Detections.empty())
        pairs = match(dets.xyxy, fr.boxes)
        if not pairs:
            continue
        di = [p[0] for p in pairs]
        ti = [p[1] for p in pairs]
        dets = estimate_range(
            dets[di],
            fr.camera,
            Mounting(KITTI_HEIGHT_M),
            fr.size,
            foot_height_m=ANKLE_HEIGHT_M,
            head_offset_m=HEAD_POINT_BELOW_TOP_M,
        )
        truth.append(fr.ranges[ti])
        for k, v in _estimates(dets).items():
            est[k].append(v)
    if not truth:
        return summarise(np.zeros(0), {k: np.zeros(0) for k in ESTIMATES}), labels_in_range
    return summarise(np.concatenate(truth), {k: np.concatenate(v) for k, v in est.items()}), labels_in_range


def format_table(title: str, rows: list[dict[str, object]]) -> str:
    """Return the rows as a text table: n, then median / mean relative error (%) of each estimate."""
    head = f"{'band':<10} {'n':>4}" + "".join(f" {k + ' med':>11} {k + ' mean':>12}" for k in ESTIMATES)
    lines = [title, head]
    for r in rows:
        line = f"{r['band']:<10} {r['n']:>4}"
        for k in ESTIMATES:
            v = r[k]
            line += f" {100 * v['median']:>10.1f}% {100 * v['mean']:>11.1f}%"
        lines.append(line)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Print the range accuracy tables; return the exit code."""
    ap = argparse.ArgumentParser(
        prog="python -m pedlog.evaluation.range_eval",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--kitti", type=Path, required=True, help="KITTI object folder with image_2/, label_2/, calib/")
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--detections", type=Path, help="JSON detections per image stem instead of running the detector")
    src.add_argument("--use-labels", action="store_true", help="score the label boxes only")
    ap.add_argument("--json", action="store_true", help="print JSON instead of tables")
    ap.add_argument("--model", type=Path, help="ONNX model for the detector (default: the shipped one)")
    ap.add_argument("--threshold", type=float, default=None,
                    help="detector score threshold (default: the model's operating point, as pedlog run uses it)")
    add_verifier_options(ap, evaluation=True)
    args = ap.parse_args(argv)
    try:
        frames = load_frames(args.kitti)
        result: dict[str, object] = {"frames": len(frames), "camera_height_m": KITTI_HEIGHT_M, "pitch_deg": 0.0}
        result["labels"] = evaluate_labels(frames)
        det_note = "skipped (--use-labels)"
        found = None
        if args.detections is not None:
            found, det_note = _load_detection_file(args.detections), f"--detections {args.detections}"
        elif not args.use_labels:
            t0 = time.perf_counter()
            found, det_note = run_detector(frames, args.model, args.threshold, verifier_choice(args))
            if found is not None:
                det_note += f", {time.perf_counter() - t0:.1f} s for {len(frames)} frames"
        result["detector_source"] = det_note
        if found is not None:
            rows, n_labels = evaluate_detections(frames, found)
            result["detector"] = rows
            result["detector_labels_5_30m"] = n_labels
    except PedlogError as err:
        print(f"pedlog: {err}", file=sys.stderr)
        return err.exit_code
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"KITTI {args.kitti}: {len(frames)} frames, camera {KITTI_HEIGHT_M} m above the road, pitch 0")
    print("relative range error |estimate - hypot(x, z)| / hypot(x, z), pedestrians by true range\n")
    print(format_table("label boxes (feet = bottom centre, head = top centre)", result["labels"]))
    print()
    if "detector" in result:
        title = f"detector boxes matched at IoU >= {MATCH_IOU} ({det_note}); labels in 5-30 m: "
        print(format_table(title + str(result["detector_labels_5_30m"]), result["detector"]))
    else:
        print(f"detector: {det_note}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
