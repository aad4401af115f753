"""Tests of pedlog.tracking.smoothing: noise reduction, range rate and time to contact, missed frames, dead tracks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pedlog.tracking.smoothing import RangeSmoother, measurement_noise, process_noise, transition
from pedlog.types import Detections


def measured(positions: list[tuple[float, float]], sigmas: list[float], ids: list[int]) -> Detections:
    """Detections that already carry a track id, a position and its radial sigma."""
    n = len(positions)
    pos = np.array(positions, dtype=np.float64).reshape(n, 2)
    return Detections(
        np.tile([0.0, 0.0, 10.0, 20.0], (n, 1)),
        np.full(n, 0.9),
        np.zeros((n, 3, 2)),
        track_id=np.array(ids, dtype=np.int64),
        confirmed=np.ones(n, bool),
        range_m=np.hypot(pos[:, 0], pos[:, 1]),
        range_sigma_m=np.array(sigmas, dtype=np.float64),
        position_m=pos,
    )


def test_matrices() -> None:
    f = transition(0.1)
    assert f @ np.array([1.0, 2.0, 3.0, -4.0]) == pytest.approx([1.3, 1.6, 3.0, -4.0])
    q = process_noise(0.1, 2.0)
    dt, var = 0.1, 4.0  # explicit white-acceleration form, per axis
    assert q[0, 0] == pytest.approx(var * dt**4 / 4) and q[0, 2] == pytest.approx(var * dt**3 / 2)
    assert q[2, 2] == pytest.approx(var * dt**2) and q[0, 1] == 0.0
    r = measurement_noise(np.array([3.0, 4.0]), 2.0, 0.1)
    u = np.array([0.6, 0.8])
    assert u @ r @ u == pytest.approx(4.0) and np.array([0.8, -0.6]) @ r @ np.array([0.8, -0.6]) == pytest.approx(0.01)


def test_approaching_pedestrian_is_smoothed_with_rate_and_ttc() -> None:
    rng = np.random.default_rng(0)
    sm = RangeSmoother(accel_sigma_mps2=0.5)
    raw, smooth = [], []
    t = 0
    out = None
    for _ in range(150):
        t += int(66e6 + rng.normal(0, 5e6))
        z_true = 30.0 - 1.5 * t * 1e-9
        z = z_true + rng.normal(0, 1.0)
        out = sm.update(measured([(1.0, z)], [1.0], [7]), t)
        raw.append(z - math.hypot(1.0, z_true))
        smooth.append(out.track_range_m[0] - math.hypot(1.0, z_true))
    def rmse(e: list[float]) -> float:
        return float(np.sqrt(np.mean(np.square(e[30:]))))  # after the start-up

    assert rmse(smooth) < 0.4 * rmse(raw)
    assert out.range_rate_mps[0] == pytest.approx(-1.5, abs=0.3)
    assert out.ttc_s[0] == pytest.approx(out.track_range_m[0] / -out.range_rate_mps[0])
    assert 0 < out.track_range_sigma_m[0] < 1.0


def test_receding_has_no_ttc_and_untracked_detections_get_nan() -> None:
    sm = RangeSmoother()
    for k in range(20):
        out = sm.update(measured([(0.0, 10.0 + 0.1 * k), (0.0, 5.0)], [0.3, 0.3], [1, -1]), k * 100_000_000)
    assert out.range_rate_mps[0] > 0 and math.isnan(out.ttc_s[0])
    for name in ("track_range_m", "track_range_sigma_m", "range_rate_mps", "ttc_s"):
        assert math.isnan(getattr(out, name)[1])


def test_missed_frames_coast_and_dead_tracks_are_dropped() -> None:
    sm = RangeSmoother(max_age_s=1.0)
    for k in range(10):
        sm.update(measured([(0.0, 20.0 - 0.2 * k)], [0.5], [3]), k * 100_000_000)
    # seen in the frame (track id) but no position: the prediction is reported (update(None) inside)
    gap = measured([(np.nan, np.nan)], [np.nan], [3])
    out = sm.update(gap, 1_000_000_000)
    assert out.track_range_m[0] == pytest.approx(18.0, abs=0.3)
    out = sm.update(Detections.empty(), 2_500_000_000)  # nothing for 1.6 s > max_age_s
    assert sm.track_ids == []
    sm.update(measured([(0.0, 5.0)], [0.5], [4]), 2_600_000_000)
    sm.drop([4])
    assert sm.track_ids == []


def test_outlier_is_gated_then_a_persistent_change_restarts() -> None:
    sm = RangeSmoother(gate_nis=25.0, max_rejected=2)
    t = 0
    for _ in range(20):
        t += 66_000_000
        sm.update(measured([(0.0, 10.0)], [0.2], [1]), t)
    out = sm.update(measured([(0.0, 25.0)], [0.2], [1]), t + 66_000_000)  # one bad foot point
    assert out.track_range_m[0] == pytest.approx(10.0, abs=0.1)
    for k in range(2, 5):
        out = sm.update(measured([(0.0, 25.0)], [0.2], [1]), t + k * 66_000_000)
    assert out.track_range_m[0] == pytest.approx(25.0, abs=0.1)


def test_empty() -> None:
    out = RangeSmoother().update(Detections.empty(), 0)
    assert len(out) == 0 and out.ttc_s.shape == (0,)


def test_a_track_learns_its_persons_height_and_the_prior_bias_goes() -> None:
    """A 1.55 m walker: the height prior (1.70 m) ranges them ~10% too far; the track learns 1.55 m from its frames."""
    from pedlog.evaluation.simulate import SIM_CAMERA, SIM_MOUNTING, Walker, render
    from pedlog.perception.geometry import estimate_range

    walker = Walker((0.0, 30.0), (0.0, -1.2), height_m=1.55)
    rng = np.random.default_rng(0)
    learn, fixed = RangeSmoother(), RangeSmoother(learn_stature=False)
    err_learn, err_fixed = [], []
    for k in range(150):
        t = k / 15.0
        bounce = SIM_MOUNTING.pitch_rad + math.radians(rng.normal(0.0, 0.15))
        actual = type(SIM_MOUNTING)(SIM_MOUNTING.height_m, bounce, SIM_MOUNTING.roll_rad)
        boxes, parts, truth, _ = render((walker,), t, actual, SIM_CAMERA)
        parts = parts + rng.normal(0.0, 1.0, parts.shape)
        dets = estimate_range(Detections(boxes, np.ones(1), parts), SIM_CAMERA, SIM_MOUNTING)
        dets = dets.with_fields(track_id=np.array([7]), confirmed=np.array([True]))
        t_ns = round(t * 1e9)
        a, b = learn.update(dets, t_ns), fixed.update(dets, t_ns)
        if k >= 75:  # the second half: both filters have settled
            err_learn.append(float(a.track_range_m[0]) - truth[0])
            err_fixed.append(float(b.track_range_m[0]) - truth[0])
    assert learn.stature_m(7) == pytest.approx(1.55, abs=0.04)
    assert fixed.stature_m(7) == pytest.approx(1.70)  # learns nothing
    rms = lambda e: float(np.sqrt(np.mean(np.square(e))))  # noqa: E731
    assert rms(err_learn) < 0.6 * rms(err_fixed)
    learn.drop([7])
    assert learn.stature_m(7) == pytest.approx(1.70)
