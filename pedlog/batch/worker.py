"""One log in a worker process (a spawned local worker or a Ray task): run it, and turn any failure into its result."""

from __future__ import annotations

import os
import time
import traceback
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from pedlog import signals
from pedlog.batch.discover import output_complete, output_options
from pedlog.batch.results import LogResult, Status, one_line
from pedlog.errors import PedlogError

if TYPE_CHECKING:
    from pedlog.pipeline import RunConfig


@dataclass
class _WorkerState:
    """What the stop-signal handler of a worker process must know about what the process is doing."""

    busy: bool = False  # a log is being processed: a stop signal must then let the pipeline clean up


# Module-level because a signal handler can reach nothing else; one per worker process (each is spawned afresh).
_state = _WorkerState()


def _worker_signal(signum: int, _frame: object) -> None:
    """Handle SIGINT / SIGTERM / SIGHUP in a local worker: interrupt the log being processed; when idle, only note it.

    While busy, as in the CLI (pedlog.signals.stop): the first signal raises (the pipeline then removes its temporary
    outputs) and later ones, while it does, are only noted. One that finds the worker idle is only noted: the worker
    starts no log after it (run_one), and the parent, which is stopping the batch, ends the process. Raising while idle
    would end the worker with a traceback in multiprocessing's loop.
    """
    if _state.busy:
        signals.stop(signum)
    else:
        signals.note(signum)


def init_local_worker(threads: int) -> None:
    """Set up a local worker process: quiet stop-signal handling and thread pools sized to share the cores."""
    signals.install(_worker_signal)
    # The parent starts its workers with the stop signals blocked (pedlog.batch.engines): one sent before the
    # handler above was in place waits, pending, and arrives now.
    signals.unblock()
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
    try:
        # busy first, then the check: a signal between them is raised (below), never only noted on a log that starts.
        _state.busy = True
        if signals.received() is not None:
            res.reason = "interrupted"
            return res
        # An earlier output that the batch redoes (not resumed): say so when other options made it.
        changed = output_complete(cfg.output) and output_options(cfg.output) != cfg.options_digest()
        summary = run(replace(cfg, threads=threads))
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
    res.seconds = time.perf_counter() - t0
    return res
