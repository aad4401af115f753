"""One log in a worker process (a spawned local worker or a Ray task): run it, and turn any failure into its result."""

from __future__ import annotations

import contextlib
import math
import os
import signal
import sys
import time
import traceback
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

from pedlog import signals
from pedlog.batch.discover import output_complete, output_options
from pedlog.batch.results import LogResult, Status, one_line
from pedlog.errors import PedlogError

if TYPE_CHECKING:
    from pedlog.pipeline import RunConfig
    from pedlog.pipeline.runner import Detector


@dataclass
class _WorkerState:
    """What the stop-signal handler of a worker process must know about what the process is doing."""

    busy: bool = False  # a log is being processed: a stop signal must then let the pipeline clean up
    frames: Any = None  # a local worker's queue to the parent for frame counts (multiprocessing.SimpleQueue), or None
    # The detectors this process has loaded, by their options (pedlog.pipeline.runner.detector_options), and how many
    # it has loaded in all (LogResult.models_loaded).
    detectors: dict[tuple[object, ...], list[Detector]] = field(default_factory=dict)
    loads: int = 0
    parent: int | None = None  # a local worker's parent (the batch) pid: its death is signalled to the worker


# How often a worker sends its log's frame count to the parent at most (its first and last count always go).
REPORT_EVERY_S = 0.25


class FrameReporter:
    """RunConfig.frame_progress in a worker: sends (log's index, done, total) to the parent's queue, a few times a second."""

    def __init__(self, queue: Any, index: int) -> None:
        self.queue = queue
        self.index = index
        self._last = -math.inf

    def __call__(self, done: int, total: int | None) -> None:
        """Send the count when it is the first, the last, or REPORT_EVERY_S after the one sent before."""
        now = time.monotonic()
        if done == 0 or done == total or now - self._last >= REPORT_EVERY_S:
            self._last = now
            with contextlib.suppress(Exception):  # progress is not worth failing a log for (a parent gone)
                self.queue.put((self.index, done, total))


# Module-level because a signal handler can reach nothing else; one per worker process (each is spawned afresh).
_state = _WorkerState()

# A worker process reuses the detectors it loaded for every later log with the same detector options: a local worker
# runs log after log in one process, and Ray reuses its worker processes across tasks, so each loads its models (and
# pays onnxruntime's first inference) once, not once a log. A few option sets at most (sidecars may give some logs
# another model or threshold); the oldest goes first.
MAX_DETECTORS = 2


def _detector_for(cfg: RunConfig, workers: int) -> list[Detector]:
    """Return this process's `workers` detectors for cfg's detector options, loading them the first time."""
    from pedlog.pipeline.runner import detector_options, load_detectors

    key = detector_options(cfg, workers)
    det = _state.detectors.get(key)
    if det is None:
        det = load_detectors(cfg, workers)  # a model that fails to load raises here, as it would in run(): the log's failure
        _state.loads += 1
        while len(_state.detectors) >= MAX_DETECTORS:
            _state.detectors.pop(next(iter(_state.detectors)))
        _state.detectors[key] = det
    return det


def _worker_signal(signum: int, _frame: object) -> None:
    """Handle SIGINT / SIGTERM / SIGHUP in a local worker: interrupt the log being processed; when idle, only note it.

    While busy, as in the CLI (pedlog.signals.stop): the first signal raises (the pipeline then removes its temporary
    outputs) and later ones, while it does, are only noted. One that finds the worker idle is only noted: the worker
    starts no log after it (run_one), and the parent, which is stopping the batch, ends the process. Raising while idle
    would end the worker with a traceback in multiprocessing's loop.
    """
    if _state.busy:
        # The first raises; later ones, while it unwinds, are only noted, so that the removal of the temporary output
        # and the lock file finishes, even when the batch is gone (run_one exits after it). A killed batch can send two:
        # PR_SET_PDEATHSIG fires when the *thread* that started this worker dies, while the batch's other threads still
        # live (getppid unchanged: it looks like an ordinary stop), and again when the batch itself is gone. Exiting on
        # the second left the output's temporary and lock files behind (CI; tests/test_signals.py).
        signals.stop(signum)
    elif _parent_gone():
        # The batch was killed outright (SIGKILL, the OOM killer): nobody will take this worker's results, so it must not
        # go on burning the cores or start another log; idle, it has nothing to clean up.
        os._exit(128 + signum)
    else:
        signals.note(signum)
        _exit_if_the_parent_goes(signum)


# How long an idle worker that was signalled while its batch still looked alive watches for the batch to be gone.
PARENT_WATCH_S = 10.0


def _exit_if_the_parent_goes(signum: int) -> None:
    """Watch, on a thread, for the batch to be gone after a stop signal found this worker idle; then exit.

    A batch killed outright may send only the one SIGTERM of PR_SET_PDEATHSIG, as the thread that started the worker
    dies, while getppid still names the dying batch: the signal looks like an ordinary stop and is only noted. An
    ordinary stop ends with the batch ending the worker. A killed batch never does, and the worker would wait for a
    task that never comes, holding the batch's stderr: a worker outlived its SIGKILLed batch by 300 s once, in a full
    test run on a loaded machine (tests/test_signals.py), which is how this case was found.
    """
    import threading  # only here: the one use

    if _state.parent is None:
        return

    def watch() -> None:
        end = time.monotonic() + PARENT_WATCH_S
        while time.monotonic() < end:
            if _parent_gone() and not _state.busy:
                os._exit(128 + signum)
            time.sleep(0.05)

    threading.Thread(target=watch, name="pedlog-parent-watch", daemon=True).start()


# prctl(2)'s PR_SET_PDEATHSIG: Linux sends the signal to this process when the thread that started it ends.
_PR_SET_PDEATHSIG = 1


def _parent_gone() -> bool:
    return _state.parent is not None and os.getppid() != _state.parent


def _signal_on_parent_death(parent: int | None) -> None:
    """Have the kernel send SIGTERM to this worker when the batch process dies (Linux); elsewhere do nothing.

    Without it, the workers of a batch killed with SIGKILL were still there 300 s later, each holding the temporary
    output of its log (tests/test_signals.py).
    """
    import ctypes  # only here: the one use

    if parent is None or not sys.platform.startswith("linux"):
        return
    _state.parent = parent
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    if _parent_gone():  # it died before the request above was in place: no signal will come
        os._exit(128 + int(signal.SIGTERM))


def init_local_worker(threads: int, frames: Any = None, parent: int | None = None) -> None:
    """Set up a local worker process: quiet stop-signal handling, thread pools sized to share the cores, the
    queue (multiprocessing's) that takes its frame counts to the parent, if any, and an end with its parent (pid).
    """
    _state.frames = frames
    signals.install(_worker_signal)
    _signal_on_parent_death(parent)
    # The parent starts its workers with the stop signals blocked (pedlog.batch.engines): one sent before the
    # handler above was in place waits, pending, and arrives now.
    signals.unblock()
    _init_worker(threads)


def _init_worker(threads: int) -> None:
    """Limit a worker process's thread pools so that the workers share the cores instead of oversubscribing them."""
    # Read when numpy's BLAS / OpenCV start their pools; setdefault keeps what the user asked for explicitly.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OPENCV_FOR_THREADS_NUM"):
        os.environ.setdefault(var, str(threads))


def run_one(cfg: RunConfig, threads: int = 1, index: int | None = None) -> LogResult:
    """Process one log and return its result; never raises for a failing log (only for an interrupt).

    In a local worker with a queue to the parent, the log's frame counts go there, tagged with `index`.
    """
    from pedlog.pipeline import run

    if index is not None and _state.frames is not None:
        cfg = replace(cfg, frame_progress=FrameReporter(_state.frames, index))
    _init_worker(threads)
    t0 = time.perf_counter()
    res = LogResult(input=str(cfg.input), output=str(cfg.output), status=Status.FAILED)
    try:
        # busy first, then the check: a signal between them is raised (below), never only noted on a log that starts.
        _state.busy = True
        if signals.received() is not None:
            res.reason = "interrupted"
            return res
        # An earlier output that the batch redoes (not resumed): say so when other options made it.
        changed = output_complete(cfg.output) and output_options(cfg.output) != cfg.options_digest()
        summary = run(replace(cfg, threads=threads), detectors=_detector_for)
    except KeyboardInterrupt:
        # The pipeline has removed its temporary output; the parent is stopping the batch and reports it.
        res.reason = "interrupted"
    except Exception as err:
        if signals.received() is not None:
            # An interrupt in disguise: a stop signal inside a C extension surfaces as that extension's own error.
            res.reason = "interrupted"
        elif isinstance(err, PedlogError):
            res.reason = one_line(str(err))
        else:  # a bug on one log must not stop the batch; the reason says it is one
            res.reason = one_line(f"internal error: {type(err).__name__}: {err}")
            res.traceback = traceback.format_exc()
    else:
        res.frames = sum(summary.frames.values())
        res.detections = sum(summary.detections.values())
        res.status = Status.DAMAGED if summary.damage else Status.DONE
        res.reason = one_line(summary.damage or "")
        if changed:
            res.reason = "; ".join(r for r in ("redone: its output was made with other options", res.reason) if r)
    finally:
        _state.busy = False
    if _parent_gone():  # interrupted because the batch died (_worker_signal): its output is removed; nobody waits
        os._exit(128 + (signals.received() or int(signal.SIGTERM)))
    res.seconds = time.perf_counter() - t0
    res.worker_pid = os.getpid()
    res.models_loaded = _state.loads
    return res
