"""The known-false-positives check (pedlog.evaluation.known_fp) on a log written by mcap_ros2, with the toy detector."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_detector import build_test_model, scene

from pedlog.evaluation import known_fp
from pedlog.testing.logwriters import write_ros2
from pedlog.types import CameraModel

CAMERA = CameraModel(320, 240, 300.0, 300.0, 160.0, 120.0, frame_id="cam")
TOPIC = "/cam/image_raw"


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # Six frames; a bright bar (what the toy model calls a pedestrian) stands at x 80 in frames 2-4 only.
    path = tmp_path_factory.mktemp("known_fp") / "bar.mcap"
    frames = [scene([(80, 60, 100)] if 2 <= i <= 4 else []) for i in range(6)]
    write_ros2(path, frames, CAMERA, topic=TOPIC)
    return path


def regions_file(tmp_path: Path, log: Path, *regions: tuple[list[int], list[float]]) -> Path:
    doc = {"regions": [{"log": str(log), "topic": TOPIC, "kind": "bar", "frames": f, "box": b} for f, b in regions]}
    path = tmp_path / "regions.json"
    path.write_text(json.dumps(doc))
    return path


def test_scores_what_the_detector_finds_on_each_box(tmp_path: Path, log: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model = build_test_model(tmp_path / "toy.onnx")
    bar, elsewhere = [58.0, 58.0, 102.0, 162.0], [220.0, 40.0, 300.0, 200.0]
    regions = regions_file(tmp_path, log, ([0, 5], bar), ([1, 3], elsewhere))
    assert known_fp.main(["--regions", str(regions), "--model", str(model), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    on_bar, empty = out["regions"]
    assert on_bar["frames"] == 6 and on_bar["frames_detected"] == 3  # frames 2-4, not the bare ones
    assert on_bar["max_score"] > 0.5 and on_bar["median_frame_max"] > 0.0
    assert empty["frames"] == 3 and empty["frames_detected"] == 0 and empty["max_score"] == 0.0


def test_a_detection_half_inside_a_small_box_counts_and_one_beside_it_does_not() -> None:
    box = np.array([0, 0, 10, 10], np.float32)
    dets = np.array([[0, 0, 10, 30], [2, 2, 8, 8], [20, 0, 30, 10]], np.float32)
    assert known_fp.on_box(dets, box).tolist() == [True, True, False]


@pytest.mark.parametrize(
    ("regions", "says"),
    [
        (([0, 9], [0.0, 0.0, 10.0, 10.0]), "the camera has 6"),
        (([0, 5], [10.0, 0.0, 5.0, 10.0]), "region 0: needs log, frames"),
    ],
)
def test_bad_regions_get_one_line(
    tmp_path: Path, log: Path, capsys: pytest.CaptureFixture[str], regions: tuple[list[int], list[float]], says: str
) -> None:
    model = build_test_model(tmp_path / "toy.onnx")
    path = regions_file(tmp_path, log, regions)
    assert known_fp.main(["--regions", str(path), "--model", str(model)]) == 1
    err = capsys.readouterr().err
    assert says in err and len(err.strip().splitlines()) == 1


def test_a_missing_regions_file_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert known_fp.main(["--regions", str(tmp_path / "nope.json")]) == 1
    assert "nope.json: no such regions file" in capsys.readouterr().err


def test_the_bundled_regions_point_at_the_bundled_sample() -> None:
    regions = known_fp.load_regions(known_fp.DEFAULT_REGIONS)
    assert regions and all(r.log.is_file() for r in regions)
