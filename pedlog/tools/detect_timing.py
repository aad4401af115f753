"""Detect time of several detectors on the same frames, alternating in one process (issues 16 and 19).

    python -m pedlog.tools.detect_timing shipped=pedlog/models/pedlog-mtnet.onnx:pedlog/models/pedlog-verifier.onnx \
        new=FIRST.onnx:VERIFIER.onnx [--rounds 3] [--frames 50] [--sizes 1242x375 1280x720] [--no-ground] [--json]

Why: a model is shipped for speed only against a cost rule ("at most 0.8 times the shipped first stage's time"), and
this machine's speed swings by two to three times within minutes. Only times taken seconds apart compare, so each
round runs every size and every detector in turn, and a detector's ratio to the first one named is taken round by
round; the report gives the median of those ratios beside each round's figure. Earlier sessions wrote such a script
for each cost rule and did not keep it (MODEL_CARD: "an ad-hoc script, not kept"); this one is kept.

A detector is NAME=FIRST[:VERIFIER]: a first stage and, for a cascade, its verifier (a verifier's part and score
calibrations do not change its cost). With no detector named, the shipped cascade is timed alone. The frames are
`pedlog bench`'s (the bundled sample's pedestrians fitted to each size), with the level ground plane of the bench's
mounting unless --no-ground; every detector runs one onnxruntime thread, as each of the pipeline's workers does.
For each detector and size:
- `first`: the first stage alone, `Detector.candidates` at the verifier's proposal threshold (the one-stage
  detector's own threshold without a verifier), without cutting the windows out;
- `detect`: the whole `Detector.detect` (for a cascade: proposals, verifier, NMS, refinement);
- `proposals`: first-stage windows a frame above that threshold, before NMS (the verifier's work grows with them).
The first frame of each detector and size is run once before the clock starts (onnxruntime's first-run set-up).
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pedlog.errors import ModelError
from pedlog.perception import geometry
from pedlog.perception.contract import DEFAULT_VERIFIER_NAME, default_model_path
from pedlog.perception.detector import Detector, FeetRows
from pedlog.tools.bench import SIZES, fitted_cycle, machine_description, sample_frames
from pedlog.types import Mounting

FIGURES = ("first", "detect", "proposals")


@dataclass(frozen=True)
class Spec:
    """A detector to time: its name in the report, its first stage and its verifier (None: one stage)."""

    name: str
    first: Path
    verifier: Path | None


def parse_spec(text: str) -> Spec:
    """Read NAME=FIRST[:VERIFIER]; a malformed one is a one-line error naming what to write."""
    name, sep, models = text.partition("=")
    first, _, verifier = models.partition(":")
    if not sep or not name or not first:
        msg = f"detector {text!r}: expected NAME=FIRST.onnx or NAME=FIRST.onnx:VERIFIER.onnx"
        raise SystemExit(f"pedlog.tools.detect_timing: {msg}")
    return Spec(name, Path(first), Path(verifier) if verifier else None)


def shipped_spec() -> Spec:
    """The shipped cascade: what a plain `pedlog run` detects with."""
    return Spec("shipped", default_model_path(), default_model_path(DEFAULT_VERIFIER_NAME))


def frames_for(size: str, n: int, source: list[np.ndarray]) -> list[np.ndarray]:
    """The first n frames of a bench log of this size: the sample's frames fitted to it, forward and back."""
    camera, _ = SIZES[size]
    cycle = fitted_cycle(source, camera)
    return [cycle[i % len(cycle)] for i in range(n)]


class Timed:
    """One detector, loaded once, and the threshold its first stage proposes at (what `first` times it with)."""

    def __init__(self, spec: Spec) -> None:
        self.spec = spec
        self.cascade = Detector(spec.first, verifier=spec.verifier, threads=1)
        vc = self.cascade.verifier.contract if self.cascade.verifier is not None else None
        self.proposal_threshold = vc.proposal_threshold if vc is not None else self.cascade.threshold

    def time(self, frames: list[np.ndarray], feet_rows: FeetRows | None) -> dict[str, float]:
        """Return this detector's ms a frame (first stage, whole detect) and proposals a frame on these frames."""
        d, thr = self.cascade, self.proposal_threshold
        d.candidates(frames[0], feet_rows, threshold=thr)
        t0 = time.perf_counter()
        proposals = sum(len(d.candidates(f, feet_rows, threshold=thr).score) for f in frames)
        first = time.perf_counter() - t0
        d.detect(frames[0], feet_rows)
        t0 = time.perf_counter()
        for f in frames:
            d.detect(f, feet_rows)
        whole = time.perf_counter() - t0
        n = len(frames)
        return {"first": first / n * 1e3, "detect": whole / n * 1e3, "proposals": proposals / n}


def run(specs: list[Spec], sizes: list[str], n_frames: int, rounds: int, ground: bool) -> dict:
    """Time every detector on every size, rounds times in turn; return each round's figures and the ratios' medians."""
    timed = [Timed(s) for s in specs]
    source = sample_frames()
    per_size = {s: frames_for(s, n_frames, source) for s in sizes}
    rows: dict[tuple[str, str], list[dict[str, float]]] = {}
    for _ in range(rounds):
        for size in sizes:
            camera, height = SIZES[size]
            feet = functools.partial(geometry.feet_rows, camera, Mounting(height)) if ground else None
            for t in timed:
                rows.setdefault((size, t.spec.name), []).append(t.time(per_size[size], feet))
    results = []
    ref = specs[0].name
    for size in sizes:
        for spec in specs:
            runs = rows[(size, spec.name)]
            base = rows[(size, ref)]
            entry: dict[str, object] = {"size": size, "detector": spec.name, "first_stage": str(spec.first),
                                        "verifier": None if spec.verifier is None else str(spec.verifier)}
            for key in FIGURES:
                entry[f"{key}_runs"] = [r[key] for r in runs]
                entry[key] = statistics.median(r[key] for r in runs)
            for key in ("first", "detect"):
                ratios = [r[key] / b[key] for r, b in zip(runs, base, strict=True)]
                entry[f"{key}_ratio_runs"] = ratios
                entry[f"{key}_ratio"] = statistics.median(ratios)
            results.append(entry)
    return {"machine": machine_description(), "frames": n_frames, "rounds": rounds, "ground_plane": ground,
            "reference": ref, "results": results}


def format_report(report: dict) -> str:
    """The report as a table: medians, each round's figures, and the ratios to the reference taken round by round."""
    ref = report["reference"]
    lines = [
        f"machine: {report['machine']}; {report['frames']} frames a size, {report['rounds']} rounds, "
        f"{'level ground plane' if report['ground_plane'] else 'no ground plane'}, one onnxruntime thread",
        "",
        f"size | detector | first stage ms | detect ms | proposals a frame | first / {ref} (rounds) | detect / {ref} (rounds)",
        "--- | --- | --- | --- | --- | --- | ---",
    ]

    def runs(values: list[float]) -> str:
        return ", ".join(f"{v:.2f}" for v in values)

    lines.extend(
        f"{r['size']} | {r['detector']} | {r['first']:.2f} ({runs(r['first_runs'])}) | "
        f"{r['detect']:.2f} ({runs(r['detect_runs'])}) | {r['proposals']:.1f} | "
        f"{r['first_ratio']:.2f} ({runs(r['first_ratio_runs'])}) | {r['detect_ratio']:.2f} ({runs(r['detect_ratio_runs'])})"
        for r in report["results"]
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m pedlog.tools.detect_timing", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("detectors", nargs="*", help="NAME=FIRST.onnx[:VERIFIER.onnx], the first is the reference "
                    "(default: the shipped cascade alone)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--frames", type=int, default=50, help="frames a size and round")
    ap.add_argument("--sizes", nargs="+", choices=sorted(SIZES), default=sorted(SIZES))
    ap.add_argument("--no-ground", action="store_true", help="search the whole frame (no ground plane)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args(argv)
    if args.rounds < 1 or args.frames < 1:
        ap.error("--rounds and --frames must be at least 1")
    specs = [parse_spec(t) for t in args.detectors] or [shipped_spec()]
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        ap.error(f"each detector needs its own name (got {', '.join(names)})")
    try:
        report = run(specs, args.sizes, args.frames, args.rounds, not args.no_ground)
    except (ModelError, OSError) as err:
        print(f"pedlog.tools.detect_timing: {err}", file=sys.stderr)
        return 1
    print(format_report(report))
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
