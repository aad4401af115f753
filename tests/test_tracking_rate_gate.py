"""Range rate and time to collision only where they mean something: confirmed tracks whose filter has had enough
measurements, and (TTC) only while the track closes by more than its rate's uncertainty."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from pedlog.pipeline import RunConfig, run
from pedlog.sample import SAMPLE_LOG
from pedlog.tracking.smoothing import MIN_RATE_UPDATES, RangeSmoother
from pedlog.types import Detections

DT_NS = 100_000_000  # 10 frames/s


def _det(z: float, *, confirmed: bool | None = True, sigma: float = 0.3, tid: int = 1) -> Detections:
    d = Detections(np.zeros((1, 4)), np.ones(1), np.zeros((1, 3, 2))).with_fields(
        track_id=np.array([tid]), position_m=np.array([[0.5, z]]), range_sigma_m=np.array([sigma]))
    return d if confirmed is None else d.with_fields(confirmed=np.array([confirmed]))


def _walk(rate_mps: float, frames: int, **kw: object) -> list[tuple[float, float]]:
    """Feed a track walking at rate_mps from 15 m, noise-free; return (range rate, ttc) per frame."""
    sm = RangeSmoother()
    out = []
    for k in range(frames):
        o = sm.update(_det(15.0 + rate_mps * k * DT_NS * 1e-9, **kw), k * DT_NS)
        out.append((float(o.range_rate_mps[0]), float(o.ttc_s[0])))
    return out


def test_rate_and_ttc_wait_for_enough_measurements() -> None:
    assert MIN_RATE_UPDATES == 5
    got = _walk(-1.5, 12)
    assert all(math.isnan(r) and math.isnan(t) for r, t in got[: MIN_RATE_UPDATES - 1])
    rate, ttc = got[MIN_RATE_UPDATES - 1]
    assert -2.0 < rate < -1.0 and ttc > 0
    assert all(r < 0 and t > 0 for r, t in got[MIN_RATE_UPDATES - 1 :])
    assert got[-1][0] == pytest.approx(-1.5, abs=0.1)


def test_tentative_tracks_get_no_rate_whatever_their_age() -> None:
    assert all(math.isnan(r) and math.isnan(t) for r, t in _walk(-1.5, 20, confirmed=False))
    # Detections from no tracker (confirmed unknown): the gate is the measurements alone, as before for such callers.
    assert not math.isnan(_walk(-1.5, 20, confirmed=None)[-1][1])


def test_a_receding_track_has_a_rate_but_no_ttc() -> None:
    got = _walk(1.0, 20)
    assert all(r > 0 and math.isnan(t) for r, t in got[MIN_RATE_UPDATES:])


def test_a_barely_closing_track_gets_no_ttc_rather_than_minutes_flickering() -> None:
    """0.2 m/s towards the camera at 15 m: 75 s to collision, a sign the filter cannot tell from noise."""
    got = _walk(-0.2, 60, sigma=0.5)
    assert all(r < 0 for r, _t in got[MIN_RATE_UPDATES:])  # the rate itself is reported, and it is closing
    assert all(math.isnan(t) for _r, t in got)


def test_a_restarted_filter_counts_its_measurements_again() -> None:
    sm = RangeSmoother(gate_nis=25.0, max_rejected=2)
    for k in range(10):
        out = sm.update(_det(10.0), k * DT_NS)
    assert not math.isnan(out.range_rate_mps[0])
    # A persistent jump: two measurements gated, the third restarts the filter, which starts counting from one.
    for k in range(10, 13):
        out = sm.update(_det(25.0), k * DT_NS)
    assert out.track_range_m[0] == pytest.approx(25.0, abs=0.1) and math.isnan(out.range_rate_mps[0])
    for k in range(13, 12 + MIN_RATE_UPDATES - 1):  # measurements 2 to MIN_RATE_UPDATES - 1 of the new filter
        out = sm.update(_det(25.0), k * DT_NS)
        assert math.isnan(out.range_rate_mps[0])
    out = sm.update(_det(25.0), (12 + MIN_RATE_UPDATES - 1) * DT_NS)
    assert out.range_rate_mps[0] == pytest.approx(0.0, abs=0.5)


def test_on_the_sample_only_confirmed_tracks_carry_rates_and_ttc_only_while_closing(tmp_path: Path) -> None:
    out = tmp_path / "out.mcap"
    run(RunConfig(input=Path(SAMPLE_LOG), output=out, end_s=3.0, threads=1))
    with open(out, "rb") as f:
        peds = [p for _s, c, m in make_reader(f).iter_messages() if c.topic.endswith("/pedlog/pedestrians")
                for p in json.loads(m.data)["pedestrians"]]
    with_rate = [p for p in peds if p["range_rate_mps"] is not None]
    assert with_rate and any(not p["confirmed"] for p in peds)  # both kinds are there
    assert all(p["confirmed"] for p in with_rate)
    assert all(p["range_rate_mps"] < 0 for p in peds if p["ttc_s"] is not None)
    assert all(p["ttc_s"] is None for p in peds if p["range_rate_mps"] is None)
