"""Detection ahead on worker threads (pedlog.pipeline.detecting): the same output whatever the workers, in order, bounded."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Channel, Message

from golden import sample_jpegs
from logmakers import merge_mcaps
from pedlog.cores import available_cores
from pedlog.io.limits import AHEAD_BYTES, AHEAD_FRAMES_PER_WORKER, DETECT_PIXELS, MAX_PIXELS
from pedlog.perception.detector import Detector
from pedlog.pipeline import RunConfig, run
from pedlog.pipeline.detecting import DetectorPool, ahead
from pedlog.pipeline.runner import detection_workers
from pedlog.pipeline.stream import CameraFrame, CopyMessage, Notice
from pedlog.sample import SAMPLE_LOG
from pedlog.testing.logwriters import write_ros2
from pedlog.types import CameraModel, Frame, Transform

LEVEL_OPTICAL = (-0.5, 0.5, -0.5, 0.5)  # base_footprint -> optical frame (z forward)


@pytest.fixture(scope="module")
def two_cameras(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A two-camera JPEG log of the sample's pedestrians (the second camera mirrored, at another time offset)."""
    tmp = tmp_path_factory.mktemp("detecting")
    frames = sample_jpegs(Path(SAMPLE_LOG), 24)
    h, w = frames[0].shape[:2]
    cam = CameraModel(w, h, 0.9 * w, 0.9 * w, w / 2, h / 2, frame_id="front")
    logs = []
    for name, imgs in (("front", frames), ("rear", [f[:, ::-1].copy() for f in frames])):
        path = tmp / f"{name}.mcap"
        c = CameraModel(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, frame_id=name)
        tf = Transform("base_footprint", name, (0.0, 0.0, 1.5), LEVEL_OPTICAL, static=True)
        write_ros2(path, imgs, c, topic=f"/{name}/image/compressed", camera_info_topic=f"/{name}/camera_info",
                   encoding="jpeg", fps=10.0 if name == "front" else 12.0, frame_id=name, tf_static=tf)
        logs.append(path)
    return merge_mcaps(logs, tmp / "two.mcap")


def _messages(path: Path) -> list[tuple[str, int, int, bytes]]:
    with path.open("rb") as f:
        return [(c.topic, m.log_time, m.publish_time, bytes(m.data)) for _s, c, m in make_reader(f).iter_messages()]


def test_the_output_is_the_same_whatever_the_number_of_workers(two_cameras: Path, tmp_path: Path) -> None:
    outs = {}
    for threads in (1, 2, 3):
        out = tmp_path / f"out{threads}.mcap"
        summary = run(RunConfig(input=two_cameras, output=out, threads=threads, command_line="same"))
        assert sum(summary.detections.values()) > 20  # the sample's people are found: there is something to compare
        outs[threads] = _messages(out)
    assert outs[2] == outs[1]
    assert outs[3] == outs[1]
    topics = {t for t, *_ in outs[1]}
    assert {"/front/image/compressed/pedlog/pedestrians", "/rear/image/compressed/pedlog/pedestrians"} <= topics


def test_a_run_uses_every_core_unless_told_but_not_for_more_pixels_than_its_bound() -> None:
    cores = available_cores()
    assert detection_workers(3) == 3  # --threads is the user's
    assert detection_workers(None, 1280 * 720) == min(cores, DETECT_PIXELS // (1280 * 720))
    assert detection_workers(None, MAX_PIXELS) == min(cores, 2)  # two 4K frames at once at most
    assert detection_workers(None, 4 * MAX_PIXELS) == 1


def _frame(i: int, nbytes: int = 12) -> CameraFrame:
    image = np.zeros((1, nbytes // 3, 3), np.uint8)
    return CameraFrame(0, Frame("/cam", image, i, i, None, index=i), i)


def _copy(i: int, nbytes: int) -> CopyMessage:
    channel = Channel(id=1, topic="/imu", message_encoding="json", metadata={}, schema_id=0)
    return CopyMessage(None, channel, Message(channel_id=1, sequence=i, log_time=i, publish_time=i, data=b"x" * nbytes))


def test_ahead_keeps_the_order_and_starts_at_most_its_frames_in_advance() -> None:
    items = []
    for i in range(40):
        items.append(_frame(i))
        if i % 3 == 0:
            items.append(_copy(i, 10))
        if i % 7 == 0:
            items.append(Notice(0, f"notice {i}"))
    started: list[int] = []
    yielded_frames = 0
    most_ahead = 0

    def start(f: CameraFrame) -> str:
        started.append(f.frame.index)
        return f"started {f.frame.index}"

    out = []
    for item, began in ahead(items, start, workers=2):
        if isinstance(item, CameraFrame):
            assert began == f"started {item.frame.index}"  # each frame with what was started for it
            yielded_frames += 1
        else:
            assert began is None
        most_ahead = max(most_ahead, len(started) - yielded_frames)
        out.append(item)
    assert out == items
    assert started == list(range(40))
    assert most_ahead == 2 * AHEAD_FRAMES_PER_WORKER  # the workers are kept busy, and no more is started


def test_ahead_holds_few_bytes_behind_a_pending_frame() -> None:
    big = AHEAD_BYTES // 4
    items = [_frame(0)] + [_copy(i, big) for i in range(1, 20)] + [_frame(20)]
    pulled = 0

    def source():  # counts what the look-ahead has taken from the stream
        nonlocal pulled
        for item in items:
            pulled += 1
            yield item

    held_most = 0
    for yielded, _ in enumerate(ahead(source(), lambda f: "x", workers=1), start=1):
        waiting = items[yielded:pulled]  # taken from the stream, not yet handed on
        held_most = max(held_most, sum(len(i.message.data) for i in waiting if isinstance(i, CopyMessage)))
    # Without the bound all 19 copies (4.75x AHEAD_BYTES) would wait behind the first frame.
    assert 0 < held_most <= AHEAD_BYTES + big


def test_ahead_yields_items_at_once_when_no_frame_is_pending() -> None:
    items = [_copy(i, 10) for i in range(5)]
    gen = ahead(iter(items), lambda f: "never", workers=2)
    assert next(gen) == (items[0], None)  # not held back waiting for frames that never come


def test_a_worker_error_comes_back_at_its_frame() -> None:
    with DetectorPool([Detector(threads=1), Detector(threads=1)]) as pool:
        ok = pool.submit(np.zeros((120, 80, 3), np.uint8), None)
        bad = pool.submit(np.zeros((120, 80), np.uint8), None)
        dets, seconds = ok.result()
        assert len(dets.score) == 0 and seconds > 0
        with pytest.raises(ValueError, match=r"image must be \(H, W, 3\) uint8 RGB"):
            bad.result()


def test_frames_started_ahead_keep_the_intrinsics_of_their_own_size(tmp_path: Path) -> None:
    # The stream halves its size mid-way (same aspect ratio: the calibration is scaled with a warning). Frames before
    # the change are still in the later stages when frames after it are started: their ranges must not be computed with
    # the refitted intrinsics.
    frames = sample_jpegs(Path(SAMPLE_LOG), 16)
    h, w = frames[0].shape[:2]
    import cv2

    images = frames[:8] + [cv2.resize(f, (w // 2, h // 2), interpolation=cv2.INTER_AREA) for f in frames[8:]]
    cam = CameraModel(w, h, 0.9 * w, 0.9 * w, w / 2, h / 2, frame_id="front")
    tf = Transform("base_footprint", "front", (0.0, 0.0, 1.5), LEVEL_OPTICAL, static=True)
    log = tmp_path / "halves.mcap"
    write_ros2(log, images, cam, topic="/front/image/compressed", camera_info_topic="/front/camera_info",
               encoding="jpeg", frame_id="front", tf_static=tf)
    outs = {}
    warnings: dict[int, list[str]] = {}
    for threads in (1, 2):
        out = tmp_path / f"out{threads}.mcap"
        warnings[threads] = []
        summary = run(RunConfig(input=log, output=out, threads=threads, command_line="same",
                                progress=warnings[threads].append))
        assert sum(summary.detections.values()) > 10
        outs[threads] = _messages(out)
    assert outs[2] == outs[1]
    scaled = [line for line in warnings[2] if "scaled by" in line]
    assert scaled == [line for line in warnings[1] if "scaled by" in line] and len(scaled) == 1
