"""`pedlog events LOG`: the events of an annotated output as a table or JSON, with the track's range and TTC."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from annotated import DT, T0, tracked, write_output

from pedlog.cli import main
from pedlog.review.reader import read_events, tracks_table
from pedlog.sample import SAMPLE_LOG
from pedlog.testing.logwriters import write_ros2
from pedlog.types import CameraModel

FRONT, REAR = "/cam/front/image", "/cam/rear/image"
# Front: track 3 closes from 14 m to 8 m (a range event at frame 2, 9 m, with a TTC of 4.5 s), then its TTC drops to
# 1.5 s at frame 3 (a ttc event, at 8 m). Rear: track 5 at 6 m from its first confirmed frame (frame 1), no TTC.
FRONT_FRAMES = [
    tracked([3], [True], [14.0], [None]),
    tracked([3], [True], [12.0], [6.0]),
    tracked([3], [True], [9.0], [4.5]),
    tracked([3], [True], [8.0], [1.5]),
]
REAR_FRAMES = [tracked([5], [False], [6.0]), tracked([5], [True], [6.0]), tracked([5], [True], [6.0])]


def pedlog(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = main(argv)
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    return rc, out, err


@pytest.fixture
def output(tmp_path: Path) -> Path:
    path = tmp_path / "drive.annotated.mcap"
    events = write_output(path, {FRONT: FRONT_FRAMES, REAR: REAR_FRAMES})
    expected = [(REAR, "range_below"), (FRONT, "range_below"), (FRONT, "ttc_below")]
    assert [(e["image_topic"], e["kind"]) for e in events] == expected
    return path


def test_the_table_lists_every_event_with_range_and_ttc(output: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = pedlog(["events", str(output)], capsys)
    assert rc == 0 and err == ""
    rows = [line.split() for line in out.splitlines()]
    assert rows[0] == ["time", "camera", "track", "kind", "range", "ttc", "threshold"]
    # Times from the log's first message (the front camera's first frame, T0); the rear camera's frames are 1 ns later.
    assert rows[1:-1] == [
        ["0.10", "s", REAR, "5", "range", "6.0", "m", "-", "<", "10", "m"],
        ["0.20", "s", FRONT, "3", "range", "9.0", "m", "4.5", "s", "<", "10", "m"],
        ["0.30", "s", FRONT, "3", "ttc", "8.0", "m", "1.5", "s", "<", "2", "s"],
    ]
    assert out.splitlines()[-1] == "3 events"


def test_json_keeps_every_field(output: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = pedlog(["events", str(output), "--json"], capsys)
    assert rc == 0
    got = json.loads(out)
    assert [(r["image_topic"], r["track_id"], r["kind"], r["range_m"], r["ttc_s"]) for r in got] == [
        (REAR, 5, "range_below", 6.0, None),
        (FRONT, 3, "range_below", 9.0, 4.5),
        (FRONT, 3, "ttc_below", 8.0, 1.5),
    ]
    assert [r["log_time_ns"] for r in got] == [T0 + DT + 1, T0 + 2 * DT, T0 + 3 * DT]
    assert [r["timestamp_ns"] for r in got] == [r["log_time_ns"] for r in got]  # written with the frame's own time
    assert [r["threshold"] for r in got] == [10.0, 10.0, 2.0]
    assert got[0]["time_s"] == pytest.approx((DT + 1) / 1e9)
    # The rows are the events as the reader reads them.
    assert [(r["kind"], r["value"]) for r in got] == [(e["kind"], e["value"]) for e in read_events(output)]


def test_an_output_without_events_lists_none(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "far.mcap"
    write_output(path, {FRONT: [tracked([1], [True], [40.0]) for _ in range(3)]})
    rc, out, _ = pedlog(["events", str(path)], capsys)
    assert rc == 0 and out.splitlines() == ["time  camera  track  kind  range  ttc  threshold", "0 events"]
    rc, out, _ = pedlog(["events", str(path), "--json"], capsys)
    assert rc == 0 and json.loads(out) == []


def test_a_log_pedlog_never_processed_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "drive.mcap"
    cam = CameraModel(32, 24, 30.0, 30.0, 15.5, 11.5, "plumb_bob", (0.0,) * 5, "cam")
    write_ros2(log, [np.zeros((24, 32, 3), np.uint8)] * 2, cam)
    rc, out, err = pedlog(["events", str(log)], capsys)
    assert rc == 1 and out == ""
    assert err == (
        f"pedlog: error: {log}: no pedlog output in this log (no pedlog.PedestrianArray channel); `pedlog events` reads "
        "the MCAP that `pedlog run` writes\n"
    )
    rc, _, err = pedlog(["events", str(tmp_path / "missing.mcap")], capsys)
    assert rc == 1 and "missing.mcap: no such file" in err


def test_a_cut_output_lists_the_events_before_the_cut_and_exits_3(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "cut.mcap"
    write_output(path, {FRONT: FRONT_FRAMES})
    path.write_bytes(path.read_bytes()[:-100])  # into the summary section: every message is still readable
    rc, out, err = pedlog(["events", str(path)], capsys)
    assert rc == 3 and out.splitlines()[-1] == "2 events"
    assert re.fullmatch(rf"pedlog: warning: {re.escape(str(path))}: .*; listed the events before it\n", err), err


def test_the_events_of_a_real_run_match_its_tracks(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The sample through `pedlog run` with a far range threshold: every event is listed with its track's values."""
    out = tmp_path / "sample.mcap"
    assert main(["run", str(SAMPLE_LOG), "-o", str(out), "--max-frames", "8", "--range-event", "60", "--quiet"]) == 0
    capsys.readouterr()
    rc, text, _ = pedlog(["events", str(out), "--json"], capsys)
    assert rc == 0
    got = json.loads(text)
    events = read_events(out)
    assert len(got) == len(events) > 0
    table = {(r["image_topic"], r["log_time_ns"], r["track_id"]): r for r in tracks_table(out)}
    for row, ev in zip(got, events, strict=True):
        assert (row["kind"], row["track_id"], row["value"]) == (ev["kind"], ev["track_id"], ev["value"])
        det = table[(row["image_topic"], row["log_time_ns"], row["track_id"])]
        assert det["confirmed"] is True
        assert row["range_m"] == (ev["value"] if ev["kind"] == "range_below" else det["track_range_m"])
        assert row["ttc_s"] == (ev["value"] if ev["kind"] == "ttc_below" else det["ttc_s"])
