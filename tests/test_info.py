"""`pedlog info`'s summary and table."""

from __future__ import annotations

import json
from pathlib import Path

from test_source import _multi_camera_log, make_log

from pedlog.io.source import LogSource
from pedlog.review.info import format_table, summarize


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
    }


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
    assert cam_row.split()[1:] == ["compressed_image", "jpeg", "8x6", "left_cam", "/rig/calib_left"]


def test_damaged_log_is_reported(tmp_path: Path) -> None:
    p = tmp_path / "cut.mcap"
    make_log(p, n=6, chunk_size=1500)
    p.write_bytes(p.read_bytes()[:2500])
    with LogSource(p) as src:
        s = summarize(src)
    assert s["damage"] and not s["indexed"]
    table = format_table(s)
    assert "DAMAGED:" in table and "read by linear scan" in table
