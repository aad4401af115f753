"""A calibration whose image size differs from the images (issue 15, case 12): scaled, taken or refused, never silent."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from pedlog import cli
from pedlog.paths import aux_paths_for
from pedlog.testing.logwriters import write_ros2
from pedlog.types import CameraModel

W, H = 64, 48
TOPIC = "/camera/image_raw"


def frames(n: int = 2) -> list[np.ndarray]:
    """Return n RGB frames of W x H."""
    y, x = np.mgrid[:H, :W]
    return [np.stack([x * 4 % 256, y * 5 % 256, (x + y + 40 * i) % 256], -1).astype(np.uint8) for i in range(n)]


def log_with_calibration(path: Path, width: int, height: int, scale: float) -> Path:
    """Write W x H frames whose camera_info says width x height, with intrinsics `scale` times the true ones."""
    cam = CameraModel(width, height, 52.5 * scale, 51.0 * scale, 31.5 * scale, 23.5 * scale, "plumb_bob", (0.0,) * 5, "cam")
    write_ros2(path, frames(), cam, topic=TOPIC)
    return path


def run(log: Path, out: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    rc = cli.main(["run", str(log), "-o", str(out), "--camera-height", "1.5"])
    return rc, capsys.readouterr().err


def used_camera(out: Path) -> dict:
    """Return the camera parameters the output's pedlog metadata record says were used."""
    with open(out, "rb") as f:
        (meta,) = [m for m in make_reader(f).iter_metadata() if m.name == "pedlog"]
    return json.loads(meta.metadata["cameras"])[TOPIC]["camera"]


def test_a_calibration_for_twice_the_size_is_scaled_with_a_warning(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out.mcap"
    rc, err = run(log_with_calibration(tmp_path / "in.mcap", 2 * W, 2 * H, 2.0), out, capsys)
    assert rc == 0, err
    warnings = [ln for ln in err.splitlines() if ln.startswith("pedlog: warning:")]
    assert warnings == [
        f"pedlog: warning: {TOPIC}: calibration /camera/camera_info is for 128x96 images but they are 64x48: scaled by 0.5 x 0.5"
    ]
    cam = used_camera(out)
    assert (cam["width"], cam["height"]) == (W, H)
    assert (cam["fx"], cam["fy"], cam["cx"], cam["cy"]) == pytest.approx((52.5, 51.0, 31.5, 23.5))


def test_a_calibration_of_another_aspect_ratio_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out.mcap"
    rc, err = run(log_with_calibration(tmp_path / "in.mcap", 1920, 1080, 30.0), out, capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 1 and len(lines) == 1, err
    assert lines[0] == (
        f"pedlog: error: {TOPIC}: calibration /camera/camera_info is for 1920x1080 images but they are 64x48, another "
        "aspect ratio; give this camera's intrinsics with --camera-file or --fx --fy --cx --cy"
    )
    assert not out.exists() and not aux_paths_for(out)


def test_a_calibration_without_a_size_takes_the_images_with_a_warning(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out.mcap"
    rc, err = run(log_with_calibration(tmp_path / "in.mcap", 0, 0, 1.0), out, capsys)
    assert rc == 0, err
    assert f"pedlog: warning: {TOPIC}: calibration /camera/camera_info gives no image size (0x0); taking the images' 64x48" in err
    cam = used_camera(out)
    assert (cam["width"], cam["height"], cam["fx"]) == (W, H, 52.5)


def test_a_matching_calibration_gives_no_warning(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out.mcap"
    rc, err = run(log_with_calibration(tmp_path / "in.mcap", W, H, 1.0), out, capsys)
    assert rc == 0 and "warning" not in err, err
    assert used_camera(out)["fx"] == 52.5
