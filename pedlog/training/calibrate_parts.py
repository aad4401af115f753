"""Fit the calibration of the detector's head and feet rows on held-out labelled people; record it in the model.

Why: the networks' parts regression barely follows scale, and the detection that wins is often a window somewhat
smaller than the person, so the head and feet that `Detector.detect` reports sit inside the person's true extent. On
CamVid's driving frames the feet came out about 0.06 of the person's height above where the training targets put
them (3/52, 0.058, above the soles); on KITTI the range from the feet was 25% long for it (session 3).

What: the whole detector (cascade, refinement) runs without calibration over people whose extent is known:

- `--fit-on camvid` (the default): CamVid frames of the training sequences (0001TP, 0016E5), at 1x and 2x, and their
  labelled pedestrians that stand alone and whole (a blob of class-9 pixels 1.8-4.5 times as tall as wide, >= 40 px,
  off the top and bottom edges): the mask's top is the top of the head, its bottom the soles. Driving frames, as
  pedlog's users have. The background of these sequences trained the negatives; their people never did.
- `--fit-on inria`: INRIA validation positives (a person 96 px tall from row 32 of a 96x160 crop, centred on column
  48), padded by reflection. Session 3's fit.

For the detection on each person (IoU >= 0.5), the rows of the head and the feet's mid-point are compared with where
the training targets put them (3/52 of the height inside the top and the soles). Two numbers are fitted, the medians of

    gain  = target span / detected span,
    shift = (target middle - detected middle) / detected span,

and `Detector.detect` then reports y' = mid + shift * span + gain * (y - mid) (`pedlog.perception.boxes.calibrate_parts`). They
are written into the final stage's ONNX metadata (`pedlog.part_gain`, `pedlog.part_shift`): the verifier's for the
cascade, the first stage's for `--no-verifier`. INRIA's test split and CamVid's validation and test sequences
(0006R0, Seq05VD) are reported before and after, as checks; the test sets (INRIA test, Seq05VD) only with --test.

    python -m pedlog.training.calibrate_parts                      # the shipped cascade: fit and print
    python -m pedlog.training.calibrate_parts --write              # ... and record it in pedlog-verifier.onnx
    python -m pedlog.training.calibrate_parts --no-verifier --write  # the first stage alone, in pedlog-mtnet.onnx
    python -m pedlog.training.calibrate_parts --test               # ... with the test sets: once per shipped model
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pedlog.cmdline import add_verifier_options, verifier_choice
from pedlog.datasets import loaders
from pedlog.datasets.driving import PEDESTRIAN, person_boxes
from pedlog.perception.boxes import PART_INSET, calibrate_parts, iou_matrix
from pedlog.perception.detector import Detector
from pedlog.types import Detections

PAD = 40  # px of reflected border around each crop, so the person stands away from the image edge as in a scene
INRIA_TOP, INRIA_HEIGHT, INRIA_CX = 32.0, 96.0, 48.0  # the person in an INRIA 96x160 positive
MIN_PEOPLE = 20  # fewer detected people than this fit nothing
CAMVID_PEDESTRIAN = PEDESTRIAN  # CamVid's class id of pedestrians (9)
CAMVID_MIN_HEIGHT = 40  # px at the native 480x360
CAMVID_SCALES = (1.0, 2.0)  # people 40-170 px at 1x; 2x covers the near ones of a 1242x375 or 720p frame
# CamVid sequences: people of the sequences whose background trained the negatives (their own pixels, with a margin,
# never did) fit the calibration; the validation and test sequences check it.
CAMVID_FIT = ("0001TP", "0016E5")
CAMVID_CHECK = ("0006R0", "Seq05VD")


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
        rows.extend((head, feet) for _, head, feet in _rows_on_people(dets, truth))
    arr = np.array(rows, np.float64).reshape(-1, 2)
    n = len(arr)
    return PartRows(
        arr[:, 0], arr[:, 1], np.full(n, top + inset), np.full(n, bottom - inset), np.full(n, INRIA_HEIGHT), len(images)
    )


def _rows_on_people(dets: Detections, truth: np.ndarray) -> list[tuple[int, float, float]]:
    """For each true box (n, 4) with a detection on it (the best IoU, >= 0.5): (index, head row, feet mid-point row)."""
    if not len(dets) or not len(truth):
        return []
    iou = iou_matrix(dets.xyxy, truth)
    out = []
    for j in range(len(truth)):
        best = int(np.argmax(iou[:, j]))
        if iou[best, j] >= 0.5:
            p = dets.parts[best]
            out.append((j, float(p[0, 1]), float(p[1:, 1].mean())))
    return out


def _camvid_people(label: np.ndarray) -> np.ndarray:
    """Return boxes (n, 4) of the labelled pedestrians that stand alone, whole and at least 40 px tall.

    The rule is the driving windows' (pedlog.datasets.driving.person_boxes): a blob 1.8-4.5 times as tall as wide,
    touching neither the top nor the bottom edge.
    """
    return person_boxes(label, min_px=CAMVID_MIN_HEIGHT)[0]


def camvid_part_rows(
    detector: Detector, root: Path, sequences: tuple[str, ...], scales: tuple[float, ...] = CAMVID_SCALES
) -> PartRows:
    """Detect on CamVid frames of some sequences (each frame at each scale) and collect the rows on labelled people.

    The targets are the training targets' places in the person's labelled extent: PART_INSET of its height inside the
    top of the head and the soles. Driving frames, people 40-350 px tall: the domain the calibration serves.
    """
    head, feet, t_head, t_feet, height = [], [], [], [], []
    people = 0
    for lab_path in sorted((root / "camvid" / "labels").glob("*.png")):
        if lab_path.stem.split("_")[0] not in sequences:
            continue
        label = cv2.imread(str(lab_path), cv2.IMREAD_GRAYSCALE)
        found = _camvid_people(label) if label is not None else np.zeros((0, 4), np.float32)
        if not len(found):
            continue
        bgr = cv2.imread(str(root / "camvid" / "images" / (lab_path.stem + ".jpg")))
        if bgr is None:
            continue
        for s in scales:
            img = bgr if s == 1.0 else cv2.resize(bgr, None, fx=s, fy=s, interpolation=cv2.INTER_LINEAR)
            truth = found * s
            people += len(truth)
            dets = detector.detect(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
            for j, head_y, feet_y in _rows_on_people(dets, truth):
                top, bottom = float(truth[j, 1]), float(truth[j, 3])
                h = bottom - top
                head.append(head_y)
                feet.append(feet_y)
                t_head.append(top + PART_INSET * h)
                t_feet.append(bottom - PART_INSET * h)
                height.append(h)
    a = [np.array(v, np.float64) for v in (head, feet, t_head, t_feet, height)]
    return PartRows(*a, people)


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
    root: Path,
    model: Path | None,
    verifier: Path | str | None,
    threshold: float = 0.5,
    write: bool = False,
    source: str = "camvid",
    test: bool = False,
) -> list[str]:
    """Fit the calibration of a model (with its verifier); return the report lines.

    source "camvid" fits on the people of CamVid's training sequences, "inria" on INRIA validation positives. The
    held-out checks are reported before and after: CamVid's validation sequence, and with `test` the test sets too
    (INRIA test, CamVid's test sequence). With `write`, record the fit in the final stage's ONNX file (the
    verifier's when there is one).
    """
    det = Detector(model, threshold=threshold, verifier=verifier, part_calibration=False)
    final = det.verifier if det.verifier is not None else det
    if source == "camvid":
        fit_rows, fit_name = camvid_part_rows(det, root, CAMVID_FIT), f"CamVid {'+'.join(CAMVID_FIT)}"
    elif source == "inria":
        fit_rows, fit_name = inria_part_rows(det, loaders.load_inria(root, "val")), "INRIA validation"
    else:
        msg = f"unknown calibration source {source!r}: use camvid or inria"
        raise ValueError(msg)
    if len(fit_rows.head) < MIN_PEOPLE:
        return [f"{det.name}: only {len(fit_rows.head)} of {fit_rows.people} people detected in {fit_name}; no fit"]
    # The checks are held-out people, each set on its own: CamVid 0006R0 is validation (where choices are made); the
    # test sets (INRIA test, CamVid Seq05VD: issue 16's head / feet figure on driving-frame people) only with `test`,
    # which the protocol reads once per shipped model.
    checks = {f"CamVid {CAMVID_CHECK[0]} (validation)": camvid_part_rows(det, root, CAMVID_CHECK[:1])}
    if test:
        checks["INRIA test"] = inria_part_rows(det, loaders.load_inria(root, "test"))
        checks[f"CamVid {CAMVID_CHECK[1]} (test)"] = camvid_part_rows(det, root, CAMVID_CHECK[1:])
    gain, shift = fit(fit_rows)
    lines = [
        f"{det.name}: fit on {fit_name}, {len(fit_rows.head)} of {fit_rows.people} people detected",
        "row error (detected - training target) / height, median; feet = the feet's mid-point",
        _line(f"{fit_name}, uncalibrated", errors(fit_rows)),
        f"fitted: gain {gain:.4f}, shift {shift:+.4f}",
    ]
    for name, rows in checks.items():
        if len(rows.head) == 0:
            lines.append(f"{name}: no people detected")
            continue
        lines.append(f"{name}: {len(rows.head)} of {rows.people} people detected")
        lines.append(_line(f"  {name}, uncalibrated", errors(rows)))
        lines.append(_line(f"  {name}, calibrated", errors(rows, gain, shift)))
    if write:
        write_calibration(final.path, gain, shift)
        lines.append(f"written to {final.path} (pedlog.part_gain, pedlog.part_shift)")
    return lines


def _line(name: str, e: dict[str, float]) -> str:
    return (
        f"{name:<40} head {e['head_median']:+.3f} (mean |e| {e['head_mean_abs']:.3f})   "
        f"feet {e['feet_median']:+.3f} (mean |e| {e['feet_mean_abs']:.3f})"
    )


def main(argv: list[str] | None = None) -> int:
    """Fit, print, and with --write record the calibration."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=loaders.default_data_root())
    ap.add_argument("--model", type=Path, default=None, help="first stage (default: the shipped one)")
    add_verifier_options(ap)
    ap.add_argument("--threshold", type=float, default=0.5, help="detection threshold while fitting (default 0.5)")
    ap.add_argument(
        "--fit-on",
        choices=("camvid", "inria"),
        default="camvid",
        help="people to fit on: CamVid's training sequences (driving frames, default) or INRIA validation crops",
    )
    ap.add_argument("--write", action="store_true", help="record the fit in the final stage's ONNX metadata")
    ap.add_argument("--test", action="store_true",
                    help="also report the test sets (INRIA test, CamVid Seq05VD): once per shipped model")
    args = ap.parse_args(argv)
    lines = calibrate(args.data, args.model, verifier_choice(args), args.threshold, args.write, args.fit_on, args.test)
    for line in lines:
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
