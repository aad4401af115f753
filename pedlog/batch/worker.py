"""One log in a worker process (a spawned local worker or a Ray task): run it, and turn any failure into its result."""

from __future__ import annotations

import os
import time
import traceback
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from pedlog.batch.results import LogResult, Status, one_line
from pedlog.errors import EXIT_INTERRUPTED, PedlogError

if TYPE_CHECKING:
    from pedlog.pipeline import RunConfig


@dataclass
class _WorkerState:
    """What the SIGINT handler of a worker process must know about what the process is doing."""

    busy: bool = False  # a log is being processed: Ctrl-C must then let the pipeline clean up
    stopping: bool = False  # Ctrl-C was pressed: logs already queued to this worker are not started


# Module-level because a signal handler can reach nothing else; one per worker process (each is spawned afresh).
_state = _WorkerState()


def _worker_sigint(_signum: int, _frame: object) -> None:
    """Handle Ctrl-C in a local worker: interrupt the log being processed, or leave quietly when idle."""
    _state.stopping = True
    if _state.busy:
        raise KeyboardInterrupt
    # SystemExit ends a multiprocessing worker without the traceback an uncaught KeyboardInterrupt prints.
    raise SystemExit(EXIT_INTERRUPTED)


def init_local_worker(threads: int) -> None:
    """Set up a local worker process: quiet Ctrl-C handling and thread pools sized to share the cores."""
    import signal

    signal.signal(signal.SIGINT, _worker_sigint)
    _init_worker(threads)


def _init_worker(threads: int) -> None:
    """Limit a worker process's thread pools so that the workers share the cores instead of oversubscribing them."""
    # Read when numpy's BLAS / OpenCV start their pools; setdefault keeps what the user asked for explicitly.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OPENCV_FOR_THREADS_NUM"):
        os.environ.setdefault(var, str(threads))


def run_one(cfg: RunConfig, threads: int = 1) -> LogResult:
    """Process one log and return its result; never raises for a failing log (only for an interrupt)."""
    from pedlog.pipeline import run

    _init_worker(threads)
    t0 = time.perf_counter()
    res = LogResult(input=str(cfg.input), output=str(cfg.output), status=Status.FAILED)
    if _state.stopping:
        res.reason = "interrupted"
        return res
    _state.busy = True
    try:
        summary = run(replace(cfg, threads=threads))
    except KeyboardInterrupt:
        # The pipeline has removed its temporary output; the parent is stopping the batch and reports it.
        res.reason = "interrupted"
    except PedlogError as err:
        res.reason = one_line(str(err))
    except Exception as err:  # a bug on one log must not stop the batch; the reason says it is one
        res.reason = one_line(f"internal error: {type(err).__name__}: {err}")
        res.traceback = traceback.format_exc()
    else:
        res.frames = sum(summary.frames.values())
        res.detections = sum(summary.detections.values())
        res.status = Status.DAMAGED if summary.damage else Status.DONE
        res.reason = one_line(summary.damage or "")
    finally:
        _state.busy = False
    res.seconds = time.perf_counter() - t0
    return res
