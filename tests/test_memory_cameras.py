"""A six-camera 1280x720 log (nuScenes-like) stays under 1 GiB of memory, and its peak does not grow with log length.

Issue 19: "peak RSS stays flat in log length and below 1 GiB at 720p, with six cameras too". The logs are written with
the real writer (pedlog.testing.logwriters.write_ros2_rig: six JPEG channels, each with its CameraInfo, and their
mountings on /tf_static), from the bundled sample's frames so that the detector finds and tracks people. `pedlog run`
runs in a child under the measuring wrapper of pedlog.testing.processes (as tests/test_safety_memory.py): a bound on
memory, not a timing.
"""

from __future__ import annotations

import json
import sys

import pytest

from pedlog.testing.processes import run_measured
from pedlog.tools.bench import RIG_CAMERAS, build_rig_log, sample_frames

pytestmark = pytest.mark.usefixtures("shipped_model")

MIB_KB = 1024
RUN_S = 400.0  # a deadline for a run on the busy 2-core machine, not a timing
SHORT, LONG = 5, 20  # frames a camera: the long log is four times the short one
# Flat: the long log's peak within this of the short one's (KiB). Each frame's work is the same whatever the log's
# length; what may grow is bookkeeping (the output's message index, tracks, events): a few MiB at most here.
FLAT_MARGIN_KB = 32 * MIB_KB


@pytest.fixture(scope="module")
def peaks(tmp_path_factory: pytest.TempPathFactory) -> dict[int, tuple[int, dict]]:
    """Run `pedlog run` on the short and the long rig log; return {frames a camera: (peak RSS KiB, summary)}."""
    folder = tmp_path_factory.mktemp("rig")
    frames = sample_frames()
    out = {}
    for n in (SHORT, LONG):
        log = folder / f"rig{n}.mcap"
        build_rig_log(log, n, frames)
        summary = folder / f"rig{n}.json"
        # The mounting of each camera comes from the log's /tf_static, as a nuScenes conversion has it.
        m = run_measured([sys.executable, "-m", "pedlog", "run", str(log), "-o", str(folder / f"rig{n}.out.mcap"),
                          "--summary-json", str(summary)], timeout=RUN_S)
        assert m.returncode == 0, m.stderr
        out[n] = (m.peak_rss_kb, json.loads(summary.read_text()))
    return out


def test_every_camera_of_the_rig_is_processed(peaks: dict[int, tuple[int, dict]]) -> None:
    for n, (_, summary) in peaks.items():
        assert summary["frames"] == {f"/{name}/image_rect_compressed": n for name, _ in RIG_CAMERAS}
        assert summary["skipped"] == {}
    assert sum(peaks[LONG][1]["detections"].values()) > 0  # real people in the frames: the detector has work to do


def test_six_cameras_at_720p_stay_under_one_gib(peaks: dict[int, tuple[int, dict]]) -> None:
    for n, (kb, _) in peaks.items():
        assert kb < 1024 * MIB_KB, f"{n} frames a camera: peak RSS {kb / MIB_KB:.0f} MiB"


def test_peak_memory_is_flat_in_log_length(peaks: dict[int, tuple[int, dict]]) -> None:
    short, long = peaks[SHORT][0], peaks[LONG][0]
    assert long <= short + FLAT_MARGIN_KB, (
        f"peak RSS {short / MIB_KB:.0f} MiB on {SHORT} frames a camera, {long / MIB_KB:.0f} MiB on {LONG}"
    )
