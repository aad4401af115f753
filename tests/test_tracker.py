"""Tests of pedlog.tracking.tracker: ids, confirmation, time-based death, the low-score round, crossing boxes."""

from __future__ import annotations

import numpy as np

from pedlog.tracking.tracker import Tracker
from pedlog.types import Detections

FRAME_NS = 66_666_667  # 15 fps


def dets_for(boxes: list[list[float]], scores: list[float] | None = None) -> Detections:
    """Build detections from boxes with parts at the head and feet."""
    b = np.array(boxes, dtype=np.float64).reshape(-1, 4)
    xc = (b[:, 0] + b[:, 2]) / 2
    parts = np.stack([np.stack([xc, b[:, 1]], 1), np.stack([xc, b[:, 3]], 1), np.stack([xc, b[:, 3]], 1)], 1)
    s = np.full(len(b), 0.9) if scores is None else np.array(scores)
    return Detections(b, s, parts)


def box_at(x: float, y: float = 200.0, w: float = 40.0, h: float = 100.0) -> list[float]:
    return [x, y, x + w, y + h]


def test_ids_confirmation_and_every_detection_reported() -> None:
    tr = Tracker(min_hits=3)
    rng = np.random.default_rng(0)
    t = 0
    for k in range(20):
        t += FRAME_NS + int(rng.normal(0, 10e6))  # frame-rate jitter
        out = tr.update(dets_for([box_at(100 + 8 * k), box_at(600 - 5 * k)]), t)
        assert len(out) == 2 and out.track_id.dtype == np.int64 and out.confirmed.dtype == bool
        assert list(out.track_id) == [1, 2]
        assert list(out.confirmed) == ([k >= 2] * 2)


def test_ids_are_per_instance() -> None:
    a, b = Tracker(), Tracker()
    a.update(dets_for([box_at(0)]), 0)
    assert b.update(dets_for([box_at(0)]), 0).track_id[0] == 1


def test_dropped_frames_keep_the_id_and_long_gaps_kill_it() -> None:
    tr = Tracker(min_hits=2, max_age_s=1.0)
    for k in range(5):
        tr.update(dets_for([box_at(100 + 10 * k)]), k * FRAME_NS)
    # 0.6 s without the person, moving on at constant speed: the prediction bridges the gap
    t = 4 * FRAME_NS + 600_000_000
    out = tr.update(dets_for([box_at(100 + 10 * 4 + 10 * 0.6 / (FRAME_NS * 1e-9))]), t)
    assert out.track_id[0] == 1 and out.confirmed[0]
    tr.update(Detections.empty(), t + 1_100_000_000)  # over max_age_s with nothing: dead
    assert tr.removed_ids == [1] and tr.active_ids == []
    out = tr.update(dets_for([box_at(100)]), t + 1_200_000_000)
    assert out.track_id[0] == 2 and not out.confirmed[0]


def test_low_score_detection_extends_a_confirmed_track_but_never_starts_one() -> None:
    tr = Tracker(min_hits=2, high_score=0.5, low_score=0.1)
    for k in range(3):
        tr.update(dets_for([box_at(100 + 5 * k)]), k * FRAME_NS)
    out = tr.update(dets_for([box_at(115), box_at(800)], scores=[0.3, 0.3]), 3 * FRAME_NS)
    assert list(out.track_id) == [1, -1]  # the partly occluded one keeps its id; the new low one gets none
    assert list(out.confirmed) == [True, False]
    out = tr.update(dets_for([box_at(120)], scores=[0.05]), 4 * FRAME_NS)  # below low_score: ignored
    assert list(out.track_id) == [-1]


def test_tentative_tracks_die_fast() -> None:
    tr = Tracker(min_hits=3, tentative_max_age_s=0.3)
    tr.update(dets_for([box_at(100)]), 0)  # a one-frame false positive
    tr.update(Detections.empty(), 400_000_000)
    assert tr.removed_ids == [1] and tr.active_ids == []


def test_crossing_boxes_keep_their_ids_by_motion() -> None:
    tr = Tracker(min_hits=2)
    ids = []
    for k in range(40):
        a = box_at(200 + 12 * k, y=200, h=120, w=48)  # nearer, bigger, moving right
        b = box_at(700 - 12 * k, y=210, h=100, w=40)  # farther, moving left
        out = tr.update(dets_for([a, b]), k * FRAME_NS)
        ids.append(tuple(out.track_id))
    assert all(i == (1, 2) for i in ids)


def test_empty_frames_and_nan_boxes() -> None:
    tr = Tracker()
    out = tr.update(Detections.empty(), 0)
    assert len(out) == 0 and out.track_id.shape == (0,)
    out = tr.update(dets_for([[np.nan, 0, 10, 10], box_at(50)]), FRAME_NS)
    assert list(out.track_id) == [-1, 1]
