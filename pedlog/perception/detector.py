"""Find pedestrians and their head and feet in one RGB frame with pedlog's ONNX network; the only onnxruntime import.

What a model must hold (inputs, outputs, metadata, verifiers) is the model contract in ``pedlog.perception.contract``;
the box math (NMS, boxes from head and feet) is in ``pedlog.perception.boxes``.

How a frame is searched
-----------------------
An image pyramid with one level per ``scale_step`` of pedestrian height, from ``min_height_px`` up to the image height
(or ``max_height_px``): at each level the image is resized so that the pedestrians of that level's height are
person_bottom - person_top (52) px tall, edge-replicated so that people at the border (and as tall as the image) still
fit a window, and the whole level is scored in one fully convolutional pass. With ``feet_rows`` (the ground-plane
constraint: person height in px -> the image rows where that person's feet can be) only the band of rows that windows
with their feet in that range can occupy is scored. ``feet_rows`` must be a pure function of the height; it may
also take an array of heights and return two arrays (as ``pedlog.perception.geometry.feet_rows`` does), and an infinite limit
leaves that side unconstrained. The bands are cached per constraint (equal ``functools.partial`` objects of hashable
arguments count as one) and image size, so the constraint is evaluated once per camera, not once per frame.
By default the pyramid is searched coarse to fine (``coarse_threshold``, pedlog.perception.search): every third level
and the top one are scored whole, the levels between only around the windows of their nearest coarse level that
score at least ``coarse_threshold``, with exactly the pixels the whole level would give there.
Windows above ``threshold`` are decoded: the parts to image pixels, the box from the parts (top = head_y - 3/46 span,
bottom = ankle_y + 3/46 span, width 0.41 x height; for detection-only models the window's nominal box), then greedy
NMS at ``nms_iou``, which also drops detections mostly (``nms_contained``) inside a better one. With a verifier, the
windows above its proposal threshold are rescored (and their parts regressed) by it before NMS; a verifier whose
window is larger (``ModelContract.context_margins``) gets each window with that much of the level around it. Each kept
detection is then refined (``refine_steps``): windows at six scales around it (on its feet and on its centre) are
scored, their head and feet are averaged with weights in proportion to each window's odds, and a second NMS merges
detections that now coincide. With ``rescore`` (the default for a final stage whose metadata says
``pedlog.score_source`` "refined"), the detection's score becomes the final stage's scores of those refinement windows
(and their mirror images), averaged in logit with the same odds weights, which the score calibration was fitted on;
the proposals refined are then those whose own score is at least RESCORE_FLOOR, and ``threshold`` applies to the new
score. Last, the final stage's part calibration (``pedlog.part_gain``, ``pedlog.part_shift``) is applied and the box
rebuilt from the calibrated parts.

Sessions run sequentially with ``threads`` intra-op threads (default: all cores) and without busy-waiting.
"""

from __future__ import annotations

import functools
import hashlib
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from pedlog.errors import ModelError
from pedlog.perception import search
from pedlog.perception.boxes import BOX_ASPECT, boxes_from_parts, calibrate_parts, fitted_boxes, image_order_feet, nms
from pedlog.perception.contract import (
    DEFAULT_MODEL_NAME,
    DEFAULT_VERIFIER_NAME,
    NO_MARGINS,
    Margins,
    ModelContract,
    default_model_path,
    logit,
    read_contract,
    sigmoid,
    table_logit,
    table_score,
)
from pedlog.types import Detections

# Box heights, relative to a detection's, that Detector.refine scores around it (the pyramid's step is 1.25).
REFINE_SCALES = (0.85, 0.92, 1.0, 1.08, 1.17, 1.27)
# With rescoring, the final stage's score of its proposal window that a detection needs to be refined and rescored
# (before NMS). Chosen on validation frames (CamVid 0006R0 at 2x; MODEL_CARD "Rescoring"): the highest of 0.003, 0.01,
# 0.05, 0.1, 0.3, 0.5 and 0.9 that kept the lowest LAMR; 0.5 lost a person.
RESCORE_FLOOR = 0.3

FeetRows = Callable[[float], tuple[float, float]]


@dataclass
class Level:
    """One pyramid level: scale factors image -> level (sx, sy), padding, and the rows of windows to score."""

    person_px: float  # pedestrian height (image px) this level is tuned to
    octave: int  # resampled from the image halved this many times
    sx: float
    sy: float
    width: int  # resized image size, before padding
    height: int
    pad: tuple[int, int, int, int]  # top, bottom, left, right (level px)
    rows: tuple[int, int]  # first and last output row (window index) to score, inclusive


@dataclass
class Candidates:
    """Every window above threshold before NMS: score (n,), parts (n, 3, 2) image px, box (n, 4), level and cell."""

    score: np.ndarray
    parts: np.ndarray
    xyxy: np.ndarray
    level: np.ndarray  # (n,) int
    cell: np.ndarray  # (n, 2) int: output row, column in the full (uncropped) level
    # (n, h, w, 3) uint8: the pixels each score was computed on, with the context margins asked for around them
    windows: np.ndarray | None = None

    @staticmethod
    def empty(window_shape: tuple[int, int] | None = None) -> Candidates:
        """Return no candidates (with an empty (0, h, w, 3) windows array when window_shape is given)."""
        windows = None if window_shape is None else np.zeros((0, *window_shape, 3), np.uint8)
        return Candidates(
            np.zeros(0, np.float32), np.zeros((0, 3, 2), np.float32), np.zeros((0, 4), np.float32),
            np.zeros(0, np.int64), np.zeros((0, 2), np.int64), windows,
        )


def _cache_key(feet_rows: FeetRows, height: int, width: int) -> tuple[object, ...] | None:
    """Return a hashable key that identifies a ground-plane constraint, or None when it cannot be cached."""
    # The pipeline builds functools.partial(geometry.feet_rows, camera, mounting) per frame: equal partials of frozen
    # dataclasses give equal keys, so the (slow, bisection-based) rows are computed once per camera.
    if isinstance(feet_rows, functools.partial):
        key: tuple[object, ...] = (feet_rows.func, feet_rows.args, tuple(sorted(feet_rows.keywords.items())))
    else:
        key = (feet_rows,)
    key = (*key, height, width)
    try:
        hash(key)
    except TypeError:
        return None
    return key


def _feet_limits(feet_rows: FeetRows, heights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Evaluate feet_rows at every height (k,): (lo (k,), hi (k,)); one call when it accepts an array."""
    try:
        res = feet_rows(heights)  # type: ignore[arg-type]
    except Exception:  # any failure means a scalar-only callable: ask it one height at a time below
        res = None
    if res is not None and len(res) == 2:
        lo, hi = np.asarray(res[0], np.float64), np.asarray(res[1], np.float64)
        if lo.shape == hi.shape == heights.shape:
            return np.minimum(lo, hi), np.maximum(lo, hi)
    pairs = np.array([feet_rows(float(p)) for p in heights], np.float64).reshape(-1, 2)
    return pairs.min(axis=1), pairs.max(axis=1)


def _odds_weights(score: np.ndarray) -> np.ndarray:
    """Row-normalised weights in proportion to each score's odds s / (1 - s) (n, k); scores are clipped off 0 and 1.

    Computed as exp(logit - max logit), so one window scoring 1 - 1e-7 does not overflow the rest to nothing.
    """
    z = logit(score)
    w = np.exp(z - z.max(axis=1, keepdims=True))
    return w / w.sum(axis=1, keepdims=True)


def _octave(octaves: list[np.ndarray], k: int) -> np.ndarray:
    """Return the image halved k times by exact 2x2 box filtering (octaves[0] is the image), adding what is missing.

    Cheap and anti-aliased: the source of every pyramid level and of refinement's windows.
    """
    while len(octaves) <= k:
        src = octaves[-1]
        h2, w2 = src.shape[0] // 2, src.shape[1] // 2
        octaves.append(cv2.resize(src[: 2 * h2, : 2 * w2], (w2, h2), interpolation=cv2.INTER_AREA))
    return octaves[k]


def _crop_windows(band: np.ndarray, ys: np.ndarray, xs: np.ndarray, wh: int, ww: int) -> np.ndarray:
    """Cut (n, wh, ww, 3) windows with top-left corners (ys, xs) out of a level band, edge-replicating any shortfall.

    The network's receptive field is one row and column short of the window, so the band may end one row early.
    """
    short_y = max(0, int(ys.max()) + wh - band.shape[0]) if len(ys) else 0
    short_x = max(0, int(xs.max()) + ww - band.shape[1]) if len(xs) else 0
    if short_y or short_x:
        band = cv2.copyMakeBorder(band, 0, short_y, 0, short_x, cv2.BORDER_REPLICATE)
    view = np.lib.stride_tricks.sliding_window_view(band, (wh, ww, 3))[:, :, 0]
    return np.ascontiguousarray(view[ys, xs])


class _Scratch:
    """Flat buffers reused for every pyramid level of every frame, each grown to the largest size asked of it.

    A fresh multi-megabyte array per level is fresh pages from the kernel each time (glibc maps such sizes): in the
    pipeline, converting the bands to float took 11 ms a 1242x375 frame that way, 5 ms in reused memory. Memory
    stays what the largest level needs, as before. A Detector (and so its scratch) belongs to one thread at a time.
    """

    def __init__(self) -> None:
        self._flat: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype: type[np.generic]) -> np.ndarray:
        """Return a C-contiguous array of `shape` over buffer `name`; its previous contents are overwritten."""
        n = int(np.prod(shape))
        flat = self._flat.get(name)
        if flat is None or flat.size < n or flat.dtype != dtype:
            flat = self._flat[name] = np.empty(n, dtype)
        return flat[:n].reshape(shape)


class Detector:
    """A pedestrian detector over pedlog's ONNX network (see pedlog.perception.contract for the model contract).

    Not for several threads at once (its buffers are its own): pedlog.pipeline.detecting gives each worker one.
    """

    def __init__(
        self,
        model_path: Path | None = None,
        threshold: float | None = None,
        min_height_px: float = 50.0,
        max_height_px: float | None = None,
        scale_step: float = 1.25,
        threads: int | None = None,
        nms_iou: float = 0.4,
        nms_contained: float | None = 0.65,
        verifier: Path | str | None = "auto",
        refine_steps: int = 1,
        part_calibration: bool = True,
        refine_flip: bool = True,
        score_calibration: bool = True,
        coarse_threshold: float | None = search.COARSE_THRESHOLD,
        rescore: bool | None = None,
    ) -> None:
        """Load a model (default: the shipped one) and, with `verifier`, a second stage that rescores its proposals.

        verifier "auto" means the shipped verifier when the shipped first stage is used (and installed), else none;
        None means one stage; a path names a verifier model. `threshold` applies to the final (verified) score;
        None takes the operating point in the final stage's metadata (``pedlog.operating_threshold``), else 0.5.
        `part_calibration` applies the final stage's ``pedlog.part_gain`` / ``pedlog.part_shift`` to the head and
        feet that detect() reports (off only to fit them). `refine_flip` also scores the mirror image of each
        refinement window (see refine()). `score_calibration` maps the final stage's scores through its
        ``pedlog.score_table`` or ``pedlog.score_slope`` / ``score_offset`` (off only to fit them; the threshold is
        then in raw units). `coarse_threshold` searches coarse to fine (pedlog.perception.search): every few
        levels whole, the levels between only around the windows of the coarse ones that score at least this; None
        scores every level whole (the full pyramid). `rescore` scores each detection by its refinement windows (see
        the module's docstring); None does so when the final stage's metadata says its calibration was fitted so
        (``pedlog.score_source`` "refined").
        """
        if scale_step <= 1.0:
            msg = f"scale_step must be > 1 (got {scale_step:g})"
            raise ValueError(msg)
        if min_height_px <= 0:
            msg = f"min_height_px must be positive (got {min_height_px:g})"
            raise ValueError(msg)
        self.path = Path(model_path) if model_path is not None else default_model_path()
        self.threshold = 0.5 if threshold is None else float(threshold)  # None: default_threshold, once loaded
        self.min_height_px = float(min_height_px)
        self.max_height_px = None if max_height_px is None else float(max_height_px)
        self.scale_step = float(scale_step)
        self.nms_iou = float(nms_iou)
        self.nms_contained = None if nms_contained is None else float(nms_contained)
        self.refine_steps = int(refine_steps)
        self.part_calibration = bool(part_calibration)
        self.refine_flip = bool(refine_flip)
        self.score_calibration = bool(score_calibration)
        self.coarse_threshold = None if coarse_threshold is None else float(coarse_threshold)
        self._session = self._open(self.path, threads)
        self._network_s = 0.0  # seconds inside onnxruntime's run (network_seconds)
        self._contract = read_contract(self.path, self._session.get_modelmeta().custom_metadata_map)
        self._check_shapes()
        self._sha256: str | None = None
        self._band_cache: dict[tuple[object, ...], list[Level]] = {}
        self._scratch = _Scratch()
        self.verifier: Detector | None = None
        # How far the verifier's window reaches beyond the first stage's (a verifier that sees context); none else.
        self._margins = NO_MARGINS
        if isinstance(verifier, str) and verifier == "auto":
            shipped = default_model_path(DEFAULT_VERIFIER_NAME)
            verifier = shipped if model_path is None and shipped.is_file() else None
        if verifier is not None:
            self.verifier = Detector(Path(verifier), threshold=0.0, threads=threads, verifier=None)
            vc = self.verifier.contract
            if vc.proposal_threshold is None:
                msg = f"{verifier}: not a verifier (metadata pedlog.role is not 'verifier'); pass it as the model instead"
                raise ModelError(msg)
            margins = self._contract.context_margins(vc)
            if margins is None:
                msg = (
                    f"{verifier}: its window geometry {vc.geometry} does not contain the model's "
                    f"{self._contract.geometry}; a verifier must see the first stage's windows (the same person size "
                    "and place, with whole pixels of context around them at most)"
                )
                raise ModelError(msg)
            self._margins = margins
        if threshold is None:
            self.threshold = self.default_threshold
        self.rescore = self.final_contract.score_source == "refined" if rescore is None else bool(rescore)

    @property
    def default_threshold(self) -> float:
        """The threshold `threshold=None` takes: the final stage's operating point (its metadata), else 0.5."""
        op = self.final_contract.operating_threshold
        return 0.5 if op is None else op

    # -- scores --------------------------------------------------------------------------------------------------

    def calibrated(self, score: np.ndarray) -> np.ndarray:
        """Map the final stage's own scores to reported ones (its score calibration; identity if it has none)."""
        c = self.final_contract
        score = np.asarray(score, np.float32)
        if not self.score_calibration or not c.score_calibrated:
            return score
        z = logit(score)
        if c.score_table is not None:
            return table_score(z, c.score_table).astype(np.float32)
        return sigmoid(c.score_slope * z + c.score_offset).astype(np.float32)

    def raw_threshold(self, threshold: float) -> float:
        """Return the final stage's own score that `threshold` (in reported units) corresponds to."""
        c = self.final_contract
        if not self.score_calibration or not c.score_calibrated or threshold <= 0.0:
            return float(threshold)
        t = min(max(float(threshold), 1e-7), 1 - 1e-7)
        platt = (np.log(t / (1 - t)) - c.score_offset) / c.score_slope
        z = table_logit(t, c.score_table) if c.score_table is not None else platt
        return float(sigmoid(z))

    # -- loading -------------------------------------------------------------------------------------------------

    @staticmethod
    def _open(path: Path, threads: int | None) -> ort.InferenceSession:
        if not path.is_file():
            hint = (
                " (the shipped model is missing: reinstall pedlog or pass --model)"
                if path.name == DEFAULT_MODEL_NAME
                else ""
            )
            msg = f"model file {path} does not exist{hint}"
            raise ModelError(msg)
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.intra_op_num_threads = threads or os.cpu_count() or 1
        opts.inter_op_num_threads = 1
        # No busy-waiting between ops: on a small machine the decoder, tracker and viewer share the cores, and
        # spinning workers steal their time (on 2 shared cores, spinning made a frame 2x slower).
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        opts.log_severity_level = 3  # onnxruntime's warnings would reach the user's terminal
        try:
            # Bytes, not a path: onnxruntime then never looks for external data next to an untrusted file.
            sess = ort.InferenceSession(path.read_bytes(), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as err:  # onnxruntime raises its own hierarchy (InvalidProtobuf, Fail, ...)
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            msg = f"{path} is not a loadable ONNX model: {first[:200]}"
            raise ModelError(msg) from err
        inputs = [(i.name, i.type, len(i.shape)) for i in sess.get_inputs()]
        if len(inputs) != 1 or inputs[0][0] != "image" or inputs[0][1] != "tensor(float)" or inputs[0][2] != 4:
            msg = f"{path}: expected one float32 input 'image' of shape (N,3,H,W), found {inputs}"
            raise ModelError(msg)
        outputs = {o.name for o in sess.get_outputs()}
        if not {"score", "parts"} <= outputs:
            msg = f"{path}: expected outputs 'score' and 'parts', found {sorted(outputs)}"
            raise ModelError(msg)
        return sess

    def _check_shapes(self) -> None:
        c = self._contract
        try:
            s, p = self._run(np.zeros((1, 3, c.window_h, c.window_w), np.float32))
        except Exception as err:
            msg = f"{self.path}: the model fails on one {c.window_h}x{c.window_w} window: {str(err).splitlines()[0][:200]}"
            raise ModelError(msg) from err
        if s.shape != (1, 1, 1, 1) or p.shape != (1, 6, 1, 1):
            msg = (
                f"{self.path}: one {c.window_h}x{c.window_w} window must give score (1,1,1,1) and parts (1,6,1,1), "
                f"got {s.shape} and {p.shape}"
            )
            raise ModelError(msg)

    def _run(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t0 = time.perf_counter()
        s, p = self._session.run(["score", "parts"], {"image": x})
        self._network_s += time.perf_counter() - t0
        return s, p

    @property
    def network_seconds(self) -> float:
        """Seconds spent inside onnxruntime by this detector and its verifier since they were loaded.

        Why: it is the part of detection that no change around the networks can cut, so `pedlog bench` measures with
        it the lowest ratio to the decode floor that a pipeline running these networks on every frame can reach.
        Two clock reads a network call (a few a frame) cost well under a microsecond.
        """
        return self._network_s + (self.verifier.network_seconds if self.verifier is not None else 0.0)

    # -- properties ----------------------------------------------------------------------------------------------

    @property
    def name(self) -> str:
        """The model's name (metadata pedlog.name, else the file's stem), with the verifier's after a '+'."""
        if self.verifier is not None:
            return f"{self._contract.name}+{self.verifier.name}"
        return self._contract.name

    @property
    def sha256(self) -> str:
        """The SHA-256 of the model file, hex."""
        if self._sha256 is None:
            self._sha256 = hashlib.sha256(self.path.read_bytes()).hexdigest()
        return self._sha256

    @property
    def contract(self) -> ModelContract:
        """The model's window geometry and whether its parts output is trained."""
        return self._contract

    @property
    def context_margins(self) -> Margins:
        """How many px the verifier's window reaches beyond the first stage's on each side (none without one)."""
        return self._margins

    # -- windows -------------------------------------------------------------------------------------------------

    def score_windows(self, windows: np.ndarray, batch: int = 1024) -> tuple[np.ndarray, np.ndarray]:
        """Score window crops (n, window_h, window_w, 3) uint8 RGB: probability (n,) and parts (n, 3, 2) window px."""
        c = self._contract
        windows = np.asarray(windows)
        if windows.ndim != 4 or windows.shape[1:] != (c.window_h, c.window_w, 3):
            msg = f"windows must have shape (n, {c.window_h}, {c.window_w}, 3), got {windows.shape}"
            raise ValueError(msg)
        scores, parts = [], []
        for i in range(0, len(windows), batch):
            x = np.ascontiguousarray(windows[i : i + batch].transpose(0, 3, 1, 2), dtype=np.float32)
            s, p = self._run(x)
            scores.append(s[:, 0, 0, 0])
            parts.append(p[:, :, 0, 0])
        if not scores:
            return np.zeros(0, np.float32), np.zeros((0, 3, 2), np.float32)
        p = np.concatenate(parts).reshape(-1, 3, 2) * np.array([c.window_w, c.window_h], np.float32)
        return np.concatenate(scores), p

    def score_cascade(self, windows: np.ndarray, batch: int = 1024) -> tuple[np.ndarray, np.ndarray]:
        """Score window crops through both stages: what detect() would report for each window (see score_windows).

        A window the first stage does not propose scores 0; the others get the verifier's score and parts. Without a
        verifier this is score_windows. The windows are the final stage's size: with a verifier that sees context
        (`context_margins`), the first stage scores their middle. The feet come in image order (left foot = the
        image-left one) in the final stage's window px, and a detection-only final stage gives the window's nominal
        head and feet.
        """
        m = self._margins
        windows = np.asarray(windows)
        inner = windows[:, m.top : windows.shape[1] - m.bottom, m.left : windows.shape[2] - m.right] if m.any else windows
        score, parts = self.score_windows(inner, batch)
        final = self.verifier or self
        if self.verifier is not None and len(score):
            proposed = score >= float(self.verifier.contract.proposal_threshold)
            vs, parts = self.verifier.score_windows(windows, batch)
            score = np.where(proposed, vs, 0.0).astype(np.float32)
        if not final.contract.parts:  # untrained parts: the nominal ones, as detect() reports them
            parts = np.broadcast_to(final.contract.nominal_parts, parts.shape)
        return score, image_order_feet(parts)

    # -- frames --------------------------------------------------------------------------------------------------

    def levels(
        self, height: int, width: int, feet_rows: FeetRows | None = None, spread: float = 0.5
    ) -> list[Level]:
        """Plan the pyramid for an image of this size: one Level per scale (the band of rows when feet_rows is given).

        A level's band holds the feet of people within `spread` pyramid steps of its height (0.5: those nearer this
        level than any other). Coarse to fine asks its coarse levels for their neighbours' bands too
        (search.SEED_SPREAD), so that they can seed them; both are computed, and cached, together.
        """
        if feet_rows is None:
            return self._plan(height, width)
        key = _cache_key(feet_rows, height, width)
        if key is not None and (*key, spread) in self._band_cache:
            return self._band_cache[(*key, spread)]
        plan = self._plan(height, width)
        # Sample each level's range of heights, for its own band and coarse to fine's seeding band at once: one
        # vectorised call where feet_rows takes arrays (geometry.feet_rows), once per camera.
        spreads = sorted({0.5, search.SEED_SPREAD, spread})
        heights = np.concatenate([
            np.geomspace(lv.person_px / self.scale_step**sp, lv.person_px * self.scale_step**sp, 5)
            for sp in spreads for lv in plan
        ])
        lo, hi = _feet_limits(feet_rows, heights)
        bands: dict[float, list[Level]] = {}
        for si, sp in enumerate(spreads):
            out = bands[sp] = []
            for k, lv in enumerate(plan):
                at = 5 * (si * len(plan) + k)
                band = self._band(float(np.min(lo[at : at + 5])), float(np.max(hi[at : at + 5])), lv)
                if band is not None:
                    out.append(replace(lv, rows=band))
            if key is not None:
                if len(self._band_cache) >= 16:
                    self._band_cache.pop(next(iter(self._band_cache)))
                self._band_cache[(*key, sp)] = out
        return bands[spread]

    def _plan(self, height: int, width: int) -> list[Level]:
        """Return every level of the full pyramid for an image of this size."""
        c = self._contract
        top_h = float(height) if self.max_height_px is None else min(self.max_height_px, float(height))
        top_h = max(top_h, self.min_height_px)
        # The last level's range (its height times sqrt(step)) reaches the tallest person.
        n = max(1, int(np.ceil(np.log(top_h / self.min_height_px) / np.log(self.scale_step) - 0.5 - 1e-9)) + 1)
        # Room for people whose head touches the top, whose feet touch the bottom or who stand at the side.
        pt = int(np.ceil(c.person_top))
        pb = int(np.ceil(c.window_h - c.person_bottom))
        pl = int(np.ceil(c.window_w / 2))
        out: list[Level] = []
        for k in range(n):
            person = self.min_height_px * self.scale_step**k
            s = c.person_height / person
            w, h = max(1, round(width * s)), max(1, round(height * s))
            # cv2's INTER_AREA is slow for non-integer factors: halve the image by exact 2x2 box filtering (cheap,
            # anti-aliased) as often as the level allows, then resample bilinearly by a factor in (0.5, 1].
            octave = 0
            while (width >> (octave + 1)) >= w and (height >> (octave + 1)) >= h:
                octave += 1
            # Each step maps pixel centres as (x + 0.5) * f - 0.5, so the steps compose to the same form.
            sx = w / (width >> octave) / 2**octave
            sy = h / (height >> octave) / 2**octave
            extra_b = max(0, c.window_h - (h + pt + pb))
            extra_r = max(0, c.window_w - (w + 2 * pl))
            pad = (pt, pb + extra_b, pl, pl + extra_r)
            last = (h + pad[0] + pad[1] - c.window_h) // c.stride  # windows that lie wholly inside the padded level
            out.append(Level(person, octave, sx, sy, w, h, pad, (0, int(last))))
        return out

    def _band(self, lo: float, hi: float, lv: Level) -> tuple[int, int] | None:
        """Return the output rows whose windows put the feet in image rows lo..hi, or None when no window does."""
        c = self._contract
        last = lv.rows[1]

        # Window row i has its nominal feet at level row stride*i - pad_top + person_bottom.
        def to_i(y_img: float) -> float:
            return ((y_img + 0.5) * lv.sy - 0.5 + lv.pad[0] - c.person_bottom) / c.stride

        # An infinite or undefined limit (geometry says no standing person fits) constrains nothing on that side.
        i0 = max(0, int(np.floor(to_i(lo)))) if np.isfinite(lo) else 0
        i1 = min(last, int(np.ceil(to_i(hi)))) if np.isfinite(hi) else last
        if i1 < i0:
            return None
        return i0, i1

    def candidates(
        self,
        image: np.ndarray,
        feet_rows: FeetRows | None = None,
        with_windows: bool = False,
        threshold: float | None = None,
        margins: Margins | None = None,
    ) -> Candidates:
        """Score every pyramid window of an (H, W, 3) uint8 RGB image and return those above threshold, before NMS.

        This is the first stage alone. With `with_windows` the candidates also carry their window crops (what a
        second-stage model rescores), grown by `margins` on each side (default: the verifier's context margins, so
        that the crops are the verifier's windows), with the level's own pixels there and edge replication beyond
        the image, as the level is padded; `threshold` overrides the detector's own.
        """
        # The threshold is in reported units: a first stage that is the final stage compares its own scores with the
        # raw score it corresponds to.
        if threshold is not None:
            thr = float(threshold)
        else:
            thr = self.raw_threshold(self.threshold) if self.verifier is None else self.threshold
        image = self._check_image(image)
        c = self._contract
        m = (self._margins if margins is None else margins) if with_windows else NO_MARGINS
        h0, w0 = image.shape[:2]
        res: dict[str, list[np.ndarray]] = {"score": [], "parts": [], "nominal": [], "level": [], "cell": [], "win": []}
        octaves = [image]  # image, then halved by 2x2 box filtering: cheap, anti-aliased sources for every level
        levels = self.levels(h0, w0, feet_rows)
        found: dict[int, list[tuple[np.ndarray, ...]]] = {}  # level -> its candidates' arrays, kept in level order
        if self.coarse_threshold is None:
            for li, lv in enumerate(levels):
                band = self._band_pixels(octaves, lv, m)
                cells = (lv.rows[0], lv.rows[1], 0, None)
                found[li] = [self._score_region(band, lv, li, cells, thr, with_windows, margins=m)]
        else:
            wide = levels if feet_rows is None else self.levels(h0, w0, feet_rows, spread=search.SEED_SPREAD)
            found = self._coarse_to_fine(octaves, levels, wide, thr, with_windows, m)
        for li in sorted(found):
            parts = [part for part in found[li] if part[0].size]
            if len(parts) > 1:  # regions of one level: back into the whole level's row-major order
                joined = [np.concatenate(arrays) if arrays[0] is not None else None for arrays in zip(*parts, strict=True)]
                order = np.lexsort((joined[4][:, 1], joined[4][:, 0]))
                parts = [tuple(a[order] if a is not None else None for a in joined)]
            for part in parts:
                for key, value in zip(("score", "parts", "nominal", "level", "cell", "win"), part, strict=True):
                    res[key].append(value)
        if not res["score"]:
            shape = (c.window_h + m.top + m.bottom, c.window_w + m.left + m.right)
            return Candidates.empty(shape if with_windows else None)
        parts = np.concatenate(res["parts"]).astype(np.float32)
        boxes = boxes_from_parts(parts)
        # A trained model can still put the head below the feet on an odd window: use the window's box there.
        bad = ~(boxes[:, 3] > boxes[:, 1])
        if bad.any():
            boxes[bad] = boxes_from_parts(np.concatenate(res["nominal"])[bad])
        return Candidates(
            np.concatenate(res["score"]).astype(np.float32),
            parts,
            boxes.astype(np.float32),
            np.concatenate(res["level"]),
            np.concatenate(res["cell"]),
            np.concatenate(res["win"]) if with_windows else None,
        )

    def _score_region(
        self, band: np.ndarray, lv: Level, li: int, cells: tuple[int, int, int, int | None], thr: float,
        with_windows: bool, seed_threshold: float | None = None, margins: Margins = NO_MARGINS,
    ) -> tuple[np.ndarray, ...]:
        """Score the windows of rows cells[0]..cells[1], columns cells[2]..cells[3] (None: all) of a level's band.

        Returns (score, parts, nominal parts, level, cell, windows) of the windows at or above thr and, with
        seed_threshold, a seventh array: the image (x, y) centres of the windows at or above it (coarse-to-fine seeds).
        The band's row 0 is window row lv.rows[0] (after `margins.top` rows of context, and `margins.left` columns
        of it, which the first stage does not score: _band_pixels); a region is cut at multiples of the stride, so
        valid convolutions score its windows exactly as they score them in the whole band. The windows are cut with
        the margins around them.
        """
        c = self._contract
        r0, r1, c0, c1 = cells
        inner_w = band.shape[1] - margins.left - margins.right
        top, left = (r0 - lv.rows[0]) * c.stride, c0 * c.stride
        bottom = (r1 - lv.rows[0]) * c.stride + c.window_h
        right = inner_w if c1 is None else min(inner_w, c1 * c.stride + c.window_w)
        region = band[margins.top + top : margins.top + bottom, margins.left + left : margins.left + right]
        x = self._scratch.get("input", (1, 3, *region.shape[:2]), np.float32)
        x[0] = region.transpose(2, 0, 1)  # one casting copy, into memory kept from the last frame (see _Scratch)
        s, p = self._run(x)
        ncols = s.shape[3] if c1 is None else c1 - c0 + 1
        s = s[0, 0, : r1 - r0 + 1, :ncols]
        p = p[0, :, : r1 - r0 + 1, :ncols]
        low = thr if seed_threshold is None else min(thr, seed_threshold)
        ii, jj = np.nonzero(s >= low)
        sc = s[ii, jj]
        seeds = None
        if seed_threshold is not None:
            seed = sc >= seed_threshold
            centre = np.full((int(seed.sum()), 1, 2), 0.5, np.float32)  # the window's centre, in window fractions
            seeds = self._to_image(centre, lv, ii[seed] + r0, jj[seed] + c0)[:, 0]
            keep = sc >= thr
            ii, jj, sc = ii[keep], jj[keep], sc[keep]
        nominal = self._nominal_parts(len(ii))
        part = p[:, ii, jj].T.reshape(-1, 3, 2) if c.parts else nominal  # fractions of the window
        wins = None
        if with_windows:  # the band holds each window's context at the same offsets: cut window and margins at once
            wh, ww = c.window_h + margins.top + margins.bottom, c.window_w + margins.left + margins.right
            wins = _crop_windows(band, top + ii * c.stride, left + jj * c.stride, wh, ww)
        out = (
            sc, self._to_image(part, lv, ii + r0, jj + c0), self._to_image(nominal, lv, ii + r0, jj + c0),
            np.full(ii.size, li), np.stack([ii + r0, jj + c0], axis=1), wins,
        )
        return out if seeds is None else (*out, seeds)

    def _coarse_to_fine(
        self, octaves: list[np.ndarray], levels: list[Level], wide: list[Level], thr: float, with_windows: bool,
        margins: Margins = NO_MARGINS,
    ) -> dict[int, list[tuple[np.ndarray, ...]]]:
        """Score the coarse levels whole, then the fine levels around the coarse windows that seed them (search.py).

        `wide` is the same pyramid with the bands of the coarse levels' neighbours (search.SEED_SPREAD): with the
        ground plane, a person of a fine level's height stands lower in the frame than the coarse level's own band
        reaches, and only the wide band scores the coarse window that seeds it. Candidates stay in each level's own
        band, as the full pyramid's do.
        """
        c = self._contract
        by_height = {lv.person_px: lv for lv in wide}
        assert self.coarse_threshold is not None
        index = [search.level_index(lv.person_px, self.min_height_px, self.scale_step) for lv in levels]
        found: dict[int, list[tuple[np.ndarray, ...]]] = {}
        seeds: dict[int, np.ndarray] = {}
        # The top level is coarse too: the smallest image, and the only neighbour of a top level that is not.
        coarse = {k for k in index if search.is_coarse(k)} | {max(index, default=0)}
        for li, lv in enumerate(levels):
            if index[li] in coarse:
                wl = by_height.get(lv.person_px, lv)
                band = self._band_pixels(octaves, wl, margins)
                *part, seeds[index[li]] = self._score_region(
                    band, wl, li, (wl.rows[0], wl.rows[1], 0, None), thr, with_windows, self.coarse_threshold, margins
                )
                own = (part[4][:, 0] >= lv.rows[0]) & (part[4][:, 0] <= lv.rows[1])
                found[li] = [tuple(a[own] if a is not None else None for a in part)]
        for li, lv in enumerate(levels):
            k = index[li]
            if k in coarse:
                continue
            # Seeds from the nearest coarse level(s): one step of scale away, or two when levels in between are gone.
            gap = min(abs(j - k) for j in coarse)
            near = [seeds[j] for j in sorted(coarse) if abs(j - k) == gap and len(seeds[j])]
            if not near:
                continue
            ncols = (lv.width + lv.pad[2] + lv.pad[3] - c.window_w) // c.stride + 1
            cells = search.seed_cells(
                np.concatenate(near), (lv.sx, lv.sy), (lv.pad[0], lv.pad[2]), (c.window_h, c.window_w), c.stride
            )
            boxes = search.regions(cells, lv.rows, ncols)
            if not boxes:
                continue
            band = self._band_pixels(octaves, lv, margins)
            found[li] = [self._score_region(band, lv, li, box, thr, with_windows, margins=margins) for box in boxes]
        return found

    def _band_pixels(self, octaves: list[np.ndarray], lv: Level, margins: Margins = NO_MARGINS) -> np.ndarray:
        """Return the padded level's rows that hold the windows of lv.rows (edge-replicated beyond the image).

        `margins` grows the band by that many px of the level on each side: the context a verifier sees around the
        first stage's windows, the level's own pixels where it has them.
        """
        c = self._contract
        src = _octave(octaves, lv.octave)
        # (A single cv2.warpAffine onto the band was measured slower than resize + crop + pad here.)
        if src.shape[:2] == (lv.height, lv.width):
            img = src
        else:
            img = cv2.resize(src, (lv.width, lv.height), dst=self._scratch.get("level", (lv.height, lv.width, 3), np.uint8))
        # Rows r0..r1 of the padded level, i.e. r0 - pad_top .. r1 - pad_top of the level; pad only what lies outside.
        r0 = lv.rows[0] * c.stride - lv.pad[0] - margins.top
        r1 = lv.rows[1] * c.stride + c.window_h - lv.pad[0] + margins.bottom
        crop = img[max(r0, 0) : min(r1, lv.height)]
        top, bottom = max(0, -r0), max(0, r1 - lv.height)
        left, right = lv.pad[2] + margins.left, lv.pad[3] + margins.right
        shape = (crop.shape[0] + top + bottom, crop.shape[1] + left + right, 3)
        return cv2.copyMakeBorder(crop, top, bottom, left, right, cv2.BORDER_REPLICATE,
                                  dst=self._scratch.get("band", shape, np.uint8))

    def _nominal_parts(self, n: int) -> np.ndarray:
        """Return the nominal head and feet (n, 3, 2) as fractions of the window."""
        c = self._contract
        frac = c.nominal_parts / np.array([c.window_w, c.window_h], np.float32)
        return np.tile(frac, (n, 1, 1))

    def _to_image(self, frac: np.ndarray, lv: Level, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Map parts (n, 3, 2) in window fractions of windows at (rows, cols) of a level to image px."""
        c = self._contract
        # Window px -> padded level px -> level px -> image px (pixel centres, as cv2.resize maps them).
        lx = frac[..., 0] * c.window_w + (cols * c.stride - lv.pad[2])[:, None]
        ly = frac[..., 1] * c.window_h + (rows * c.stride - lv.pad[0])[:, None]
        return np.stack([(lx + 0.5) / lv.sx - 0.5, (ly + 0.5) / lv.sy - 0.5], axis=-1)

    def detect(self, image: np.ndarray, feet_rows: FeetRows | None = None) -> Detections:
        """Find pedestrians in an (H, W, 3) uint8 RGB image; feet_rows(height_px) -> (y_lo, y_hi) limits the search."""
        floor = RESCORE_FLOOR if self.rescore else None  # else the threshold (in the proposals' own units)
        if self.verifier is not None:
            cand = self.verified(image, feet_rows, floor)
        else:
            cand = self.candidates(image, feet_rows, threshold=floor)
        if len(cand.score) == 0:
            return Detections.empty()
        keep = nms(cand.xyxy, cand.score, self.nms_iou, self.nms_contained)
        xyxy, score, parts = cand.xyxy[keep], cand.score[keep], cand.parts[keep]
        if self.refine_steps > 0 or self.rescore:
            xyxy, parts, around = self._refine(image, xyxy, parts, self.refine_steps)
            if self.rescore:
                # The refinement windows' logits, averaged with the refinement's own odds weights: a look at the
                # person over six scales, two anchors and the mirror, led by the windows that fit them best, where
                # the proposal's one window sat wherever the pyramid's grid put it.
                z = np.einsum("nw,nw->n", _odds_weights(around), logit(around))
                score = sigmoid(z).astype(np.float32)
                kept = score >= self.raw_threshold(self.threshold)
                xyxy, score, parts = xyxy[kept], score[kept], parts[kept]
            again = nms(xyxy, score, self.nms_iou, self.nms_contained)  # refined boxes of one person now coincide
            xyxy, score, parts = xyxy[again], score[again], parts[again]
        final = self.final_contract
        if self.part_calibration and (final.part_gain != 1.0 or final.part_shift != 0.0):
            parts = calibrate_parts(parts, final.part_gain, final.part_shift)
            fitted, ok = fitted_boxes(parts)
            xyxy = np.where(ok[:, None], fitted, xyxy).astype(np.float32)
        return Detections(xyxy, self.calibrated(score), image_order_feet(parts))

    @property
    def final_contract(self) -> ModelContract:
        """The contract of the stage whose score and parts detect() reports: the verifier's when there is one."""
        return self.verifier.contract if self.verifier is not None else self._contract

    def refine(
        self, image: np.ndarray, xyxy: np.ndarray, parts: np.ndarray, steps: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Search scales around each detection for the windows that score highest; take their head and feet.

        The winning window of a pedestrian is seldom the aligned one: the pyramid steps by 1.25 and the grid by 8 px,
        and a window on a person up to a third larger than the nominal one still scores high. Its parts regression
        barely responds to scale (it reports the nominal span of the window it sees), so such a detection's box is
        10-25% short (KITTI, Penn-Fudan). The score does peak at the aligned window, so windows of REFINE_SCALES times
        the box's height, kept on the same feet or the same centre, are scored.
        The windows' head and feet are averaged with weights in proportion to their odds s / (1 - s): near the peak
        several windows score alike, and their mean is steadier than the single best one's (on held-out INRIA and
        CamVid people it cut the mean head and feet error by about a tenth; pedlog/models/MODEL_CARD.md). With
        `refine_flip` (the default) the mirror image of each window is scored too, its parts mapped back, and all 24
        averaged alike: on CamVid's fit sequences the calibrated head and feet errors fell by 5-7% more.
        The detection's score is kept here; detect() with `rescore` replaces it by these windows' (Detector.__init__).
        `steps` repeats the search around the new box. Uses the verifier where there is one; a detection-only model's
        windows give their nominal head and feet.
        """
        steps = self.refine_steps if steps is None else int(steps)
        if len(xyxy) == 0 or steps <= 0:
            return xyxy, parts
        xyxy, parts, _ = self._refine(image, xyxy, parts, steps)
        return xyxy, parts

    def _refine(
        self, image: np.ndarray, xyxy: np.ndarray, parts: np.ndarray, steps: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """refine(), also returning the last search's window scores (n, windows); steps 0 scores without moving.

        The scores are those of the windows around the boxes that the last step started from (the given boxes when
        steps <= 1).
        """
        model = self.verifier or self
        octaves = [image]
        xyxy, parts = np.array(xyxy, np.float32), np.array(parts, np.float32)
        n, k = len(xyxy), len(REFINE_SCALES)
        score = np.zeros((n, 0), np.float32)
        for step in range(max(steps, 1)):
            h = xyxy[:, 3] - xyxy[:, 1]
            cx = (xyxy[:, 0] + xyxy[:, 2]) / 2
            cands = []
            for anchor in ("feet", "centre"):
                for f in REFINE_SCALES:
                    nh = h * f
                    bottom = xyxy[:, 3] if anchor == "feet" else (xyxy[:, 1] + xyxy[:, 3]) / 2 + nh / 2
                    half = BOX_ASPECT * nh / 2
                    cands.append(np.stack([cx - half, bottom - nh, cx + half, bottom], axis=1))
            boxes = np.stack(cands, axis=1).reshape(-1, 4)  # (n * 2k, 4), detection-major
            windows, maps = self._aligned_windows(octaves, boxes, model.contract)
            mirrored = self.refine_flip and model.contract.parts
            if mirrored:  # one call for the windows and their mirror images (below): half the calls' overhead
                score, win_parts = model.score_windows(np.concatenate([windows, windows[:, :, ::-1]]))
                f_score, f_parts = score[len(windows) :], win_parts[len(windows) :]
                score, win_parts = score[: len(windows)], win_parts[: len(windows)]
            else:
                score, win_parts = model.score_windows(windows)
            if not model.contract.parts:  # a detection-only model: each window's nominal head and feet
                win_parts = np.broadcast_to(model.contract.nominal_parts, win_parts.shape)
            m = np.asarray(maps, np.float64)  # (n * 2k, 3): sc, ox, oy per window
            img_parts = ((win_parts - m[:, None, 1:]) / m[:, None, :1]).astype(np.float32)  # x = (u - ox) / sc
            score, img_parts = score.reshape(n, 2 * k), img_parts.reshape(n, 2 * k, 3, 2)
            if mirrored:
                # The mirror image of each window (the networks trained on mirrored windows half the time): a
                # second look whose head and feet errors are partly independent of the first's.
                f_parts = f_parts[:, [0, 2, 1]].copy()  # the mirror's left foot is the right one
                f_parts[:, :, 0] = (model.contract.window_w - 1) - f_parts[:, :, 0]
                f_img = ((f_parts - m[:, None, 1:]) / m[:, None, :1]).astype(np.float32)
                score = np.concatenate([score, f_score.reshape(n, 2 * k)], axis=1)
                img_parts = np.concatenate([img_parts, f_img.reshape(n, 2 * k, 3, 2)], axis=1)
            if step >= steps:  # steps 0: the scores only
                break
            weights = _odds_weights(score)
            new = np.einsum("nw,nwpc->npc", weights, img_parts).astype(np.float32)
            fitted, ok = fitted_boxes(new)
            parts[ok], xyxy[ok] = new[ok], fitted[ok]
        return xyxy, parts, score

    def _aligned_windows(
        self, octaves: list[np.ndarray], xyxy: np.ndarray, c: ModelContract
    ) -> tuple[np.ndarray, list[tuple[float, float, float]]]:
        """Cut the window of geometry `c` (the model that scores it) that puts each box where its nominal pedestrian
        stands; also return each map (scale, ox, oy).

        Image px map to window px as u = sc * x + ox, v = sc * y + oy, sc = person_height / box height, sampled
        from the image halved by box filtering as often as keeps the rest of the scale in (0.5, 1], as the pyramid is.
        """
        out = np.empty((len(xyxy), c.window_h, c.window_w, 3), np.uint8)
        maps = []
        for i, (x1, y1, x2, y2) in enumerate(np.asarray(xyxy, np.float64)):
            sc = c.person_height / max(y2 - y1, 1.0)
            k = 0
            while sc * 2 ** (k + 1) <= 1.0 and min(_octave(octaves, k).shape[:2]) >= 4 and k < 8:
                k += 1
            sk = sc * 2**k  # scale from the k-times-halved image
            cx = (x1 + x2) / 2
            ox = c.center_x - sc * cx
            oy = c.person_top - sc * y1
            # Pixel xk of the k-times-halved image is centred on x = 2^k xk + (2^k - 1) / 2 of the image, so
            # u = sc * x + ox = sk * xk + sc * (2^k - 1) / 2 + ox.
            shift = sc * (2**k - 1) / 2.0
            m = np.array([[sk, 0.0, ox + shift], [0.0, sk, oy + shift]])
            out[i] = cv2.warpAffine(
                _octave(octaves, k), m, (c.window_w, c.window_h), flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REPLICATE,
            )
            maps.append((sc, ox, oy))
        return out, maps

    def verified(
        self, image: np.ndarray, feet_rows: FeetRows | None = None, floor: float | None = None
    ) -> Candidates:
        """Return the first stage's proposals rescored by the verifier, those at or above threshold, before NMS.

        `floor` overrides the threshold with a score in the verifier's own (uncalibrated) units.
        """
        assert self.verifier is not None
        v = self.verifier
        # Propose at the verifier's training threshold, whatever the final threshold: the verifier was trained on
        # exactly those windows.
        cand = self.candidates(image, feet_rows, with_windows=True, threshold=v.contract.proposal_threshold)
        if len(cand.score) == 0 or cand.windows is None:
            return cand
        score, parts_px = v.score_windows(cand.windows)
        ok = score >= (self.raw_threshold(self.threshold) if floor is None else floor)
        if not ok.any():
            return Candidates.empty()
        c = self._contract
        levels = self.levels(*image.shape[:2], feet_rows)
        # The verifier's px are the first stage's window px shifted by the context it sees above and to the left.
        origin = np.array([self._margins.left, self._margins.top], np.float32)
        frac = ((parts_px - origin) / np.array([c.window_w, c.window_h], np.float32))[ok]
        lvl, cell = cand.level[ok], cand.cell[ok]
        parts = np.empty_like(frac)
        for li in np.flatnonzero(np.bincount(lvl)):  # the levels present, ascending (np.unique imports numpy.ma)
            sel = lvl == li
            src = frac[sel] if v.contract.parts else self._nominal_parts(int(sel.sum()))
            parts[sel] = self._to_image(src, levels[li], cell[sel, 0], cell[sel, 1])
        boxes = boxes_from_parts(parts)
        bad = ~(boxes[:, 3] > boxes[:, 1])
        if bad.any():  # as in candidates(): an implausible regression falls back to the first stage's box
            boxes[bad] = cand.xyxy[ok][bad]
        return Candidates(score[ok].astype(np.float32), parts.astype(np.float32), boxes.astype(np.float32), lvl, cell)

    def _check_image(self, image: np.ndarray) -> np.ndarray:
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            msg = f"image must be (H, W, 3) uint8 RGB, got shape {image.shape} dtype {image.dtype}"
            raise ValueError(msg)
        return image
