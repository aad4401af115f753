"""Per-camera setup (pedlog.pipeline.cameras): per-camera camera files with distortion, every missing input at once."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import pedlog
from golden import sample_jpegs
from logmakers import merge_mcaps
from pedlog.cli import main
from pedlog.errors import CalibrationError
from pedlog.io.source import LogSource
from pedlog.perception import geometry
from pedlog.pipeline import RunConfig
from pedlog.pipeline.cameras import plan_cameras
from pedlog.sample import __file__ as sample_init
from pedlog.testing.logwriters import write_ros2
from pedlog.types import CameraModel, Detections, Transform

SAMPLE = Path(sample_init).with_name("vtest-ros2.mcap")
LEFT, RIGHT = "/t265/fisheye1/image_raw", "/t265/fisheye2/image_raw"
LEFT_FRAME, RIGHT_FRAME = "t265_fisheye1_optical_frame", "t265_fisheye2_optical_frame"
W, H = 768, 576  # the sample's frames
# Two fisheye lenses as a T265 has them, with intrinsics far enough apart that swapping them would show.
LEFT_FILE = {
    "fx": 300.0, "fy": 301.0, "cx": 384.0, "cy": 288.0, "width": W, "height": H,
    "distortion_model": "equidistant", "distortion": [-0.02, 0.04, -0.04, 0.008], "height_m": 6.0, "pitch_deg": 25.0,
}
RIGHT_FILE = {
    "fx": 340.0, "fy": 338.0, "cx": 380.0, "cy": 290.0, "width": W, "height": H,
    "distortion_model": "equidistant", "distortion": [0.05, -0.03, 0.01, -0.002], "height_m": 5.5, "pitch_deg": 22.0,
}
# A pinhole CameraInfo in the log that the camera file must win over.
LOG_CAMERA = CameraModel(W, H, 700.0, 700.0, 384.0, 288.0, "plumb_bob", (0.0,) * 5, "")


def _two_camera_log(tmp_path: Path, n: int = 3, *, calibration: tuple[bool, bool] = (True, True)) -> Path:
    """Write two ROS 2 camera logs of the sample's frames (mcap_ros2) and merge them into one rig log."""
    frames = sample_jpegs(SAMPLE, n)
    parts = []
    for (topic, frame), calib in zip(((LEFT, LEFT_FRAME), (RIGHT, RIGHT_FRAME)), calibration, strict=True):
        p = tmp_path / f"{frame}.mcap"
        info = topic.rsplit("/", 1)[0] + "/camera_info" if calib else None
        write_ros2(p, frames, LOG_CAMERA, topic=topic, encoding="jpeg", camera_info_topic=info, frame_id=frame)
        parts.append(p)
    return merge_mcaps(parts, tmp_path / "t265.mcap")


def _rig_file(tmp_path: Path) -> Path:
    p = tmp_path / "t265.json"
    p.write_text(json.dumps({"cameras": {LEFT: LEFT_FILE, f"frame_id:{RIGHT_FRAME}": RIGHT_FILE}}))
    return p


def test_two_fisheyes_get_their_own_intrinsics_and_distortion_from_a_camera_file(tmp_path: Path) -> None:
    log, rig = _two_camera_log(tmp_path), _rig_file(tmp_path)
    with LogSource(log) as src:
        setups = {s.channel.topic: s for s in plan_cameras(RunConfig(log, Path(), camera_file=rig), src)}
    left, right = setups[LEFT], setups[RIGHT]
    assert (left.camera_source, right.camera_source) == ("camera file", "camera file")
    assert (left.mounting_source, right.mounting_source) == ("camera file", "camera file")
    assert left.camera.fx == 300.0 and left.camera.distortion == (-0.02, 0.04, -0.04, 0.008)
    assert right.camera.fx == 340.0 and right.camera.distortion_model == "equidistant"
    assert right.camera.source == f"{rig} [frame_id:{RIGHT_FRAME}]" and right.mounting.height_m == 5.5

    out = tmp_path / "out.mcap"
    argv = ["run", str(log), "-o", str(out), "--camera-file", str(rig), "--min-height", "60", "--quiet"]
    assert main(argv) == 0
    with LogSource(out) as src:
        meta = next(m.metadata for m in src.metadata() if m.name == "pedlog")
    used = json.loads(meta["cameras"])
    assert used[LEFT]["camera"]["distortion"] == LEFT_FILE["distortion"] and used[LEFT]["camera"]["fx"] == 300.0
    assert used[RIGHT]["camera"]["distortion"] == RIGHT_FILE["distortion"] and used[RIGHT]["camera"]["fy"] == 338.0
    assert used[RIGHT]["mounting"]["height_m"] == 5.5

    # Each range is the one the camera's own fisheye model gives for the detection's head and feet, and not the one
    # its pinhole part alone would give: the distortion is used.
    rows = pedlog.tracks_table(out)
    assert {r["image_topic"] for r in rows} == {LEFT, RIGHT}, "the sample's pedestrians are found in both cameras"
    for topic, setup in setups.items():
        mine = [r for r in rows if r["image_topic"] == topic]
        dets = Detections(
            xyxy=[[r["x1"], r["y1"], r["x2"], r["y2"]] for r in mine],
            score=[r["score"] for r in mine],
            parts=[[[r["head_x"], r["head_y"]], [r["left_foot_x"], r["left_foot_y"]],
                    [r["right_foot_x"], r["right_foot_y"]]] for r in mine],
        )
        want = geometry.estimate_range(dets, setup.camera, setup.mounting, (W, H)).range_m
        pinhole = CameraModel(W, H, setup.camera.fx, setup.camera.fy, setup.camera.cx, setup.camera.cy)
        without = geometry.estimate_range(dets, pinhole, setup.mounting, (W, H)).range_m
        got = np.array([r["range_m"] for r in mine], dtype=float)
        np.testing.assert_allclose(got, want, rtol=2e-3)
        assert np.nanmax(np.abs(without - want) / want) > 0.02, topic


def test_topic_keys_win_over_frame_id_keys_and_the_top_level_is_the_rest(tmp_path: Path) -> None:
    log = _two_camera_log(tmp_path, n=1)
    p = tmp_path / "rig.yaml"  # YAML as well as JSON
    p.write_text(
        f"height_m: 1.2\n"
        f"cameras:\n"
        f"  frame_id:/{LEFT_FRAME}:\n    height_m: 2.0\n"  # a ROS 1 style leading slash matches too
        f"  topic:{LEFT}:\n    height_m: 3.0\n"
    )
    with LogSource(log) as src:
        setups = {s.channel.topic: s for s in plan_cameras(RunConfig(log, Path(), camera_file=p), src)}
    assert setups[LEFT].mounting.height_m == 3.0 and setups[LEFT].mounting.source == f"{p} [topic:{LEFT}]"
    assert setups[RIGHT].mounting.height_m == 1.2 and setups[RIGHT].mounting.source == str(p)
    # The log's CameraInfo stays where the file gives no intrinsics.
    assert setups[LEFT].camera_source == "log" and setups[LEFT].camera.fx == 700.0
    # Global flags stay global: they win for every camera.
    cfg = RunConfig(log, Path(), camera_file=p, fx=111.0, fy=112.0, cx=1.0, cy=2.0, camera_height=4.0)
    with LogSource(log) as src:
        both = plan_cameras(cfg, src)
    assert [(s.camera_source, s.camera.fx, s.mounting_source, s.mounting.height_m) for s in both] == [
        ("flags", 111.0, "flags + camera file", 4.0)
    ] * 2


def test_a_camera_file_key_naming_no_camera_is_refused(tmp_path: Path) -> None:
    log = _two_camera_log(tmp_path, n=1)
    p = tmp_path / "typo.json"
    p.write_text(json.dumps({"cameras": {"/t265/fisheye3/image_raw": {"height_m": 1.0}, LEFT: {"height_m": 1.0}}}))
    with LogSource(log) as src, pytest.raises(
        CalibrationError, match=rf"typo\.json: /t265/fisheye3/image_raw names no camera of .*its cameras: .*{LEFT} "
        rf"\(frame_id:{LEFT_FRAME}\)"
    ):
        plan_cameras(RunConfig(log, Path(), camera_file=p), src)


def test_every_missing_input_of_every_camera_is_reported_at_once(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    log = _two_camera_log(tmp_path, n=1, calibration=(False, True))  # no /tf_static either
    out = tmp_path / "out.mcap"
    assert main(["run", str(log), "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and not out.exists()
    assert f"cannot process 2 of 2 cameras: camera {LEFT}: no calibration" in err
    assert f"camera {LEFT}: no calibration (no camera_info / calibration channel found); give --fx --fy --cx --cy, " \
           f"or --camera-file with its intrinsics (an entry keyed {LEFT} or frame_id:{LEFT_FRAME} for this camera) " \
           f"and no mounting height (no /tf_static chain from base_footprint to {LEFT_FRAME})" in err
    assert f"; camera {RIGHT}: no mounting height (no /tf_static chain from base_footprint to {RIGHT_FRAME}); " \
           "give --camera-height METRES" in err
    # With a height, only the missing calibration is left, and it is all that is said.
    assert main(["run", str(log), "-o", str(out), "--camera-height", "1.5"]) == 1
    err = capsys.readouterr().err
    assert f"cannot process 1 of 2 cameras: camera {LEFT}: no calibration" in err and "mounting" not in err
    assert RIGHT not in err


def test_a_tf_mounting_reports_its_source_and_flags_override_it(tmp_path: Path, camera: CameraModel, frames: list,
                                                                tf_static: Transform) -> None:
    log = tmp_path / "tf.mcap"
    write_ros2(log, frames, camera, tf_static=tf_static)
    with LogSource(log) as src:
        (tf,) = plan_cameras(RunConfig(log, Path()), src)
        (flag,) = plan_cameras(RunConfig(log, Path(), camera_pitch_deg=3.0), src)
        (fallback,) = plan_cameras(RunConfig(log, Path(), camera_height=2.5, override_mounting=False), src)
    assert (tf.mounting_source, tf.mounting.height_m) == ("tf", pytest.approx(1.5))
    assert tf.describe()["mounting"] == {
        "height_m": 1.5, "pitch_deg": 0.0, "roll_deg": 0.0, "source": "tf",
        "from": "/tf_static base_footprint -> cam_optical",
    }
    assert flag.mounting_source == "flags + tf" and flag.mounting.pitch_rad == pytest.approx(math.radians(3.0))
    assert flag.mounting.height_m == pytest.approx(1.5)
    # As batch does without --override-mounting: the flags are a fallback, the tf mounting is kept whole.
    assert fallback.mounting_source == "tf" and fallback.mounting.height_m == pytest.approx(1.5)

