"""Fit the calibration of the detector's final score on full-frame validation detections; record it in the model.

Why: the verifier's temperature is fitted on windows (a few per cent of them positives, most negatives easy), so on
driving frames every detection it reports scores 0.99-1.00 and `--detector-threshold` has no usable range (issue
16). What a reviewer needs is a score that means "about this share of detections like this one are pedestrians".

What: the whole detector (cascade, refinement, no ground plane, threshold 0.05; with `--score-source refined`, the
default since session 11, each detection scored by its refinement windows: pedlog.perception.detector) runs over
validation frames: CamVid's validation sequence 0006R0 at 2x (its mask truth: pedlog.evaluation.common.load_camvid).
Each detection >= 40 px is matched (IoU 0.5; detections on groups, cyclists and unlabelled pixels are ignored), and
a logistic regression of "is a pedestrian" on z = logit(s), s the final stage's own score, gives

    reported = sigmoid(slope * z + offset)                      (Platt 1999; monotonic, so ranking is unchanged)

or, where it calibrates better, an isotonic (pool-adjacent-violators) map of z, interpolated. The expected calibration
error (10 equal-width bins) is reported cross-fitted: the fit on the first half of the frames is scored on the second
half and the reverse, so the figure is not the fit's own data; the method with the lower figure is kept. The default
threshold is the reported score that maximises F1 on the validation detections. `--write` records the map and that
threshold in the final stage's ONNX metadata (pedlog.score_slope and pedlog.score_offset, or pedlog.score_table; and
pedlog.operating_threshold), with the score they belong to (pedlog.score_source).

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
from pedlog.perception.contract import SCORE_SOURCES, logit, sigmoid, table_score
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


def fit_platt(raw: np.ndarray, label: np.ndarray, ridge: float = 1e-3) -> tuple[float, float]:
    """Fit P(pedestrian) = sigmoid(a * logit(raw) + b) by damped Newton steps on the log-loss; return (a, b)."""
    z = logit(raw)
    x = np.stack([z, np.ones_like(z)], axis=1)
    y = np.asarray(label, np.float64)

    def loss(w: np.ndarray) -> float:
        t = x @ w
        return float(np.sum(np.logaddexp(0.0, t) - y * t) + 0.5 * ridge * w @ w)

    prior = float(np.clip(y.mean(), 1e-3, 1 - 1e-3)) if len(y) else 0.5
    w = np.array([0.0, np.log(prior / (1 - prior))])  # start from the base rate: Newton from far away overshoots
    for _ in range(100):
        p = sigmoid(x @ w)
        grad = x.T @ (p - y) + ridge * w
        hess = (x * (p * (1 - p))[:, None]).T @ x + ridge * np.eye(2)
        step = np.linalg.solve(hess, grad)
        t, before = 1.0, loss(w)
        while loss(w - t * step) > before and t > 1e-6:  # halve until the loss falls
            t /= 2
        w = w - t * step
        if np.abs(t * step).max() < 1e-9:
            break
    a, b = float(w[0]), float(w[1])
    if a <= 0:  # a score that does not rank at all: keep the identity rather than invert it
        return 1.0, 0.0
    return a, b


def fit_isotonic(raw: np.ndarray, label: np.ndarray, floor: float = 0.005) -> tuple[tuple[float, float], ...]:
    """Fit a monotonic map logit(raw) -> P(pedestrian) by pool-adjacent-violators; return its table of block means.

    Each block's (mean logit, share true) is a point; shares are kept inside [floor, 1 - floor] and made strictly
    increasing (by a hair where PAV leaves equal neighbours), so the map interpolated between them never ties two
    scores that the network ranked apart.
    """
    order = np.argsort(logit(raw), kind="stable")
    z, y = logit(raw)[order], label[order].astype(np.float64)
    blocks: list[list[float]] = []  # [sum z, sum y, count]
    for zi, yi in zip(z, y, strict=True):
        blocks.append([zi, yi, 1.0])
        while len(blocks) > 1 and blocks[-2][1] / blocks[-2][2] >= blocks[-1][1] / blocks[-1][2]:
            b = blocks.pop()
            blocks[-1] = [blocks[-1][0] + b[0], blocks[-1][1] + b[1], blocks[-1][2] + b[2]]
    zs = np.array([b[0] / b[2] for b in blocks])
    ps = np.clip(np.array([b[1] / b[2] for b in blocks]), floor, 1 - floor)
    for i in range(1, len(ps)):
        ps[i] = max(ps[i], ps[i - 1] + 1e-4)
        zs[i] = max(zs[i], zs[i - 1] + 1e-4)
    if len(zs) == 1:
        zs, ps = np.r_[zs - 1, zs + 1], np.r_[ps, ps + 1e-4]
    ps = np.minimum(ps, 1 - floor / 2)
    return tuple((float(a), float(b)) for a, b in zip(zs, ps, strict=True))


def apply(raw: np.ndarray, a: float, b: float) -> np.ndarray:
    """Return the Platt-calibrated scores."""
    return sigmoid(a * logit(raw) + b)


def apply_table(raw: np.ndarray, table: tuple[tuple[float, float], ...]) -> np.ndarray:
    """Return the table-calibrated scores (as pedlog.perception.detector.Detector.calibrated maps them)."""
    return table_score(logit(raw), table)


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


CALIBRATION_KEYS = ("pedlog.score_slope", "pedlog.score_offset", "pedlog.score_table", "pedlog.operating_threshold",
                    "pedlog.score_source")


def write_calibration(path: Path, fit: Calibration, *, source: str) -> None:
    """Record a calibration, its threshold and the score it maps (`source`, SCORE_SOURCES) in an ONNX model's metadata.

    The weights are untouched. `source` has no default: a calibration fitted on one score and recorded as the other
    would make the detector map the wrong score (the CLI's default is "refined", the shipped cascade's).
    """
    if source not in SCORE_SOURCES:
        msg = f"score source {source!r} is not one of {', '.join(SCORE_SOURCES)}"
        raise ValueError(msg)
    import onnx  # training extra

    m = onnx.load(str(path))
    keep = [(p.key, p.value) for p in m.metadata_props if p.key not in CALIBRATION_KEYS]
    if fit.method == "isotonic":
        new = [("pedlog.score_table", json.dumps([[round(z, 5), round(p, 5)] for z, p in fit.table]))]
    else:
        new = [("pedlog.score_slope", f"{fit.slope:.6f}"), ("pedlog.score_offset", f"{fit.offset:.6f}")]
    del m.metadata_props[:]
    for k, v in [*keep, *new, ("pedlog.operating_threshold", f"{fit.threshold:.6f}"), ("pedlog.score_source", source)]:
        m.metadata_props.add(key=k, value=v)
    onnx.save(m, str(path))


@dataclass
class Calibration:
    """A fitted score calibration: its method (platt / isotonic), parameters and the default threshold."""

    method: str
    slope: float
    offset: float
    table: tuple[tuple[float, float], ...]
    threshold: float

    def apply(self, raw: np.ndarray) -> np.ndarray:
        """Return the calibrated scores."""
        return apply_table(raw, self.table) if self.method == "isotonic" else apply(raw, self.slope, self.offset)


def _fit(method: str, raw: np.ndarray, label: np.ndarray) -> Calibration:
    if method == "isotonic":
        return Calibration(method, 1.0, 0.0, fit_isotonic(raw, label), 0.5)
    a, b = fit_platt(raw, label)
    return Calibration(method, a, b, (), 0.5)


def report(s: Scored) -> tuple[dict[str, object], Calibration]:
    """Fit both methods, cross-fit each one's ECE over the two halves of the frames, keep the lower; report it.

    The choice between Platt and isotonic is made here, on the validation detections' cross-fitted ECE.
    """
    half = s.frame < s.n_frames // 2
    _, ece_raw = reliability(np.asarray(s.raw, np.float64), s.label)
    out: dict[str, object] = {
        "detections": len(s.raw), "true": int(s.label.sum()), "people": s.n_truth, "frames": s.n_frames,
        "ece_raw": ece_raw, "raw_score_range": [float(s.raw.min()), float(s.raw.max())] if len(s.raw) else [],
    }
    best: tuple[float, str, list[dict[str, float]]] | None = None
    for method in ("platt", "isotonic"):
        cross = np.zeros(len(s.raw))
        for part in (half, ~half):
            cross[part] = _fit(method, s.raw[~part], s.label[~part]).apply(s.raw[part])
        table, ece = reliability(cross, s.label)
        out[f"ece_cross_fitted_{method}"] = ece
        if best is None or ece < best[0]:
            best = (ece, method, table)
    assert best is not None
    fit = _fit(best[1], s.raw, s.label)
    thr, prec, rec = best_f1_threshold(fit.apply(s.raw), s.label, s.n_truth)
    fit.threshold = thr
    out.update({
        "method": fit.method, "slope": fit.slope, "offset": fit.offset, "table": fit.table,
        "ece_cross_fitted": best[0], "reliability_cross_fitted": best[2],
        "threshold": thr, "precision_at_threshold": prec, "recall_at_threshold": rec,
    })
    return out, fit


def main(argv: list[str] | None = None) -> int:
    """Fit, print and optionally record the score calibration."""
    ap = argparse.ArgumentParser(prog="python -m pedlog.training.calibrate_scores", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=loaders.default_data_root())
    ap.add_argument("--model", type=Path, default=None, help="first stage (default: the shipped one)")
    ap.add_argument("--sequences", nargs="+", default=["0006R0"], help="CamVid validation sequences")
    ap.add_argument("--write", action="store_true", help="record the fit in the final stage's ONNX metadata")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--score-source", choices=SCORE_SOURCES, default="refined",
                    help="the score to calibrate: the proposal window's (window) or the refinement windows' (refined), "
                         "the shipped cascade's since session 11; recorded as pedlog.score_source")
    add_verifier_options(ap, evaluation=True)
    args = ap.parse_args(argv)
    det = Detector(args.model, threshold=0.05, verifier=verifier_choice(args), score_calibration=False,
                   rescore=args.score_source == "refined")
    frames = load_camvid(args.data / "camvid", tuple(args.sequences), 2.0, MIN_HEIGHT)
    scored = collect(det, frames)
    out, fit = report(scored)
    thr = fit.threshold
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"{out['detections']} validation detections ({out['true']} on {out['people']} people, "
              f"{out['frames']} frames); raw scores {out['raw_score_range']}")
        print(f"ECE raw {out['ece_raw']:.3f}; cross-fitted: Platt {out['ece_cross_fitted_platt']:.3f}, isotonic "
              f"{out['ece_cross_fitted_isotonic']:.3f}; kept {fit.method}")
        if fit.method == "platt":
            print(f"reported = sigmoid({fit.slope:.4f} * logit(s) + {fit.offset:+.4f})")
        else:
            print("reported = interpolation of [logit(s), share true]: " + ", ".join(f"[{z:.2f}, {p:.3f}]" for z, p in fit.table))
        print("bin        n  mean score  share true")
        for r in out["reliability_cross_fitted"]:  # type: ignore[union-attr]
            print(f"{r['bin']:<8} {r['n']:>4} {r['mean_score']:>10.3f} {r['share_true']:>11.3f}")
        print(f"default threshold (max F1 on validation): {thr:.3f} (precision {out['precision_at_threshold']:.3f}, "
              f"recall {out['recall_at_threshold']:.3f})")
    if args.write:
        final = det.verifier.path if det.verifier is not None else det.path
        write_calibration(final, fit, source=args.score_source)
        print(f"recorded in {final}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
