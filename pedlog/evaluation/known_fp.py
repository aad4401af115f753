"""Known false positives: how the detector scores objects that reviewers found it reporting as pedestrians.

    python -m pedlog.evaluation.known_fp [--regions FILE] [--model M] [--verifier V | --no-verifier] [--json]

Issue 16's reviewers found sign posts, parked bicycles and the like tracked as pedestrians for seconds. A regions file
(JSON; the default, `known_false_positives.json` beside this module, lists those found in the bundled sample) names
for each such object its log, camera topic, frame range and a box around it. Every frame in range is run through the
whole detector over the full pyramid (no ground plane, so nothing the mounting would hide is hidden here) at a low
threshold, and the detections on the box (IoU >= 0.3, or at least half the detection inside it) are kept. Per region
it reports the highest reported score, the median over the frames of each frame's highest, and the frames with a
detection on it at the detector's default threshold. Issue 16's target: every such object scores below 0.5.

The file is a check, never a choice: the frames are not validation data, and no threshold or model is picked on them.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from pedlog.cmdline import add_verifier_options, verifier_choice
from pedlog.errors import InputError, PedlogError
from pedlog.io.images import camera_images
from pedlog.perception.boxes import box_area, intersection_matrix, iou_matrix
from pedlog.perception.detector import Detector

DEFAULT_REGIONS = Path(__file__).with_name("known_false_positives.json")
PACKAGE = Path(__file__).resolve().parents[1]  # relative log paths in a regions file are relative to the package
LOW_THRESHOLD = 0.05  # detections are collected from here, so a score under the default threshold is seen too
ON_IOU = 0.3
ON_INSIDE = 0.5


@dataclass(frozen=True)
class Region:
    """A box around an object that is not a pedestrian, in frames first..last (0-based, inclusive) of a camera."""

    log: Path
    topic: str | None
    kind: str
    what: str
    first: int
    last: int
    box: tuple[float, float, float, float]


@dataclass
class RegionResult:
    """How the detector scored one region."""

    kind: str
    what: str
    log: str
    frames: int
    max_score: float  # the highest reported score on the box in any frame (0: nothing found even at LOW_THRESHOLD)
    median_frame_max: float  # the median over frames of each frame's highest score on the box (0 for none)
    frames_detected: int  # frames with a detection on the box at the detector's default threshold
    default_threshold: float

    def row(self) -> str:
        """One line of the report table."""
        return (f"{self.kind:<12} {self.frames:>6} {self.max_score:>9.3f} {self.median_frame_max:>10.3f} "
                f"{self.frames_detected:>6}/{self.frames:<6} {self.log}")


HEADER = f"{'kind':<12} {'frames':>6} {'max score':>9} {'median max':>10} {'detected':>13}  log"


def load_regions(path: Path) -> list[Region]:
    """Read a regions file; raise InputError naming the file and the entry that is wrong."""
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError as err:
        msg = f"{path}: no such regions file"
        raise InputError(msg) from err
    except (OSError, ValueError) as err:
        msg = f"{path}: not a readable JSON regions file ({err})"
        raise InputError(msg) from err
    entries = doc.get("regions") if isinstance(doc, dict) else None
    if not isinstance(entries, list) or not entries:
        msg = f"{path}: expected {{\"regions\": [ ... ]}} with at least one region"
        raise InputError(msg)
    out = []
    for i, e in enumerate(entries):
        try:
            log = Path(e["log"])
            first, last = (int(v) for v in e["frames"])
            box = tuple(float(v) for v in e["box"])
            if len(box) != 4 or not (box[2] > box[0] and box[3] > box[1]) or not 0 <= first <= last:
                raise ValueError("box must be [x1, y1, x2, y2] with x2 > x1, y2 > y1; frames [first, last]")
        except (KeyError, TypeError, ValueError) as err:
            msg = f"{path}: region {i}: needs log, frames [first, last] and box [x1, y1, x2, y2] ({err})"
            raise InputError(msg) from err
        out.append(Region(log if log.is_absolute() else PACKAGE / log, e.get("topic"), str(e.get("kind", "object")),
                          str(e.get("what", "")), first, last, box))  # type: ignore[arg-type]
    return out


def on_box(xyxy: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Say which detections (n, 4) lie on a box (4,): IoU >= 0.3, or at least half of the detection inside it."""
    if not len(xyxy):
        return np.zeros(0, bool)
    b = box[None].astype(np.float32)
    inside = intersection_matrix(xyxy, b)[:, 0] / np.maximum(box_area(xyxy), 1e-9)
    return (iou_matrix(xyxy, b)[:, 0] >= ON_IOU) | (inside >= ON_INSIDE)


def score_regions(regions: list[Region], detector: Detector, default_threshold: float) -> list[RegionResult]:
    """Run the detector over each region's frames and score what it finds on the region's box."""
    out = []
    for r in regions:
        frame_max: list[float] = []
        for i, image in enumerate(camera_images(r.log, r.topic)):
            if i > r.last:
                break
            if i < r.first:
                continue
            found = detector.detect(image)
            on = on_box(found.xyxy, np.asarray(r.box, np.float32))
            frame_max.append(float(found.score[on].max()) if on.any() else 0.0)
        if len(frame_max) < r.last - r.first + 1:
            msg = f"{r.log}: frames {r.first}-{r.last} asked for, but the camera has {r.first + len(frame_max)}"
            raise InputError(msg)
        fm = np.array(frame_max)
        out.append(RegionResult(
            r.kind, r.what, str(r.log), len(fm), float(fm.max()), float(np.median(fm)),
            int((fm >= default_threshold).sum()), default_threshold,
        ))
    return out


def main(argv: list[str] | None = None) -> int:
    """Score the known false positives of a regions file; print a table (or JSON)."""
    ap = argparse.ArgumentParser(prog="python -m pedlog.evaluation.known_fp", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--regions", type=Path, default=DEFAULT_REGIONS, help="regions file (default: the bundled one)")
    ap.add_argument("--model", type=Path, default=None, help="first-stage ONNX model (default: the shipped one)")
    add_verifier_options(ap, evaluation=True)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args(argv)
    try:
        regions = load_regions(args.regions)
        low = Detector(args.model, threshold=LOW_THRESHOLD, verifier=verifier_choice(args), threads=args.threads)
        default = low.default_threshold
        results = score_regions(regions, low, default)
    except PedlogError as err:
        print(f"pedlog.evaluation.known_fp: {err}", file=sys.stderr)
        return err.exit_code
    if args.json:
        print(json.dumps({"detector": low.name, "regions": [asdict(r) for r in results]}, indent=2))
    else:
        print(f"{low.name}: default threshold {default:.3f} (reported scores; issue 16's target: max score < 0.5)")
        print(HEADER)
        for r in results:
            print(r.row())
    return 0


if __name__ == "__main__":
    sys.exit(main())
