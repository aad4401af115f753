"""viz_process: the rerun sink in a child process writes the same recording, reports its errors, keeps no partial file."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pedlog.errors import OutputError, UsageError
from pedlog.paths import aux_paths_for
from pedlog.review.viz import RerunSink
from pedlog.review.viz_process import RerunProcess, decode, encode
from rrd_helpers import chunks, frames, run_cli


def test_child_writes_the_recording_the_sink_writes_in_process(tmp_path: Path) -> None:
    here, there = tmp_path / "here.rrd", tmp_path / "there.rrd"
    with RerunSink(save=here, thin=2) as sink:
        for fr, d in frames(7, jpeg=True):
            sink.log_frame(fr, d, fr.header_stamp)
    with RerunProcess(save=there, thin=2) as proc:
        for fr, d in frames(7, jpeg=True):
            proc.log_frame(fr, d, fr.header_stamp)
    assert run_cli("rrd", "verify", str(there)).returncode == 0
    # The rows recorded per entity and set of components (the blueprint's containers have random ids, so they are
    # left out). Summed over chunks: how rerun cuts rows into chunks depends on its flush timer, not on the data.
    def rows(rrd: Path) -> dict[tuple[str, str], int]:
        out: dict[tuple[str, str], int] = {}
        for n, e, cols in chunks(rrd):
            if e.startswith("/cam/"):
                out[(e, cols)] = out.get((e, cols), 0) + n
        return out

    assert rows(there) == rows(here) and len(rows(here)) > 10
    assert not aux_paths_for(there)


def test_raw_images_cross_the_pipe(tmp_path: Path) -> None:
    rrd = tmp_path / "raw.rrd"
    proc = RerunProcess(save=rrd)
    for fr, d in frames(2, jpeg=False):
        proc.log_frame(fr, d, fr.log_time)
    proc.close()
    proc.close()  # twice is harmless
    proc.abort()  # and so is abort after close: the recording stays
    images = [c for c in chunks(rrd) if c[1].endswith("/image")]
    assert sum(rows for rows, _, _ in images) == 2 and all("Image:buffer" in cols for _, _, cols in images)


def test_abort_leaves_no_recording(tmp_path: Path) -> None:
    rrd = tmp_path / "gone.rrd"

    def interrupted_run() -> None:
        with RerunProcess(save=rrd) as proc:
            for fr, d in frames(3, jpeg=True):
                proc.log_frame(fr, d, fr.log_time)
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        interrupted_run()
    assert list(tmp_path.iterdir()) == []


def test_options_are_checked_before_a_process_starts(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="thin must be a whole number >= 1"):
        RerunProcess(save=tmp_path / "x.rrd", thin=0)
    with pytest.raises(UsageError, match="needs a destination"):
        RerunProcess()
    with pytest.raises(OutputError, match="does not exist; create it"):
        RerunProcess(save=tmp_path / "missing" / "x.rrd")
    with pytest.raises(OutputError, match="is a directory"):
        RerunProcess(save=tmp_path)


def test_an_error_in_the_child_is_raised_in_the_parent_as_one_line(tmp_path: Path) -> None:
    proc = RerunProcess(connect="not-a-url")
    with pytest.raises(UsageError, match="cannot connect to rerun at 'not-a-url'"):
        proc.web_url  # noqa: B018 - waits for the child's answer
    fr, d = frames(1, jpeg=True)[0]
    with pytest.raises(UsageError, match="cannot connect to rerun"):  # and again on the next frame logged
        proc.log_frame(fr, d, fr.log_time)
    proc.abort()


def test_child_discards_the_recording_when_its_parent_disappears(tmp_path: Path) -> None:
    rrd = tmp_path / "orphan.rrd"
    # Popen as a context closes the child's stdout too, which the test reads from but never ends itself.
    with subprocess.Popen(
        [sys.executable, "-m", "pedlog.review.viz_process"], stdin=subprocess.PIPE, stdout=subprocess.PIPE
    ) as child:
        assert child.stdin is not None and child.stdout is not None
        child.stdin.write(encode("open", {"save": str(rrd)}))
        for fr, d in frames(3, jpeg=True):
            child.stdin.write(encode("frame", {"time_ns": fr.log_time}, fr, d))
        child.stdin.flush()
        assert decode(child.stdout)[0] == "ready"
        child.stdin.close()  # what a parent killed mid-run leaves: the pipe closed, no "close"
        assert child.wait(timeout=60) == 0
    assert not rrd.exists() and not aux_paths_for(rrd)


def test_the_wire_format_carries_frames_and_detections_exactly() -> None:
    import io

    for jpeg in (True, False):
        for fr, d in frames(3, jpeg=jpeg):
            kind, body, fr2, d2 = decode(io.BytesIO(encode("frame", {"time_ns": 7}, fr, d)))
            assert (kind, body) == ("frame", {"time_ns": 7}) and fr2 is not None and d2 is not None
            assert (fr2.topic, fr2.log_time, fr2.publish_time, fr2.header_stamp, fr2.index, fr2.compressed) == (
                fr.topic, fr.log_time, fr.publish_time, fr.header_stamp, fr.index, fr.compressed)
            if not jpeg:
                np.testing.assert_array_equal(fr2.image, fr.image)
            for name in ("xyxy", "score", "parts", "track_id", "confirmed", "range_m", "track_range_m", "ttc_s"):
                np.testing.assert_array_equal(getattr(d2, name), getattr(d, name))
                assert getattr(d2, name).dtype == getattr(d, name).dtype
    with pytest.raises(EOFError):
        decode(io.BytesIO(encode("close")[:-1]))  # a message cut short is the end of the stream


def test_a_prestarted_child_is_the_one_that_records(tmp_path: Path) -> None:
    from pedlog.review import viz_process

    viz_process.prestart()
    (spare,) = viz_process._SPARE
    rrd = tmp_path / "pre.rrd"
    with RerunProcess(save=rrd, thin=1) as proc:
        assert proc._proc is spare  # taken, not a second child
        for fr, d in frames(5, jpeg=True):
            proc.log_frame(fr, d, fr.header_stamp)
    assert not viz_process._SPARE
    assert run_cli("rrd", "verify", str(rrd)).returncode == 0
    assert spare.wait(timeout=30) == 0


def test_a_prestarted_child_never_taken_exits_quietly_and_writes_nothing(tmp_path: Path) -> None:
    # What `pedlog run --rerun-save X` leaves when the run fails before its rerun output opens (a bad input, say).
    proc = subprocess.Popen(
        [sys.executable, "-c", "from pedlog.review import viz_process; viz_process.prestart(); "
         "print(viz_process._SPARE[0].pid, flush=True)"],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0 and err == ""
    child = int(out.strip())
    # communicate() returned, so every holder of the stderr pipe closed it: the child too, having said nothing. It saw
    # its input end with its parent and exits by itself (a zombie until the system reaps it counts as gone).
    import time

    def gone() -> bool:
        try:
            return Path(f"/proc/{child}/stat").read_text().split(")")[-1].split()[0] in ("Z", "X")
        except OSError:
            return True

    deadline = time.monotonic() + 60
    while not gone():
        assert time.monotonic() < deadline, "the spare rerun process outlived its parent"
        time.sleep(0.05)
    assert list(tmp_path.iterdir()) == []
