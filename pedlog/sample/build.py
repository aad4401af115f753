"""Rebuild the bundled sample log from OpenCV's vtest.avi (needs ../shared/data; not run by users).

    python -m pedlog.sample.build [--video PATH] [--frames 100]

The clip has no calibration of its own: the intrinsics and the mounting written here are estimates (see README.md).
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from pedlog.sample import SAMPLE_LOG
from pedlog.testing.logwriters import write_ros2
from pedlog.types import CameraModel, Transform

# Estimated for vtest.avi (768x576, an elevated camera looking down at a campus path): see README.md.
FX = FY = 700.0
CX, CY = 384.0, 288.0
HEIGHT_M = 6.0
PITCH_DEG = 25.0


def optical_mount(height_m: float, pitch_deg: float, parent: str, child: str) -> Transform:
    """Return the transform base_footprint -> camera optical frame (z forward, x right, y down) for a pitched camera."""
    t = np.deg2rad(pitch_deg)
    # Columns: the optical frame's axes in base_footprint (x forward, y left, z up), pitched down by t.
    x_c = [0.0, -1.0, 0.0]
    y_c = [-np.sin(t), 0.0, -np.cos(t)]
    z_c = [np.cos(t), 0.0, -np.sin(t)]
    q = Rotation.from_matrix(np.array([x_c, y_c, z_c]).T).as_quat()  # x, y, z, w
    return Transform(parent, child, (0.0, 0.0, height_m), tuple(float(v) for v in q), static=True)


def _frames(video: Path, first: int, count: int) -> Iterator[np.ndarray]:
    cap = cv2.VideoCapture(str(video))
    cap.set(cv2.CAP_PROP_POS_FRAMES, first)
    for _ in range(count):
        ok, bgr = cap.read()
        if not ok:
            break
        yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    cap.release()


def main(argv: list[str] | None = None) -> None:
    """Write pedlog/sample/vtest-ros2.mcap."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--video", type=Path, default=Path(__file__).resolve().parents[3] / "shared/data/video/vtest.avi")
    ap.add_argument("--first", type=int, default=60)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--out", type=Path, default=SAMPLE_LOG)
    args = ap.parse_args(argv)
    camera = CameraModel(768, 576, FX, FY, CX, CY, "plumb_bob", (0.0, 0.0, 0.0, 0.0, 0.0), "camera_optical_frame")
    n = write_ros2(
        args.out,
        _frames(args.video, args.first, args.frames),
        camera,
        topic="/camera/image_raw/compressed",
        camera_info_topic="/camera/camera_info",
        encoding="jpeg",
        fps=10.0,
        frame_id="camera_optical_frame",
        tf_static=optical_mount(HEIGHT_M, PITCH_DEG, "base_footprint", "camera_optical_frame"),
        jpeg_quality=70,
        compression="none",
    )
    print(f"wrote {args.out}: {n} frames, {args.out.stat().st_size / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
