"""Interrupting `pedlog run`: Ctrl-C leaves nothing behind; a killed run leaves at most its temporary file."""

from __future__ import annotations

import hashlib
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from pedlog.paths import aux_paths_for, lock_path_for, temp_paths_for
from pedlog.testing.logwriters import write_ros2
from pedlog.types import CameraModel, Transform

# Every test runs the shipped model (pedlog's default); a missing one fails them (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("shipped_model")

# The log is far longer than any test lets a run get: each run is interrupted a few progress lines in, so its length
# costs only the writing (a few seconds), and the thousands of frames left after the first progress line keep a run
# from finishing in the moment between that line and the signal, however fast the machine.
W, H, N = 320, 240, 3000
CAM = CameraModel(W, H, 260.0, 260.0, 159.5, 119.5, "plumb_bob", (0.0,) * 5, "cam_optical")
TF = Transform("base_footprint", "cam_optical", (1.0, 0.0, 1.5), (-0.5, 0.5, -0.5, 0.5))
START_S = 120.0  # how long a run may take to reach its first progress line on a busy machine
CLEANUP_S = 60.0  # how long the rerun child may take to start, or to notice its parent is gone


def sha(path: Path) -> str:
    """Return a file's sha256."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def wait_until(condition: Callable[[], bool], what: str, timeout_s: float, run: Run | None = None) -> None:
    """Poll `condition` until it holds; fail, naming `what` was awaited, at the deadline or as soon as `run` ends."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if run is not None and run.proc.poll() is not None:
            pytest.fail(f"pedlog run ended (exit {run.proc.returncode}) while waiting for {what}: {run.stderr()}")
        if time.monotonic() > deadline:
            pytest.fail(f"waited {timeout_s:.0f} s for {what}")
        time.sleep(0.05)


@pytest.fixture(scope="module")
def long_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """3000 JPEG frames of 320x240 (eight patterns in turn): minutes of work, so a run is always interrupted mid-way."""
    path = tmp_path_factory.mktemp("interrupt") / "long.mcap"
    y, x = np.mgrid[:H, :W]
    patterns = [np.stack([x % 256, y % 256, (x + y + 7 * i) % 256], -1).astype(np.uint8) for i in range(8)]
    write_ros2(path, (patterns[i % len(patterns)] for i in range(N)), CAM, encoding="jpeg", tf_static=TF)
    return path


class Run:
    """`python -m pedlog run` in a child process, its stderr read on a thread so that waits can have deadlines."""

    def __init__(self, log: Path, out: Path, *extra: str) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "pedlog", "run", str(log), "-o", str(out), *extra],
            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env,
        )
        self._lines: list[str] = []
        self._progress = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        with self.proc.stderr:
            for line in self.proc.stderr:
                self._lines.append(line)
                if re.match(r"\d+/\d+ frames \(", line):  # progress: "150/3000 frames (5%), 20.1 frames/s, ..."
                    self._progress.set()
        self._progress.set()  # the end of its stderr: the run is over, without a progress line perhaps

    def wait_for_progress(self) -> None:
        """Wait until the run has processed frames (its first progress line); fail if it ends or stalls first."""
        if not self._progress.wait(START_S):
            pytest.fail(f"pedlog run printed no progress line within {START_S:.0f} s: {self.stderr()}")
        if self.proc.poll() is not None:
            pytest.fail(f"pedlog run ended (exit {self.proc.returncode}) before it could be interrupted: {self.stderr()}")

    def finish(self) -> tuple[int, str]:
        """Wait for the run to end; return its exit status and everything it wrote to stderr."""
        code = self.proc.wait(timeout=CLEANUP_S)
        self._reader.join(timeout=CLEANUP_S)
        return code, self.stderr()

    def stderr(self) -> str:
        """Return what the run has written to stderr so far."""
        return "".join(self._lines)


def start(log: Path, out: Path, *extra: str) -> Run:
    """Start `pedlog run` and wait until it is writing frames to the output's temporary file."""
    run = Run(log, out, *extra)
    run.wait_for_progress()
    assert len(temp_paths_for(out)) == 1  # mid-run: the output is being written to its temporary file
    return run


def test_sigint_mid_run_leaves_nothing(long_log: Path, tmp_path: Path) -> None:
    """SIGINT mid-run: exit 130, a one-line notice, input unchanged, no output and no temporary file."""
    digest = sha(long_log)
    out = tmp_path / "out.mcap"
    run = start(long_log, out)
    run.proc.send_signal(signal.SIGINT)
    code, err = run.finish()
    assert code == 130, err
    assert "Traceback" not in err and "interrupted" in err
    assert not out.exists() and not aux_paths_for(out)
    assert sorted(x.name for x in tmp_path.iterdir()) == []
    assert sha(long_log) == digest


def test_sigkill_leaves_only_the_temp_file_and_the_next_run_cleans_it(long_log: Path, tmp_path: Path) -> None:
    """SIGKILL mid-run: only the temporary file remains; the next run removes it, says so and succeeds."""
    digest = sha(long_log)
    out = tmp_path / "out.mcap"
    run = start(long_log, out)
    run.proc.kill()
    code, _ = run.finish()
    assert code == -signal.SIGKILL
    assert not out.exists()
    # It was there before the kill (start() saw it), and a killed process removes nothing: its temporary file and
    # its lock file (unlocked now: the lock died with the process) stay.
    (stale,) = temp_paths_for(out)
    assert {x.name for x in tmp_path.iterdir()} == {stale.name, lock_path_for(out).name}
    assert sha(long_log) == digest
    r = subprocess.run(
        [sys.executable, "-m", "pedlog", "run", str(long_log), "-o", str(out), "--max-frames", "5"],
        capture_output=True, text=True, timeout=300, check=False,
    )
    assert r.returncode == 0, r.stderr
    assert out.exists() and not aux_paths_for(out)
    assert sha(long_log) == digest
    assert f"removed {stale}" in r.stderr  # the next run names what it removed
    assert sorted(x.name for x in tmp_path.iterdir()) == ["out.mcap"]


def test_sigint_with_a_recording_leaves_neither_log_nor_rrd(long_log: Path, tmp_path: Path) -> None:
    """SIGINT mid-run while the rerun child process writes an .rrd: exit 130, nothing left behind."""
    out, rrd = tmp_path / "out.mcap", tmp_path / "out.rrd"
    run = start(long_log, out, "--rerun-save", str(rrd))
    # The rerun process starts beside the pipeline, and may trail it; the recording, too, has a temporary name.
    wait_until(lambda: bool(temp_paths_for(rrd)), "the rerun child's temporary .rrd to appear", CLEANUP_S, run)
    run.proc.send_signal(signal.SIGINT)
    code, err = run.finish()
    assert code == 130, err
    assert "Traceback" not in err
    assert sorted(x.name for x in tmp_path.iterdir()) == []


def test_sigkill_leaves_no_partial_rrd(long_log: Path, tmp_path: Path) -> None:
    """SIGKILL of pedlog mid-run: its rerun child sees the pipe close and removes the partial recording itself."""
    out, rrd = tmp_path / "out.mcap", tmp_path / "out.rrd"
    run = start(long_log, out, "--rerun-save", str(rrd))
    # Only a recording that was being written can show that the child removes it.
    wait_until(lambda: bool(temp_paths_for(rrd)), "the rerun child's temporary .rrd to appear", CLEANUP_S, run)
    (partial,) = temp_paths_for(rrd)
    run.proc.kill()
    code, _ = run.finish()
    assert code == -signal.SIGKILL
    wait_until(lambda: not partial.exists(), "the rerun child to remove its temporary .rrd", CLEANUP_S)
    # What is left is the killed pipeline's own temporary log and the two lock files it held (unlocked now; the next
    # run removes them): no recording, whole or part.
    (log_temp,) = temp_paths_for(out)
    assert {x.name for x in tmp_path.iterdir()} == {log_temp.name, lock_path_for(out).name, lock_path_for(rrd).name}
