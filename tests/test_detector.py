"""Tests of pedlog.perception.detector with small ONNX models built here with onnx's helper API (no trained weights needed)."""

from __future__ import annotations

import functools
import time
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from pedlog.errors import ModelError
from pedlog.perception.boxes import (
    box_area,
    boxes_from_parts,
    calibrate_parts,
    fitted_boxes,
    image_order_feet,
    ioa_matrix,
    iou_matrix,
    nms,
)
from pedlog.perception.contract import ModelContract, read_contract
from pedlog.perception.detector import Detector, _odds_weights
from pedlog.types import Detections

WIN_H, WIN_W, STRIDE = 72, 40, 8
META = {
    "pedlog.window_h": "72",
    "pedlog.window_w": "40",
    "pedlog.stride": "8",
    "pedlog.person_top": "10.0",
    "pedlog.person_bottom": "62.0",
    "pedlog.center_x": "20.0",
    "pedlog.parts": "1",
    "pedlog.name": "toy",
}
# The nominal head point and ankles of the window, as fractions (rows 13 and 59, column 20).
NOMINAL = np.array([20 / 40, 13 / 72, 20 / 40, 59 / 72, 20 / 40, 59 / 72], np.float32)


def build_test_model(
    path: Path, input_name: str = "image", meta: dict[str, str] | None = None, parts_bias: np.ndarray = NOMINAL
) -> Path:
    """Write a contract-following ONNX model: a bright upright bar on a dark window scores high.

    One 72x40 convolution at stride 8 compares the mean brightness of the nominal pedestrian's box (rows 10..61,
    columns 10..30) with the rest of the window; the parts output is constant (`parts_bias`).
    """
    k = 20.0
    w = np.zeros((1, 3, WIN_H, WIN_W), np.float32)
    inside = np.zeros((WIN_H, WIN_W), bool)
    inside[10:62, 10:31] = True
    w[:, :, inside] = k / (3 * inside.sum() * 255.0)
    w[:, :, ~inside] = -k / (3 * (~inside).sum() * 255.0)
    return write_toy_model(path, w, -k / 2, parts_bias, META if meta is None else meta, input_name)


def write_toy_model(
    path: Path, w: np.ndarray, bias: float, parts_bias: np.ndarray, meta: dict[str, str], input_name: str = "image"
) -> Path:
    """Write a one-convolution model: score = sigmoid(w * window + bias) and constant parts, at stride 8.

    `w` is (1, 3, window_h, window_w); the window is its size, and `meta` the model's metadata.
    """
    nodes = [
        helper.make_node("Conv", [input_name, "w", "b"], ["logit"], strides=[STRIDE, STRIDE]),
        helper.make_node("Sigmoid", ["logit"], ["score"]),
        helper.make_node("Conv", [input_name, "wp", "bp"], ["parts"], strides=[STRIDE, STRIDE]),
    ]
    inits = [
        numpy_helper.from_array(w.astype(np.float32), "w"),
        numpy_helper.from_array(np.array([bias], np.float32), "b"),
        numpy_helper.from_array(np.zeros((6, *w.shape[1:]), np.float32), "wp"),
        numpy_helper.from_array(parts_bias.astype(np.float32), "bp"),
    ]
    graph = helper.make_graph(
        nodes,
        "toy",
        [helper.make_tensor_value_info(input_name, TensorProto.FLOAT, ["n", 3, "h", "w"])],
        [
            helper.make_tensor_value_info("score", TensorProto.FLOAT, ["n", 1, "oh", "ow"]),
            helper.make_tensor_value_info("parts", TensorProto.FLOAT, ["n", 6, "oh", "ow"]),
        ],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for key, value in meta.items():
        model.metadata_props.add(key=key, value=value)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_test_model(tmp_path_factory.mktemp("m") / "toy.onnx")


def scene(people: list[tuple[int, int, int]], h: int = 240, w: int = 320) -> np.ndarray:
    """Draw white upright bars (x centre, top, height) 0.4 x height wide on black."""
    img = np.zeros((h, w, 3), np.uint8)
    for cx, top, ph in people:
        half = round(0.2 * ph)
        img[top : top + ph, cx - half : cx + half] = 255
    return img


def iou(a: np.ndarray, b: np.ndarray) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def test_blank_image_gives_no_detections(model: Path) -> None:
    det = Detector(model, threshold=0.5, threads=1).detect(np.zeros((200, 300, 3), np.uint8))
    assert isinstance(det, Detections)
    assert len(det) == 0
    assert det.xyxy.shape == (0, 4) and det.parts.shape == (0, 3, 2)


def test_finds_a_bar_with_valid_shapes_and_consistent_parts(model: Path) -> None:
    d = Detector(model, threshold=0.5, threads=1)
    assert d.name == "toy"
    assert len(d.sha256) == 64
    assert d.contract.parts and d.contract.person_height == 52.0
    truth = np.array([150 - 26, 60, 150 + 26, 190], float)  # a 130 px tall bar
    det = d.detect(scene([(150, 60, 130)]))
    assert det.xyxy.shape == (len(det), 4) and det.score.shape == (len(det),) and det.parts.shape == (len(det), 3, 2)
    assert len(det) >= 1
    assert np.all(det.score >= 0.5) and np.all(np.diff(det.score) <= 0)
    assert iou(det.xyxy[0], truth) > 0.5
    # The box follows from the parts: head above the feet, box 0.41 x height wide.
    assert np.all(det.head[:, 1] < det.feet[:, 1])
    h = det.xyxy[:, 3] - det.xyxy[:, 1]
    np.testing.assert_allclose(det.xyxy[:, 2] - det.xyxy[:, 0], 0.41 * h, rtol=1e-4)
    np.testing.assert_allclose(boxes_from_parts(det.parts), det.xyxy, atol=1e-3)


def test_people_as_tall_as_the_image_are_found(model: Path) -> None:
    img = scene([(100, 0, 160)], h=160, w=200)
    det = Detector(model, threshold=0.5, threads=1).detect(img)
    assert len(det) >= 1
    assert iou(det.xyxy[0], np.array([100 - 33, 0, 100 + 33, 160], float)) > 0.5


def test_threshold_and_nms(model: Path) -> None:
    img = scene([(80, 40, 100), (230, 50, 120)])
    low = Detector(model, threshold=0.05, nms_iou=1.0, nms_contained=None, threads=1)
    high = Detector(model, threshold=0.9, nms_iou=1.0, nms_contained=None, threads=1)
    raw = low.candidates(img)
    assert np.all(raw.score >= 0.05)
    assert len(high.candidates(img).score) == int(np.sum(raw.score >= 0.9))
    # NMS leaves one detection per bar; without it (IoU 1.0) many overlapping windows remain.
    assert len(low.detect(img)) > 2
    # (the toy model also half-fires on windows over part of a bar: a high threshold keeps the whole-bar windows)
    nmsd = Detector(model, threshold=0.9, nms_iou=0.4, threads=1).detect(img)
    assert len(nmsd) == 2
    assert sorted(float(c) for c in nmsd.xyxy[:, [0, 2]].mean(axis=1).round(-1)) == pytest.approx([80, 230], abs=15)


def test_iou_matrix() -> None:
    iou = iou_matrix(np.array([[0, 0, 10, 10], [20, 20, 30, 30]]), np.array([[5, 0, 15, 10]]))
    assert iou.shape == (2, 1)
    assert iou[0, 0] == 50 / 150 and iou[1, 0] == 0
    # Boxes without area (a point, an inverted side) overlap nothing; NaN corners give 0, not NaN.
    odd = np.array([[5, 5, 5, 5], [10, 0, 0, 10], [np.nan, 0, 10, 10]])
    np.testing.assert_array_equal(iou_matrix(odd, np.array([[0, 0, 10, 10]])), np.zeros((3, 1)))
    np.testing.assert_array_equal(box_area(odd[:2]), [0.0, 0.0])


def test_ioa_matrix_is_the_share_of_the_first_box_covered() -> None:
    ioa = ioa_matrix(np.array([[0, 0, 10, 10], [3, 3, 3, 3]]), np.array([[5, 0, 15, 10], [0, 0, 1, 1]]))
    np.testing.assert_allclose(ioa, [[0.5, 0.01], [0.0, 0.0]])


def test_box_math_gives_empty_for_empty() -> None:
    none4, none_parts = np.zeros((0, 4)), np.zeros((0, 3, 2), np.float32)
    assert iou_matrix(none4, np.ones((2, 4))).shape == (0, 2) and iou_matrix(np.ones((2, 4)), none4).shape == (2, 0)
    assert ioa_matrix(none4, none4).shape == (0, 0) and box_area(none4).shape == (0,)
    assert boxes_from_parts(none_parts).shape == (0, 4)
    boxes, ok = fitted_boxes(none_parts)
    assert boxes.shape == (0, 4) and ok.shape == (0,)
    assert calibrate_parts(none_parts, 1.1, 0.05).shape == (0, 3, 2)
    assert image_order_feet(none_parts).shape == (0, 3, 2)


def test_image_order_feet_puts_the_image_left_foot_first() -> None:
    parts = np.array([[[5, 0], [8, 10], [2, 10]], [[5, 0], [1, 10], [9, 11]]], np.float32)
    out = image_order_feet(parts)
    np.testing.assert_array_equal(out[0], [[5, 0], [2, 10], [8, 10]])
    np.testing.assert_array_equal(out[1], parts[1])
    assert parts[0, 1, 0] == 8  # the input is left as it was


def test_read_contract_takes_the_geometry_and_refuses_a_missing_key() -> None:
    c = read_contract(Path("toy.onnx"), META)
    assert isinstance(c, ModelContract) and c.geometry == (72, 40, 8, 10.0, 62.0, 20.0) and c.name == "toy"
    np.testing.assert_allclose(c.nominal_parts, NOMINAL.reshape(3, 2) * [40, 72], atol=1e-4)
    meta = {k: v for k, v in META.items() if k != "pedlog.stride"}
    with pytest.raises(ModelError, match=r"pedlog\.stride is missing.*pedlog\.perception\.contract"):
        read_contract(Path("toy.onnx"), meta)
    with pytest.raises(ModelError, match=r"pedlog\.part_gain='3' must lie in \[0\.5, 2\]"):
        read_contract(Path("toy.onnx"), {**META, "pedlog.part_gain": "3"})


def test_nms_is_greedy_by_score() -> None:
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [50, 50, 60, 60], [0, 0, 10, 5]], float)
    scores = np.array([0.5, 0.9, 0.3, 0.8])
    # Box 1 wins and suppresses box 0 (IoU 0.82); box 3 overlaps box 1 by IoU 0.45 > 0.4 and goes too.
    assert nms(boxes, scores, 0.4).tolist() == [1, 2]
    assert nms(boxes, scores, 0.5).tolist() == [1, 3, 2]
    assert nms(np.zeros((0, 4)), np.zeros(0), 0.4).tolist() == []


def test_nms_drops_boxes_inside_a_better_one() -> None:
    person = [0, 0, 40, 100]
    torso = [5, 10, 35, 50]  # wholly inside: IoU 0.3, but all of it is covered
    boxes = np.array([person, torso, [100, 0, 140, 100]], float)
    scores = np.array([0.9, 0.95, 0.5])
    assert nms(boxes, scores, 0.4).tolist() == [1, 0, 2]
    # The torso scores higher and is kept first; the person box is suppressed by it only by containment.
    assert nms(boxes, scores, 0.4, contained=0.65).tolist() == [1, 2]
    assert nms(boxes, np.array([0.95, 0.9, 0.5]), 0.4, contained=0.65).tolist() == [0, 2]


def test_band_search_matches_the_full_pyramid_inside_the_band(model: Path) -> None:
    img = scene([(60, 30, 60), (160, 80, 100), (260, 20, 140)], h=260, w=330)

    def feet_rows(p: float) -> tuple[float, float]:
        return 150.0 + 0.2 * p, 190.0 + 0.2 * p

    d = Detector(model, threshold=0.2, threads=1)
    full = d.candidates(img)
    band = d.candidates(img, feet_rows)
    assert 0 < len(band.score) < len(full.score)
    # Level indices differ when levels are skipped: key the windows by the level's person height and their cell.
    lv_full = {i: lv.person_px for i, lv in enumerate(d.levels(*img.shape[:2]))}
    lv_band = {i: lv.person_px for i, lv in enumerate(d.levels(*img.shape[:2], feet_rows))}
    full_map = {
        (lv_full[int(li)], *map(int, c)): (s, p)
        for li, c, s, p in zip(full.level, full.cell, full.score, full.parts, strict=True)
    }
    for li, c, s, p in zip(band.level, band.cell, band.score, band.parts, strict=True):
        key = (lv_band[int(li)], *map(int, c))
        assert key in full_map
        np.testing.assert_allclose(s, full_map[key][0], atol=1e-5)
        np.testing.assert_allclose(p, full_map[key][1], atol=1e-3)
    # And every full-pyramid window whose nominal feet lie inside the band is also scored by the band search.
    band_keys = {(lv_band[int(li)], *map(int, c)) for li, c in zip(band.level, band.cell, strict=True)}
    feet_y = full.parts[:, 1:, 1].mean(axis=1)
    for li, c, fy in zip(full.level, full.cell, feet_y, strict=True):
        lo, hi = feet_rows(lv_full[int(li)])
        if lo + 10 <= fy <= hi - 10:
            assert (lv_full[int(li)], *map(int, c)) in band_keys
    # A band below the image leaves nothing to search.
    assert len(d.candidates(img, lambda p: (1e4, 2e4)).score) == 0


def test_unbounded_feet_rows_search_everything(model: Path) -> None:
    img = scene([(60, 30, 60), (200, 80, 100)])
    d = Detector(model, threshold=0.2, threads=1)
    full = d.candidates(img)
    # pedlog.perception.geometry.feet_rows answers (-inf, inf) where no standing person fits: nothing may be skipped then.
    free = d.candidates(img, lambda p: (-np.inf, np.inf))
    np.testing.assert_array_equal(free.score, full.score)
    half = d.candidates(img, lambda p: (-np.inf, 100.0))
    assert 0 < len(half.score) < len(full.score)


def test_feet_rows_called_once_per_camera(model: Path) -> None:
    calls: list[object] = []

    def rows(camera_height: float, p: float | np.ndarray) -> tuple[float | np.ndarray, float | np.ndarray]:
        calls.append(np.shape(p))
        return 100.0 + 0 * np.asarray(p), 200.0 + camera_height + 0 * np.asarray(p)

    d = Detector(model, threshold=0.5, threads=1)
    img = scene([(150, 60, 100)])
    a = d.detect(img, functools.partial(rows, 1.5))
    b = d.detect(img, functools.partial(rows, 1.5))  # a new but equal partial, as the pipeline makes per frame
    # One vectorised call, for the levels' own bands and coarse to fine's seeding bands (pedlog.perception.search).
    assert len(calls) == 1 and calls[0] == (2 * 5 * len(d.levels(*img.shape[:2])),)
    np.testing.assert_array_equal(a.xyxy, b.xyxy)
    d.detect(img, functools.partial(rows, 1.6))
    assert len(calls) == 2


def test_detection_only_model_uses_the_nominal_box(tmp_path: Path) -> None:
    meta = dict(META, **{"pedlog.parts": "0"})
    # Garbage parts output: a detection-only model's parts are never read.
    path = build_test_model(tmp_path / "detonly.onnx", meta=meta, parts_bias=np.full(6, 7.0, np.float32))
    d = Detector(path, threshold=0.5, threads=1)
    assert not d.contract.parts
    det = d.detect(scene([(150, 60, 130)]))
    assert len(det) >= 1
    assert iou(det.xyxy[0], np.array([124, 60, 176, 190], float)) > 0.5
    assert np.all(det.head[:, 1] < det.feet[:, 1])


def test_score_windows(model: Path) -> None:
    d = Detector(model, threads=1)
    wins = np.zeros((3, WIN_H, WIN_W, 3), np.uint8)
    wins[1, 10:62, 10:31] = 255
    score, parts = d.score_windows(wins, batch=2)
    assert score.shape == (3,) and parts.shape == (3, 3, 2)
    assert score[1] > 0.99 and score[0] < 0.01
    np.testing.assert_allclose(parts[1], [[20, 13], [20, 59], [20, 59]], atol=1e-4)
    with pytest.raises(ValueError, match="windows must have shape"):
        d.score_windows(np.zeros((2, 10, 10, 3), np.uint8))


def test_missing_model_file(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match=r"nope\.onnx does not exist"):
        Detector(tmp_path / "nope.onnx")


def test_text_file_named_onnx(tmp_path: Path) -> None:
    p = tmp_path / "fake.onnx"
    p.write_text("this is not a model\n")
    with pytest.raises(ModelError, match=r"fake\.onnx is not a loadable ONNX model"):
        Detector(p)


def test_wrong_input_name(tmp_path: Path) -> None:
    p = build_test_model(tmp_path / "wrong.onnx", input_name="input")
    with pytest.raises(ModelError, match=r"expected one float32 input 'image'.*'input'"):
        Detector(p)


def test_missing_metadata(tmp_path: Path) -> None:
    meta = {k: v for k, v in META.items() if k != "pedlog.stride"}
    p = build_test_model(tmp_path / "nometa.onnx", meta=meta)
    with pytest.raises(ModelError, match=r"metadata key pedlog\.stride is missing"):
        Detector(p)


def test_window_geometry_that_does_not_fit_the_graph(tmp_path: Path) -> None:
    meta = dict(META, **{"pedlog.window_h": "80"})  # the graph gives 2 rows of output for an 80-row window
    p = build_test_model(tmp_path / "geom.onnx", meta=meta)
    with pytest.raises(ModelError, match=r"one 80x40 window must give score \(1,1,1,1\)"):
        Detector(p)


def test_bad_image(model: Path) -> None:
    with pytest.raises(ValueError, match="uint8 RGB"):
        Detector(model, threads=1).detect(np.zeros((100, 100), np.uint8))


def test_verifier_rescores_the_proposals_and_its_parts_replace_the_first_stage(tmp_path: Path, model: Path) -> None:
    # A verifier whose parts put the head 4 px lower than the first stage does, and whose feet come in the anatomical
    # order with the left foot on the image's right: pedlog reports the left foot as the image-left one anyway.
    vparts = NOMINAL.copy()
    vparts[1] += 4 / 72
    vparts[2], vparts[4] = 24 / 40, 16 / 40
    meta = dict(META, **{"pedlog.role": "verifier", "pedlog.proposal_threshold": "0.3", "pedlog.name": "toy-v"})
    vpath = build_test_model(tmp_path / "verifier.onnx", meta=meta, parts_bias=vparts)
    img = scene([(150, 60, 130)])
    one = Detector(model, threshold=0.5, threads=1, verifier=None).detect(img)
    two = Detector(model, threshold=0.5, threads=1, verifier=vpath)
    assert two.name == "toy+toy-v" and two.verifier is not None
    det = two.detect(img)
    assert len(det) == len(one) >= 1
    scale = (det.xyxy[0, 3] - det.xyxy[0, 1]) / 52.0 * (46 / 52)  # roughly image px per window px
    assert det.head[0, 1] > one.head[0, 1] + 2 * scale
    lf, rf = det.parts[0, 1], det.parts[0, 2]
    assert lf[0] < rf[0]
    # The verifier's score is the one reported and thresholded.
    cand = two.candidates(img, with_windows=True, threshold=0.3)
    assert cand.windows is not None and cand.windows.shape[1:] == (WIN_H, WIN_W, 3)
    s, _ = two.verifier.score_windows(cand.windows)
    np.testing.assert_allclose(s, cand.score, atol=1e-6)  # same toy network: the windows are the ones scored


def test_network_seconds_count_both_stages_onnxruntime_calls_and_only_those(tmp_path: Path, model: Path) -> None:
    meta = dict(META, **{"pedlog.role": "verifier", "pedlog.proposal_threshold": "0.3", "pedlog.name": "toy-v"})
    two = Detector(model, threshold=0.5, threads=1, verifier=build_test_model(tmp_path / "v.onnx", meta=meta))
    assert two.verifier is not None
    img = scene([(150, 60, 130)])
    first0, verifier0 = two.network_seconds - two.verifier.network_seconds, two.verifier.network_seconds
    assert len(two.detect(img)) >= 1
    first, verifier = two.network_seconds - two.verifier.network_seconds, two.verifier.network_seconds
    assert first > first0 and verifier > verifier0  # both stages ran their networks, and each counted its own
    t0 = time.perf_counter()
    two.detect(img)
    wall = time.perf_counter() - t0
    assert 0 < two.network_seconds - first - verifier <= wall  # inside detect's own time: never more than it


def test_a_first_stage_model_is_refused_as_verifier(model: Path) -> None:
    with pytest.raises(ModelError, match=r"not a verifier .*pass it as the model instead"):
        Detector(model, verifier=model)


def test_a_verifier_with_other_window_geometry_is_refused(tmp_path: Path, model: Path) -> None:
    meta = dict(META, **{"pedlog.role": "verifier", "pedlog.proposal_threshold": "0.3", "pedlog.center_x": "19"})
    vpath = build_test_model(tmp_path / "v.onnx", meta=meta)
    with pytest.raises(ModelError, match=r"window geometry .* does not contain"):
        Detector(model, verifier=vpath)


def test_a_verifier_needs_a_numeric_proposal_threshold(tmp_path: Path, model: Path) -> None:
    meta = dict(META, **{"pedlog.role": "verifier", "pedlog.proposal_threshold": "high"})
    vpath = build_test_model(tmp_path / "v.onnx", meta=meta)
    with pytest.raises(ModelError, match=r"pedlog\.proposal_threshold as a number, found 'high'"):
        Detector(model, verifier=vpath)


def test_custom_model_gets_no_shipped_verifier_by_default(model: Path) -> None:
    assert Detector(model, threads=1).verifier is None


def test_refine_moves_a_short_box_to_the_scale_that_scores_best(model: Path) -> None:
    # The toy model's score peaks when the bar fills the nominal pedestrian's box; its parts are always nominal, as
    # a regression that ignores scale would report them.
    img = scene([(150, 60, 130)])
    d = Detector(model, threads=1, verifier=None)
    short = np.array([[150 - 0.41 * 110 / 2, 80, 150 + 0.41 * 110 / 2, 190]], np.float32)  # same feet, 110 px tall
    parts = np.array([[[150, 86], [150, 184], [150, 184]]], np.float32)
    boxes, new_parts = d.refine(img, short, parts)
    h = boxes[0, 3] - boxes[0, 1]
    assert abs(h - 130) < abs(110 - 130) / 2
    assert new_parts.shape == (1, 3, 2) and new_parts[0, 0, 1] < parts[0, 0, 1]  # the head moved up
    same, _ = d.refine(img, short, parts, steps=0)
    np.testing.assert_array_equal(same, short)


def test_refine_maps_the_mirrored_windows_parts_back_onto_the_person(model: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A stand-in for the network whose head follows the brightness centroid of each window's columns, and whose left
    # and right feet sit 5 px either side of it: a mirrored window then reports the mirrored places, and mapping them
    # back (x -> W - 1 - x, feet swapped) must give exactly what the window itself gives.
    img = scene([(140, 60, 130)])
    img[:, 140:] //= 3  # the bar's right half darker: the windows are not their own mirror images
    d = Detector(model, threads=1, verifier=None)
    cols = np.arange(WIN_W, dtype=np.float64)

    def fake(windows: np.ndarray, batch: int = 1024) -> tuple[np.ndarray, np.ndarray]:
        mass = windows.astype(np.float64).sum(axis=(1, 3))  # (n, W)
        c = (mass * cols).sum(axis=1) / np.maximum(mass.sum(axis=1), 1e-9)
        parts = np.stack([np.stack([c, np.full_like(c, 20.0)], 1), np.stack([c - 5, np.full_like(c, 90.0)], 1),
                          np.stack([c + 5, np.full_like(c, 90.0)], 1)], axis=1)
        return np.full(len(windows), 0.9, np.float32), parts.astype(np.float32)

    monkeypatch.setattr(d, "score_windows", fake)
    box = np.array([[140 - 0.41 * 130 / 2, 60, 140 + 0.41 * 130 / 2, 190]], np.float32)
    parts = np.array([[[140, 66], [137, 184], [143, 184]]], np.float32)
    _, plain = d.refine(img, box, parts)
    d.refine_flip = True
    _, both = d.refine(img, box, parts)
    np.testing.assert_allclose(both, plain, atol=1e-3)
    assert plain[0, 1, 0] < plain[0, 0, 0] < plain[0, 2, 0]  # the left foot stays on the left


def test_refine_weights_windows_by_their_odds_without_overflow() -> None:
    w = _odds_weights(np.array([[0.5, 0.8, 0.9], [1.0, 1.0 - 1e-12, 0.0]]))
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    np.testing.assert_allclose(w[0], np.array([1.0, 4.0, 9.0]) / 14.0)  # odds 1 : 4 : 9
    assert np.isfinite(w).all() and w[1, 2] < 1e-12 and w[1, 0] == pytest.approx(w[1, 1])  # clipped alike


def test_threshold_defaults_to_the_models_operating_point(tmp_path: Path, model: Path) -> None:
    assert Detector(model, threads=1).threshold == pytest.approx(0.5)  # no operating point recorded
    path = build_test_model(tmp_path / "op.onnx", meta=dict(META, **{"pedlog.operating_threshold": "0.93"}))
    assert Detector(path, threads=1).threshold == pytest.approx(0.93)
    assert Detector(path, threshold=0.2, threads=1).threshold == pytest.approx(0.2)
    vmeta = dict(META, **{"pedlog.role": "verifier", "pedlog.proposal_threshold": "0.3", "pedlog.operating_threshold": "0.97"})
    vpath = build_test_model(tmp_path / "v.onnx", meta=vmeta)
    assert Detector(path, threads=1, verifier=vpath).threshold == pytest.approx(0.97)  # the final stage's
    bad = build_test_model(tmp_path / "bad.onnx", meta=dict(META, **{"pedlog.operating_threshold": "1.5"}))
    with pytest.raises(ModelError, match=r"operating_threshold='1.5' must lie in \[0, 1\]"):
        Detector(bad)


def test_calibrate_parts_stretches_and_moves_the_rows_only() -> None:
    parts = np.array([[[10, 100], [8, 180], [14, 180]], [[50, 20], [48, 60], [52, 70]]], np.float32)
    np.testing.assert_array_equal(calibrate_parts(parts, 1.0, 0.0), parts)
    out = calibrate_parts(parts, 1.25, 0.1)
    np.testing.assert_array_equal(out[:, :, 0], parts[:, :, 0])  # columns kept
    # First person: mid 140, span 80 -> head 140 + 8 - 50 = 98, feet 140 + 8 + 50 = 198.
    np.testing.assert_allclose(out[0, :, 1], [98, 198, 198])
    # Second: head 20, feet mid 65 -> mid 42.5, span 45; each row moves by 4.5 and stretches about the middle.
    np.testing.assert_allclose(out[1, :, 1], 42.5 + 4.5 + 1.25 * (parts[1, :, 1] - 42.5), rtol=1e-6)


def test_the_final_stages_part_calibration_applies_to_detect(tmp_path: Path, model: Path) -> None:
    img = scene([(150, 60, 130)])
    cal = build_test_model(tmp_path / "cal.onnx", meta=dict(META, **{"pedlog.part_gain": "1.1", "pedlog.part_shift": "0.05"}))
    raw = Detector(cal, threads=1, verifier=None, part_calibration=False).detect(img)
    got = Detector(cal, threads=1, verifier=None).detect(img)
    assert len(raw) == len(got) == 1
    np.testing.assert_allclose(got.parts, calibrate_parts(raw.parts, 1.1, 0.05), atol=1e-4)
    np.testing.assert_allclose(got.xyxy, boxes_from_parts(got.parts), atol=1e-4)  # the box follows the parts
    assert got.xyxy[0, 3] > raw.xyxy[0, 3]
    # A first stage's calibration does not apply under a verifier: the verifier's parts are reported, as they are.
    vmeta = dict(META, **{"pedlog.role": "verifier", "pedlog.proposal_threshold": "0.3"})
    v = build_test_model(tmp_path / "v.onnx", meta=vmeta)
    np.testing.assert_allclose(
        Detector(cal, threads=1, verifier=v).detect(img).parts,
        Detector(model, threads=1, verifier=v).detect(img).parts, atol=1e-4,
    )
    for key, value in (("pedlog.part_gain", "3"), ("pedlog.part_shift", "x")):
        bad = build_test_model(tmp_path / "bad.onnx", meta=dict(META, **{key: value}))
        with pytest.raises(ModelError, match=key.replace(".", r"\.")):
            Detector(bad)
