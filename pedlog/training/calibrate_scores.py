"""Fit the calibration of the detector's final score on full-frame validation detections; record it in the model.

Why: the verifier's temperature is fitted on windows (a few per cent of them positives, most negatives easy), so on
driving frames every detection it reports scores 0.99-1.00 and `--detector-threshold` has no usable range (issue
16). What a reviewer needs is a score that means "about this share of detections like this one are pedestrians".

What: the whole detector (cascade, refinement, no ground plane, threshold 0.05) runs over validation frames: CamVid's
validation sequence 0006R0 at 2x (its mask truth: pedlog.evaluation.common.load_camvid). Each detection >= 40 px is
matched (IoU 0.5; detections on groups, cyclists and unlabelled pixels are ignored), and a logistic regression of
"is a pedestrian" on z = logit(s), s the final stage's own score, gives

    reported = sigmoid(slope * z + offset)                      (Platt 1999; monotonic, so ranking is unchanged)

The expected calibration error (10 equal-width bins) is reported cross-fitted: the fit on the first half of the frames
is scored on the second half and the reverse, so the figure is not the fit's own data. The default threshold is the
reported score that maximises F1 on the validation detections. `--write` records slope, offset and that threshold in
the final stage's ONNX metadata (pedlog.score_slope, pedlog.score_offset, pedlog.operating_threshold).

    python -m pedlog.training.calibrate_scores                 # the shipped cascade: fit and print
    python -m pedlog.training.calibrate_scores --write         # ... and record it in pedlog-verifier.onnx
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pedlog.cmdline import add_verifier_options, verifier_choice
from pedlog.datasets import loaders
from pedlog.evaluation.common import FrameTruth, load_camvid, match_frame
from pedlog.evaluation.frames import read_rgb
from pedlog.perception.detector import Detector

MIN_HEIGHT = 50.0  # px at the validation frames' scale, as the frame evaluation counts people
BINS = 10


@dataclass
class Scored:
    """Validation detections: the final stage's own score (n,), truth label (n,) 1/0, and the frame index (n,)."""

    raw: np.ndarray
    label: np.ndarray
    frame: np.ndarray
    n_truth: int
    n_frames: int


def collect(detector: Detector, frames: list[FrameTruth]) -> Scored:
    """Detect on every frame (raw scores) and label each detection by matching it to the frame's truth."""
    raw, lab, idx = [], [], []
    n_truth = 0
    for i, fr in enumerate(frames):
        img = read_rgb(fr.image, float(fr.meta.get("scale", 1.0)))  # type: ignore[arg-type]
        d = detector.detect(img)
        m = match_frame(d.xyxy, d.score, fr.boxes, fr.ignore, min_height=MIN_HEIGHT)
        keep = m.label >= 0
        raw.append(m.score[keep])
        lab.append(m.label[keep])
        idx.append(np.full(int(keep.sum()), i))
        n_truth += m.n_truth
    return Scored(np.concatenate(raw), np.concatenate(lab).astype(np.int64), np.concatenate(idx), n_truth, len(frames))


def logit(s: np.ndarray) -> np.ndarray:
    """Return log(s / (1 - s)) with s clipped off 0 and 1 (float32 scores saturate there)."""
    s = np.clip(np.asarray(s, np.float64), 1e-7, 1 - 1e-7)
    return np.log(s / (1 - s))


def fit_platt(raw: np.ndarray, label: np.ndarray, ridge: float = 1e-3) -> tuple[float, float]:
    """Fit P(pedestrian) = sigmoid(a * logit(raw) + b) by Newton's method on the log-loss; return (a, b)."""
    z = logit(raw)
    x = np.stack([z, np.ones_like(z)], axis=1)
    w = np.array([1.0, 0.0])
    for _ in range(100):
        p = 1.0 / (1.0 + np.exp(-(x @ w)))
        grad = x.T @ (p - label) + ridge * w
        hess = (x * (p * (1 - p))[:, None]).T @ x + ridge * np.eye(2)
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-9:
            break
    a, b = float(w[0]), float(w[1])
    if a <= 0:  # a score that does not rank at all: keep the identity rather than invert it
        return 1.0, 0.0
    return a, b


def apply(raw: np.ndarray, a: float, b: float) -> np.ndarray:
    """Return the calibrated scores."""
    return 1.0 / (1.0 + np.exp(-(a * logit(raw) + b)))


def reliability(p: np.ndarray, label: np.ndarray, bins: int = BINS) -> tuple[list[dict[str, float]], float]:
    """Return the reliability table (per equal-width bin: count, mean score, share true) and the ECE."""
    rows = []
    ece = 0.0
    edges = np.linspace(0, 1, bins + 1)
    for lo, hi in itertools.pairwise(edges):
        sel = (p >= lo) & ((p < hi) if hi < 1 else (p <= hi))
        n = int(sel.sum())
        if n == 0:
            continue
        conf, acc = float(p[sel].mean()), float(label[sel].mean())
        rows.append({"bin": f"{lo:.1f}-{hi:.1f}", "n": n, "mean_score": conf, "share_true": acc})
        ece += n / len(p) * abs(conf - acc)
    return rows, float(ece)


def best_f1_threshold(p: np.ndarray, label: np.ndarray, n_truth: int) -> tuple[float, float, float]:
    """Return (threshold, precision, recall) maximising F1 over the validation detections."""
    order = np.argsort(-p)
    tp = np.cumsum(label[order] == 1)
    k = np.arange(1, len(p) + 1)
    prec, rec = tp / k, tp / max(n_truth, 1)
    f1 = 2 * prec * rec / np.maximum(prec + rec, 1e-12)
    i = int(np.argmax(f1))
    return float(p[order][i]), float(prec[i]), float(rec[i])


def write_calibration(path: Path, a: float, b: float, threshold: float) -> None:
    """Set pedlog.score_slope / score_offset / operating_threshold in an ONNX model's metadata (weights untouched)."""
    import onnx  # training extra

    keys = ("pedlog.score_slope", "pedlog.score_offset", "pedlog.operating_threshold")
    m = onnx.load(str(path))
    keep = [(p.key, p.value) for p in m.metadata_props if p.key not in keys]
    del m.metadata_props[:]
    for k, v in [*keep, (keys[0], f"{a:.6f}"), (keys[1], f"{b:.6f}"), (keys[2], f"{threshold:.6f}")]:
        m.metadata_props.add(key=k, value=v)
    onnx.save(m, str(path))


def report(s: Scored) -> tuple[dict[str, object], float, float, float]:
    """Fit on all validation detections, cross-fit the ECE over the two halves; return the report, a, b, threshold."""
    a, b = fit_platt(s.raw, s.label)
    half = s.frame < s.n_frames // 2
    cross = np.zeros(len(s.raw))
    for part in (half, ~half):
        ca, cb = fit_platt(s.raw[~part], s.label[~part])
        cross[part] = apply(s.raw[part], ca, cb)
    table, ece = reliability(cross, s.label)
    _, ece_raw = reliability(np.asarray(s.raw, np.float64), s.label)
    p = apply(s.raw, a, b)
    thr, prec, rec = best_f1_threshold(p, s.label, s.n_truth)
    out = {
        "detections": len(s.raw), "true": int(s.label.sum()), "people": s.n_truth, "frames": s.n_frames,
        "slope": a, "offset": b, "ece_raw": ece_raw, "ece_cross_fitted": ece, "reliability_cross_fitted": table,
        "threshold": thr, "precision_at_threshold": prec, "recall_at_threshold": rec,
        "raw_score_range": [float(s.raw.min()), float(s.raw.max())] if len(s.raw) else [],
    }
    return out, a, b, thr


def main(argv: list[str] | None = None) -> int:
    """Fit, print and optionally record the score calibration."""
    ap = argparse.ArgumentParser(prog="python -m pedlog.training.calibrate_scores", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=loaders.default_data_root())
    ap.add_argument("--model", type=Path, default=None, help="first stage (default: the shipped one)")
    ap.add_argument("--sequences", nargs="+", default=["0006R0"], help="CamVid validation sequences")
    ap.add_argument("--write", action="store_true", help="record the fit in the final stage's ONNX metadata")
    ap.add_argument("--json", action="store_true")
    add_verifier_options(ap, evaluation=True)
    args = ap.parse_args(argv)
    det = Detector(args.model, threshold=0.05, verifier=verifier_choice(args), score_calibration=False)
    frames = load_camvid(args.data / "camvid", tuple(args.sequences), 2.0, MIN_HEIGHT)
    scored = collect(det, frames)
    out, a, b, thr = report(scored)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"{out['detections']} validation detections ({out['true']} on {out['people']} people, "
              f"{out['frames']} frames); raw scores {out['raw_score_range']}")
        print(f"reported = sigmoid({a:.4f} * logit(s) + {b:+.4f}); ECE raw {out['ece_raw']:.3f}, "
              f"calibrated (cross-fitted) {out['ece_cross_fitted']:.3f}")
        print("bin        n  mean score  share true")
        for r in out["reliability_cross_fitted"]:  # type: ignore[union-attr]
            print(f"{r['bin']:<8} {r['n']:>4} {r['mean_score']:>10.3f} {r['share_true']:>11.3f}")
        print(f"default threshold (max F1 on validation): {thr:.3f} (precision {out['precision_at_threshold']:.3f}, "
              f"recall {out['recall_at_threshold']:.3f})")
    if args.write:
        final = det.verifier.path if det.verifier is not None else det.path
        write_calibration(final, a, b, thr)
        print(f"recorded in {final}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
