"""The shipped models' validation figures, recomputed through the product's own Detector (onnxruntime), so that a
model or pipeline change that moves them fails here.

The model card (pedlog/models/MODEL_CARD.md) records the shipped cascade's validation figures, measured on the
validation split only (for pedlog-verifier-v8, session 6: the verifier's score at 1e-3 / 3e-4 / 1e-4 false positives
per window, 0.9214 / 0.9870 / 0.9988, on 36,664 windows; since session 7 scores are calibrated on full-frame detections
and ``pedlog.operating_threshold`` is their F1 optimum, pedlog.training.calibrate_scores), on
``pedlog.training.validation.validation_windows`` (3,000 Market + 1,000 INRIA positives and 30,000 negatives, 5,000 of
them misaligned people, seed 7) and the first stage's proposals at >= 0.3 on the validation frames at four scales.
Drawing all of that takes about three minutes on 2 cores, so these tests draw a fifth of it in the same way, from the
same split: ``make_windows`` with a fifth of each count and seed 7, and the proposals on every tenth validation frame
(mining them is the costly part).
They also run the whole detector (pyramid, cascade, refinement, part calibration) over CamVid's validation sequence
0006R0, as ``pedlog.training.calibrate_parts`` checks its calibration (there on 0006R0 and the test sequence together).

The constants below are those subsamples' figures, computed from the shipped models (pedlog-mtnet-v2-int8, sha256
155cb035af24...; pedlog-verifier-v12, the ensemble of three verifiers with its score calibration of the rescored
detections, a435371a726b..., since session 12). Each tolerance says why
it is what it is. After a deliberate
change (a new model, a new window draw), recompute them with

    python tests/test_model_figures.py

which prints the current figures, update the constants, and say so in the commit (and in the model card).

No data, no test: the figures need the shared data folder (``pedlog.datasets.loaders.default_data_root()``, or
PEDLOG_DATA), which CI keeps beside the clone. Without it these tests fail, saying so; they do not skip.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pytest

from pedlog.datasets import loaders
from pedlog.datasets.window import geometry_for
from pedlog.datasets.windowsets import WindowSet, make_windows
from pedlog.perception.detector import Detector
from pedlog.training import calibrate_parts
from pedlog.training.validation import VAL_PROPOSAL_SCALES, mine_proposals

FRACTION = 5  # a fifth of validation_windows' counts
FRAME_STEP = 10  # every tenth validation frame for the proposals
VAL_SEED = 7  # validation_windows' seed
CAMVID_VAL = ("0006R0",)  # CamVid's validation sequence (pedlog.datasets.loaders.load_negatives)
NEEDED = ("market1501/keypoints-train.csv", "market1501/images/train", "inria_pos", "negatives", "camvid")

# The card's figures on the full validation set, which the subsample's below lie near (a fifth as many windows).
# The default threshold, in calibrated units since session 7: the F1 optimum of the calibrated scores on CamVid
# 0006R0's full-frame validation detections, rescored since session 11 (python -m pedlog.training.calibrate_scores).
CARD_OPERATING_THRESHOLD = 0.4511
# The subsample's figures (python tests/test_model_figures.py).
PROPOSALS = 196  # first-stage windows at >= 0.3 on 17 validation frames at 4 scales (the card's 166 frames: 2,664)
# Positives whose window score is below the operating threshold's raw score (10.8%). Since session 11 that raw score
# is in the units of the rescored detections (pedlog.score_source "refined"), which windows do not have: a fixed
# point of the window figures, not the share of people detect() misses (v10: 75; v10 before rescoring: 83; v8: 45 at
# 0.295).
MISSED_AT_OPERATING = 86
SCORE_AT_1E3 = 0.945594  # the cascade's score that lets 1e-3 of the negatives through (v10: 0.961094, v8: 0.910492)
CAMVID_PEOPLE = 42  # upright, whole, >= 40 px labelled pedestrians in the 0006R0 frames (labels only: no model)
CAMVID_FOUND = 24  # of them, matched by a detection at IoU >= 0.5 (native 480x360; the detector's floor is 50 px)
# Their head and feet rows' error (detected - target) as a fraction of height, median and mean |.|, as detect() reports
# them (calibrated): calibrate_parts.errors, the card's "median / mean abs" (on 0006R0 and Seq05VD at 1x and 2x there).
CAMVID_ERRORS = {"head_median": 0.0324, "head_mean_abs": 0.0628, "feet_median": -0.0169, "feet_mean_abs": 0.0294}


@dataclass
class Figures:
    """What the tests hold: the subsample's window figures and the CamVid validation people's."""

    model: str
    operating_threshold: float
    proposals: int
    positives: int
    negatives: int
    missed_at_operating: int
    score_at_1e3: float
    camvid_people: int
    camvid_found: int
    camvid_errors: dict[str, float]


def data_root() -> Path:
    """Return the shared data folder; fail (not skip) when it is not there, since CI has it."""
    root = loaders.default_data_root()
    missing = [name for name in NEEDED if not (root / name).exists()]
    if missing:
        what = "does not exist" if not root.is_dir() else f"lacks {', '.join(missing)}"
        pytest.fail(
            f"{root}: the shared data folder {what}; the model's validation figures need it "
            "(CI keeps shared/ beside the clone): put it there or set PEDLOG_DATA to it",
        )
    return root


def compute(root: Path) -> Figures:
    """Draw the validation subsample, score it with the shipped cascade and run it over CamVid's validation people."""
    det = Detector()  # the shipped first stage and verifier, at the operating threshold in the verifier's metadata
    assert det.verifier is not None and det.verifier.contract.proposal_threshold is not None, "the shipped verifier"
    market = loaders.load_market(root, "val", feet_order="image")
    inria = loaders.load_inria(root, "val")
    negatives = loaders.load_negatives(root, "val")
    geo = geometry_for(det.context_margins)  # the windows the shipped verifier scores (context, if it sees any)
    windows = make_windows(
        market, inria, negatives, 3000 // FRACTION, 1000 // FRACTION, 30000 // FRACTION,
        np.random.default_rng(VAL_SEED), n_misaligned=5000 // FRACTION, geo=geo,
    )
    proposals = mine_proposals(
        det.path, negatives[::FRAME_STEP], det.verifier.contract.proposal_threshold, VAL_PROPOSAL_SCALES, 20000 // FRACTION,
        geo=geo,
    )
    val = WindowSet.concat([windows, WindowSet.negatives(proposals)])
    score, _ = det.score_cascade(val.x)
    pos, neg = score[val.y == 1], np.sort(score[val.y == 0])[::-1]
    rows = calibrate_parts.camvid_part_rows(det, root, CAMVID_VAL, scales=(1.0,))
    return Figures(
        model=f"{det.name} ({det.sha256[:12]}, verifier {det.verifier.sha256[:12]})",
        operating_threshold=det.threshold,
        proposals=len(proposals),
        positives=len(pos),
        negatives=len(neg),
        # Window scores are the verifier's own; the operating threshold is in calibrated units (pedlog.score_table).
        missed_at_operating=int(np.sum(pos < det.raw_threshold(det.threshold))),
        score_at_1e3=float(neg[int(1e-3 * len(neg))]),  # as operating_threshold picks it
        camvid_people=rows.people,
        camvid_found=len(rows.head),
        camvid_errors=calibrate_parts.errors(rows),
    )


@pytest.fixture(scope="module")
def figures() -> Figures:
    return compute(data_root())


def test_the_default_threshold_is_the_validation_operating_point_the_card_records() -> None:
    # The card rounds to 3 places; the metadata holds 6 (0.451096).
    assert Detector().threshold == pytest.approx(CARD_OPERATING_THRESHOLD, abs=5e-5)


def test_the_first_stage_proposes_as_many_windows_on_validation_frames(figures: Figures) -> None:
    # The first stage's whole pyramid over person-free frames at four scales. +-1% (2 windows): the int8 first stage's
    # scores may differ in the last bits between onnxruntime's int8 kernels on other CPUs, moving a window or two
    # across 0.3; a pyramid step of 1.3 instead of 1.25 gives 25 fewer.
    assert figures.proposals == pytest.approx(PROPOSALS, rel=0.01), figures.model


def test_the_cascade_misses_as_many_validation_positives_at_its_operating_point(figures: Figures) -> None:
    # +-3 of 800 positives (0.4 points of miss rate): room for a few scores that sit on the threshold to land on the
    # other side on another CPU; scoring with the first stage alone (the verifier skipped) misses 29 more.
    assert figures.missed_at_operating == pytest.approx(MISSED_AT_OPERATING, abs=3), figures.model


def test_the_cascade_scores_as_high_at_1e3_false_positives_per_window(figures: Figures) -> None:
    # The 7th-highest score of the 6,196 negatives (6,000 drawn and the proposals; 800 positives). +-0.003 in
    # probability (about 4% in odds, there): float noise between CPUs is far below it; a 2% change of the temperature
    # alone moves it by about 0.004, skipping the verifier by 0.04.
    assert figures.score_at_1e3 == pytest.approx(SCORE_AT_1E3, abs=0.003), figures.model


def test_the_detector_finds_as_many_camvid_validation_people_as_well_placed(figures: Figures) -> None:
    assert figures.camvid_people == CAMVID_PEOPLE  # the labels alone
    # +-1 person: one detection near IoU 0.5 or near the threshold may go either way on another CPU.
    assert figures.camvid_found == pytest.approx(CAMVID_FOUND, abs=1), figures.model
    # +-0.003 of the height: the card reports these errors to 0.001, and a few pixels' drift over 15 people stays
    # inside it; without the part calibration the feet's median moves by 0.058, without the mirrored refinement
    # windows by 0.013 and the head's mean by 0.006, without refinement the head's mean by 0.017.
    assert figures.camvid_errors == pytest.approx(CAMVID_ERRORS, abs=0.003), figures.model


if __name__ == "__main__":
    # Recompute the pinned figures: python tests/test_model_figures.py
    print(json.dumps(asdict(compute(loaders.default_data_root())), indent=2))
