"""What a run is asked to do (RunConfig) and what it did (RunSummary)."""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from pedlog.errors import UsageError
from pedlog.pipeline.clock import Clock

TIME_SOURCES = ("log", "publish", "header")


@dataclass
class RunConfig:
    """Everything `pedlog run` needs, as plain values."""

    input: Path
    output: Path
    force: bool = False
    topics: list[str] | None = None
    camera_height: float | None = None
    camera_pitch_deg: float | None = None
    camera_roll_deg: float | None = None
    camera_file: Path | None = None
    camera_file_data: dict[str, Any] | None = None  # a camera file's contents given inline (a batch sidecar's)
    override_mounting: bool = True  # the mounting flags win over a camera file or /tf_static (False: only a fallback)
    sidecar: Path | None = None  # the batch sidecar (LOG.pedlog.json) that set some of these options
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    ground_frame: str = "base_footprint"
    detector_threshold: float | None = None  # None: the model's operating point (its metadata), see cli.py
    model: Path | None = None
    verifier: Path | str | None = "auto"  # "auto": the shipped verifier with the shipped model; None: one stage
    min_height_px: float = 50.0
    full_pyramid: bool = False  # score every pyramid level whole (default: coarse to fine, pedlog.perception.search)
    threads: int | None = None  # frames detected at once, by a single-threaded detector each (None: every core)
    max_frames: int | None = None
    # The time range processed, in seconds from the log's first message (log time); frames outside it, and all but
    # every `every`-th frame of each camera inside it, are copied but not annotated.
    start_s: float | None = None
    end_s: float | None = None
    every: int = 1
    time_source: str = "log"
    chunk_size: int = 4 * 1024 * 1024
    compression: str = "auto"
    range_event_m: float = 10.0
    ttc_event_s: float = 2.0
    rerun_save: Path | None = None
    rerun_spawn: bool = False
    rerun_connect: str | None = None
    rerun_web: bool = False
    rerun_web_host: str = "127.0.0.1"
    rerun_thin: int = 1
    rerun_in_process: bool = False  # run the rerun sink in this process, not in a child (pedlog.review.viz_process)
    prefetch: int = 4  # frames read and decoded ahead on a worker thread while the network runs (0: inline)
    command_line: str = ""
    progress: Callable[[str], None] | None = None
    # Called with (camera messages taken so far, how many the run expects or None) once before the first frame and
    # after each frame processed or skipped: `pedlog run`'s bar or periodic lines (pedlog.cli.progress).
    frame_progress: Callable[[int, int | None], None] | None = None
    clock: Clock | None = None  # times the stages for `pedlog bench` (pedlog.pipeline.clock); None: nothing is timed

    def check(self) -> None:
        """Raise UsageError for an option no run can use."""
        if self.time_source not in TIME_SOURCES:
            msg = f"--time-source must be one of {', '.join(TIME_SOURCES)}, not {self.time_source!r}"
            raise UsageError(msg)
        self._check_frames()

    def _check_frames(self) -> None:
        """Raise UsageError for a time range, frame step or thread count no run can use (end > start >= 0, >= 1)."""
        for name, value in (("--start", self.start_s), ("--end", self.end_s)):
            # `not 0 <= v < inf` also refuses NaN, for which every comparison is false.
            if value is not None and (not isinstance(value, int | float) or isinstance(value, bool)
                                      or not 0 <= value < math.inf):
                msg = f"{name} must be a number of seconds from the log's start, at least 0, not {value!r}"
                raise UsageError(msg)
        start = self.start_s or 0.0
        if self.end_s is not None and not self.end_s > start:
            msg = f"--end ({self.end_s:g} s) must be after --start ({start:g} s)"
            raise UsageError(msg)
        for name, count in (("--every", self.every), ("--threads", self.threads)):
            if count is None and name == "--threads":
                continue  # onnxruntime's default: every core
            if not isinstance(count, int) or isinstance(count, bool) or count < 1:
                msg = f"{name} must be a whole number of at least 1, not {count!r}"
                raise UsageError(msg)

    def options_digest(self) -> str:
        """Return a hash of the options that shape the output log, so that a batch resumes only what they made.

        Only options set to other than their defaults count (an option added later leaves older digests as they
        were); files (camera file, model, verifier) count by their contents, not their names. Where the input and the
        outputs are, how the run is shown or timed and how many threads it takes do not count.
        """
        options: dict[str, Any] = {}
        for f in fields(self):
            if f.name in _NOT_OPTIONS or (f.name.startswith("rerun_") and f.name != "rerun_thin"):
                continue
            value = getattr(self, f.name)
            default = f.default_factory() if f.default_factory is not MISSING else f.default
            if value == default:
                continue
            options[f.name] = _file_digest(value) if isinstance(value, Path) else value
        text = json.dumps(options, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()


# RunConfig fields that do not change what the output log holds.
_NOT_OPTIONS = frozenset(
    {"input", "output", "force", "sidecar", "threads", "prefetch", "command_line", "progress", "frame_progress", "clock"}
)


def _file_digest(path: Path) -> str:
    """Return "sha256:HEX" of a file's contents, or the path itself when it cannot be read (the run will say why)."""
    try:
        return "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return str(path)


@dataclass
class RunSummary:
    """What a run did, printed at its end and stored in the output's metadata."""

    input: str
    output: str
    frames: dict[str, int]
    detections: dict[str, int]
    skipped: dict[str, dict[str, int]]
    messages_copied: int
    events: list[dict]
    damage: str | None
    seconds: float
    # The clock's figures (RunConfig.clock); a plain run (NoClock) has only loop_seconds and first_frame_seconds.
    stage_seconds: dict[str, float] = field(default_factory=dict)  # read and decode overlap the rest when read ahead
    loop_seconds: float | None = None  # wall time of the message loop: the run without start-up and finishing
    loop_cpu_seconds: float | None = None  # CPU time of the process (all its threads) during the message loop
    # From the process's start to the first frame done (start-up included; in a reused batch worker, from its start).
    first_frame_seconds: float | None = None
    removed_stale_temp: str | None = None  # a temporary file left by a killed run, removed by this one

    def to_json(self) -> str:
        """Return the summary as JSON."""
        return json.dumps(asdict(self), indent=2)
