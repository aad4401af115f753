"""The fixed validation windows and what is fitted on them: the score temperature and the operating threshold.

Training reports on these windows every epoch and ends by calibrating its scores on them; export fits the same
calibration when it re-exports a checkpoint. A verifier's validation windows add the first stage's proposals on the
validation frames: what it will be asked to reject.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pedlog.datasets.loaders import NegativeFrame, PartCrop
from pedlog.datasets.window import CANONICAL, Geometry
from pedlog.datasets.windowsets import WindowSet, make_windows
from pedlog.perception.contract import Margins
from pedlog.perception.detector import Detector

VAL_PROPOSAL_SCALES = (1.0, 0.8, 1.25, 1.6)  # the validation proposals, whatever the training ones
OPERATING_FPPW = 3e-4  # the validation false-positive rate per window the default threshold is chosen at


def mine_proposals(
    model: Path, frames: list[NegativeFrame], threshold: float, scales: tuple[float, ...], limit: int,
    threads: int | None = None, geo: Geometry = CANONICAL,
) -> np.ndarray:
    """Return the windows a first-stage ONNX model proposes on person-free frames (what a verifier must reject).

    With a `geo` of some context the windows come with that many px of the frame around them, as the detector cuts
    them for a verifier that sees context.
    """
    margins = Margins(geo.context, geo.context, geo.context, geo.context)
    # The full pyramid, as when the recorded recipes mined their pools: a superset of what coarse to fine proposes.
    det = Detector(model, threshold=threshold, threads=threads, coarse_threshold=None)
    found: list[np.ndarray] = []
    for f in frames:
        h, w = f.image.shape[:2]
        for s in scales:
            size = (round(w * s), round(h * s))
            img = f.image if s == 1.0 else cv2.resize(f.image, size, interpolation=cv2.INTER_LINEAR)
            cand = det.candidates(img, with_windows=True, margins=margins)
            if cand.windows is None or not len(cand.score):
                continue
            keep = np.ones(len(cand.score), bool)
            if f.forbidden is not None:  # CamVid: drop proposals that touch a (dilated) person or cyclist
                ii = f.forbidden
                b = np.clip(cand.xyxy / s, 0, [w - 1, h - 1, w - 1, h - 1]).astype(int)
                x0, y0, x1, y1 = b[:, 0], b[:, 1], b[:, 2] + 1, b[:, 3] + 1
                inside = ii[y1, x1] - ii[y0, x1] - ii[y1, x0] + ii[y0, x0]
                keep = inside == 0
            found.append(cand.windows[keep])
    return cap_pool(np.concatenate(found) if found else np.zeros((0, geo.win_h, geo.win_w, 3), np.uint8), limit)


def cap_pool(pool: np.ndarray, limit: int) -> np.ndarray:
    """Return at most `limit` windows of a pool, a fixed random draw (seed 0) when it holds more."""
    if len(pool) > limit:
        pool = pool[np.random.default_rng(0).permutation(len(pool))[:limit]]
    return pool


def validation_windows(
    market: list[PartCrop],
    inria: list[np.ndarray],
    negatives: list[NegativeFrame],
    proposals: Path | None = None,
    proposal_threshold: float = 0.3,
    threads: int | None = None,
    geo: Geometry = CANONICAL,
) -> WindowSet:
    """Return the fixed validation windows (seed 7) that training reports on and export calibrates on.

    A verifier (`proposals`: its first-stage model) is validated on what it will see: the first stage's proposals on
    the validation frames too.
    """
    val = make_windows(market, inria, negatives, 3000, 1000, 30000, np.random.default_rng(7), n_misaligned=5000, geo=geo)
    if proposals is None:
        return val
    vhard = mine_proposals(proposals, negatives, proposal_threshold, VAL_PROPOSAL_SCALES, 20000, threads, geo)
    print(f"first-stage proposals on validation frames: {len(vhard)}", flush=True)
    return WindowSet.concat([val, WindowSet.negatives(vhard)])


def fit_temperature(logits: np.ndarray, y: np.ndarray) -> float:
    """Return the temperature minimising the validation log-loss of softmax(logits / T): (n, 2), (n,) -> T."""
    best_t, best_nll = 1.0, np.inf
    for t in np.exp(np.linspace(np.log(0.5), np.log(20.0), 60)):
        z = logits / t
        z = z - z.max(axis=1, keepdims=True)
        logp = z - np.log(np.exp(z).sum(axis=1, keepdims=True))
        nll = -float(np.mean(logp[np.arange(len(y)), y]))
        if nll < best_nll:
            best_t, best_nll = float(t), nll
    return best_t



def calibrated_scores(logits: np.ndarray, temperature: float) -> np.ndarray:
    """Return the pedestrian probability of (n, 2) logits after temperature scaling, as the shipped graph gives it."""
    z = logits / temperature
    return 1.0 / (1.0 + np.exp(-(z[:, 1] - z[:, 0])))


def operating_threshold(logits: np.ndarray, y: np.ndarray, temperature: float, fppw: float = OPERATING_FPPW) -> float:
    """Return the temperature-scaled score that lets `fppw` of the validation negatives through."""
    score = calibrated_scores(logits, temperature)
    neg = np.sort(score[y == 0])[::-1]
    return float(neg[min(int(fppw * len(neg)), len(neg) - 1)]) if len(neg) else 0.5
