"""What happened to each log of a batch: its status and result, the batch's exit status, the table and progress lines."""

from __future__ import annotations

import enum
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from pedlog.errors import EXIT_DAMAGED, EXIT_ERROR, EXIT_OK

if TYPE_CHECKING:
    from pedlog.pipeline import RunConfig


class Status(enum.StrEnum):
    """The outcome of one log; a str, so it prints, compares and goes to JSON as its value."""

    DONE = "done"
    SKIPPED = "skipped"  # its finished output was already there
    FAILED = "failed"
    DAMAGED = "damaged"  # done, but the input was damaged: its readable part was processed


@dataclass
class LogResult:
    """What happened to one log of a batch: status is done, skipped, failed or damaged."""

    input: str
    output: str
    status: Status
    frames: int = 0
    detections: int = 0
    seconds: float = 0.0
    reason: str = ""
    traceback: str = ""  # only for an unexpected exception (a bug), kept for the summary JSON, never printed
    worker_pid: int | None = None  # the process that ran it (None: not run, e.g. skipped)
    models_loaded: int = 0  # detectors that process had loaded by the end of this log (1 when it reused its first)

    @property
    def name(self) -> str:
        """Return the input's file name, as progress lines show it."""
        return Path(self.input).name


@dataclass(frozen=True)
class LogStarted:
    """A log of the batch began processing: its first frame count came (local), or its Ray task was sent (ray)."""

    index: int  # its place in the batch's list of logs
    name: str  # as the progress lines show it
    frames: int | None = None  # camera messages it will take, when its worker says (None for a Ray task)

    @property
    def line(self) -> str:
        """Return the line that reports the start."""
        return f"{self.name}: started" + (f", {self.frames} frames to process" if self.frames is not None else "")


@dataclass(frozen=True)
class LogFrames:
    """A running log's frame count, as its worker reported it (a few times a second)."""

    index: int
    name: str
    done: int
    total: int | None


@dataclass(frozen=True)
class LogEnded:
    """A log of the batch ended (done, damaged, failed or skipped); `line` is its progress line."""

    index: int
    line: str


LogEvent = LogStarted | LogFrames | LogEnded


def one_line(text: str) -> str:
    """Return the text with every run of whitespace (newlines included) made one space."""
    return " ".join(text.split())


def crashed(cfg: RunConfig, what: str) -> LogResult:
    """Return the failed result of a log whose worker died: `what` says how."""
    msg = f"{cfg.input}: {what}; the log was not processed (run it alone with `pedlog run` to see why)"
    return LogResult(input=str(cfg.input), output=str(cfg.output), status=Status.FAILED, reason=msg)


def exit_status(results: Iterable[LogResult]) -> int:
    """Return the batch's exit status: 1 if any log failed, else 3 if any was damaged, else 0."""
    statuses = {r.status for r in results}
    if Status.FAILED in statuses:
        return EXIT_ERROR
    if Status.DAMAGED in statuses:
        return EXIT_DAMAGED
    return EXIT_OK


def format_table(results: Sequence[LogResult]) -> str:
    """Return the results as an aligned text table: log, status, frames, detections, seconds, reason."""
    rows = [("log", "status", "frames", "detections", "seconds", "reason")]
    for shown, r in zip(display_names([Path(r.input) for r in results]), results, strict=True):
        ran = r.status in (Status.DONE, Status.DAMAGED)
        rows.append(
            (
                shown,
                str(r.status),
                str(r.frames) if ran else "-",
                str(r.detections) if ran else "-",
                f"{r.seconds:.1f}" if r.status != Status.SKIPPED else "-",
                r.reason,
            )
        )
    widths = [max(len(row[c]) for row in rows) for c in range(5)]
    lines = []
    for row in rows:
        cells = [row[0].ljust(widths[0]), row[1].ljust(widths[1])]
        cells += [row[c].rjust(widths[c]) for c in (2, 3, 4)]
        lines.append("  ".join([*cells, row[5]]).rstrip())
    counts = Counter(r.status for r in results)
    lines.append(", ".join(f"{counts[s]} {s}" for s in Status if counts[s]) + f" of {len(results)} logs")
    return "\n".join(lines)


def display_names(paths: Sequence[Path]) -> list[str]:
    """Return each log's file name, or its full path where two logs share a name."""
    dup = {n for n, c in Counter(p.name for p in paths).items() if c > 1}
    return [str(p) if p.name in dup else p.name for p in paths]


def progress_line(k: int, total: int, shown: str, res: LogResult) -> str:
    """Return the line that reports the k-th finished log of `total`."""
    head = f"[{k}/{total}] {shown} {res.status}"
    if res.status == Status.DONE:
        return f"{head} {res.frames} frames {res.seconds:.1f} s"
    if res.status == Status.DAMAGED:
        return f"{head} {res.frames} frames {res.seconds:.1f} s: {res.reason}"
    return f"{head}: {res.reason}"
