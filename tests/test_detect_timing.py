"""`python -m pedlog.tools.detect_timing` times detectors alternately and computes its ratios round by round.

Nothing here asserts a time: the figures' structure, the round-by-round ratios and the proposals count are checked,
and bad arguments give one-line errors.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pytest

from pedlog.perception import geometry
from pedlog.perception.detector import Detector
from pedlog.tools import detect_timing
from pedlog.tools.bench import SIZES, fit_frame, sample_frames
from pedlog.types import Mounting

pytestmark = pytest.mark.usefixtures("shipped_model")


def test_two_detectors_alternate_and_each_ratio_is_taken_within_its_round(tmp_path: Path) -> None:
    shipped = Detector(threads=1)
    assert shipped.verifier is not None
    pair = f"{shipped.path}:{shipped.verifier.path}"
    out = tmp_path / "t.json"
    argv = [f"cascade={pair}", f"alone={shipped.path}", "--frames", "2", "--rounds", "2", "--sizes", "1242x375",
            "--json", str(out)]
    assert detect_timing.main(argv) == 0
    report = json.loads(out.read_text())
    assert (report["reference"], report["frames"], report["rounds"], report["ground_plane"]) == ("cascade", 2, 2, True)
    cascade, alone = report["results"]
    assert (cascade["detector"], alone["detector"]) == ("cascade", "alone")
    assert alone["verifier"] is None and cascade["verifier"] == str(shipped.verifier.path)
    for key in ("first", "detect"):
        assert cascade[f"{key}_ratio_runs"] == [1.0, 1.0]
        want = [a / c for a, c in zip(alone[f"{key}_runs"], cascade[f"{key}_runs"], strict=True)]
        assert alone[f"{key}_ratio_runs"] == pytest.approx(want)
        assert all(v > 0 for v in alone[f"{key}_runs"])
    # The cascade's proposals are the first stage's windows at the verifier's proposal threshold, on the bench's frames.
    camera, height = SIZES["1242x375"]
    frames = detect_timing.frames_for("1242x375", 2, sample_frames())
    feet = functools.partial(geometry.feet_rows, camera, Mounting(height))
    thr = shipped.verifier.contract.proposal_threshold
    counted = sum(len(shipped.candidates(f, feet, threshold=thr).score) for f in frames) / 2
    assert cascade["proposals_runs"] == [counted, counted]
    # Alone, the first stage proposes at its own operating threshold, which lets fewer windows through.
    assert alone["proposals"] < cascade["proposals"]


def test_frames_are_the_bench_logs_frames_cycling_when_more_are_asked_for() -> None:
    source = sample_frames()[:3]
    frames = detect_timing.frames_for("1280x720", 7, source)
    assert len(frames) == 7 and all(f.shape == (720, 1280, 3) for f in frames)
    # The bench's cycle of three frames is 0, 1, 2, 1 (forward and back, so that a long log has no jump).
    fitted = [fit_frame(f, 1280, 720) for f in source]
    for got, k in zip(frames, [0, 1, 2, 1, 0, 1, 2], strict=True):
        assert np.array_equal(got, fitted[k])


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["nameonly"], "expected NAME=FIRST.onnx or NAME=FIRST.onnx:VERIFIER.onnx"),
        (["=a.onnx"], "expected NAME=FIRST.onnx"),
    ],
)
def test_a_malformed_detector_is_refused_in_one_line(argv: list[str], message: str) -> None:
    with pytest.raises(SystemExit, match=message):
        detect_timing.main(argv)


def test_a_missing_model_is_a_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert detect_timing.main([f"x={tmp_path / 'missing.onnx'}", "--frames", "1", "--rounds", "1"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.onnx does not exist" in err[0]


def test_two_detectors_of_one_name_are_refused(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit):
        detect_timing.main(["a=x.onnx", "a=y.onnx"])
    assert "each detector needs its own name" in capsys.readouterr().err
