"""Camera files (pedlog.perception.mounting): the single-camera format, per-camera entries by topic or frame id, YAML."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from pedlog.errors import CalibrationError
from pedlog.perception.mounting import camera_file_from, load_camera_file, read_camera_file, resolve_mounting
from pedlog.types import Mounting

FISHEYE = {"fx": 285.0, "fy": 286.0, "cx": 424.0, "cy": 400.0, "width": 848, "height": 800,
           "distortion_model": "kannala_brandt", "distortion": [-0.004, 0.04, -0.037, 0.006]}


def _write(tmp_path: Path, data: object, name: str = "rig.json") -> Path:
    p = tmp_path / name
    p.write_text(json.dumps(data) if name.endswith(".json") else str(data))
    return p


def test_per_camera_entries_with_their_own_intrinsics_distortion_and_mounting(tmp_path: Path) -> None:
    p = _write(tmp_path, {
        "height_m": 1.4,  # the top level: every camera that no entry names
        "cameras": {
            "/cam/left": {**FISHEYE, "height_m": 1.5, "pitch_deg": 2.0, "_note": "T265 fisheye 1"},
            "frame_id:right_optical": {**FISHEYE, "fx": 300.0, "distortion": [0.1, 0.0, 0.0, 0.0]},
        },
    })
    cf = read_camera_file(p)
    key, left = cf.entry_for("/cam/left", "left_optical")
    assert key == "/cam/left" and left.camera.distortion == (-0.004, 0.04, -0.037, 0.006)
    assert left.camera.distortion_model == "kannala_brandt" and left.camera.source == f"{p} [/cam/left]"
    assert left.mounting.height_m == 1.5 and left.mounting.pitch_rad == pytest.approx(math.radians(2.0))
    key, right = cf.entry_for("/cam/right", "/right_optical")  # a ROS 1 frame id's leading slash is not part of it
    assert key == "frame_id:right_optical" and right.camera.fx == 300.0 and right.mounting is None
    key, other = cf.entry_for("/cam/rear", "rear_optical")
    assert key is None and other.camera is None and other.mounting.height_m == 1.4 and other.mounting.source == str(p)
    assert cf.unmatched([("/cam/left", "left_optical")]) == ["frame_id:right_optical"]


def test_the_single_camera_format_still_reads(tmp_path: Path) -> None:
    p = _write(tmp_path, {**FISHEYE, "height_m": 1.2, "roll_deg": 1.0})
    cam, mount = load_camera_file(p)
    assert cam.fx == 285.0 and cam.distortion_model == "kannala_brandt" and mount.roll_rad == pytest.approx(math.radians(1))
    cf = read_camera_file(p)
    assert cf.entries == {} and cf.entry_for("/any", "any")[1].camera == cam


def test_yaml_camera_files(tmp_path: Path) -> None:
    p = _write(tmp_path, "cameras:\n  /cam/a:\n    height_m: 1.1\n    pitch_deg: -3\n", "rig.yaml")
    (key, entry) = read_camera_file(p).entry_for("/cam/a", "")
    assert key == "/cam/a" and entry.mounting.height_m == 1.1 and entry.mounting.pitch_rad == pytest.approx(math.radians(-3))
    bad = _write(tmp_path, "cameras: [unclosed\n", "bad.yml")
    with pytest.raises(CalibrationError, match=r"bad\.yml: not valid YAML \(line 2: "):
        read_camera_file(bad)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"cameras": {"/cam/a": {"heigth_m": 1}}}, r"rig\.json \[/cam/a\]: unknown key\(s\) heigth_m"),
        ({"cameras": {"/cam/a": {}}}, r"rig\.json \[/cam/a\]: has neither intrinsics"),
        ({"cameras": {"/cam/a": 1.5}}, r"cameras entry '/cam/a' must be a topic or \"frame_id:NAME\" with an object"),
        ({"cameras": {"frame_id:": {"height_m": 1}}}, r"cameras entry 'frame_id:' must be"),
        ({"cameras": []}, r"'cameras' must map topics or \"frame_id:NAME\" to objects"),
        ({"cameras": {"/a": {**FISHEYE, "distortion": [0.1, 0.2]}}}, r"\[/a\]: kannala_brandt distortion needs 4"),
        ({"cameras": {"/a": {**FISHEYE, "distortion_model": "plumb_bob", "distortion": [0.0] * 15}}},
         r"\[/a\]: 15 distortion coefficients, at most 14"),
        ({"cameras": {"/a": {"height_m": 1.0, "pitch_deg": 95}}}, r"\[/a\]: pitch_deg must be an angle .* got 95"),
    ],
)
def test_bad_per_camera_entries_name_the_entry(tmp_path: Path, data: dict, match: str) -> None:
    with pytest.raises(CalibrationError, match=match):
        read_camera_file(_write(tmp_path, data))


def test_a_per_camera_only_file_has_no_single_camera(tmp_path: Path) -> None:
    p = _write(tmp_path, {"cameras": {"/cam/a": {"height_m": 1.0}}})
    assert read_camera_file(p).default is None
    with pytest.raises(CalibrationError, match=r"has only per-camera entries under 'cameras'"):
        load_camera_file(p)
    # Inline contents (a batch sidecar's) are checked the same way, named by where they came from.
    with pytest.raises(CalibrationError, match=r"camera file d\.pedlog\.json \[/x\]: height_m must be positive"):
        camera_file_from({"cameras": {"/x": {"height_m": -1}}}, "d.pedlog.json")


def test_mounting_flags_as_a_fallback_keep_a_logs_mounting_whole() -> None:
    tf_m = Mounting(1.3, pitch_rad=0.02, source="/tf_static base_footprint -> cam")
    assert resolve_mounting(height_m=2.0, pitch_deg=1.0, tf_mounting=tf_m, flags_override=False) == tf_m
    fallback = resolve_mounting(height_m=2.0, pitch_deg=1.0, flags_override=False)
    assert fallback.height_m == 2.0 and fallback.source == "flags"
    assert resolve_mounting(height_m=2.0, tf_mounting=tf_m).height_m == 2.0  # `run`: the flags win
