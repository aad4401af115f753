"""The seam where a benchmark times a run: per stage, and the message loop as a whole. A plain run times nothing.

`pedlog bench` passes its StageClock (pedlog.tools.bench) in RunConfig.clock; the run's summary then carries the
figures (stage_seconds, loop_seconds, loop_cpu_seconds). Without one the run uses NoClock, and those stay empty.
"""

from __future__ import annotations

import contextlib
from contextlib import AbstractContextManager
from typing import Protocol


class Clock(Protocol):
    """Where a run reports the time it spends: in each stage, and in its message loop."""

    totals: dict[str, float]  # seconds per stage (read, decode, detect, geometry, track, write, rerun, rerun_close)
    loop_seconds: float | None  # wall time of the message loop: the run without start-up and finishing
    loop_cpu_seconds: float | None  # CPU time of the process (all its threads) during the message loop

    def __call__(self, stage: str) -> AbstractContextManager[object]:
        """Time the block run inside the returned context and charge it to `stage`."""
        ...

    def add(self, stage: str, seconds: float) -> None:
        """Charge `seconds` measured elsewhere (the read-ahead thread's) to `stage`."""
        ...

    def loop(self) -> AbstractContextManager[object]:
        """Time the message loop, which runs inside the returned context."""
        ...


class NoClock:
    """A Clock that times nothing: the run's own, when no benchmark watches it."""

    def __init__(self) -> None:
        self.totals: dict[str, float] = {}
        self.loop_seconds: float | None = None
        self.loop_cpu_seconds: float | None = None
        self._nothing = contextlib.nullcontext()  # one, reused: a stage is entered several times a frame

    def __call__(self, stage: str) -> AbstractContextManager[object]:
        """Return a context that does nothing."""
        return self._nothing

    def add(self, stage: str, seconds: float) -> None:
        """Forget `seconds`."""

    def loop(self) -> AbstractContextManager[object]:
        """Return a context that does nothing."""
        return self._nothing
