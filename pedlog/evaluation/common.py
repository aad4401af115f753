"""Label readers (KITTI, Penn-Fudan), detection-to-truth matching and miss-rate / FPPI curves (Dollar et al. 2012).

The protocol, as in the Caltech pedestrian benchmark: a ground-truth pedestrian counts when it is tall enough and
visible enough; every other person-like label (cyclists, sitting people, small or occluded pedestrians, KITTI's DontCare
regions) is an ignore region. Detections are matched greedily, best score first, to the unmatched counted truth box of
highest IoU (>= 0.5); a detection that matches nothing but covers an ignore region (intersection over the detection's
area >= 0.5; one region may absorb many detections) is neither a true nor a false positive. Box widths are
standardised to 0.41 x height about their centres before matching, for truth and detections alike, so that the
annotators' arm and stride widths do not decide a match.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pedlog.errors import InputError
from pedlog.perception.boxes import ioa_matrix, iou_matrix

ASPECT = 0.41
FPPI_REFS = np.logspace(-2.0, 0.0, 9)


@dataclass
class FrameTruth:
    """The labels of one image: counted boxes (n, 4) and ignore regions (m, 4), xyxy px."""

    image: Path
    boxes: np.ndarray
    ignore: np.ndarray
    calib: np.ndarray | None = None  # 3x4 projection matrix P2 (KITTI), when known
    meta: dict[str, object] = field(default_factory=dict)


# -- readers -----------------------------------------------------------------------------------------------------


def kitti_label_lines(path: Path) -> list[tuple[int, str, list[str]]]:
    """Return (line number, line, fields) of every non-empty line of a KITTI label_2 file."""
    try:
        lines = path.read_text().splitlines()
    except OSError as err:
        msg = f"cannot read KITTI label file {path}: {err.strerror}"
        raise InputError(msg) from err
    return [(n, line, f) for n, line in enumerate(lines, 1) if (f := line.split())]


def read_kitti_labels(
    path: Path, min_height: float = 50.0, max_occlusion: int = 1, max_truncation: float = 0.3
) -> tuple[np.ndarray, np.ndarray]:
    """Read a KITTI label_2 file: counted pedestrian boxes (n, 4) and ignore regions (m, 4)."""
    boxes: list[list[float]] = []
    ignore: list[list[float]] = []
    for n, line, f in kitti_label_lines(path):
        if len(f) < 8:
            msg = f"{path}:{n}: a KITTI label line needs at least 8 fields (type trunc occ alpha x1 y1 x2 y2), got {len(f)}"
            raise InputError(msg)
        kind = f[0]
        try:
            trunc, occ = float(f[1]), int(float(f[2]))
            box = [float(v) for v in f[4:8]]
        except ValueError as err:
            msg = f"{path}:{n}: truncation, occlusion or box is not a number: {line.strip()!r}"
            raise InputError(msg) from err
        if kind == "Pedestrian":
            tall = box[3] - box[1] >= min_height
            if tall and occ <= max_occlusion and trunc <= max_truncation:
                boxes.append(box)
            else:
                ignore.append(box)
        elif kind in ("Person_sitting", "Cyclist", "DontCare"):
            ignore.append(box)
    return _arr(boxes), _arr(ignore)


def read_kitti_calib(path: Path) -> np.ndarray:
    """Read the colour camera's 3x4 projection matrix P2 from a KITTI calib file."""
    try:
        text = path.read_text()
    except OSError as err:
        msg = f"cannot read KITTI calibration {path}: {err.strerror}"
        raise InputError(msg) from err
    for line in text.splitlines():
        if line.startswith("P2:"):
            vals = line.split()[1:]
            if len(vals) == 12:
                try:
                    return np.array([float(v) for v in vals]).reshape(3, 4)
                except ValueError:
                    break
    msg = f"{path}: no valid 'P2:' line with 12 numbers (KITTI object calibration format)"
    raise InputError(msg)


_PF_BOX = re.compile(r"Bounding box for object \d+ .*?:\s*\((\d+),\s*(\d+)\)\s*-\s*\((\d+),\s*(\d+)\)")


def read_pennfudan_boxes(path: Path) -> np.ndarray:
    """Read the boxes (n, 4) of a Penn-Fudan annotation file (1-based inclusive corners -> 0-based xyxy)."""
    try:
        text = path.read_text(errors="replace")
    except OSError as err:
        msg = f"cannot read Penn-Fudan annotation {path}: {err.strerror}"
        raise InputError(msg) from err
    boxes = [[float(a) - 1, float(b) - 1, float(c), float(d)] for a, b, c, d in _PF_BOX.findall(text)]
    return _arr(boxes)


def _image_for(folder: Path, stem: str) -> Path | None:
    for ext in (".png", ".jpg", ".jpeg", ".PNG", ".JPG"):
        p = folder / (stem + ext)
        if p.exists():
            return p
    return None


def load_kitti(root: Path, min_height: float = 50.0) -> list[FrameTruth]:
    """Load a KITTI-format folder (image_2/, label_2/, optional calib/): one FrameTruth per labelled image."""
    labels = sorted((root / "label_2").glob("*.txt"))
    if not labels:
        msg = f"{root}: no label_2/*.txt files; expected a KITTI object folder with image_2/, label_2/ and calib/"
        raise InputError(msg)
    out = []
    for lab in labels:
        img = _image_for(root / "image_2", lab.stem)
        if img is None:
            msg = f"{root / 'image_2'}: no image for label {lab.name} (looked for .png and .jpg)"
            raise InputError(msg)
        boxes, ignore = read_kitti_labels(lab, min_height=min_height)
        cal = root / "calib" / lab.name
        out.append(FrameTruth(img, boxes, ignore, read_kitti_calib(cal) if cal.exists() else None))
    return out


def load_pennfudan(root: Path, min_height: float = 50.0) -> list[FrameTruth]:
    """Load Penn-Fudan (images/, annotations/*.txt): boxes >= min_height count, smaller ones are ignored."""
    anns = sorted((root / "annotations").glob("*.txt"))
    if not anns:
        msg = f"{root}: no annotations/*.txt files; expected the Penn-Fudan layout images/ + annotations/"
        raise InputError(msg)
    out = []
    for a in anns:
        img = _image_for(root / "images", a.stem)
        if img is None:
            msg = f"{root / 'images'}: no image for annotation {a.name}"
            raise InputError(msg)
        b = read_pennfudan_boxes(a)
        tall = (b[:, 3] - b[:, 1]) >= min_height
        out.append(FrameTruth(img, b[tall], b[~tall]))
    return out


def load_camvid(
    root: Path, sequences: tuple[str, ...] = ("0006R0",), scale: float = 2.0, min_height: float = 50.0
) -> list[FrameTruth]:
    """Load CamVid frames of some sequences (images/, labels/) as validation frames, each to be read at `scale`.

    The truth is what the masks give: a blob of pedestrian pixels that is one whole upright person counts
    (pedlog.datasets.driving.person_boxes) when it is >= min_height tall at `scale`; groups, fragments, cyclists,
    unlabelled pixels and smaller people are ignore regions. 0006R0 is CamVid's validation sequence (every choice is
    made there); Seq05VD is its test sequence.
    """
    from pedlog.datasets.driving import person_boxes  # the evaluation's only use of the training data's rules

    images = sorted((root / "images").glob("*.jpg"))
    if not images:
        msg = f"{root}: no images/*.jpg; expected CamVid's layout images/ + labels/"
        raise InputError(msg)
    out = []
    for img in images:
        if img.stem.split("_")[0] not in sequences:
            continue
        label = cv2.imread(str(root / "labels" / (img.stem + ".png")), cv2.IMREAD_GRAYSCALE)
        if label is None:
            msg = f"{root / 'labels'}: no label image for {img.name}"
            raise InputError(msg)
        people, other = person_boxes(label, min_px=1)
        people, other = people * scale, other * scale
        tall = (people[:, 3] - people[:, 1]) >= min_height
        out.append(FrameTruth(img, people[tall], np.concatenate([people[~tall], other]), meta={"scale": scale}))
    if not out:
        msg = f"{root}: no CamVid frames of the sequences {', '.join(sequences)}"
        raise InputError(msg)
    return out


def _arr(rows: list[list[float]]) -> np.ndarray:
    return np.asarray(rows, np.float64).reshape(-1, 4)


# -- geometry for the ground-plane constraint --------------------------------------------------------------------


def level_camera_feet_rows(
    fy: float,
    cy: float,
    camera_height_m: float = 1.65,
    min_person_m: float = 1.0,
    max_person_m: float = 2.1,
    margin_frac: float = 0.15,
    margin_px: float = 8.0,
) -> Callable[[float], tuple[float, float]]:
    """Return feet_rows(P) for a level camera on flat ground: people of P px have their feet at cy + h*P/H_person.

    A person of height H (m) at depth Z is P = fy*H/Z px tall with the feet at cy + fy*h/Z = cy + h*P/H; the margin
    (a fraction of P plus a few px) covers kerbs, slopes, pitch and the network's part noise.
    """
    del fy  # the feet row depends on the ratio h/H only; fy is kept in the signature for clarity of the model

    def feet_rows(p: float) -> tuple[float, float]:
        m = margin_frac * p + margin_px
        return cy + camera_height_m * p / max_person_m - m, cy + camera_height_m * p / min_person_m + m

    return feet_rows


# -- matching and curves -----------------------------------------------------------------------------------------


def standardise(xyxy: np.ndarray, aspect: float = ASPECT) -> np.ndarray:
    """Set every box's width to aspect x height about its centre: (n, 4) -> (n, 4)."""
    b = np.asarray(xyxy, np.float64).reshape(-1, 4).copy()
    cx = (b[:, 0] + b[:, 2]) / 2
    half = aspect * (b[:, 3] - b[:, 1]) / 2
    b[:, 0], b[:, 2] = cx - half, cx + half
    return b


@dataclass
class FrameMatch:
    """Per-detection outcome in one frame: score (n,), label (n,) 1 = true positive, 0 = false positive, -1 = ignored."""

    score: np.ndarray
    label: np.ndarray
    n_truth: int


def match_frame(
    det_xyxy: np.ndarray,
    det_score: np.ndarray,
    truth: np.ndarray,
    ignore: np.ndarray,
    iou: float = 0.5,
    min_height: float = 50.0,
    height_margin: float = 1.25,
    aspect: float | None = ASPECT,
) -> FrameMatch:
    """Match one frame's detections to its truth: best score first, each truth box at most once, IoU >= iou.

    Detections shorter than min_height / height_margin are dropped first (Dollar's protocol: a detector is not
    penalised for finding people just below the evaluated range).
    """
    d = np.asarray(det_xyxy, np.float64).reshape(-1, 4)
    s = np.asarray(det_score, np.float64).reshape(-1)
    keep = (d[:, 3] - d[:, 1]) >= min_height / height_margin
    d, s = d[keep], s[keep]
    order = np.argsort(-s, kind="stable")
    d, s = d[order], s[order]
    t = np.asarray(truth, np.float64).reshape(-1, 4)
    g = np.asarray(ignore, np.float64).reshape(-1, 4)
    if aspect is not None:
        d, t = standardise(d, aspect), standardise(t, aspect)
    ov = iou_matrix(d, t)
    ig = ioa_matrix(d, g).max(axis=1) if len(g) else np.zeros(len(d))
    used = np.zeros(len(t), bool)
    label = np.zeros(len(d), np.int8)
    for i in range(len(d)):
        cand = np.where(used, -1.0, ov[i]) if len(t) else np.zeros(0)
        j = int(np.argmax(cand)) if len(cand) else -1
        if j >= 0 and cand[j] >= iou:
            used[j] = True
            label[i] = 1
        elif ig[i] >= iou:
            label[i] = -1
    return FrameMatch(s, label, len(t))


@dataclass
class Curve:
    """Miss rate against false positives per image, one point per score threshold (descending)."""

    threshold: np.ndarray
    fppi: np.ndarray
    miss_rate: np.ndarray
    n_images: int
    n_truth: int

    def miss_at(self, fppi: float) -> float:
        """Return the lowest miss rate reached with at most `fppi` false positives per image (1.0 if none)."""
        ok = self.fppi <= fppi
        return float(self.miss_rate[ok].min()) if ok.any() else 1.0

    def threshold_at(self, fppi: float) -> float:
        """Return the lowest score threshold that keeps false positives per image at or below `fppi`."""
        ok = np.flatnonzero(self.fppi <= fppi)
        return float(self.threshold[ok[-1]]) if ok.size else float("inf")

    def log_average_miss_rate(self, refs: np.ndarray = FPPI_REFS) -> float:
        """Return the geometric mean of the miss rate at the reference FPPIs (9 points, 1e-2..1 by default)."""
        mr = np.array([self.miss_at(float(r)) for r in refs])
        return float(np.exp(np.mean(np.log(np.maximum(mr, 1e-10)))))


def bootstrap_lamr(
    matches: list[FrameMatch], rounds: int = 1000, level: float = 0.90, seed: int = 0
) -> tuple[float, float]:
    """Return the bootstrap `level` interval of the log-average miss rate, resampling images with replacement."""
    if not matches:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    vals = []
    for _ in range(rounds):
        pick = rng.integers(len(matches), size=len(matches))
        c = curve([matches[i] for i in pick])
        if c.n_truth:
            vals.append(c.log_average_miss_rate())
    if not vals:
        return float("nan"), float("nan")
    lo, hi = np.percentile(vals, [50 * (1 - level), 50 * (1 + level)])
    return float(lo), float(hi)


def bootstrap_lamr_difference(
    reference: list[FrameMatch], other: list[FrameMatch], rounds: int = 1000, level: float = 0.90, seed: int = 0
) -> tuple[float, float, float]:
    """Return LAMR(other) - LAMR(reference) and its paired bootstrap `level` interval: (difference, lo, hi).

    Both lists hold the same images in the same order (two detectors on one set); each round resamples images and
    scores both detectors on the same draw. Where two detectors find and miss mostly the same people, their own
    intervals overlap while this one can lie on one side of 0: it is the interval that says whether one is better.
    """
    if len(reference) != len(other):
        msg = f"paired bootstrap: {len(reference)} and {len(other)} images; both detectors must run on the same ones"
        raise ValueError(msg)
    nan = float("nan")
    if not reference:
        return nan, nan, nan
    diff = curve(other).log_average_miss_rate() - curve(reference).log_average_miss_rate()
    rng = np.random.default_rng(seed)
    vals = []
    for _ in range(rounds):
        pick = rng.integers(len(reference), size=len(reference))
        a, b = curve([reference[i] for i in pick]), curve([other[i] for i in pick])
        if a.n_truth:
            vals.append(b.log_average_miss_rate() - a.log_average_miss_rate())
    if not vals:
        return diff, nan, nan
    lo, hi = np.percentile(vals, [50 * (1 - level), 50 * (1 + level)])
    return diff, float(lo), float(hi)


def curve(matches: list[FrameMatch]) -> Curve:
    """Accumulate frame matches into a miss-rate / FPPI curve."""
    n_img = len(matches)
    n_truth = int(sum(m.n_truth for m in matches))
    s = np.concatenate([m.score for m in matches]) if matches else np.zeros(0)
    lab = np.concatenate([m.label for m in matches]) if matches else np.zeros(0, np.int8)
    s, lab = s[lab >= 0], lab[lab >= 0]
    order = np.argsort(-s, kind="stable")
    s, lab = s[order], lab[order]
    tp = np.cumsum(lab == 1)
    fp = np.cumsum(lab == 0)
    # One point per distinct threshold: the last detection of each run of equal scores.
    last = np.r_[s[1:] != s[:-1], True] if len(s) else np.zeros(0, bool)
    thr = np.r_[np.inf, s[last]]
    tp = np.r_[0, tp[last]]
    fp = np.r_[0, fp[last]]
    mr = 1.0 - tp / n_truth if n_truth else np.zeros(len(tp))
    return Curve(thr, fp / max(n_img, 1), mr, n_img, n_truth)

