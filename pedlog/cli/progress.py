"""A run's progress on stderr: a tqdm bar on a terminal, plain lines with the same figures when stderr is not one.

The pipeline reports (camera messages taken, how many it expects) through RunConfig.frame_progress; `pedlog run` shows
one FrameProgress, `pedlog batch` one per log being processed (BatchProgress). A bar shows the count against the
total, the percent, the rate and the time left (tqdm's own estimates); a plain line ("120/300 frames (40%), 23.5
frames/s, ETA 0:08") comes every LINE_EVERY frames or so, so that a log file or CI output gets a line every few percent
rather than every frame. The only tqdm import (lazily, when a bar is first shown).
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable
from typing import Any, TextIO

# Frames between two plain lines: a twentieth of the run (a line every 5%), kept between these bounds so that a short
# run still says something and a long one does not flood a log file.
LINE_EVERY = (50, 500)
BAR_FORMAT = "{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}, {rate_noinv_fmt}]"


def line_every(total: int | None) -> int:
    """Return how many frames apart the plain progress lines of a run of `total` frames are."""
    low, high = LINE_EVERY
    if total is None:
        return low
    return max(low, min(high, math.ceil(total / 20)))


def clock(seconds: float) -> str:
    """Return a duration as M:SS, or H:MM:SS from an hour."""
    s = max(0, round(seconds))
    h, rest = divmod(s, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def progress_line(done: int, total: int | None, seconds: float) -> str:
    """Return the plain line for `done` frames of `total` after `seconds`: count, percent, rate and time left."""
    rate = done / seconds if seconds > 0 else 0.0
    if total is None:
        return f"{done} frames, {rate:.1f} frames/s"
    pct = 100.0 * min(done, total) / total if total else 100.0
    eta = clock((total - done) / rate) if rate > 0 and done < total else ("0:00" if done >= total else "?")
    return f"{done}/{total} frames ({pct:.0f}%), {rate:.1f} frames/s, ETA {eta}"


def _tqdm() -> Any:
    """Return tqdm's class, its write lock made a thread lock (its default also makes a multiprocessing one)."""
    from tqdm import tqdm

    # tqdm's default lock includes a multiprocessing RLock, a named semaphore that starts multiprocessing's resource
    # tracker (a child process) in whatever process first draws a bar; pedlog's bars are all drawn from one thread.
    tqdm.set_lock(threading.RLock())
    return tqdm


class FrameProgress:
    """The frames of one run on `stream`: a bar when it is a terminal (or bar=True), else a plain line now and then.

    Call it as RunConfig.frame_progress; write() prints a line without breaking the bar; close() ends the bar.
    """

    def __init__(
        self, stream: TextIO, *, label: str = "", bar: bool | None = None, position: int | None = None,
        timer: Callable[[], float] = time.monotonic,
    ) -> None:
        self.stream = stream
        self.timer = timer  # the plain lines' clock (the bar keeps its own)
        self.label = label  # put before each plain line and as the bar's description (a log's name in a batch)
        self.use_bar = _is_terminal(stream) if bar is None else bar
        self.position = position
        self.done = 0
        self.total: int | None = None
        self._bar: Any = None
        self._t0: float | None = None
        self._every = line_every(None)
        self._last_line = 0  # `done` at the last plain line

    def __call__(self, done: int, total: int | None) -> None:
        """Take the run's count so far (and the total it expects); redraw the bar or print a line when one is due."""
        if self._t0 is None:
            self._t0 = self.timer()
            self.total = total
            self._every = line_every(total)
            if self.use_bar:
                # A terminal that reports no size (a pty nobody sized) gets no bar from tqdm at all: 80x24 then.
                width = {"dynamic_ncols": True} if _columns(self.stream) else {"ncols": 80, "nrows": 24}
                # tqdm's own layout, but the rate always as frames/s (tqdm turns a slow one into "s/frame").
                layout = {"bar_format": BAR_FORMAT} if total is not None else {}
                self._bar = _tqdm()(
                    total=total, desc=self.label or None, unit=" frames", file=self.stream, smoothing=0.1,
                    mininterval=0.2, leave=self.position is None, position=self.position, **width, **layout,
                )
        self.total = total
        self.done = done
        if self._bar is not None:
            if total != self._bar.total:
                self._bar.total = total
            self._bar.update(done - self._bar.n)
        elif done // self._every > self._last_line // self._every:  # the end is the summary's line, not one of these
            self._last_line = done
            self.write(self.line())

    def line(self) -> str:
        """Return the plain progress line for the count so far."""
        seconds = self.timer() - self._t0 if self._t0 is not None else 0.0
        text = progress_line(self.done, self.total, seconds)
        return f"{self.label}: {text}" if self.label else text

    def write(self, line: str) -> None:
        """Print a line (a notice, a finished log) above the bar, or as it is when there is no bar."""
        if self._bar is not None:
            self._bar.write(line, file=self.stream)
        else:
            print(line, file=self.stream, flush=True)

    def close(self) -> None:
        """End the bar (it stays on screen for a single run); later calls do nothing."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None


class BatchProgress:
    """A batch's logs on `stream`: a line when each starts and ends, and a FrameProgress for each one running."""

    def __init__(self, stream: TextIO, *, bar: bool | None = None) -> None:
        self.stream = stream
        self.use_bar = _is_terminal(stream) if bar is None else bar
        self._running: dict[int, FrameProgress] = {}

    def started(self, index: int, name: str, line: str) -> None:
        """Say that log `index` (shown as `name`) started; its frames are shown from now on."""
        self.write(line)
        self._running[index] = FrameProgress(self.stream, label=name, bar=self.use_bar, position=self._free_slot())

    def frames(self, index: int, done: int, total: int | None) -> None:
        """Take a running log's frame count."""
        shown = self._running.get(index)
        if shown is not None:
            shown(done, total)

    def ended(self, index: int, line: str) -> None:
        """Say that log `index` ended (line: its result); its bar goes."""
        shown = self._running.pop(index, None)
        if shown is not None:
            shown.close()
        self.write(line)

    def write(self, line: str) -> None:
        """Print a line above the bars."""
        with_bar = next((p for p in self._running.values() if p.use_bar and p._bar is not None), None)
        if with_bar is not None:
            with_bar.write(line)
        else:
            print(line, file=self.stream, flush=True)

    def close(self) -> None:
        """End every bar still shown (an interrupted batch)."""
        for shown in self._running.values():
            shown.close()
        self._running.clear()

    def _free_slot(self) -> int:
        """Return the lowest bar row that no running log holds."""
        taken = {p.position for p in self._running.values()}
        return next(i for i in range(len(taken) + 1) if i not in taken)


def _columns(stream: TextIO) -> int:
    """Return the terminal's width in columns (0 when it does not say)."""
    try:
        return os.get_terminal_size(stream.fileno()).columns
    except (AttributeError, OSError, ValueError):
        return 0


def _is_terminal(stream: TextIO) -> bool:
    """Say whether the stream is a terminal (a closed or odd stream is not)."""
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False
