"""Pedestrian tracks across frames: IoU + motion association (Hungarian, ByteTrack-style two rounds), time-based life.

Each track predicts its box with a constant image-plane velocity over the real time since it was last seen, so jitter
and dropped frames only change dt. Tracks are born tentative, confirmed after `min_hits` matches, and die `max_age_s`
seconds after their last match (tentative ones after `tentative_max_age_s`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pedlog.lazyimport import extension_alone
from pedlog.perception.boxes import iou_matrix
from pedlog.types import Detections

_NO_MATCH = 1e6  # cost of a pair that fails the gates; never chosen as a match

# scipy's linear_sum_assignment is a function of its compiled module scipy.optimize._lsap, which needs only numpy;
# `from scipy.optimize import ...` runs scipy.optimize's __init__ first, which imports all of scipy.optimize (and
# scipy.linalg, scipy.sparse, ...): about 1 s of start-up. The module is loaded alone, or, where this scipy build
# has it otherwise, through the public import.
_lsap = extension_alone("scipy.optimize._lsap")
if _lsap is not None and callable(getattr(_lsap, "linear_sum_assignment", None)):
    linear_sum_assignment = _lsap.linear_sum_assignment
else:  # a scipy whose _lsap is not a compiled module: tests/test_startup.py notices
    from scipy.optimize import linear_sum_assignment


@dataclass
class _Track:
    """One track's state: its last box (4,) xyxy px, box velocity (4,) px/s, and life counters."""

    track_id: int
    box: np.ndarray
    velocity: np.ndarray
    last_seen_ns: int
    hits: int = 1
    confirmed: bool = False

    def predict(self, t_ns: int, max_dt_s: float) -> np.ndarray:
        """Return the box (4,) expected at t_ns under constant velocity (dt capped so long gaps do not fly off)."""
        dt = min(max((t_ns - self.last_seen_ns) * 1e-9, 0.0), max_dt_s)
        return self.box + self.velocity * dt


class Tracker:
    """Assign track ids to detections frame by frame; ids count per instance from 1."""

    def __init__(
        self,
        *,
        min_hits: int = 3,
        max_age_s: float = 1.0,
        tentative_max_age_s: float = 0.3,
        high_score: float = 0.5,
        low_score: float = 0.1,
        min_iou: float = 0.1,
        max_center_dist: float = 0.5,
        motion_weight: float = 0.5,
        velocity_tau_s: float = 0.2,
        max_speed: float = 3.0,
        max_size_ratio: float = 1.5,
    ) -> None:
        """Set the life rules (hits, seconds), score split for the two rounds and the association gates.

        A pair is allowed when IoU(predicted track box, detection) >= min_iou, or when their centres are within
        max_center_dist box heights and their heights within max_size_ratio; its cost is 1 - IoU plus motion_weight
        times the centre distance in box heights. The box velocity is smoothed with time constant velocity_tau_s
        (a sample over dt weighs dt / (dt + tau), so two frames a few ms apart do not make a wild velocity) and capped
        at max_speed box heights per second.
        """
        self.min_hits = int(min_hits)
        self.max_age_s = float(max_age_s)
        self.tentative_max_age_s = float(tentative_max_age_s)
        self.high_score = float(high_score)
        self.low_score = float(low_score)
        self.min_iou = float(min_iou)
        self.max_center_dist = float(max_center_dist)
        self.motion_weight = float(motion_weight)
        self.velocity_tau_s = float(velocity_tau_s)
        self.max_speed = float(max_speed)
        self.max_size_ratio = float(max_size_ratio)
        self._tracks: list[_Track] = []
        self._next_id = 1
        self.removed_ids: list[int] = []  # ids that died in the latest update()

    @property
    def active_ids(self) -> list[int]:
        """Return the ids of the tracks alive now (tentative and confirmed)."""
        return [t.track_id for t in self._tracks]

    def _cost(self, predicted: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """Return the association cost (k, m) of k predicted track boxes against m detection boxes."""
        iou = iou_matrix(predicted, boxes)
        ph = np.maximum(predicted[:, 3] - predicted[:, 1], 1.0)
        dh = np.maximum(boxes[:, 3] - boxes[:, 1], 1.0)
        pc = np.column_stack([(predicted[:, 0] + predicted[:, 2]) / 2, (predicted[:, 1] + predicted[:, 3]) / 2])
        dc = np.column_stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2])
        dist = np.linalg.norm(pc[:, None, :] - dc[None, :, :], axis=2) / ph[:, None]  # in predicted box heights
        ratio = np.maximum(ph[:, None] / dh[None, :], dh[None, :] / ph[:, None])
        allowed = (iou >= self.min_iou) | ((dist <= self.max_center_dist) & (ratio <= self.max_size_ratio))
        cost = (1.0 - iou) + self.motion_weight * dist
        return np.where(allowed, cost, _NO_MATCH)

    def _associate(
        self, track_idx: list[int], det_idx: np.ndarray, predicted: np.ndarray, boxes: np.ndarray
    ) -> tuple[list[tuple[int, int]], list[int], list[int]]:
        """Match tracks to detections by the Hungarian method; return matches and the unmatched of each."""
        if not track_idx or len(det_idx) == 0:
            return [], list(track_idx), [int(d) for d in det_idx]
        cost = self._cost(predicted[track_idx], boxes[det_idx])
        rows, cols = linear_sum_assignment(cost)
        matches = [(track_idx[r], int(det_idx[c])) for r, c in zip(rows, cols, strict=True) if cost[r, c] < _NO_MATCH]
        hit_t = {m[0] for m in matches}
        hit_d = {m[1] for m in matches}
        return matches, [t for t in track_idx if t not in hit_t], [int(d) for d in det_idx if int(d) not in hit_d]

    def update(self, dets: Detections, t_ns: int) -> Detections:
        """Return dets with track_id (n,) int64 (-1 = none) and confirmed (n,) bool for the frame taken at t_ns."""
        n = len(dets)
        track_id = np.full(n, -1, np.int64)
        confirmed = np.zeros(n, bool)
        boxes = dets.xyxy.astype(np.float64)
        scores = dets.score.astype(np.float64)
        finite = np.all(np.isfinite(boxes), axis=1)

        # 1. Predict every track's box at this frame's time.
        predicted = np.array([t.predict(t_ns, self.max_age_s) for t in self._tracks]).reshape(-1, 4)

        # 2. Split detections by score (ByteTrack): high ones may start tracks, low ones only extend confirmed tracks.
        high = np.flatnonzero(finite & (scores >= self.high_score))
        low = np.flatnonzero(finite & (scores >= self.low_score) & (scores < self.high_score))

        # 3. First round: all tracks against the high-score detections.
        all_tracks = list(range(len(self._tracks)))
        matches, left_tracks, left_high = self._associate(all_tracks, high, predicted, boxes)

        # 4. Second round: confirmed tracks still unmatched against the low-score detections.
        left_confirmed = [i for i in left_tracks if self._tracks[i].confirmed]
        matches2, _, _ = self._associate(left_confirmed, low, predicted, boxes)
        matches += matches2

        # 5. Update matched tracks: velocity from the real time since they were last seen, then the new box.
        for ti, di in matches:
            tr = self._tracks[ti]
            dt = (t_ns - tr.last_seen_ns) * 1e-9
            if dt > 1e-6:
                sample = (boxes[di] - tr.box) / dt
                a = dt / (dt + self.velocity_tau_s)  # v <- v + a (sample - v): noise / dt must not dominate
                vel = tr.velocity + a * (sample - tr.velocity)
                cap = self.max_speed * max(boxes[di, 3] - boxes[di, 1], 1.0)
                tr.velocity = np.clip(vel, -cap, cap)
            tr.box = boxes[di].copy()
            tr.last_seen_ns = int(t_ns)
            tr.hits += 1
            if tr.hits >= self.min_hits:
                tr.confirmed = True
            track_id[di] = tr.track_id
            confirmed[di] = tr.confirmed

        # 6. Birth: each unmatched high-score detection starts a tentative track (ids from this instance's counter).
        for di in left_high:
            tr = _Track(self._next_id, boxes[di].copy(), np.zeros(4), int(t_ns), confirmed=self.min_hits <= 1)
            self._next_id += 1
            self._tracks.append(tr)
            track_id[di] = tr.track_id
            confirmed[di] = tr.confirmed

        # 7. Death: by time since the last match, so frame-rate jitter and dropped frames do not change lifetimes.
        alive, self.removed_ids = [], []
        for tr in self._tracks:
            age = (t_ns - tr.last_seen_ns) * 1e-9
            limit = self.max_age_s if tr.confirmed else self.tentative_max_age_s
            if age <= limit:
                alive.append(tr)
            else:
                self.removed_ids.append(tr.track_id)
        self._tracks = alive

        # 8. Report every detection of the frame, matched or not.
        return dets.with_fields(track_id=track_id, confirmed=confirmed)
