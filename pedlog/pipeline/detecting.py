"""Detect camera frames ahead of the stages that need them in order, on worker threads with one Detector each.

Why: on a small machine onnxruntime's intra-op threads barely help this network (on 2 cores, two threads made a
1242x375 frame 7% faster than one), while two frames detected at once by two single-threaded sessions take about 0.6
of the time: onnxruntime and OpenCV release the GIL. Detection is the one stage that needs nothing from earlier frames;
everything after it (range, tracking, smoothing, events, writing, rerun) stays on the main thread, in the stream's
order. The output is therefore the same, byte for byte, whatever the number of workers (tests/test_detecting.py).

Memory stays bounded: at most AHEAD_FRAMES_PER_WORKER frames per worker are in flight, and the items queued behind
them (chunks and messages to copy) hold at most AHEAD_BYTES besides the first one.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

from pedlog.io.limits import AHEAD_BYTES, AHEAD_FRAMES_PER_WORKER
from pedlog.perception.detector import Detector, FeetRows
from pedlog.pipeline.stream import CameraFrame, CopyChunk, CopyMessage, StreamItem
from pedlog.types import CameraModel, Detections


@dataclass(frozen=True)
class Started:
    """A frame on its way through a worker: its detections to come, and the intrinsics fitted to its size then.

    The later stages take the camera from here, not from the camera's current state: frames started after it may
    have refitted that state to another image size (a stream whose size changes).
    """

    detections: Future[tuple[Detections, float]]  # the detections and the worker's seconds
    camera: CameraModel | None


# What a frame started ahead holds: Started, or why the frame is not searched.
Ahead = Started | str


class DetectorPool:
    """Run Detector.detect on as many threads as it has detectors; each thread keeps one detector for good.

    A Detector is not shared between threads: each has its own onnxruntime session, input buffers and caches.
    """

    def __init__(self, detectors: list[Detector]) -> None:
        if not detectors:
            msg = "a DetectorPool needs at least one detector"
            raise ValueError(msg)
        self._free = list(detectors)
        self._lock = threading.Lock()
        self._local = threading.local()
        # The executor starts at most len(detectors) threads, so each finds a detector left in _free.
        self._pool = ThreadPoolExecutor(len(detectors), thread_name_prefix="pedlog-detect")
        self.workers = len(detectors)

    def submit(self, image: object, feet_rows: FeetRows | None) -> Future[tuple[Detections, float]]:
        """Detect pedestrians in `image` on a worker; the future gives the detections and the worker's seconds."""
        return self._pool.submit(self._detect, image, feet_rows)

    def _detect(self, image: object, feet_rows: FeetRows | None) -> tuple[Detections, float]:
        det: Detector | None = getattr(self._local, "detector", None)
        if det is None:
            with self._lock:
                det = self._local.detector = self._free.pop()
        t0 = time.perf_counter()
        dets = det.detect(image, feet_rows)  # type: ignore[arg-type]
        return dets, time.perf_counter() - t0

    def close(self) -> None:
        """Drop the frames not started yet and wait for the workers (a frame takes tens of milliseconds)."""
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> DetectorPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _held_bytes(item: StreamItem) -> int:
    """Return about the bytes an item waiting in the look-ahead holds."""
    if isinstance(item, CopyChunk):
        return len(item.chunk.body)
    if isinstance(item, CopyMessage):
        return len(item.message.data)
    if isinstance(item, CameraFrame):
        return item.frame.image.nbytes
    return 0


def ahead(
    items: Iterable[StreamItem], start: Callable[[CameraFrame], Ahead], workers: int
) -> Iterator[tuple[StreamItem, Ahead | None]]:
    """Yield each item in order with what `start` began for it (CameraFrames only), starting frames in advance.

    Up to AHEAD_FRAMES_PER_WORKER * workers frames are started before the first of them is yielded, so the workers
    stay busy while the consumer runs the stages that follow detection. An item is held back only while a frame before
    it is; the held items' bytes are bounded by AHEAD_BYTES (the oldest then goes out first, waiting for its frame).
    """
    limit = max(1, AHEAD_FRAMES_PER_WORKER * workers)
    queued: deque[tuple[StreamItem, Ahead | None, int]] = deque()
    frames = held = 0
    for item in items:
        started = start(item) if isinstance(item, CameraFrame) else None
        if not queued and started is None:
            yield item, None  # nothing before it to wait for
            continue
        size = _held_bytes(item)
        queued.append((item, started, size))
        frames += started is not None
        held += size
        while queued and (frames > limit or (held > AHEAD_BYTES and len(queued) > 1) or queued[0][1] is None):
            first, first_started, first_size = queued.popleft()
            frames -= first_started is not None
            held -= first_size
            yield first, first_started
    while queued:
        first, first_started, _ = queued.popleft()
        yield first, first_started
