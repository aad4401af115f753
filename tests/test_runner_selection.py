"""Which frames a run annotates: --start / --end (seconds from the log's start), --every N, and --threads."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from pedlog.cli import main
from pedlog.errors import InputError, UsageError
from pedlog.io.source import LogSource
from pedlog.pipeline import RunConfig, run
from pedlog.pipeline.clock import NoClock
from pedlog.pipeline.stream import CameraFrame, Selection, stream
from pedlog.review import annotate
from pedlog.sample import SAMPLE_LOG
from pedlog.testing.logwriters import LOG_DELAY_NS, START_NS, write_ros2
from pedlog.types import CameraModel, Transform

H, W = 48, 64
CAMERA = CameraModel(W, H, 60.0, 60.0, 31.5, 23.5, "plumb_bob", (0.0,) * 5, "cam_optical")
MOUNT = Transform("base_footprint", "cam_optical", (0.0, 0.0, 1.5), (-0.5, 0.5, -0.5, 0.5), static=True)
TOPIC = "/camera/image_raw"
N, FPS = 20, 10.0  # 2 s of frames, 0.1 s apart; the first image is logged at START_NS + LOG_DELAY_NS


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("sel") / "in.mcap"
    rng = np.random.default_rng(1)
    write_ros2(path, [rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for _ in range(N)], CAMERA, fps=FPS,
               tf_static=MOUNT, extra_channels=True)
    return path


def _messages(path: Path) -> list[tuple[str, int, int, bytes]]:
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.publish_time, m.data) for _s, c, m in make_reader(f).iter_messages()]


def _annotated(path: Path) -> list[int]:
    """Return the frame_index of every PedestrianArray of the output, in order."""
    topic = annotate.output_topic(TOPIC, "pedestrians")
    return [json.loads(d)["frame_index"] for t, _l, _p, d in _messages(path) if t == topic]


def _run(log: Path, out: Path, **options: object) -> list[int]:
    run(RunConfig(input=log, output=out, force=True, **options))
    # Every input message is copied, annotated or not, with its bytes and times.
    copied = [m for m in _messages(out) if "/pedlog/" not in m[0]]
    assert copied == _messages(log)
    return _annotated(out)


def test_start_and_end_choose_frames_by_seconds_from_the_log_start(log: Path, tmp_path: Path) -> None:
    # The log's first message (tf_static) is at START_NS; frame i is logged at START_NS + LOG_DELAY_NS + i * 0.1 s.
    # [0.5 s, 1.2 s) holds frames 5 (0.503 s) to 11 (1.103 s).
    assert LOG_DELAY_NS < 50_000_000
    assert _run(log, tmp_path / "a.mcap", start_s=0.5, end_s=1.2) == list(range(5, 12))
    assert _run(log, tmp_path / "b.mcap", start_s=1.5) == list(range(15, N))
    assert _run(log, tmp_path / "c.mcap", end_s=0.25) == [0, 1, 2]


def test_every_nth_frame_is_annotated_counted_from_the_range_start(log: Path, tmp_path: Path) -> None:
    assert _run(log, tmp_path / "a.mcap", every=3) == list(range(0, N, 3))
    assert _run(log, tmp_path / "b.mcap", every=4, start_s=0.5, end_s=1.9) == [5, 9, 13, 17]
    assert _run(log, tmp_path / "c.mcap", every=2, max_frames=3) == [0, 2, 4]


def test_every_hands_the_tracker_the_frames_real_times(log: Path) -> None:
    """The tracker and the filter step over the real time between the frames they get (0.3 s), not one frame's."""
    with LogSource(log) as src:
        cams = {c.channel_id: c.kind for c in src.cameras()}
        items = list(stream(src, cams, chunks=False, selection=Selection(every=3), time_source="header", prefetch=0,
                            clock=NoClock()))
    frames = [it for it in items if isinstance(it, CameraFrame)]
    assert [f.frame.index for f in frames] == list(range(0, N, 3))
    assert [f.time_ns for f in frames] == [START_NS + round(i * 1e9 / FPS) for i in range(0, N, 3)]


def test_every_on_the_sample_still_confirms_tracks_with_rates(tmp_path: Path) -> None:
    """At half the frame rate tracks still live and are confirmed: their lifetimes are seconds, not frames."""
    out = tmp_path / "out.mcap"
    run(RunConfig(input=Path(SAMPLE_LOG), output=out, every=2, end_s=4.0, threads=1))
    msgs = [json.loads(d) for t, _l, _p, d in _messages(out) if t.endswith("/pedlog/pedestrians")]
    assert [m["frame_index"] for m in msgs] == list(range(0, 40, 2))
    peds = [p for m in msgs for p in m["pedestrians"]]
    confirmed = {p["track_id"] for p in peds if p["confirmed"]}
    assert len(confirmed) >= 2
    assert any(p["range_rate_mps"] is not None for p in peds)


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"start_s": -1.0}, r"--start must be a number of seconds from the log's start, at least 0, not -1.0"),
        ({"end_s": float("nan")}, r"--end must be .* at least 0, not nan"),
        ({"start_s": "1"}, r"--start must be a number"),
        ({"start_s": 2.0, "end_s": 2.0}, r"--end \(2 s\) must be after --start \(2 s\)"),
        ({"end_s": 0.0}, r"--end \(0 s\) must be after --start \(0 s\)"),
        ({"every": 0}, r"--every must be a whole number of at least 1, not 0"),
        ({"every": 1.5}, r"--every must be a whole number of at least 1, not 1.5"),
        ({"threads": 0}, r"--threads must be a whole number of at least 1, not 0"),
    ],
)
def test_run_config_refuses_ranges_steps_and_threads_no_run_can_use(
    log: Path, tmp_path: Path, options: dict, match: str
) -> None:
    out = tmp_path / "out.mcap"
    with pytest.raises(UsageError, match=match):
        run(RunConfig(input=log, output=out, **options))
    assert not out.exists()


def test_a_start_past_the_log_end_is_an_error_naming_the_log(log: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.mcap"
    with pytest.raises(InputError, match=r"in\.mcap: --start 5 s is past the log's end \(its messages span 1\.903 s\)"):
        run(RunConfig(input=log, output=out, start_s=5.0))
    assert not out.exists()


def test_cli_range_every_and_threads(log: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "out.mcap"
    argv = ["run", str(log), "-o", str(out), "--start", "1", "--end", "60", "--every", "5", "--threads", "1"]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "pedlog: warning: --end 60 s is past the log's end (1.903 s); processing to the end" in err
    assert _annotated(out) == [10, 15]
    for flag, value, match in [
        ("--every", "0", "argument --every: expected a whole number of at least 1"),
        ("--threads", "-2", "argument --threads: expected a whole number of at least 1"),
        ("--start", "-1", "argument --start: expected a number of seconds of at least 0"),
        ("--end", "inf", "argument --end: expected a number of seconds of at least 0"),
    ]:
        assert main(["run", str(log), "-o", str(tmp_path / "x.mcap"), flag, value]) == 2
        err = capsys.readouterr().err
        assert match in err and "Traceback" not in err
    assert main(["run", str(log), "-o", str(tmp_path / "x.mcap"), "--start", "3", "--end", "2"]) == 2
    assert "--end (2 s) must be after --start (3 s)" in capsys.readouterr().err
    assert main(["run", str(log), "-o", str(tmp_path / "x.mcap"), "--start", "30"]) == 1
    assert "--start 30 s is past the log's end" in capsys.readouterr().err
    assert not (tmp_path / "x.mcap").exists()
