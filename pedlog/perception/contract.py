"""The model contract: what an ONNX file must hold to be a pedlog model, read and checked from its metadata.

The model contract (for users who bring their own model)
--------------------------------------------------------
A pedlog model is an ONNX file with

- one input ``image``: float32 (N, 3, H, W), RGB, values 0..255, any H >= window_h and W >= window_w;
- two outputs, for the window whose top-left corner is at (x, y) = (stride * j, stride * i) of the input:
  ``score`` (N, 1, h, w), the probability that the window holds a pedestrian, and
  ``parts`` (N, 6, h, w), the head, left foot and right foot (x, y) as fractions of the window's width and height;
  pedlog's own network uses valid convolutions with a 71x39 receptive field, so h = floor((H - 71) / 8) + 1;
- ``metadata_props``: ``pedlog.window_h`` (72), ``pedlog.window_w`` (40), ``pedlog.stride`` (8), ``pedlog.person_top``
  (10) and ``pedlog.person_bottom`` (62), the rows of the top of the head and of the soles of the nominal pedestrian in
  the window, ``pedlog.center_x`` (20), the column of the pedestrian's axis, ``pedlog.parts`` ("1": the parts output is
  trained; "0": a detection-only model whose parts output is ignored and the nominal part positions are used) and
  ``pedlog.name``, shown in output metadata (the file's stem when absent).

A 72x40 window gives a 1x1 output, so the same model scores single windows (``Detector.score_windows``).

Optional keys: ``pedlog.feet_order`` ("image": the left-foot output is the foot on the image's left; "anatomical":
the person's own left foot) and, for a second-stage model, ``pedlog.role`` ("verifier") with
``pedlog.proposal_threshold``, the first-stage score its training proposals were drawn at; and
``pedlog.operating_threshold``, the score threshold chosen on the model's validation windows, used when no threshold
is given (that of the verifier when there is one); ``pedlog.part_gain`` and ``pedlog.part_shift``, a calibration of
the reported head and feet rows fitted on held-out frames (``pedlog.training.calibrate_parts``; the final stage's
applies); ``pedlog.score_slope`` and ``pedlog.score_offset``, a calibration of the final score fitted on full-frame
validation detections (``pedlog.training.calibrate_scores``: reported = sigmoid(slope * logit(s) + offset); the
threshold is in reported units), or ``pedlog.score_table``, the same as a monotonic table of [logit(s), reported];
and ``pedlog.score_source``, what s is, which the calibration was fitted on: "window" (the default), the final
stage's score of the proposal window, or "refined", its scores of the refinement windows around the detection
averaged in logit with the refinement's odds weights (``Detector.detect``). Whatever a model's order, pedlog reports
``left_foot`` as the foot on the image's left.

A verifier follows the same contract and the same window geometry as the first stage, or a larger window around
the same nominal pedestrian (its ``person_top`` and ``center_x`` moved by whole pixels, ``person_bottom - person_top``
unchanged: ``ModelContract.context_margins``), which then shows it the scene around each proposal. It is not slid over the frame:
it rescores only the windows the first stage proposes (score >= its proposal threshold), and its score and parts
replace the first stage's. The shipped model comes with a shipped verifier (``pedlog-verifier.onnx``), wider networks
that could not be evaluated densely within the speed budget but cost little on a few dozen proposals per frame. It is
an ensemble of three: ``pedlog.training.ensemble`` merges verifiers that share this window geometry into one file
that follows this same contract (the mean of their score logits, the mean of their parts), so the detector runs an
ensemble as it runs one network.

How the detector searches a frame with such a model is told in ``pedlog.perception.detector``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

import numpy as np

from pedlog.errors import ModelError
from pedlog.perception.boxes import PART_INSET

DEFAULT_MODEL_NAME = "pedlog-mtnet.onnx"
DEFAULT_VERIFIER_NAME = "pedlog-verifier.onnx"
REQUIRED_META = ("window_h", "window_w", "stride", "person_top", "person_bottom", "center_x")
SCORE_SOURCES = ("window", "refined")  # pedlog.score_source: what the final stage's score (and its calibration) is of


def default_model_path(name: str = DEFAULT_MODEL_NAME) -> Path:
    """Return the path of a model shipped with pedlog (it may not exist in a source checkout without the model)."""
    try:
        return Path(str(resources.files("pedlog") / "models" / name))
    except (ModuleNotFoundError, TypeError):  # unusual loaders: fall back to the source tree
        return Path(__file__).resolve().parents[1] / "models" / name


@dataclass(frozen=True)
class Margins:
    """Pixels a verifier's window adds to the first stage's on each side (ModelContract.context_margins)."""

    top: int = 0
    bottom: int = 0
    left: int = 0
    right: int = 0

    @property
    def any(self) -> bool:
        """Whether the verifier sees anything beyond the first stage's window."""
        return bool(self.top or self.bottom or self.left or self.right)


NO_MARGINS = Margins()


@dataclass(frozen=True)
class ModelContract:
    """The window geometry a model was trained with, read from its metadata."""

    window_h: int
    window_w: int
    stride: int
    person_top: float
    person_bottom: float
    center_x: float
    parts: bool
    name: str
    feet_order: str = "anatomical"
    proposal_threshold: float | None = None  # set for a second-stage (verifier) model
    operating_threshold: float | None = None  # the score threshold recommended by the model's validation
    # Calibration of the final head and feet rows, fitted on held-out frames (pedlog.training.calibrate_parts):
    # y' = mid + part_shift * span + part_gain * (y - mid), mid and span those of the head and the feet mid-point.
    part_gain: float = 1.0
    part_shift: float = 0.0
    # Calibration of the final score, fitted on full-frame validation detections (pedlog.training.calibrate_scores):
    # reported = sigmoid(score_slope * logit(s) + score_offset), s the network's own score. Window-level temperature
    # scaling leaves detections piled up at 0.99-1.00; this makes a reported 0.9 mean about 90% of such detections are
    # pedestrians. Monotonic (slope > 0), so ranking, NMS and refinement are unchanged.
    score_slope: float = 1.0
    score_offset: float = 0.0
    # Or a monotonic table (pedlog.score_table, JSON [[logit(s), reported], ...], both strictly increasing) from
    # isotonic regression, interpolated in logit (table_score); it takes precedence over slope / offset.
    score_table: tuple[tuple[float, float], ...] | None = None
    # What the final score is (pedlog.score_source, SCORE_SOURCES): the proposal window's own score, or the refinement
    # windows' scores around the detection, averaged in logit. The calibration above belongs to one of them.
    score_source: str = "window"

    @property
    def score_calibrated(self) -> bool:
        """Whether the final score is mapped at all."""
        return self.score_table is not None or self.score_slope != 1.0 or self.score_offset != 0.0

    @property
    def geometry(self) -> tuple[float, ...]:
        """The window geometry a first stage and its verifier must share."""
        return (self.window_h, self.window_w, self.stride, self.person_top, self.person_bottom, self.center_x)

    def context_margins(self, verifier: ModelContract) -> Margins | None:
        """Return how many px a verifier's window reaches beyond this first stage's on each side, or None.

        A verifier may see more of the scene around the person than the first stage slides over the frame (context:
        a sign post's top, the ground under the feet): the same nominal pedestrian at the same size, in a window
        wider or taller by whole pixels on each side. None when it is not such a window (another person size, the
        person placed off by a fraction of a pixel, or a smaller window).
        """
        if verifier.person_height != self.person_height:
            return None
        sides = (
            verifier.person_top - self.person_top,
            (verifier.window_h - verifier.person_bottom) - (self.window_h - self.person_bottom),
            verifier.center_x - self.center_x,
            (verifier.window_w - verifier.center_x) - (self.window_w - self.center_x),
        )
        if any(m < 0 or m != int(m) for m in sides):
            return None
        return Margins(*(int(m) for m in sides))

    @property
    def person_height(self) -> float:
        """Height of the nominal pedestrian in the window (px)."""
        return self.person_bottom - self.person_top

    @property
    def nominal_parts(self) -> np.ndarray:
        """The nominal pedestrian's head, left and right foot (3, 2) in window px (head and ankles 3/52 inside)."""
        inset = PART_INSET * self.person_height
        head = (self.center_x, self.person_top + inset)
        foot = (self.center_x, self.person_bottom - inset)
        return np.array([head, foot, foot], np.float32)


def _meta_number(path: Path, meta: dict[str, str], key: str, lo: float, hi: float) -> float:
    """Return the optional metadata number pedlog.KEY, refusing one that is not a number in [lo, hi]."""
    raw = meta[f"pedlog.{key}"]
    try:
        value = float(raw)
    except ValueError as err:
        msg = f"{path}: metadata pedlog.{key}={raw!r} is not a number"
        raise ModelError(msg) from err
    if not lo <= value <= hi:
        msg = f"{path}: metadata pedlog.{key}={raw!r} must lie in [{lo:g}, {hi:g}]"
        raise ModelError(msg)
    return value


TABLE_END_SLOPE = 0.05  # d logit(reported) / d logit(raw) beyond a score table's ends


def logit(score: np.ndarray) -> np.ndarray:
    """Return log(s / (1 - s)) of scores clipped off 0 and 1 (float32 scores saturate there), as float64."""
    s = np.clip(np.asarray(score, np.float64), 1e-7, 1 - 1e-7)
    return np.log(s / (1 - s))


def sigmoid(z: np.ndarray) -> np.ndarray:
    """Return 1 / (1 + exp(-z)) as float64, without overflow."""
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(z, np.float64)))


def table_score(z: np.ndarray, table: tuple[tuple[float, float], ...]) -> np.ndarray:
    """Map logit(raw score) through a score table: linear in logit(reported) between its points, and beyond its ends
    with a small slope, so that the map is strictly increasing everywhere and never ties scores float32 can tell apart
    (interpolating the probabilities themselves and clamping at the ends put every raw score above the last point on
    one float32 value, which reordered detections). Returns float64 probabilities."""
    zs = np.array([t[0] for t in table])
    ls = np.log([t[1] / (1 - t[1]) for t in table])
    z = np.asarray(z, np.float64)
    out = np.interp(z, zs, ls)
    out = np.where(z > zs[-1], ls[-1] + TABLE_END_SLOPE * (z - zs[-1]), out)
    out = np.where(z < zs[0], ls[0] + TABLE_END_SLOPE * (z - zs[0]), out)
    return sigmoid(out)


def table_logit(p: float, table: tuple[tuple[float, float], ...]) -> float:
    """Invert table_score: return the logit of the raw score that a reported score `p` in (0, 1) corresponds to."""
    zs = np.array([t[0] for t in table])
    ls = np.log([t[1] / (1 - t[1]) for t in table])
    target = float(np.log(p / (1 - p)))
    if target > ls[-1]:
        return float(zs[-1] + (target - ls[-1]) / TABLE_END_SLOPE)
    if target < ls[0]:
        return float(zs[0] + (target - ls[0]) / TABLE_END_SLOPE)
    return float(np.interp(target, ls, zs))


def _score_table(path: Path, raw: str) -> tuple[tuple[float, float], ...]:
    """Parse pedlog.score_table: at least two [logit, reported] pairs, both columns strictly increasing, reported in (0, 1)."""
    try:
        rows = json.loads(raw)
        table = tuple((float(z), float(p)) for z, p in rows)
    except (ValueError, TypeError) as err:
        msg = f"{path}: metadata pedlog.score_table is not a JSON list of [logit, score] pairs"
        raise ModelError(msg) from err
    z = np.array([t[0] for t in table])
    p = np.array([t[1] for t in table])
    if len(table) < 2 or not (np.all(np.diff(z) > 0) and np.all(np.diff(p) > 0) and p[0] > 0 and p[-1] < 1):
        msg = f"{path}: metadata pedlog.score_table must hold >= 2 pairs, both columns strictly increasing, scores in (0, 1)"
        raise ModelError(msg)
    return table


def read_contract(path: Path, meta: dict[str, str]) -> ModelContract:
    """Return the contract in a model's metadata map (path only names the model in errors); raise ModelError if bad."""
    vals: dict[str, float] = {}
    for key in REQUIRED_META:
        raw = meta.get(f"pedlog.{key}")
        if raw is None:
            msg = (
                f"{path}: metadata key pedlog.{key} is missing; "
                "pedlog models carry the window geometry (see pedlog.perception.contract)"
            )
            raise ModelError(msg)
        try:
            vals[key] = float(raw)
        except ValueError as err:
            msg = f"{path}: metadata pedlog.{key}={raw!r} is not a number"
            raise ModelError(msg) from err
    c = ModelContract(
        window_h=int(vals["window_h"]),
        window_w=int(vals["window_w"]),
        stride=int(vals["stride"]),
        person_top=vals["person_top"],
        person_bottom=vals["person_bottom"],
        center_x=vals["center_x"],
        parts=meta.get("pedlog.parts", "1").strip() != "0",
        name=meta.get("pedlog.name", path.stem),
        feet_order=meta.get("pedlog.feet_order", "anatomical").strip(),
    )
    if "pedlog.operating_threshold" in meta:
        c = replace(c, operating_threshold=_meta_number(path, meta, "operating_threshold", 0.0, 1.0))
    if "pedlog.part_gain" in meta:
        c = replace(c, part_gain=_meta_number(path, meta, "part_gain", 0.5, 2.0))
    if "pedlog.part_shift" in meta:
        c = replace(c, part_shift=_meta_number(path, meta, "part_shift", -0.5, 0.5))
    if "pedlog.score_slope" in meta:
        c = replace(c, score_slope=_meta_number(path, meta, "score_slope", 1e-3, 1e3))
    if "pedlog.score_offset" in meta:
        c = replace(c, score_offset=_meta_number(path, meta, "score_offset", -1e3, 1e3))
    if "pedlog.score_table" in meta:
        c = replace(c, score_table=_score_table(path, meta["pedlog.score_table"]))
    if "pedlog.score_source" in meta:
        source = meta["pedlog.score_source"].strip()
        if source not in SCORE_SOURCES:
            msg = f"{path}: metadata pedlog.score_source={source!r} must be one of {', '.join(SCORE_SOURCES)}"
            raise ModelError(msg)
        c = replace(c, score_source=source)
    if meta.get("pedlog.role", "").strip() == "verifier":
        raw = meta.get("pedlog.proposal_threshold", "")
        try:
            thr = float(raw)
        except ValueError as err:
            msg = f"{path}: a verifier needs metadata pedlog.proposal_threshold as a number, found {raw!r}"
            raise ModelError(msg) from err
        if not 0.0 <= thr < 1.0:
            msg = f"{path}: metadata pedlog.proposal_threshold={raw!r} must lie in [0, 1)"
            raise ModelError(msg)
        c = replace(c, proposal_threshold=thr)
    if not (c.window_h > 0 and c.window_w > 0 and c.stride > 0 and 0 <= c.person_top < c.person_bottom <= c.window_h):
        msg = f"{path}: inconsistent window geometry in metadata ({c})"
        raise ModelError(msg)
    return c
