"""Helpers the rerun tests share: small tracked frames to log, and the `rerun` CLI that rerun-sdk ships to check .rrd files."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from pedlog.types import Detections, Frame

T0 = 1_700_000_000_000_000_000
TOPIC = "/cam/front/image/compressed"


def rerun_cli() -> str:
    """Return the rerun binary installed beside this interpreter (or on PATH); fail the test when there is none."""
    beside = Path(sys.executable).parent / "rerun"
    found = str(beside) if beside.exists() else shutil.which("rerun")
    if found is None:
        # rerun-sdk is a core dependency and ships the CLI: its absence is a broken install, not an optional part.
        pytest.fail(f"the rerun CLI is missing (neither {beside} nor on PATH): rerun-sdk ships it; pip install -e .")
    return found


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    """Run the rerun CLI with args; return its result, output captured as text."""
    return subprocess.run([rerun_cli(), *args], capture_output=True, text=True, timeout=60, check=False)


def frames(n: int, *, jpeg: bool) -> list[tuple[Frame, Detections]]:
    """Return n small frames with 0..2 tracked pedestrians (track 3 unconfirmed at first, one untracked)."""
    img = np.full((48, 64, 3), 90, np.uint8)
    data = cv2.imencode(".jpg", img)[1].tobytes() if jpeg else None
    out = []
    for k in range(n):
        t = T0 + k * 33_000_000
        fr = Frame(
            TOPIC, img, t, t, t - 1000, frame_id="cam", encoding="jpeg" if jpeg else "rgb8", compressed=data, index=k
        )
        m = k % 3  # 0, 1, 2 pedestrians: an empty frame has to clear the previous boxes
        d = Detections(
            np.tile([[10.0, 5.0, 20.0, 40.0]], (m, 1)) + np.arange(m)[:, None] * 25,
            np.full(m, 0.9),
            np.tile([[[15.0, 6.0], [12.0, 39.0], [18.0, 39.0]]], (m, 1, 1)) + np.arange(m)[:, None, None] * 25,
            track_id=np.array([3, -1][:m], np.int64),
            confirmed=np.array([k > 1, False][:m]),
            range_m=np.full(m, 12.0 - k),
            range_sigma_m=np.full(m, 0.5),
            track_range_m=np.full(m, 12.0 - k),
            track_range_sigma_m=np.full(m, 0.4),
            range_rate_mps=np.full(m, -1.0),
            ttc_s=np.full(m, np.nan) if k < 3 else np.full(m, 4.0),
        )
        out.append((fr, d))
    return out


def chunks(rrd: Path) -> list[tuple[int, str, str]]:
    """Return (rows, entity, data columns) of each chunk `rerun rrd print` lists."""
    res = run_cli("rrd", "print", str(rrd))
    assert res.returncode == 0, res.stderr
    pattern = re.compile(r"with (\d+) rows .* - (/\S+) - data columns: \[(.*)\]")
    return [(int(m[1]), m[2], m[3]) for m in pattern.finditer(res.stdout + res.stderr)]
