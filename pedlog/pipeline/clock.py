"""The seam where a benchmark times a run: per stage, and the message loop as a whole.

`pedlog bench` passes its StageClock (pedlog.tools.bench) in RunConfig.clock; the run's summary then carries the
figures (stage_seconds, loop_seconds, loop_cpu_seconds). Without one the run uses NoClock, which times no stage but
still notes the loop's wall time and when the first frame was done (three clock reads a run), so that a plain
`pedlog run` says how long its start-up and its loop took (issue 19's time to first frame).
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterator
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Protocol


class Clock(Protocol):
    """Where a run reports the time it spends: in each stage, and in its message loop."""

    totals: dict[str, float]  # seconds per stage (read, decode, detect, geometry, track, write, rerun, rerun_close)
    loop_seconds: float | None  # wall time of the message loop: the run without start-up and finishing
    loop_cpu_seconds: float | None  # CPU time of the process (all its threads) during the message loop
    first_frame_seconds: float | None  # from the process's start (process_age) to the end of the first frame

    def __call__(self, stage: str) -> AbstractContextManager[object]:
        """Time the block run inside the returned context and charge it to `stage`."""
        ...

    def add(self, stage: str, seconds: float) -> None:
        """Charge `seconds` measured elsewhere (the read-ahead thread's) to `stage`."""
        ...

    def loop(self) -> AbstractContextManager[object]:
        """Time the message loop, which runs inside the returned context."""
        ...

    def frame_done(self) -> None:
        """Note that a camera frame has gone through every stage (the first one sets first_frame_seconds)."""
        ...


def process_age() -> float | None:
    """Return the seconds since this process started (Linux's /proc/self/stat, 10 ms steps), None where unknown."""
    try:
        # Field 22, after the parenthesised command name (which may hold spaces): the start in clock ticks after boot.
        start_ticks = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        return time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return None


class NoClock:
    """A Clock that times no stage, only the loop and the first frame: the run's own, when no benchmark watches it."""

    def __init__(self) -> None:
        self.totals: dict[str, float] = {}
        self.loop_seconds: float | None = None
        self.loop_cpu_seconds: float | None = None
        self.first_frame_seconds: float | None = None
        self._first_done = False
        self._nothing = contextlib.nullcontext()  # one, reused: a stage is entered several times a frame

    def __call__(self, stage: str) -> AbstractContextManager[object]:
        """Return a context that does nothing."""
        return self._nothing

    def add(self, stage: str, seconds: float) -> None:
        """Forget `seconds`."""

    @contextlib.contextmanager
    def loop(self) -> Iterator[None]:
        """Measure the message loop's wall time."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.loop_seconds = time.perf_counter() - t0

    def frame_done(self) -> None:
        """Note the process's age at the first frame done; later frames cost one attribute test."""
        if not self._first_done:
            self._first_done = True
            self.first_frame_seconds = process_age()
