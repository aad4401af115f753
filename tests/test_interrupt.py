"""Interrupting `pedlog run`: Ctrl-C leaves nothing behind; a killed run leaves at most its temporary file."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pedlog.io.sink import temp_path_for
from pedlog.perception.detector import default_model_path
from pedlog.testing.logwriters import write_ros2
from pedlog.types import CameraModel, Transform

W, H, N = 320, 240, 200
CAM = CameraModel(W, H, 260.0, 260.0, 159.5, 119.5, "plumb_bob", (0.0,) * 5, "cam_optical")
TF = Transform("base_footprint", "cam_optical", (1.0, 0.0, 1.5), (-0.5, 0.5, -0.5, 0.5))


def model_args() -> list[str]:
    """Return the --model arguments: none when the shipped model exists, else the smoke model (or skip)."""
    if default_model_path().exists():
        return []
    smoke = Path("/tmp/smoke/m.onnx")
    if not smoke.exists():
        pytest.skip("no detector model: neither the shipped pedlog-mtnet.onnx nor /tmp/smoke/m.onnx exists")
    return ["--model", str(smoke)]


def sha(path: Path) -> str:
    """Return a file's sha256."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def long_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """200 JPEG frames of 320x240: a run takes seconds, long enough to interrupt."""
    path = tmp_path_factory.mktemp("interrupt") / "long.mcap"
    y, x = np.mgrid[:H, :W]
    frames = (np.stack([x % 256, y % 256, (x + y + 7 * i) % 256], -1).astype(np.uint8) for i in range(N))
    write_ros2(path, frames, CAM, encoding="jpeg", tf_static=TF)
    return path


def start(log: Path, out: Path, *extra: str) -> subprocess.Popen[str]:
    """Start `python -m pedlog run` and wait until it has written frames (its first progress line)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.Popen(
        [sys.executable, "-m", "pedlog", "run", str(log), "-o", str(out), *model_args(), *extra],
        stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env,
    )
    assert p.stderr is not None
    deadline = time.monotonic() + 120
    for line in p.stderr:  # progress: "<topic>: 50 frames"
        if line.rstrip().endswith("frames") or time.monotonic() > deadline:
            break
    if p.poll() is not None:
        pytest.fail(f"pedlog run ended (exit {p.returncode}) before it could be interrupted: {p.stderr.read()}")
    assert temp_path_for(out).exists()  # mid-run: the output is being written to its temporary file
    return p


def test_sigint_mid_run_leaves_nothing(long_log: Path, tmp_path: Path) -> None:
    """SIGINT mid-run: exit 130, a one-line notice, input unchanged, no output and no temporary file."""
    digest = sha(long_log)
    out = tmp_path / "out.mcap"
    p = start(long_log, out)
    p.send_signal(signal.SIGINT)
    rest = p.communicate(timeout=60)[1]
    assert p.returncode == 130, rest
    assert "Traceback" not in rest and "interrupted" in rest
    assert not out.exists() and not temp_path_for(out).exists()
    assert sorted(x.name for x in tmp_path.iterdir()) == []
    assert sha(long_log) == digest


def test_sigkill_leaves_at_most_the_temp_file_and_the_next_run_cleans_it(long_log: Path, tmp_path: Path) -> None:
    """SIGKILL mid-run: only the temporary file may remain; the next run removes it and succeeds."""
    digest = sha(long_log)
    out = tmp_path / "out.mcap"
    p = start(long_log, out)
    p.kill()
    p.communicate(timeout=60)
    assert p.returncode == -signal.SIGKILL
    assert not out.exists()
    assert {x.name for x in tmp_path.iterdir()} <= {temp_path_for(out).name}
    assert sha(long_log) == digest
    left = temp_path_for(out).exists()
    r = subprocess.run(
        [sys.executable, "-m", "pedlog", "run", str(long_log), "-o", str(out), "--max-frames", "5", *model_args()],
        capture_output=True, text=True, timeout=300, check=False,
    )
    assert r.returncode == 0, r.stderr
    assert out.exists() and not temp_path_for(out).exists()
    assert sha(long_log) == digest
    if left:  # the next run names what it removed
        assert f"removed {temp_path_for(out)}" in r.stderr


def test_sigint_with_a_recording_leaves_neither_log_nor_rrd(long_log: Path, tmp_path: Path) -> None:
    """SIGINT mid-run while the rerun child process writes an .rrd: exit 130, nothing left behind."""
    out, rrd = tmp_path / "out.mcap", tmp_path / "out.rrd"
    p = start(long_log, out, "--rerun-save", str(rrd))
    deadline = time.monotonic() + 30  # the rerun process starts beside the pipeline, and may trail it
    while not temp_path_for(rrd).exists() and p.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert temp_path_for(rrd).exists()  # the recording, too, is written under a temporary name
    p.send_signal(signal.SIGINT)
    rest = p.communicate(timeout=60)[1]
    assert p.returncode == 130, rest
    assert "Traceback" not in rest
    assert sorted(x.name for x in tmp_path.iterdir()) == []


def test_sigkill_leaves_no_partial_rrd(long_log: Path, tmp_path: Path) -> None:
    """SIGKILL of pedlog mid-run: its rerun child sees the pipe close and removes the partial recording itself."""
    out, rrd = tmp_path / "out.mcap", tmp_path / "out.rrd"
    p = start(long_log, out, "--rerun-save", str(rrd))
    p.kill()
    p.communicate(timeout=60)
    deadline = time.monotonic() + 60
    while temp_path_for(rrd).exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not rrd.exists() and not temp_path_for(rrd).exists()
