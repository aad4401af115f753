"""Progress: a tqdm bar when stderr is a terminal (a pty here), plain lines with total, percent, rate and ETA when it is
a pipe; per-log start and end lines and frame progress in `pedlog batch`; Ctrl-C on a batch exits 130, leaving nothing.
"""

from __future__ import annotations

import fcntl
import io
import os
import pty
import re
import select
import signal
import struct
import subprocess
import sys
import termios
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from logmakers import write_gradient_log
from pedlog.cli.progress import BatchProgress, FrameProgress, clock, line_every, progress_line
from pedlog.pipeline import RunConfig, run
from pedlog.types import CameraModel, Transform

pytestmark = pytest.mark.usefixtures("shipped_model")

W, H = 160, 120
CAM = CameraModel(W, H, 150.0, 150.0, 79.5, 59.5, "plumb_bob", (0.0,) * 5, "cam_optical")
MOUNT = Transform("base_footprint", "cam_optical", (0.0, 0.0, 1.5), (-0.5, 0.5, -0.5, 0.5))
DEADLINE_S = 300.0  # how long a condition may take on a loaded machine before the test fails
# A plain progress line: "50/120 frames (42%), 23.4 frames/s, ETA 0:03".
LINE = re.compile(r"(\d+)/(\d+) frames \((\d+)%\), (\d+\.\d) frames/s, ETA (\d+:\d\d|\?)")


def write_log(path: Path, n: int) -> Path:
    """Write a ROS 2 log of n JPEG frames with its calibration and mounting (logwriters, mcap_ros2)."""
    return write_gradient_log(path, n, CAM, MOUNT, step=5)


@pytest.fixture(scope="module")
def log120(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_log(tmp_path_factory.mktemp("progress") / "drive.mcap", 120)


@pytest.fixture(scope="module")
def two_logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("progress_batch")
    write_log(folder / "a.mcap", 60)
    write_log(folder / "b.mcap", 60)
    return folder


# -- the figures ------------------------------------------------------------------------------------------------------


def test_a_plain_line_has_count_total_percent_rate_and_eta() -> None:
    assert progress_line(50, 200, 10.0) == "50/200 frames (25%), 5.0 frames/s, ETA 0:30"
    assert progress_line(200, 200, 8.0) == "200/200 frames (100%), 25.0 frames/s, ETA 0:00"
    assert progress_line(0, 200, 0.0) == "0/200 frames (0%), 0.0 frames/s, ETA ?"
    assert progress_line(40, None, 4.0) == "40 frames, 10.0 frames/s"  # a log whose index gave no count
    assert progress_line(30, 1000, 1.0) == "30/1000 frames (3%), 30.0 frames/s, ETA 0:32"
    assert [clock(s) for s in (0, 59.4, 61, 3599, 3600, 7384)] == ["0:00", "0:59", "1:01", "59:59", "1:00:00", "2:03:04"]


def test_lines_come_every_twentieth_of_the_run_within_bounds() -> None:
    assert [line_every(n) for n in (None, 10, 300, 1000, 3000, 10_000, 100_000)] == [50, 50, 50, 50, 150, 500, 500]


def test_frame_progress_prints_a_line_at_each_step_crossed() -> None:
    """Counts that jump (a batch worker's, a few a second) still give one line per step crossed, with the count."""
    now = [100.0]
    out = io.StringIO()
    shown = FrameProgress(out, label="a.mcap", bar=False, timer=lambda: now[0])
    for done, t in ((0, 0.0), (20, 1.0), (49, 2.0), (57, 2.5), (98, 4.0), (161, 6.5), (163, 7.0)):
        now[0] = 100.0 + t
        shown(done, 163)
    assert out.getvalue().splitlines() == [
        "a.mcap: 57/163 frames (35%), 22.8 frames/s, ETA 0:05",
        "a.mcap: 161/163 frames (99%), 24.8 frames/s, ETA 0:00",
    ]


def test_batch_progress_lines_and_bars_go_with_their_logs() -> None:
    out = io.StringIO()
    shown = BatchProgress(out, bar=False)
    shown.started(0, "a.mcap", "a.mcap: started, 60 frames to process")
    shown.frames(0, 0, 60)
    shown.frames(0, 50, 60)
    shown.ended(0, "[1/2] a.mcap done 60 frames 3.0 s")
    shown.frames(0, 60, 60)  # a count that arrives after its log's end: dropped
    lines = out.getvalue().splitlines()
    assert lines[0] == "a.mcap: started, 60 frames to process"
    assert re.fullmatch(r"a\.mcap: 50/60 frames \(83%\), \d+\.\d frames/s, ETA .*", lines[1]), lines[1]
    assert lines[2:] == ["[1/2] a.mcap done 60 frames 3.0 s"]


# -- the pipeline's counts -------------------------------------------------------------------------------------------


def test_the_run_reports_every_camera_message_against_the_indexs_total(log120: Path, tmp_path: Path) -> None:
    calls: list[tuple[int, int | None]] = []

    def report(done: int, total: int | None) -> None:
        calls.append((done, total))

    run(RunConfig(input=log120, output=tmp_path / "o.mcap", max_frames=30, frame_progress=report))
    assert calls == [(k, 30) for k in range(31)]  # 0 before the first frame, then one per frame; --max-frames caps it
    calls.clear()
    run(RunConfig(input=log120, output=tmp_path / "o.mcap", force=True, frame_progress=report))
    assert calls[0] == (0, 120) and calls[-1] == (120, 120) and len(calls) == 121
    calls.clear()
    run(RunConfig(input=log120, output=tmp_path / "o.mcap", force=True, every=4, frame_progress=report))
    assert calls == [(k, 30) for k in range(31)]  # every 4th of 120, the first included
    calls.clear()
    # --start / --end: the index has no count per time range, so the total is estimated from the camera's rate.
    run(RunConfig(input=log120, output=tmp_path / "o.mcap", force=True, start_s=2.0, end_s=8.0, frame_progress=report))
    done, total = calls[-1]
    assert done == 60 and abs(calls[0][1] - 60) <= 1 and total in (60, 61)


# -- pedlog run on a pipe and on a terminal ---------------------------------------------------------------------------


def pedlog(*argv: str | Path, **kw: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "pedlog", *map(str, argv)], capture_output=True, text=True, timeout=DEADLINE_S, check=False,
        **kw,  # type: ignore[arg-type]
    )


def test_on_a_pipe_run_prints_plain_lines_with_total_percent_rate_and_eta(log120: Path, tmp_path: Path) -> None:
    r = pedlog("run", log120, "-o", tmp_path / "o.mcap")
    assert r.returncode == 0, r.stderr
    lines = r.stderr.splitlines()
    progress = [LINE.fullmatch(line) for line in lines[:-1]]
    assert all(progress), lines
    assert [(m.group(1), m.group(2), m.group(3)) for m in progress if m] == [("50", "120", "42"), ("100", "120", "83")]
    assert "\r" not in r.stderr and "\x1b" not in r.stderr  # no bar: nothing a log file would keep as garbage
    assert lines[-1].startswith(f"wrote {tmp_path / 'o.mcap'}: 120 frames, ")
    r = pedlog("run", log120, "-o", tmp_path / "o.mcap", "--force", "--quiet")
    assert r.returncode == 0 and r.stderr == ""


def on_a_terminal(argv: list[str], *, until: Callable[[], bool] | None = None, columns: int = 100) -> tuple[int, str]:
    """Run `python -m pedlog ARGV` with a pty of `columns` as its terminal; press Ctrl-C once `until` holds.

    Return the exit status and what the terminal received.
    """
    pid, fd = pty.fork()
    if pid == 0:  # the child: a session leader with the pty as its controlling terminal
        try:
            os.execv(sys.executable, [sys.executable, "-m", "pedlog", *argv])
        finally:
            os._exit(127)
    fcntl.ioctl(fd, termios.TIOCSWINSZ, struct.pack("HHHH", 24, columns, 0, 0))
    received = b""
    pressed = False
    deadline = time.monotonic() + DEADLINE_S
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([fd], [], [], 0.05)
            if ready:
                try:
                    data = os.read(fd, 65536)
                except OSError:  # the child closed the terminal: it has ended
                    break
                if not data:
                    break
                received += data
            if until is not None and not pressed and until():
                os.write(fd, b"\x03")  # Ctrl-C: the terminal sends SIGINT to its foreground process group
                pressed = True
        else:
            os.kill(pid, signal.SIGKILL)
            pytest.fail(f"pedlog did not end within {DEADLINE_S:.0f} s: {received[-2000:]!r}")
        _, status = os.waitpid(pid, 0)
    finally:
        os.close(fd)
    if until is not None:
        assert pressed, received[-2000:]
    return os.waitstatus_to_exitcode(status), received.decode("utf-8", "replace")


def test_on_a_terminal_run_draws_a_bar_with_total_percent_rate_and_eta(log120: Path, tmp_path: Path) -> None:
    code, text = on_a_terminal(["run", str(log120), "-o", str(tmp_path / "o.mcap")])
    assert code == 0, text
    frames = [f for f in text.split("\r") if f.strip()]
    # The first bar has no ETA yet ("<?"): a run faster than the bar's refresh interval draws only it and the last.
    bar = r"\d+%\|.*\| *\d+/120 \[\d\d:\d\d<(\d\d:\d\d|\?), +(\d+\.\d\d|\?) frames/s\]"
    bars = [f for f in frames if re.search(bar, f)]
    assert len(bars) >= 2, text  # redrawn in place (carriage returns), not one line per frame
    assert re.search(r"100%\|█+\| 120/120 \[", text), text
    assert not LINE.search(text)  # no plain lines on a terminal
    assert f"wrote {tmp_path / 'o.mcap'}: 120 frames, " in frames[-1]  # the summary comes after the bar, on its own line


def test_a_terminal_that_reports_no_size_still_gets_a_bar(log120: Path, tmp_path: Path) -> None:
    code, text = on_a_terminal(["run", str(log120), "-o", str(tmp_path / "o.mcap"), "--max-frames", "20"], columns=0)
    assert code == 0, text
    assert re.search(r"100%\|█+\| 20/20 \[", text), text


# -- pedlog batch ------------------------------------------------------------------------------------------------------


def test_on_a_pipe_batch_says_when_each_log_starts_and_ends_and_how_far_it_is(two_logs: Path, tmp_path: Path) -> None:
    r = pedlog("batch", two_logs, "-o", tmp_path / "out", "--jobs", "1")
    assert r.returncode == 0, r.stderr
    lines = r.stderr.splitlines()
    for name, k in (("a.mcap", 1), ("b.mcap", 2)):  # one worker: the logs run one after the other, in order
        start = lines.index(f"{name}: started, 60 frames to process")
        end = next(i for i, line in enumerate(lines) if line.startswith(f"[{k}/2] {name} done 60 frames "))
        between = lines[start + 1 : end]
        step = rf"{re.escape(name)}: (5\d|60)/60 frames \(\d+%\), .* ETA .*"  # the count crossing 50, as last sent
        assert len(between) == 1 and re.fullmatch(step, between[0]), lines
    assert r.stdout.splitlines()[-1] == "2 done of 2 logs"


def test_on_a_terminal_batch_draws_a_bar_per_running_log(two_logs: Path, tmp_path: Path) -> None:
    code, text = on_a_terminal(["batch", str(two_logs), "-o", str(tmp_path / "out"), "--jobs", "2"])
    assert code == 0, text
    for name in ("a.mcap", "b.mcap"):
        assert f"{name}: started, 60 frames to process" in text
        assert re.search(rf"{re.escape(name)}: +\d+%\|.*\| *\d+/60 \[\d\d:\d\d<", text), text
        assert re.search(rf"\] {re.escape(name)} done 60 frames ", text), text
    assert not LINE.search(text)


def temp_outputs(out_dir: Path) -> Callable[[], bool]:
    """Return a condition: some log's output is being written (its temporary file is in out_dir)."""
    return lambda: out_dir.is_dir() and any(p.name.endswith(".pedlog-tmp") for p in out_dir.iterdir())


@pytest.fixture(scope="module")
def long_logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two logs of 600 frames: far more than a run gets through between its temporary output appearing and Ctrl-C."""
    folder = tmp_path_factory.mktemp("progress_long")
    for name in ("a", "b"):
        write_log(folder / f"{name}.mcap", 600)
    return folder


@pytest.mark.parametrize("engine", ["local", "ray"])
def test_ctrl_c_on_a_batch_exits_130_and_leaves_no_temporary_output(long_logs: Path, tmp_path: Path, engine: str) -> None:
    """Ctrl-C on the terminal while the logs are written: 130, the one line, and no file in the output folder.

    Ray's workers are not in the terminal's process group: the batch must interrupt their tasks itself, and wait.
    """
    out_dir = tmp_path / "out"
    code, text = on_a_terminal(["batch", str(long_logs), "-o", str(out_dir), "--jobs", "2", "--engine", engine],
                               until=temp_outputs(out_dir))
    assert code == 130, text
    assert "pedlog: interrupted; the logs reported done above have complete outputs" in text
    assert "Traceback" not in text
    assert sorted(p.name for p in out_dir.iterdir()) == []
