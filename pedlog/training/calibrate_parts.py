"""Fit the calibration of the detector's head and feet rows on held-out INRIA frames; record it in the model.

Why: the networks' parts regression barely follows scale, and the detection that wins is often a window somewhat
smaller than the person, so the head and feet that `Detector.detect` reports sit inside the person's true extent. On
INRIA validation positives the feet came out about 0.10 of the person's height above the soles, where the training
targets put the ankles 3/52 (0.058) above them; on KITTI the range from the feet was 25% long for it.

What: each INRIA positive (a person 96 px tall from row 32 of a 96x160 crop, centred on column 48) is padded and run
through the whole detector (cascade, refinement) without calibration. For the detection on the person (IoU >= 0.5),
the rows of the head and the feet's mid-point are compared with where the training targets put them (3/52 of the
height inside the top and the soles). Two numbers are fitted, the medians over the validation split of

    gain  = target span / detected span,
    shift = (target middle - detected middle) / detected span,

and `Detector.detect` then reports y' = mid + shift * span + gain * (y - mid) (`pedlog.detector.calibrate_parts`). They
are written into the final stage's ONNX metadata (`pedlog.part_gain`, `pedlog.part_shift`): the verifier's for the
cascade, the first stage's for `--no-verifier`. The test split is reported before and after, as a check.

    python -m pedlog.training.calibrate_parts                      # the shipped cascade: fit and print
    python -m pedlog.training.calibrate_parts --write              # ... and record it in pedlog-verifier.onnx
    python -m pedlog.training.calibrate_parts --no-verifier --write  # the first stage alone, in pedlog-mtnet.onnx
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pedlog.cli import add_verifier_options, verifier_choice
from pedlog.detector import PART_INSET, Detector, calibrate_parts
from pedlog.evaluation.common import iou_matrix
from pedlog.training import data

PAD = 40  # px of reflected border around each crop, so the person stands away from the image edge as in a scene
INRIA_TOP, INRIA_HEIGHT, INRIA_CX = 32.0, 96.0, 48.0  # the person in an INRIA 96x160 positive
MIN_PEOPLE = 20  # fewer detected people than this fit nothing


@dataclass
class PartRows:
    """Per matched person: detected head and feet-mid rows, the target rows, and the true height (px)."""

    head: np.ndarray
    feet: np.ndarray
    target_head: np.ndarray
    target_feet: np.ndarray
    height: np.ndarray
    people: int  # positives run, matched or not


def inria_part_rows(detector: Detector, images: list[np.ndarray]) -> PartRows:
    """Detect on each padded INRIA positive and collect the rows of the detection on the person."""
    top, bottom = PAD + INRIA_TOP, PAD + INRIA_TOP + INRIA_HEIGHT
    half = 0.41 * INRIA_HEIGHT / 2
    truth = np.array([[PAD + INRIA_CX - half, top, PAD + INRIA_CX + half, bottom]], np.float32)
    inset = PART_INSET * INRIA_HEIGHT
    rows: list[tuple[float, float]] = []
    for img in images:
        dets = detector.detect(cv2.copyMakeBorder(img, PAD, PAD, PAD, PAD, cv2.BORDER_REFLECT_101))
        if not len(dets):
            continue
        iou = iou_matrix(dets.xyxy, truth)[:, 0]
        best = int(np.argmax(iou))
        if iou[best] < 0.5:
            continue
        p = dets.parts[best]
        rows.append((float(p[0, 1]), float(p[1:, 1].mean())))
    arr = np.array(rows, np.float64).reshape(-1, 2)
    n = len(arr)
    return PartRows(
        arr[:, 0], arr[:, 1], np.full(n, top + inset), np.full(n, bottom - inset), np.full(n, INRIA_HEIGHT), len(images)
    )


def fit(rows: PartRows) -> tuple[float, float]:
    """Return (gain, shift): medians of the target span over the detected one, and of the middle's offset in spans."""
    span = rows.feet - rows.head
    ok = span > 0
    gain = np.median((rows.target_feet - rows.target_head)[ok] / span[ok])
    shift = np.median(((rows.target_head + rows.target_feet) / 2 - (rows.head + rows.feet) / 2)[ok] / span[ok])
    return float(gain), float(shift)


def errors(rows: PartRows, gain: float = 1.0, shift: float = 0.0) -> dict[str, float]:
    """Return median and mean head / feet row errors (detected - target) as fractions of height, after (gain, shift)."""
    parts = np.zeros((len(rows.head), 3, 2), np.float32)
    parts[:, 0, 1], parts[:, 1, 1], parts[:, 2, 1] = rows.head, rows.feet, rows.feet
    cal = calibrate_parts(parts, gain, shift)
    eh = (cal[:, 0, 1] - rows.target_head) / rows.height
    ef = (cal[:, 1, 1] - rows.target_feet) / rows.height
    return {
        "head_median": float(np.median(eh)), "feet_median": float(np.median(ef)),
        "head_mean_abs": float(np.mean(np.abs(eh))), "feet_mean_abs": float(np.mean(np.abs(ef))),
    }


def write_calibration(path: Path, gain: float, shift: float) -> None:
    """Set pedlog.part_gain / pedlog.part_shift in an ONNX model's metadata (the weights are untouched)."""
    import onnx

    m = onnx.load(str(path))
    keep = [(p.key, p.value) for p in m.metadata_props if p.key not in ("pedlog.part_gain", "pedlog.part_shift")]
    del m.metadata_props[:]
    for k, v in [*keep, ("pedlog.part_gain", f"{gain:.4f}"), ("pedlog.part_shift", f"{shift:.4f}")]:
        m.metadata_props.add(key=k, value=v)
    onnx.save(m, str(path))


def calibrate(
    root: Path, model: Path | None, verifier: Path | str | None, threshold: float = 0.5, write: bool = False
) -> list[str]:
    """Fit the calibration of a model (with its verifier) on INRIA validation; return the report lines.

    With `write`, record it in the final stage's ONNX file (the verifier's when there is one).
    """
    det = Detector(model, threshold=threshold, verifier=verifier, part_calibration=False)
    final = det.verifier if det.verifier is not None else det
    val = inria_part_rows(det, data.load_inria(root, "val"))
    test = inria_part_rows(det, data.load_inria(root, "test"))
    if len(val.head) < MIN_PEOPLE:
        return [f"{det.name}: only {len(val.head)} of {val.people} INRIA validation people detected; no calibration fitted"]
    gain, shift = fit(val)
    lines = [
        f"{det.name}: INRIA validation {len(val.head)} of {val.people} people detected, test {len(test.head)} of {test.people}",
        "row error (detected - training target) / height, median; feet = the feet's mid-point",
        _line("validation, uncalibrated", errors(val)),
        _line("test, uncalibrated", errors(test)),
        f"fitted on validation: gain {gain:.4f}, shift {shift:+.4f}",
        _line("test, calibrated", errors(test, gain, shift)),
    ]
    if write:
        write_calibration(final.path, gain, shift)
        lines.append(f"written to {final.path} (pedlog.part_gain, pedlog.part_shift)")
    return lines


def _line(name: str, e: dict[str, float]) -> str:
    return (
        f"{name:<28} head {e['head_median']:+.3f} (mean |e| {e['head_mean_abs']:.3f})   "
        f"feet {e['feet_median']:+.3f} (mean |e| {e['feet_mean_abs']:.3f})"
    )


def main(argv: list[str] | None = None) -> int:
    """Fit, print, and with --write record the calibration."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=data.default_data_root())
    ap.add_argument("--model", type=Path, default=None, help="first stage (default: the shipped one)")
    add_verifier_options(ap)
    ap.add_argument("--threshold", type=float, default=0.5, help="detection threshold while fitting (default 0.5)")
    ap.add_argument("--write", action="store_true", help="record the fit in the final stage's ONNX metadata")
    args = ap.parse_args(argv)
    for line in calibrate(args.data, args.model, verifier_choice(args), args.threshold, args.write):
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
