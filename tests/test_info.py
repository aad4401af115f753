"""`pedlog info`'s summary and table."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.reader import make_reader
from test_source import T0, _multi_camera_log, make_log

import pedlog
from pedlog.cli import main
from pedlog.io.source import LogSource
from pedlog.review.info import format_table, summarize
from pedlog.sample import __file__ as sample_init
from pedlog.testing.logwriters import write_ros2
from pedlog.types import CameraModel, Transform

SAMPLE = Path(sample_init).with_name("vtest-ros2.mcap")


def chunk_offsets(path: Path) -> list[int]:
    """Return the chunks' offsets as mcap's own reader finds them in the summary."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return [ci.chunk_start_offset for ci in summary.chunk_indexes]


def camera_row(table: str, topic: str) -> str:
    """Return a camera's row of the cameras table (it comes after the channels table, which lists the topic too)."""
    return [ln for ln in table.splitlines() if ln.startswith(f"{topic} ")][-1]


def info(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """Run `pedlog info ARGV`; return its exit status and stdout (stderr must be empty)."""
    rc = main(["info", *argv])
    cap = capsys.readouterr()
    assert cap.err == "", cap.err
    return rc, cap.out


def test_summary_of_a_drive(tmp_path: Path) -> None:
    p = tmp_path / "drive.mcap"
    make_log(p, n=6)
    with LogSource(p) as src:
        s = summarize(src)
    json.dumps(s)  # the CLI prints it as JSON
    assert s["message_count"] == 42 and s["duration_s"] > 0.5 and s["damage"] is None and s["indexed"]
    chans = {c["topic"]: c for c in s["channels"]}
    assert chans["/imu"]["messages"] == 24 and chans["/imu"]["message_encoding"] == "json"
    assert chans["/cam/image_raw"]["rate_hz"] == 10.0 and chans["/cam/image_raw"]["kind"] == "image"
    (cam,) = s["cameras"]
    assert cam == {
        "topic": "/cam/image_raw", "kind": "image", "width": 4, "height": 3, "encoding": "rgb8",
        "frame_id": "cam_optical", "calibration": True, "calibration_topic": "/cam/camera_info", "problem": None,
        "calibration_source": None, "intrinsics": None, "mounting": None, "run_problems": [],  # no setups given
    }
    # What `mcap info` shows: times, chunks and their compression, attachments and metadata records.
    assert s["start_time_ns"] == T0 and s["end_time_ns"] == T0 + 5 * 100_000_000 + 3 * 25_000_000 + 2  # the last /imu
    assert s["start_time"] == "2023-11-14T22:13:20.000Z" and s["end_time"] == "2023-11-14T22:13:20.575Z"
    assert s["chunk_count"] == len(chunk_offsets(p)) > 1 and s["compression"] == {"lz4": s["chunk_count"]}
    assert (s["attachment_count"], s["metadata_count"], s["metadata_names"]) == (2, 1, ["drive"])
    assert s["pedlog"] is None
    table = format_table(s)
    assert f"chunks: {s['chunk_count']} (lz4 {s['chunk_count']})" in table
    assert "attachments: 2  metadata: 1 (drive)" in table and "start: 2023-11-14T22:13:20.000Z" in table


def test_table_lists_channels_and_cameras(tmp_path: Path) -> None:
    p = tmp_path / "rig.mcap"
    _multi_camera_log(p)
    with LogSource(p) as src:
        s = summarize(src)
    cams = {c["topic"]: c for c in s["cameras"]}
    assert (cams["/left/stream"]["encoding"], cams["/left/stream"]["width"], cams["/left/stream"]["height"]) == ("jpeg", 8, 6)
    assert (cams["/front/image"]["width"], cams["/front/image"]["height"]) == (1, 1)  # JSON: base64 JPEG
    assert not cams["/lonely/image_raw"]["calibration"]
    table = format_table(s)
    lines = table.splitlines()
    header = next(line for line in lines if line.startswith("topic") and "messages" in line)
    row = next(line for line in lines if line.startswith("/rig/calib_left "))
    assert row.index("sensor_msgs/msg/CameraInfo") == header.index("schema")  # columns line up
    assert "/lonely/image_raw" in table and "NOT FOUND" in table
    cam_row = [line for line in lines if line.startswith("/left/stream ")][-1]  # the cameras table comes second
    assert cam_row.split()[1:] == ["compressed_image", "jpeg", "8x6", "left_cam", "-", "-", "-", "?", "/rig/calib_left"]


def test_damaged_log_is_reported(tmp_path: Path) -> None:
    p = tmp_path / "cut.mcap"
    make_log(p, n=6, chunk_size=1500)
    p.write_bytes(p.read_bytes()[:2500])
    with LogSource(p) as src:
        s = summarize(src)
    assert s["damage"] and not s["indexed"]
    table = format_table(s)
    assert "DAMAGED:" in table and "read by linear scan" in table


def test_info_shows_each_cameras_mounting_and_where_it_comes_from(
    tmp_path: Path, frames: list, camera: CameraModel, tf_static: Transform, capsys: pytest.CaptureFixture[str]
) -> None:
    with_tf, without = tmp_path / "tf.mcap", tmp_path / "bare.mcap"
    write_ros2(with_tf, frames, camera, tf_static=tf_static)
    write_ros2(without, frames, camera)
    rc, out = info([str(with_tf), "--json"], capsys)
    (cam,) = json.loads(out)["cameras"]
    assert rc == 0 and cam["calibration_source"] == "log" and cam["intrinsics"]["fx"] == camera.fx
    assert cam["mounting"] == {
        "height_m": 1.5, "pitch_deg": 0.0, "roll_deg": 0.0, "source": "tf",
        "from": "/tf_static base_footprint -> cam_optical",
    }
    assert cam["run_problems"] == []
    row = camera_row(info([str(with_tf)], capsys)[1], "/camera/image_raw")
    assert row.split()[5:] == ["1.50", "0.0", "0.0", "tf", "/camera/camera_info"]

    # No mounting in the log: info says so, and says what `pedlog run` would stop for.
    rc, out = info([str(without), "--json"], capsys)
    (cam,) = json.loads(out)["cameras"]
    assert rc == 0 and cam["mounting"]["source"] == "none" and cam["mounting"]["height_m"] is None
    (problem,) = cam["run_problems"]
    assert problem.startswith("no mounting height (no /tf_static chain from base_footprint to cam_optical); give --camera-height")
    table = info([str(without)], capsys)[1]
    row = camera_row(table, "/camera/image_raw")
    assert row.split()[5:] == ["-", "-", "-", "none", "/camera/camera_info"]
    assert "  /camera/image_raw: run would stop: no mounting height" in table

    # The run's camera options: info shows what a run with them would use.
    out = info([str(without), "--json", "--camera-height", "1.2", "--camera-pitch", "4"], capsys)[1]
    (cam,) = json.loads(out)["cameras"]
    assert (cam["mounting"]["source"], cam["mounting"]["height_m"], cam["mounting"]["pitch_deg"]) == ("flags", 1.2, 4.0)
    rig = tmp_path / "rig.json"
    rig.write_text(json.dumps({"cameras": {"frame_id:cam_optical": {"height_m": 2.25, "fx": 60, "fy": 61, "cx": 32,
                                                                     "cy": 24, "width": 64, "height": 48}}}))
    out = info([str(with_tf), "--json", "--camera-file", str(rig)], capsys)[1]
    (cam,) = json.loads(out)["cameras"]
    assert (cam["mounting"]["source"], cam["mounting"]["height_m"]) == ("camera file", 2.25)
    assert cam["calibration_source"] == "camera file" and cam["intrinsics"]["fy"] == 61
    row = camera_row(info([str(with_tf), "--camera-file", str(rig)], capsys)[1], "/camera/image_raw")
    assert row.split()[5:] == ["2.25", "0.0", "0.0", "camera", "file", "camera", "file"]


def test_info_on_a_pedlog_output_names_the_model_and_counts_frames_tracks_and_events(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sample.annotated.mcap"
    # A range threshold beyond every pedestrian makes events.
    assert main(["run", str(SAMPLE), "-o", str(out), "--max-frames", "6", "--range-event", "500", "--quiet"]) == 0
    rc, text = info([str(out), "--json"], capsys)
    summary = json.loads(text)
    section = summary["pedlog"]
    with LogSource(out) as src:
        record = next(m.metadata for m in src.metadata() if m.name == "pedlog")
    assert rc == 0 and section["model_name"] == record["model_name"] and "+" in section["model_name"]
    assert section["model_sha256"] == record["model_sha256"] and len(section["model_sha256"]) == 64
    assert section["version"] == pedlog.__version__ and section["options_sha256"] == record["options_sha256"]
    # The counts, against pedlog's own readers of the output.
    rows = pedlog.tracks_table(out)
    confirmed = {r["track_id"] for r in rows if r["confirmed"]}
    # A detection the tracker took into no track is written without an id (None): the new verifier leaves some.
    tentative = {r["track_id"] for r in rows if r["track_id"] is not None and r["track_id"] >= 0} - confirmed
    (topic,) = section["cameras"]
    cam = section["cameras"][topic]
    assert (cam["frames"], cam["detections"]) == (6, len(rows)) and rows
    assert (cam["tracks_confirmed"], cam["tracks_tentative"]) == (len(confirmed), len(tentative))
    events = pedlog.read_events(out)
    assert section["events"] == len(events) > 0 and section["events_by_kind"] == {"range_below": len(events)}
    assert "pedlog" in summary["metadata_names"] and summary["compression"].get("lz4", 0) >= 1
    table = info([str(out)], capsys)[1]
    assert f"pedlog {pedlog.__version__} output: model {section['model_name']} (sha256 {record['model_sha256'][:12]}...)" in table
    row = next(ln for ln in table.splitlines() if ln.startswith(f"{topic} ") and ln.split()[1] == "6")
    assert row.split()[1:] == ["6", str(len(rows)), str(len(confirmed)), str(len(tentative))]
    assert f"events: {len(events)} (range_below {len(events)})" in table


def test_info_escapes_metadata_names_from_the_log(
    tmp_path: Path, frames: list, camera: CameraModel, capsys: pytest.CaptureFixture[str]
) -> None:
    log = tmp_path / "meta.mcap"
    write_ros2(log, frames, camera, metadata={"calib\x1b[2J\n\u202eevil": {"k": "v"}})
    table = info([str(log)], capsys)[1]
    assert "\x1b" not in table and "\u202e" not in table
    assert "metadata: 1 (calib\\x1b[2J\\n\\u202eevil)" in table
    assert json.loads(info([str(log), "--json"], capsys)[1])["metadata_names"] == ["calib\x1b[2J\n\u202eevil"]
