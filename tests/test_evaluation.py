"""Tests of pedlog.evaluation: label readers, matching, miss rate / FPPI / log-average miss rate, and the frames command."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

# The builder of contract-following toy models lives with the detector's tests (pytest puts tests/ on sys.path).
from test_detector import META, build_test_model, scene

from pedlog.errors import InputError
from pedlog.evaluation import frames
from pedlog.evaluation.common import (
    FPPI_REFS,
    Curve,
    curve,
    level_camera_feet_rows,
    load_kitti,
    load_pennfudan,
    match_frame,
    read_kitti_calib,
    read_kitti_labels,
    read_pennfudan_boxes,
    standardise,
)
from pedlog.evaluation.windows import miss_rate_at_fppw, part_errors


def box(cx: float, top: float, h: float, aspect: float = 0.41) -> list[float]:
    return [cx - aspect * h / 2, top, cx + aspect * h / 2, top + h]


# -- matching ----------------------------------------------------------------------------------------------------


def test_match_frame_true_false_and_ignored() -> None:
    truth = np.array([box(100, 50, 100), box(300, 60, 80)])
    ignore = np.array([[500, 40, 600, 200]])
    dets = np.array(
        [
            box(101, 51, 100),  # matches truth 0
            box(99, 50, 98),  # duplicate of truth 0: false positive
            box(550, 60, 100),  # inside the ignore region
            box(700, 60, 100),  # nothing there
            box(302, 62, 78),  # matches truth 1
            box(300, 60, 30),  # below 50 / 1.25 px: dropped before matching
        ]
    )
    m = match_frame(dets, np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.95]), truth, ignore)
    assert m.n_truth == 2
    assert m.score.tolist() == [0.9, 0.8, 0.7, 0.6, 0.5]
    assert m.label.tolist() == [1, 0, -1, 0, 1]


def test_best_score_takes_the_truth_box_first() -> None:
    truth = np.array(box(100, 50, 100))[None]
    dets = np.array([box(100, 50, 100), box(104, 55, 100)])
    # The worse-fitting box has the higher score: it gets the match, the perfect box is a duplicate.
    m = match_frame(dets, np.array([0.3, 0.9]), truth, np.zeros((0, 4)))
    assert m.score.tolist() == [0.9, 0.3] and m.label.tolist() == [1, 0]


def test_boxes_are_compared_at_a_standard_aspect() -> None:
    wide_truth = np.array([[50.0, 50.0, 150.0, 150.0]])  # arms out: as wide as tall
    det = np.array([box(100, 50, 100)])
    assert match_frame(det, [1.0], wide_truth, np.zeros((0, 4))).label.tolist() == [1]
    assert match_frame(det, [1.0], wide_truth, np.zeros((0, 4)), aspect=None).label.tolist() == [0]
    np.testing.assert_allclose(standardise(wide_truth), [[79.5, 50, 120.5, 150]])


def test_no_detections_and_no_truth() -> None:
    m = match_frame(np.zeros((0, 4)), np.zeros(0), np.zeros((0, 4)), np.zeros((0, 4)))
    assert m.n_truth == 0 and m.label.size == 0
    c = curve([m])
    assert c.n_truth == 0 and c.fppi.tolist() == [0.0]


# -- curves ------------------------------------------------------------------------------------------------------


def test_curve_miss_rate_and_fppi() -> None:
    truth = np.array([box(100, 50, 100), box(300, 50, 100)])
    img1 = match_frame(np.array([box(100, 50, 100), box(600, 50, 100)]), [0.9, 0.7], truth, np.zeros((0, 4)))
    img2 = match_frame(np.array([box(300, 50, 100), box(800, 50, 100)]), [0.8, 0.4], truth[:1], np.zeros((0, 4)))
    # Scores in order: 0.9 TP, 0.8 FP (truth of img2 is at x=100), 0.7 FP, 0.4 FP; 3 truth boxes over 2 images.
    c = curve([img1, img2])
    assert c.n_images == 2 and c.n_truth == 3
    np.testing.assert_allclose(c.threshold, [np.inf, 0.9, 0.8, 0.7, 0.4])
    np.testing.assert_allclose(c.fppi, [0, 0, 0.5, 1.0, 1.5])
    np.testing.assert_allclose(c.miss_rate, [1, 2 / 3, 2 / 3, 2 / 3, 2 / 3])
    assert c.miss_at(0.01) == pytest.approx(2 / 3)
    assert c.threshold_at(0.5) == 0.8 and c.threshold_at(0.0) == 0.9 and c.threshold_at(-1) == np.inf
    assert c.log_average_miss_rate() == pytest.approx(2 / 3)


def test_ignored_detections_are_not_false_positives() -> None:
    truth = np.array([box(100, 50, 100)])
    ignore = np.array([[400, 0, 600, 300]])
    m = match_frame(np.array([box(500, 50, 100), box(100, 50, 100)]), [0.9, 0.5], truth, ignore)
    c = curve([m])
    # Without the ignore region the 0.9 detection would be a false positive at 1 FPPI before the hit.
    np.testing.assert_allclose(c.fppi, [0, 0])
    np.testing.assert_allclose(c.miss_rate, [1, 0])


def test_equal_scores_form_one_threshold() -> None:
    truth = np.array([box(100, 50, 100)])
    m = match_frame(np.array([box(100, 50, 100), box(500, 50, 100)]), [0.5, 0.5], truth, np.zeros((0, 4)))
    c = curve([m])
    np.testing.assert_allclose(c.fppi, [0, 1])
    np.testing.assert_allclose(c.miss_rate, [1, 0])


def test_log_average_miss_rate_by_hand() -> None:
    c = Curve(np.array([np.inf, 0.9, 0.5]), np.array([0.0, 0.05, 0.5]), np.array([1.0, 0.6, 0.2]), 10, 5)
    assert len(FPPI_REFS) == 9 and FPPI_REFS[0] == pytest.approx(0.01) and FPPI_REFS[-1] == pytest.approx(1.0)
    # refs 0.01, 0.018, 0.032 see only FPPI 0 (miss 1); 0.056 .. 0.32 see 0.05 (0.6); 0.56 and 1 see 0.5 (0.2).
    expected = np.exp((3 * np.log(1.0) + 4 * np.log(0.6) + 2 * np.log(0.2)) / 9)
    assert c.log_average_miss_rate() == pytest.approx(expected)
    assert c.miss_at(1e-3) == 1.0
    perfect = Curve(np.array([np.inf, 0.9]), np.array([0.0, 0.0]), np.array([1.0, 0.0]), 1, 1)
    assert perfect.log_average_miss_rate() == pytest.approx(1e-10)


# -- readers -----------------------------------------------------------------------------------------------------

KITTI_LABELS = """\
Pedestrian 0.00 0 -0.20 100.00 50.00 130.00 170.00 1.89 0.48 1.20 1.84 1.47 8.41 0.01
Pedestrian 0.00 2 -0.20 200.00 50.00 230.00 170.00 1.89 0.48 1.20 1.84 1.47 8.41 0.01
Pedestrian 0.50 0 -0.20 300.00 50.00 330.00 170.00 1.89 0.48 1.20 1.84 1.47 8.41 0.01
Pedestrian 0.00 0 -0.20 400.00 50.00 415.00 90.00 1.89 0.48 1.20 1.84 1.47 8.41 0.01
Cyclist 0.00 0 -1.65 676.60 163.95 688.98 193.93 1.86 0.60 2.02 4.59 1.32 45.84 -1.55
Person_sitting 0.00 0 -1.65 500.00 100.00 520.00 160.00 1.86 0.60 2.02 4.59 1.32 45.84 -1.55
Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57
DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10
"""
P2 = "P2: 7.215377e+02 0 6.095593e+02 4.485728e+01 0 7.215377e+02 1.728540e+02 2.163791e-01 0 0 1 2.745884e-03\n"


def test_read_kitti_labels(tmp_path: Path) -> None:
    p = tmp_path / "000000.txt"
    p.write_text(KITTI_LABELS)
    boxes, ignore = read_kitti_labels(p)
    assert boxes.tolist() == [[100, 50, 130, 170]]
    # Occluded, truncated and small pedestrians, the cyclist, the sitting person and DontCare; not the car.
    assert len(ignore) == 6
    assert [200, 50, 230, 170] in ignore.tolist() and [503.89, 169.71, 590.61, 190.13] in ignore.tolist()


def test_read_kitti_labels_rejects_bad_lines(tmp_path: Path) -> None:
    p = tmp_path / "bad.txt"
    p.write_text("Pedestrian 0.00 zero -0.2 1 2 3 4\n")
    with pytest.raises(InputError, match=r"bad\.txt:1: truncation, occlusion or box is not a number"):
        read_kitti_labels(p)
    p.write_text("Pedestrian 0.0 0\n")
    with pytest.raises(InputError, match=r"bad\.txt:1: a KITTI label line needs at least 8 fields"):
        read_kitti_labels(p)


def test_read_kitti_calib(tmp_path: Path) -> None:
    p = tmp_path / "c.txt"
    p.write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n" + P2)
    k = read_kitti_calib(p)
    assert k.shape == (3, 4) and k[1, 1] == pytest.approx(721.5377) and k[1, 2] == pytest.approx(172.854)
    p.write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(InputError, match=r"c\.txt: no valid 'P2:' line"):
        read_kitti_calib(p)


PF_ANNOTATION = """\
# Compatible with PASCAL Annotation Version 1.00
Image filename : "PennFudanPed/PNGImages/FudanPed00001.png"
Image size (X x Y x C) : 559 x 536 x 3
Objects with ground truth : 2 { "PASpersonWalking" "PASpersonWalking" }
# Details for pedestrian 1 ("PASpersonWalking")
Original label for object 1 "PASpersonWalking" : "PennFudanPed"
Bounding box for object 1 "PASpersonWalking" (Xmin, Ymin) - (Xmax, Ymax) : (160, 182) - (302, 431)
Pixel mask for object 1 "PASpersonWalking" : "PennFudanPed/PedMasks/FudanPed00001_mask.png"

# Details for pedestrian 2 ("PASpersonWalking")
Original label for object 2 "PASpersonWalking" : "PennFudanPed"
Bounding box for object 2 "PASpersonWalking" (Xmin, Ymin) - (Xmax, Ymax) : (420, 171) - (435, 211)
"""


def test_pennfudan(tmp_path: Path) -> None:
    (tmp_path / "annotations").mkdir()
    (tmp_path / "images").mkdir()
    (tmp_path / "annotations" / "FudanPed00001.txt").write_text(PF_ANNOTATION)
    cv2.imwrite(str(tmp_path / "images" / "FudanPed00001.jpg"), np.zeros((8, 8, 3), np.uint8))
    assert read_pennfudan_boxes(tmp_path / "annotations" / "FudanPed00001.txt").tolist() == [
        [159, 181, 302, 431],
        [419, 170, 435, 211],
    ]
    (fr,) = load_pennfudan(tmp_path)
    assert fr.boxes.tolist() == [[159, 181, 302, 431]] and fr.ignore.tolist() == [[419, 170, 435, 211]]


def test_missing_folders_are_input_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"no label_2/\*\.txt files"):
        load_kitti(tmp_path)
    with pytest.raises(InputError, match=r"no annotations/\*\.txt files"):
        load_pennfudan(tmp_path)


def test_level_camera_feet_rows() -> None:
    f = level_camera_feet_rows(707.0, 180.0, 1.65, margin_frac=0.0, margin_px=0.0)
    # A 2.1 m person 100 px tall stands at Z = 707*2.1/100; the feet are at cy + 707*1.65/Z = 180 + 1.65*100/2.1.
    lo, hi = f(100.0)
    assert lo == pytest.approx(180 + 165 / 2.1) and hi == pytest.approx(180 + 165)


# -- window metrics ----------------------------------------------------------------------------------------------


def test_miss_rate_at_fppw() -> None:
    neg = np.linspace(0, 1, 10_001)[:-1]  # 10,000 negatives; the top one scores 0.9999
    pos = np.array([0.99995, 0.9999, 0.5, 1.0])
    score = np.r_[pos, neg]
    y = np.r_[np.ones(4, int), np.zeros(10_000, int)]
    mr, thr = miss_rate_at_fppw(score, y, 1e-4)  # one negative may pass: the threshold is the second-best negative
    assert thr == pytest.approx(0.9998)
    assert mr == pytest.approx(0.25)


def test_part_errors() -> None:
    true = np.array([[[20, 13], [18, 59], [22, 59]], [[20, 10], [18, 56], [22, 56]]], float)
    pred = true.copy()
    pred[:, 0, 0] += 3  # head 3 px off
    pred[:, 1] += [3, 4]  # left foot 5 px off
    e = part_errors(pred, true)
    assert e["head"]["px"] == pytest.approx(3) and e["left_foot"]["px"] == pytest.approx(5)
    assert e["right_foot"]["px"] == 0
    assert e["head"]["frac_height"] == pytest.approx(3 / 52)  # span 46 px = 52 px of pedestrian
    assert e["feet_mid"]["px"] == pytest.approx(2.5)  # the mid-point moves by half the left foot's (3, 4)


# -- the frames command end to end -------------------------------------------------------------------------------


def test_frames_command_on_a_generated_kitti_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    root = tmp_path / "kitti"
    for sub in ("image_2", "label_2", "calib"):
        (root / sub).mkdir(parents=True)
    # One bar per frame, standing so that its feet fit a level camera 1.65 m up (feet at cy + 1.65*P/1.7).
    for i, (cx, ph) in enumerate([(120, 100), (260, 80)]):
        top = round(172.854 + 1.65 * ph / 1.7 - ph)
        img = scene([(cx, top, ph)], h=320, w=400)
        cv2.imwrite(str(root / "image_2" / f"{i:06d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        b = box(cx, top, ph, aspect=0.4)
        (root / "label_2" / f"{i:06d}.txt").write_text(
            f"Pedestrian 0.00 0 0.0 {b[0]:.2f} {b[1]:.2f} {b[2]:.2f} {b[3]:.2f} 1.7 0.5 1.0 0 1.65 10 0\n"
        )
        (root / "calib" / f"{i:06d}.txt").write_text(P2)
    model = build_test_model(tmp_path / "toy.onnx")
    assert frames.main(["--kitti", str(root), "--model", str(model), "--threshold", "0.5", "--json"]) == 0
    rows = {r["detector"]: r for r in json.loads(capsys.readouterr().out)}
    assert set(rows) == {"toy", "toy +ground"}
    for r in rows.values():
        assert r["images"] == 2 and r["pedestrians"] == 2
        assert r["mr_at_1"] == 0.0
    # --time-only: the same detectors on the same frames, timed, and not one detection matched against a label.
    def no_look(*_a: object, **_k: object) -> None:
        raise AssertionError("--time-only matched detections against the labels")

    monkeypatch.setattr(frames, "match_frame", no_look)
    assert frames.main(["--kitti", str(root), "--model", str(model), "--threshold", "0.5", "--time-only"]) == 0
    out = capsys.readouterr().out
    assert "LAMR" not in out and "labels not scored" in out
    timed = {line.split()[1] + (" +ground" if "+ground" in line else ""): line.split() for line in out.splitlines()[1:3]}
    assert set(timed) == {"toy", "toy +ground"} and all(v[0] == "kitti" and float(v[-1]) > 0 for v in timed.values())


def test_frames_command_scores_ablations_behind_the_same_first_stage(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # --ablation adds verifiers to the run: each gets its own rows, on the same frames, behind the same first stage.
    root = tmp_path / "pf"
    (root / "images").mkdir(parents=True)
    (root / "annotations").mkdir()
    img = scene([(120, 60, 100)], h=240, w=320)
    cv2.imwrite(str(root / "images" / "a.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    b = box(120, 60, 100, aspect=0.4)
    (root / "annotations" / "a.txt").write_text(
        f'Bounding box for object 1 "PASpersonWalking" (Xmin, Ymin) - (Xmax, Ymax) : '
        f"({b[0]:.0f}, {b[1]:.0f}) - ({b[2]:.0f}, {b[3]:.0f})\n"
    )
    model = build_test_model(tmp_path / "toy.onnx")
    role = {"pedlog.role": "verifier", "pedlog.proposal_threshold": "0.3"}
    v = build_test_model(tmp_path / "v.onnx", meta=dict(META, **role, **{"pedlog.name": "toy-v"}))
    d = build_test_model(tmp_path / "d.onnx", meta=dict(META, **role, **{"pedlog.name": "toy-d", "pedlog.parts": "0"}))
    argv = ["--pennfudan", str(root), "--model", str(model), "--verifier", str(v), "--threshold", "0.5", "--json"]
    assert frames.main([*argv, "--bootstrap", "0", "--ablation", str(d)]) == 0
    rows = {r["detector"]: r for r in json.loads(capsys.readouterr().out)}
    assert set(rows) == {"toy", "toy+toy-v", "toy+toy-d"}
    assert all(r["images"] == 1 and r["pedestrians"] == 1 for r in rows.values())
    # Every other row is paired with the cascade's on the same images; the cascade's own row is not.
    assert rows["toy+toy-v"]["paired_with"] == "" and "matches" not in rows["toy+toy-v"]
    for name in ("toy", "toy+toy-d"):
        r = rows[name]
        assert r["paired_with"] == "toy+toy-v"
        assert r["delta_lamr"] == pytest.approx(r["lamr"] - rows["toy+toy-v"]["lamr"])
    # Two models of one name would give rows that cannot be told apart: refused in one line.
    assert frames.main([*argv, "--ablation", str(v)]) == 1
    err = capsys.readouterr().err
    assert "both named 'toy+toy-v'" in err and len(err.strip().splitlines()) == 1


def test_frames_command_reports_bad_folders(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model = build_test_model(tmp_path / "toy.onnx")
    assert frames.main(["--kitti", str(tmp_path), "--model", str(model)]) == 1
    err = capsys.readouterr().err
    assert "no label_2/*.txt files" in err and len(err.strip().splitlines()) == 1
