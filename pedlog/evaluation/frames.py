"""Full-frame evaluation: miss rate against false positives per image and the log-average miss rate (Dollar et al.).

    python -m pedlog.evaluation.frames --kitti DIR [--pennfudan DIR] [--model PATH] [--hog] [--json]

KITTI-format folders (image_2/, label_2/, calib/) count pedestrians >= 50 px tall, occluded <= 1 and truncated <= 0.3;
cyclists, sitting people, the other pedestrians and DontCare regions are ignore regions. With calib/ the detector also
runs with the ground-plane constraint of a level camera 1.65 m above flat ground (--camera-height). Penn-Fudan folders
(images/, annotations/) count every box >= 50 px tall. --hog adds OpenCV's HOG people detector as a classical baseline.

Every row but the cascade's own also gets its LAMR minus the cascade's on the same images (the same ground setting),
with a paired bootstrap 90% interval: each draw of images scores both, so what the images share (a hard frame is
hard for both) cancels, and the interval says whether the two differ where their own intervals overlap.

--time-only runs the same detectors on the same frames and prints only their ms / frame: the labels are read (for the
frames' calibration) but no detection is matched against them, so a test set's detect time can be measured again on
another day without looking at its accuracy again (the protocol allows one look per shipped model).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pedlog.cmdline import add_verifier_options, verifier_choice
from pedlog.errors import PedlogError
from pedlog.evaluation.common import (
    FrameMatch,
    FrameTruth,
    bootstrap_lamr,
    bootstrap_lamr_difference,
    curve,
    level_camera_feet_rows,
    load_camvid,
    load_kitti,
    load_pennfudan,
    match_frame,
)
from pedlog.perception.boxes import nms
from pedlog.perception.detector import Detector, FeetRows


@dataclass
class Result:
    """One detector on one dataset."""

    dataset: str
    detector: str
    images: int
    pedestrians: int
    lamr: float
    mr_at_0_1: float
    mr_at_1: float
    threshold_at_0_1: float
    ms_per_frame: float
    lamr_lo: float = float("nan")  # bootstrap 90% interval, resampling images (--bootstrap)
    lamr_hi: float = float("nan")
    # LAMR minus that of `paired_with` (the cascade's row with the same ground setting) on the same images, and its
    # paired bootstrap 90% interval (both scored on each draw): whether this row is better or worse than the cascade.
    paired_with: str = ""
    delta_lamr: float = float("nan")
    delta_lo: float = float("nan")
    delta_hi: float = float("nan")
    matches: list[FrameMatch] = field(default_factory=list, repr=False)  # per image; not in the JSON

    def figures(self) -> dict[str, object]:
        """The row's figures (for --json): every field but the per-image matches."""
        return {k: v for k, v in self.__dict__.items() if k != "matches"}

    def row(self) -> str:
        """Format as a table row."""
        ci = f"{self.lamr_lo:.3f}-{self.lamr_hi:.3f}" if self.lamr_lo == self.lamr_lo else "-"
        return (
            f"{self.dataset:<10} {self.detector:<40} {self.images:>6} {self.pedestrians:>6} "
            f"{self.lamr:>7.3f} {ci:>13} {self.mr_at_0_1:>9.3f} {self.mr_at_1:>7.3f} {self.threshold_at_0_1:>9.3f} "
            f"{self.ms_per_frame:>9.1f}"
        )


HEADER = (
    f"{'dataset':<10} {'detector':<40} {'images':>6} {'peds':>6} {'LAMR':>7} {'90% interval':>13} {'MR@0.1fp':>9} "
    f"{'MR@1fp':>7} {'thr@0.1fp':>9} {'ms/frame':>9}"
)


def read_rgb(path: Path, scale: float = 1.0) -> np.ndarray:
    """Read an image file as (H, W, 3) uint8 RGB, resized by `scale` (bilinear) when it is not 1."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        msg = f"cannot decode image {path}"
        raise PedlogError(msg)
    if scale != 1.0:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def feet_rows_for(truth: FrameTruth, camera_height_m: float) -> FeetRows | None:
    """Return the level-camera ground-plane constraint from a frame's P2, or None without calibration."""
    if truth.calib is None:
        return None
    return level_camera_feet_rows(truth.calib[1, 1], truth.calib[1, 2], camera_height_m)


class HogBaseline:
    """OpenCV's HOG + linear SVM people detector (Dalal & Triggs), upsampled so 50 px people fill its window."""

    # The default detector's 64x128 window holds a person about 96 px tall (INRIA's 16 px margins).
    WIN_PERSON = 96.0

    def __init__(self, min_height_px: float = 50.0, hit_threshold: float = -0.5, scale: float = 1.05) -> None:
        self.hog = cv2.HOGDescriptor()
        self.hog.setSVMDetector(cv2.HOGDescriptor_getDefaultPeopleDetector())
        self.up = max(1.0, self.WIN_PERSON / min_height_px)
        self.hit_threshold = hit_threshold
        self.scale = scale

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return person boxes (n, 4) in image px and SVM scores (n,)."""
        big = cv2.resize(image, None, fx=self.up, fy=self.up, interpolation=cv2.INTER_LINEAR)
        bgr = cv2.cvtColor(big, cv2.COLOR_RGB2BGR)
        rects, weights = self.hog.detectMultiScale(
            bgr, hitThreshold=self.hit_threshold, winStride=(8, 8), padding=(16, 16), scale=self.scale, groupThreshold=0
        )
        if len(rects) == 0:
            return np.zeros((0, 4)), np.zeros(0)
        r = np.asarray(rects, np.float64).reshape(-1, 4)
        w = np.asarray(weights, np.float64).reshape(-1)
        # Window -> the person inside it (16 of 128 rows above the head and below the feet), back to image px.
        m = r[:, 3] * 16.0 / 128.0
        boxes = np.stack([r[:, 0], r[:, 1] + m, r[:, 0] + r[:, 2], r[:, 1] + r[:, 3] - m], axis=1) / self.up
        keep = nms(boxes, w, 0.4)
        return boxes[keep], w[keep]


def ground_filter(boxes: np.ndarray, feet_rows: FeetRows | None) -> np.ndarray:
    """Return a mask (n,) of boxes whose bottom row is where feet of their height can be (all True without one)."""
    if feet_rows is None or len(boxes) == 0:
        return np.ones(len(boxes), bool)
    ok = np.zeros(len(boxes), bool)
    for i, b in enumerate(boxes):
        lo, hi = feet_rows(float(b[3] - b[1]))
        ok[i] = lo <= b[3] <= hi
    return ok


def evaluate(
    name: str,
    frames: list[FrameTruth],
    detect: Callable[[np.ndarray, FrameTruth], tuple[np.ndarray, np.ndarray]],
    dataset: str,
    min_height: float = 50.0,
    bootstrap: int = 0,
    *,
    score: bool = True,
) -> Result:
    """Run `detect` on every frame and summarise its miss rate against FPPI (with a bootstrap interval if asked).

    With score=False only the time is kept: no detection is matched against the labels, and every accuracy field of
    the result is NaN (pedestrians 0).
    """
    matches: list[FrameMatch] = []
    spent = 0.0
    for fr in frames:
        img = read_rgb(fr.image, float(fr.meta.get("scale", 1.0)))  # type: ignore[arg-type]
        t0 = time.perf_counter()
        boxes, scores = detect(img, fr)
        spent += time.perf_counter() - t0
        if score:
            matches.append(match_frame(boxes, scores, fr.boxes, fr.ignore, min_height=min_height))
    ms = 1000 * spent / max(len(frames), 1)
    if not score:
        nan = float("nan")
        return Result(dataset, name, len(frames), 0, nan, nan, nan, nan, ms)
    c = curve(matches)
    lo, hi = bootstrap_lamr(matches, bootstrap) if bootstrap > 0 else (float("nan"), float("nan"))
    return Result(
        dataset,
        name,
        c.n_images,
        c.n_truth,
        c.log_average_miss_rate(),
        c.miss_at(0.1),
        c.miss_at(1.0),
        c.threshold_at(0.1),
        ms,
        lo,
        hi,
        matches=matches,
    )


def pair_with_reference(rows: list[Result], reference: str, bootstrap: int) -> None:
    """Fill each row's paired difference to the reference detector's row of the same dataset and ground setting.

    A row named "X +ground" or "X +ground filter" pairs with "reference +ground"; any other with "reference". The
    reference rows themselves, and rows with nothing to pair with, are left as they are.
    """
    def grounded(name: str) -> bool:
        return name.endswith((" +ground", " +ground filter"))

    refs = {(r.dataset, grounded(r.detector)): r for r in rows if r.detector in (reference, reference + " +ground")}
    for r in rows:
        ref = refs.get((r.dataset, grounded(r.detector)))
        if ref is None or ref is r or not r.matches or len(r.matches) != len(ref.matches):
            continue
        r.paired_with = ref.detector
        r.delta_lamr, r.delta_lo, r.delta_hi = bootstrap_lamr_difference(ref.matches, r.matches, bootstrap)


def main(argv: list[str] | None = None) -> int:
    """Evaluate pedlog's detector (and optionally HOG) on KITTI-format and Penn-Fudan folders; print a table."""
    ap = argparse.ArgumentParser(
        prog="python -m pedlog.evaluation.frames",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--kitti", type=Path, help="KITTI object folder with image_2/, label_2/ and optional calib/")
    ap.add_argument("--pennfudan", type=Path, help="Penn-Fudan folder with images/ and annotations/")
    ap.add_argument("--camvid", type=Path,
                    help="CamVid folder (images/, labels/): its validation sequence 0006R0 at 2x, where choices are made")
    ap.add_argument("--camvid-sequences", nargs="+", default=["0006R0"], help="CamVid sequences to evaluate")
    ap.add_argument("--bootstrap", type=int, default=1000,
                    help="bootstrap rounds for the LAMR's 90%% interval, resampling images (0: none)")
    ap.add_argument("--model", type=Path, default=None, help="ONNX model (default: the shipped pedlog model)")
    ap.add_argument("--hog", action="store_true", help="also evaluate OpenCV's HOG people detector")
    ap.add_argument("--threshold", type=float, default=0.05, help="lowest detector score kept (traces the curve)")
    ap.add_argument("--min-height", type=float, default=50.0, help="smallest counted pedestrian (px)")
    ap.add_argument("--camera-height", type=float, default=1.65, help="camera height above the road for KITTI (m)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--limit", type=int, default=None, help="evaluate only the first N images of each set")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ap.add_argument("--time-only", action="store_true",
                    help="print only each detector's ms / frame; no detection is matched against the labels")
    add_verifier_options(ap, evaluation=True)
    ap.add_argument("--ablation", type=Path, nargs="+", default=[], metavar="ONNX",
                    help="more verifiers, each scored behind the same first stage in the same run (for example the "
                         "detection-only ablation, trained with --no-parts); their rows carry their model names")
    args = ap.parse_args(argv)
    if args.kitti is None and args.pennfudan is None and args.camvid is None:
        ap.error("give --kitti DIR, --pennfudan DIR and/or --camvid DIR")
    try:
        results = run(args)
    except PedlogError as err:
        print(f"pedlog.evaluation.frames: {err}", file=sys.stderr)
        return err.exit_code
    if args.json:
        print(json.dumps([r.figures() for r in results], indent=2))
    elif args.time_only:
        wide = max([len("detector"), *(len(r.detector) for r in results)])
        print(f"{'dataset':<10} {'detector':<{wide}} {'images':>6} {'ms/frame':>9}")
        for r in results:
            print(f"{r.dataset:<10} {r.detector:<{wide}} {r.images:>6} {r.ms_per_frame:>9.1f}")
        print("ms/frame: detect alone (the image already decoded); labels not scored (--time-only)")
    else:
        print(HEADER)
        for r in results:
            print(r.row())
        paired = [r for r in results if r.paired_with]
        if paired:
            print()
            print("paired with the cascade on the same images (LAMR of the row minus the cascade's; "
                  "90% interval: both rescored on each bootstrap draw):")
            for r in paired:
                ci = f" (90% {r.delta_lo:+.3f} to {r.delta_hi:+.3f})" if r.delta_lo == r.delta_lo else ""
                print(f"  {r.dataset}: {r.detector} - {r.paired_with}: {r.delta_lamr:+.3f}{ci}")
        print(
            "LAMR: log-average miss rate over 9 FPPI points in 1e-2..1; MR@x: miss rate at x false positives/image; "
            "thr@0.1fp: the score threshold that gives 0.1 false positives/image"
        )
    return 0


def run(args: argparse.Namespace) -> list[Result]:
    """Run every requested evaluation."""
    def make(verifier: Path | str | None) -> Detector:
        return Detector(
            args.model, threshold=args.threshold, min_height_px=args.min_height, threads=args.threads, verifier=verifier
        )

    det = make(verifier_choice(args))
    # With a verifier, the first stage alone is scored too: the verifier's effect on the same frames.
    detectors = [make(None), det] if det.verifier is not None else [det]
    # Ablations run behind the same first stage and on the same frames, so their rows compare with the cascade's.
    detectors += [make(v.resolve()) for v in args.ablation]
    names = [d.name for d in detectors]
    if len(set(names)) < len(names):
        dup = max(set(names), key=names.count)
        msg = f"two evaluated detectors are both named {dup!r}: give each model its own name (export --name)"
        raise PedlogError(msg)
    hog = HogBaseline(args.min_height) if args.hog else None
    sets: list[tuple[str, list[FrameTruth]]] = []
    if args.kitti is not None:
        sets.append(("kitti", load_kitti(args.kitti, args.min_height)))
    if args.pennfudan is not None:
        sets.append(("pennfudan", load_pennfudan(args.pennfudan, args.min_height)))
    if args.camvid is not None:
        sets.append(("camvid-val", load_camvid(args.camvid, tuple(args.camvid_sequences), 2.0, args.min_height)))
    h = args.camera_height
    nb = 0 if args.time_only else args.bootstrap
    score = not args.time_only

    def with_detector(d: Detector, ground: bool) -> Callable[[np.ndarray, FrameTruth], tuple[np.ndarray, np.ndarray]]:
        def run_one(img: np.ndarray, fr: FrameTruth) -> tuple[np.ndarray, np.ndarray]:
            found = d.detect(img, feet_rows_for(fr, h) if ground else None)
            return found.xyxy, found.score

        return run_one

    hog_seen: dict[Path, tuple[np.ndarray, np.ndarray]] = {}

    def hog_plain(img: np.ndarray, fr: FrameTruth) -> tuple[np.ndarray, np.ndarray]:
        assert hog is not None
        hog_seen[fr.image] = hog.detect(img)
        return hog_seen[fr.image]

    def hog_ground(img: np.ndarray, fr: FrameTruth) -> tuple[np.ndarray, np.ndarray]:
        # The same HOG detections, kept only where their feet fit the ground plane: the constraint's effect alone.
        assert hog is not None
        b, s = hog_seen.pop(fr.image) if fr.image in hog_seen else hog.detect(img)
        ok = ground_filter(b, feet_rows_for(fr, h))
        return b[ok], s[ok]

    out: list[Result] = []
    for dataset, all_frames in sets:
        frames = all_frames[: args.limit] if args.limit else all_frames
        has_geometry = any(fr.calib is not None for fr in frames)
        for d in detectors:
            out.append(evaluate(d.name, frames, with_detector(d, ground=False), dataset, args.min_height, nb, score=score))
            if has_geometry:
                out.append(evaluate(
                    d.name + " +ground", frames, with_detector(d, ground=True), dataset, args.min_height, nb, score=score
                ))
        if hog is not None:
            out.append(evaluate("opencv-hog", frames, hog_plain, dataset, args.min_height, nb, score=score))
            if has_geometry:
                # (its ms/frame is the filter's only: HOG ran once per frame, above)
                out.append(evaluate(
                    "opencv-hog +ground filter", frames, hog_ground, dataset, args.min_height, nb, score=score
                ))
    if score:
        # Every other row against the cascade's (the detector the command is about) on the same images.
        pair_with_reference(out, det.name, nb)
    return out


if __name__ == "__main__":
    sys.exit(main())
