"""Score calibration (pedlog.training.calibrate_scores, the detector's pedlog.score_* metadata), the driving-scene
windows (pedlog.datasets.driving), the CamVid validation frames and the bootstrap interval (pedlog.evaluation.common),
and fine-tuning from an exported model (PedNet.from_onnx)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
import torch

from pedlog.datasets import driving
from pedlog.datasets.window import WIN_H, WIN_W
from pedlog.datasets.windowsets import Jitter
from pedlog.errors import ModelError
from pedlog.evaluation.common import FrameMatch, bootstrap_lamr, bootstrap_lamr_difference, curve, load_camvid
from pedlog.perception import detector
from pedlog.perception.detector import Detector
from pedlog.training import calibrate_scores as cs
from pedlog.training.export import export_onnx
from pedlog.training.model import ARCHS, ExportNet, PedNet


def _net(seed: int, arch: str = "classic") -> PedNet:
    torch.manual_seed(seed)
    return PedNet(arch=arch).eval()


def _set_meta(path: Path, **items: str) -> None:
    m = onnx.load(str(path))
    for k, v in items.items():
        m.metadata_props.add(key=f"pedlog.{k}", value=v)
    onnx.save(m, str(path))


# -- fitting -----------------------------------------------------------------------------------------------------


def test_platt_recovers_a_known_logistic_map() -> None:
    rng = np.random.default_rng(0)
    z = rng.normal(2.0, 3.0, 20000)
    truth = 1 / (1 + np.exp(-(0.4 * z - 1.0)))
    label = (rng.random(len(z)) < truth).astype(np.int64)
    a, b = cs.fit_platt(1 / (1 + np.exp(-z)), label)
    assert a == pytest.approx(0.4, abs=0.03) and b == pytest.approx(-1.0, abs=0.08)


def test_isotonic_map_is_strictly_increasing_and_calibrates_an_overconfident_score() -> None:
    rng = np.random.default_rng(1)
    raw = rng.uniform(0.9, 1.0, 4000)  # all "confident"
    label = (rng.random(len(raw)) < (raw - 0.9) * 6).astype(np.int64)  # but true only 0-60% of the time
    table = cs.fit_isotonic(raw, label)
    zs, ps = np.array(table).T
    assert np.all(np.diff(zs) > 0) and np.all(np.diff(ps) > 0) and ps[0] > 0 and ps[-1] < 1
    _, ece_raw = cs.reliability(raw, label)
    _, ece = cs.reliability(cs.apply_table(raw, table), label)
    assert ece_raw > 0.3 and ece < 0.03
    p = cs.apply_table(raw, table)
    order = np.argsort(raw)
    assert np.all(np.diff(p[order]) >= 0)  # the ranking is kept


def test_reliability_table_and_ece_by_hand() -> None:
    p = np.array([0.05, 0.05, 0.95, 0.95])
    label = np.array([0, 0, 1, 0])
    rows, ece = cs.reliability(p, label)
    assert [r["n"] for r in rows] == [2, 2]
    assert ece == pytest.approx(0.5 * 0.05 + 0.5 * abs(0.95 - 0.5))


def test_best_f1_threshold_picks_the_score_that_balances_precision_and_recall() -> None:
    p = np.array([0.9, 0.8, 0.7, 0.6, 0.5])
    label = np.array([1, 1, 0, 1, 0])
    thr, prec, rec = cs.best_f1_threshold(p, label, n_truth=4)
    assert thr == pytest.approx(0.6) and prec == pytest.approx(0.75) and rec == pytest.approx(0.75)


def test_report_keeps_the_method_with_the_lower_cross_fitted_ece() -> None:
    rng = np.random.default_rng(3)
    raw = rng.uniform(0.9, 1.0, 3000)
    label = (rng.random(len(raw)) < (raw - 0.9) * 6).astype(np.int64)
    s = cs.Scored(raw, label, np.arange(len(raw)) % 100, int(label.sum()) + 10, 100)
    out, fit = cs.report(s)
    assert out["method"] == fit.method
    assert out["ece_cross_fitted"] == min(out["ece_cross_fitted_platt"], out["ece_cross_fitted_isotonic"])
    assert 0 < fit.threshold < 1


# -- the detector ------------------------------------------------------------------------------------------------


def test_detector_reports_calibrated_scores_and_reads_its_threshold_in_them(tmp_path: Path) -> None:
    path = tmp_path / "m.onnx"
    export_onnx(_net(0), path, parts=True, history=[], args={}, name="m")
    img = (np.random.default_rng(2).random((160, 120, 3)) * 255).astype(np.uint8)
    raw = Detector(path, threshold=0.0, refine_steps=0).detect(img)
    want = 1 / (1 + np.exp(-(0.5 * np.log(raw.score / (1 - raw.score)) - 1.0)))
    t = float(np.median(want))  # a threshold, in calibrated units, that splits this model's detections
    _set_meta(path, score_slope="0.5", score_offset="-1.0")
    cal = Detector(path, threshold=t, refine_steps=0)
    got = cal.detect(img)
    # Calibrated scores are the map of the raw ones, and the reported threshold picks out raw ones above its inverse.
    assert len(raw) > len(got) > 0
    assert got.score.min() >= t - 1e-6
    assert cal.raw_threshold(0.2) == pytest.approx(1 / (1 + np.exp(-((np.log(0.25) + 1.0) / 0.5))))
    assert set(np.round(got.score, 5)) <= set(np.round(want, 5))
    off = Detector(path, threshold=0.0, refine_steps=0, score_calibration=False)
    np.testing.assert_allclose(np.sort(off.detect(img).score), np.sort(raw.score))


def test_detector_reads_a_score_table_and_keeps_the_ranking(tmp_path: Path) -> None:
    path = tmp_path / "m.onnx"
    export_onnx(_net(1), path, parts=True, history=[], args={}, name="m")
    _set_meta(path, score_table=json.dumps([[-2.0, 0.01], [0.0, 0.1], [3.0, 0.6], [6.0, 0.9]]))
    det = Detector(path, threshold=0.0)
    raw = np.array([1e-5, 0.01, 0.3, 0.5, 0.9, 0.99, 0.9985, 0.9995, 0.99999], np.float32)
    p = det.calibrated(raw)
    # Strictly increasing in float32 beyond the table's ends too (a clamp there tied every raw score above 6.0).
    assert np.all(np.diff(p) > 0) and p.dtype == np.float32
    assert p[3] == pytest.approx(0.1, abs=1e-5)  # logit(0.5) = 0 sits on a table point
    assert p[-1] < 0.95 and p[0] > 0.005
    for t in (0.005, 0.05, 0.3, 0.8, 0.91):
        assert det.calibrated(np.array([det.raw_threshold(t)]))[0] == pytest.approx(t, abs=1e-4)


@pytest.mark.parametrize(
    "table",
    ["[[0, 0.1]]", "[[0, 0.2], [1, 0.1]]", "[[1, 0.1], [0, 0.2]]", "[[0, 0.1], [1, 1.0]]", "not json", "[[0, 'a'], [1]]"],
)
def test_a_bad_score_table_is_refused_naming_the_key(tmp_path: Path, table: str) -> None:
    path = tmp_path / "m.onnx"
    export_onnx(_net(2), path, parts=True, history=[], args={}, name="m")
    _set_meta(path, score_table=table)
    with pytest.raises(ModelError, match=r"pedlog\.score_table"):
        Detector(path)


def test_write_calibration_records_the_map_and_threshold(tmp_path: Path) -> None:
    path = tmp_path / "m.onnx"
    export_onnx(_net(3), path, parts=True, history=[], args={}, name="m", operating=0.99)
    fit = cs.Calibration("isotonic", 1.0, 0.0, ((-1.0, 0.05), (2.0, 0.5), (5.0, 0.95)), 0.42)
    cs.write_calibration(path, fit, source="window")
    det = Detector(path)
    assert det.threshold == pytest.approx(0.42)
    assert det.contract.score_table == ((-1.0, 0.05), (2.0, 0.5), (5.0, 0.95))
    cs.write_calibration(path, cs.Calibration("platt", 0.7, -0.3, (), 0.3), source="window")  # replaces, never piles up
    det = Detector(path)
    assert det.contract.score_table is None and det.contract.score_slope == pytest.approx(0.7)
    assert det.threshold == pytest.approx(0.3)
    with pytest.raises(ValueError, match="'proposal'"):
        cs.write_calibration(path, fit, source="proposal")


def test_rescoring_follows_the_score_source_and_the_threshold_applies_to_the_new_score(tmp_path: Path) -> None:
    path = tmp_path / "m.onnx"
    export_onnx(_net(4), path, parts=True, history=[], args={}, name="m")
    img = (np.random.default_rng(5).random((200, 160, 3)) * 255).astype(np.uint8)
    assert not Detector(path).rescore  # no pedlog.score_source: the window's score, as before
    # The proposals a rescoring detector refines: the window-score detections at its floor, after the first NMS (a
    # greedy NMS over the top of the ranking keeps what it kept over all of it).
    floor = Detector(path, threshold=detector.RESCORE_FLOOR, refine_steps=0, rescore=False, score_calibration=False)
    proposals = floor.detect(img)
    assert len(proposals) >= 3
    _, _, around = floor._refine(img, proposals.xyxy, proposals.parts, 0)
    z = np.log(around / (1 - around))
    w = np.exp(z - z.max(axis=1, keepdims=True))
    want = 1 / (1 + np.exp(-(w * z).sum(axis=1) / w.sum(axis=1)))
    assert not np.allclose(want, proposals.score, atol=1e-3)  # a different score, not the window's again
    t = float(np.median(want))
    cs.write_calibration(path, cs.Calibration("platt", 1.0, 0.0, (), t), source="refined")  # identity map, threshold t
    det = Detector(path, refine_steps=0)
    assert det.rescore and det.threshold == pytest.approx(t) and det.contract.score_source == "refined"
    assert not Detector(path, rescore=False).rescore
    got = det.detect(img)
    # Each detection is one of the proposals with its rescored score; the threshold cut the new scores, not the old.
    assert 0 < len(got) < len(proposals)
    for box, score in zip(got.xyxy, got.score, strict=True):
        i = int(np.argmin(np.abs(proposals.xyxy - box).sum(axis=1)))
        assert np.allclose(proposals.xyxy[i], box, atol=1e-3)
        assert score == pytest.approx(want[i], abs=1e-5) and score >= t - 1e-6


def test_a_bad_score_source_is_refused_naming_the_key(tmp_path: Path) -> None:
    path = tmp_path / "m.onnx"
    export_onnx(_net(5), path, parts=True, history=[], args={}, name="m")
    _set_meta(path, score_source="aligned")
    with pytest.raises(ModelError, match=r"pedlog\.score_source='aligned' must be one of window, refined"):
        Detector(path)


# -- fine-tuning from an export -----------------------------------------------------------------------------------


@pytest.mark.parametrize("arch", sorted(ARCHS))
def test_from_onnx_reads_an_export_back_exactly(tmp_path: Path, arch: str) -> None:
    net = _net(4, arch)
    for m in net.modules():  # non-trivial batch norm, so that the fused read-back is tested on more than identity
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
    path = tmp_path / "m.onnx"
    export_onnx(net, path, parts=True, history=[], args={}, temperature=1.3, name="m")
    back, t = PedNet.from_onnx(path)
    assert t == pytest.approx(1.3) and back.fused and back.arch == arch
    x = torch.rand(2, 3, WIN_H + 16, WIN_W + 24) * 255
    with torch.no_grad():
        a, b = ExportNet(net, 1.3).eval()(x)
        c, d = ExportNet(back.eval(), t)(x)
    torch.testing.assert_close(a, c, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(b, d, atol=1e-5, rtol=1e-4)
    again = tmp_path / "again.onnx"
    export_onnx(back, again, parts=True, history=[], args={}, temperature=t, name="again")  # export of a fused net
    back2, _ = PedNet.from_onnx(again)
    with torch.no_grad():
        torch.testing.assert_close(ExportNet(back2.eval(), t)(x)[0], a, atol=1e-5, rtol=1e-4)


# -- driving-scene windows ---------------------------------------------------------------------------------------


def _camvid(tmp_path: Path, seqs: tuple[str, ...] = ("0016E5", "0006R0")) -> Path:
    """Write a tiny CamVid folder: one person 80 px tall on a pavement, a pole, a group, a cyclist."""
    label = np.full((360, 480), driving.ROAD, np.uint8)
    label[:150] = 1  # building
    label[100:180, 50:80] = driving.PEDESTRIAN  # one person: feet wider than the head
    label[100:110, 60:70] = driving.PEDESTRIAN
    label[100:110, 50:60] = 1
    label[100:110, 70:80] = 1
    label[60:200, 420:426] = driving.POLE
    label[100:180, 200:290] = driving.PEDESTRIAN  # a group
    label[200:300, 350:385] = driving.CYCLIST
    img = np.full((360, 480, 3), 100, np.uint8)
    img[label == driving.PEDESTRIAN] = (20, 200, 20)
    return _write_camvid(tmp_path, label, img, seqs)


def _write_camvid(tmp_path: Path, label: np.ndarray, img: np.ndarray, seqs: tuple[str, ...]) -> Path:
    """Write one frame (BGR image and its class labels) of each sequence into a CamVid folder under tmp_path."""
    root = tmp_path / "camvid"
    for sub in ("images", "labels"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for seq in seqs:
        cv2.imwrite(str(root / "labels" / f"{seq}_000001.png"), label)
        cv2.imwrite(str(root / "images" / f"{seq}_000001.jpg"), img)
    return root


def test_person_boxes_separate_single_people_from_groups_and_cyclists(tmp_path: Path) -> None:
    label = cv2.imread(str(_camvid(tmp_path) / "labels" / "0016E5_000001.png"), cv2.IMREAD_GRAYSCALE)
    people, other = driving.person_boxes(label)
    np.testing.assert_array_equal(people, [[50, 100, 80, 180]])
    assert len(other) == 2  # the group and the cyclist
    assert [200, 100, 290, 180] in other.tolist() and [350, 200, 385, 300] in other.tolist()


def test_person_windows_put_the_mask_s_head_and_feet_where_the_targets_are(tmp_path: Path) -> None:
    frames = driving.load_frames(tmp_path, ("0016E5",))
    _camvid(tmp_path, ("0016E5",))
    frames = driving.load_frames(tmp_path, ("0016E5",))
    people = driving.load_people(frames)
    assert len(frames) == 1 and len(people) == 1
    head, left, right = people[0].parts
    assert head[1] == pytest.approx(100 + 80 * 3 / 52) and left[1] == pytest.approx(180 - 80 * 3 / 52)
    assert left[0] < head[0] < right[0]
    x, p = driving.person_windows(frames, people, 40, np.random.default_rng(0), Jitter(0.0, 0.0, 0.0))
    # With no jitter the person fills the canonical extent: green pixels from row 10 to 62, centred on column 20.
    green = (x[..., 1] > 150) & (x[..., 0] < 80)
    rows = np.flatnonzero(green[0].any(axis=1))
    assert rows[0] == pytest.approx(10, abs=1) and rows[-1] == pytest.approx(61, abs=1)
    heads = p.reshape(-1, 3, 2)[:, 0]
    np.testing.assert_allclose(heads[:, 1], 13.0, atol=0.2)
    np.testing.assert_allclose(heads[:, 0], 19.5, atol=1.0)
    feet = p.reshape(-1, 3, 2)[:, 1:]
    assert np.all(feet[:, 0, 0] <= feet[:, 1, 0])  # mirrored windows keep the image-order feet


def test_object_and_pasted_windows_stay_off_people(tmp_path: Path) -> None:
    _camvid(tmp_path, ("0016E5",))
    frames = driving.load_frames(tmp_path, ("0016E5",))
    rng = np.random.default_rng(1)
    obj = driving.object_windows(frames, 30, rng)
    assert len(obj) == 30
    assert not ((obj[..., 1] > 150) & (obj[..., 0] < 80)).any()  # no green person pixel in any pole window
    from pedlog.datasets.loaders import PartCrop

    crop = PartCrop(np.full((128, 64, 3), 250, np.uint8), np.array([32.0, 20.0]), np.array([28.0, 110.0]),
                    np.array([36.0, 110.0]))
    x, p = driving.pasted_windows(frames, [crop], 20, rng, Jitter(), (0.546, 138.0))
    assert len(x) == 20 and np.all(np.isfinite(p))
    assert not ((x[..., 1] > 150) & (x[..., 0] < 80)).any()


def _bollard_rows(tmp_path: Path, standing: float) -> tuple[np.ndarray, np.ndarray, int]:
    """object_windows on one white post 40 px tall on the road and a blue sign on a wall: the top and bottom row of
    the post in each window that shows it, and how many windows show the sign instead."""
    label = np.full((360, 480), driving.ROAD, np.uint8)
    label[:150] = 1  # building
    label[200:240, 300:306] = driving.POLE
    label[60:90, 100:110] = driving.SIGN
    img = np.full((360, 480, 3), 100, np.uint8)
    img[label == driving.POLE] = 250
    img[label == driving.SIGN] = (250, 0, 0)  # BGR: blue
    _write_camvid(tmp_path, label, img, ("0016E5",))
    frames = driving.load_frames(tmp_path, ("0016E5",))
    win = driving.object_windows(frames, 60, np.random.default_rng(3), standing=standing)
    assert len(win) == 60
    sign = np.array([((w[..., 2] > 200) & (w[..., 0] < 80)).any() for w in win])
    rows = [np.flatnonzero((w[..., 0] > 200).any(axis=1)) for w in win[~sign]]
    return np.array([r.min() for r in rows]), np.array([r.max() for r in rows]), int(sign.sum())


def test_standing_object_windows_put_the_person_box_on_the_post_s_foot(tmp_path: Path) -> None:
    # The cascade's false positives on bollards stand on the post's foot, 1.1-2.2 times its height (MODEL_CARD).
    from pedlog.datasets.window import CANONICAL as geo

    top, bottom, signs = _bollard_rows(tmp_path, standing=1.0)
    assert signs == 0  # only posts that stand on the ground: never the sign on the wall
    span = geo.person_bottom - geo.person_top
    # The post's foot is the person box's bottom (+-5% of the box, and a pixel of resampling) ...
    assert np.all(np.abs(bottom + 1 - geo.person_bottom) <= 0.05 * span + 1.5)
    # ... and the post is at most the box's height: its top never above the person's head, often well below it.
    assert np.all(top >= geo.person_top - 1.5)
    assert np.median(top - geo.person_top) > 0.2 * span
    # The recipe's own draws put the person box's top at most 0.15 of it above the post's top (the post may run out
    # of the window's top): their feet are seldom the post's.
    top0, bottom0, signs0 = _bollard_rows(tmp_path, standing=0.0)
    assert signs0 > 0  # the recipe's draws take signs too
    assert np.all(top0 <= geo.person_top + 0.15 * span + 1.5)
    assert np.mean(np.abs(bottom0 + 1 - geo.person_bottom) > 0.05 * span + 1.5) > 0.5


# -- the CamVid validation frames and the bootstrap --------------------------------------------------------------


def test_load_camvid_counts_single_people_at_scale_and_ignores_the_rest(tmp_path: Path) -> None:
    root = _camvid(tmp_path)
    frames = load_camvid(root, ("0006R0",), scale=2.0, min_height=50)
    assert len(frames) == 1 and frames[0].meta["scale"] == 2.0
    np.testing.assert_array_equal(frames[0].boxes, [[100, 200, 160, 360]])
    assert len(frames[0].ignore) == 2
    small = load_camvid(root, ("0006R0",), scale=0.5, min_height=50)  # the person is 40 px there: ignored
    assert len(small[0].boxes) == 0 and len(small[0].ignore) == 3
    with pytest.raises(Exception, match="no CamVid frames of the sequences Seq05VD"):
        load_camvid(root, ("Seq05VD",))


def test_bootstrap_interval_contains_the_estimate_and_narrows_with_more_images() -> None:
    rng = np.random.default_rng(5)

    def frames(n: int) -> list[FrameMatch]:
        out = []
        for _ in range(n):
            hit = rng.random() < 0.6
            out.append(FrameMatch(np.array([rng.random(), rng.random() * 0.5]), np.array([int(hit), 0], np.int8), 1))
        return out

    few, many = frames(20), frames(400)
    lo, hi = bootstrap_lamr(few, 300)
    est = curve(few).log_average_miss_rate()
    assert lo <= est <= hi
    lo2, hi2 = bootstrap_lamr(many, 300)
    assert hi2 - lo2 < (hi - lo) / 2


def test_paired_bootstrap_scores_both_detectors_on_each_draw() -> None:
    rng = np.random.default_rng(11)
    n = 60
    # Each image has one person; detector A finds it in 60% of the images, B in the same ones and in a fifth of the rest,
    # each with one false positive below its hit.
    hit_a = rng.random(n) < 0.6
    hit_b = hit_a | (rng.random(n) < 0.2)

    def frames(hits: np.ndarray) -> list[FrameMatch]:
        return [FrameMatch(np.array([0.9, 0.2 + 0.1 * rng.random()]), np.array([int(h), 0], np.int8), 1) for h in hits]

    a, b = frames(hit_a), frames(hit_b)
    same, lo0, hi0 = bootstrap_lamr_difference(a, a, 200)
    assert (same, lo0, hi0) == (0.0, 0.0, 0.0)  # a detector against itself: no difference on any draw
    diff, lo, hi = bootstrap_lamr_difference(a, b, 300)
    assert diff == pytest.approx(curve(b).log_average_miss_rate() - curve(a).log_average_miss_rate())
    assert lo <= diff <= hi < 0  # B finds a superset of A's people: never worse on a draw, better on most
    # What the pairing is for: the two LAMRs' own intervals overlap, so they cannot tell the detectors apart, while
    # the difference, both scored on each draw, lies below zero on nearly every draw.
    (alo, ahi), (blo, bhi) = bootstrap_lamr(a, 300), bootstrap_lamr(b, 300)
    assert blo < ahi and alo < bhi
    with pytest.raises(ValueError, match="same ones"):
        bootstrap_lamr_difference(a, b[:-1])
    assert np.isnan(bootstrap_lamr_difference(a, b, 0)[1])  # no rounds: the difference alone
