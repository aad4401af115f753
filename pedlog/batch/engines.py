"""Run a batch's logs: each in a spawned local process (a pool, `--jobs` at a time) or as a Ray task."""

from __future__ import annotations

import contextlib
import enum
import os
import signal
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, ThreadPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pedlog import signals
from pedlog.batch.discover import output_resumable
from pedlog.batch.results import (
    LogEnded,
    LogEvent,
    LogFrames,
    LogResult,
    LogStarted,
    Status,
    crashed,
    display_names,
    one_line,
    progress_line,
)
from pedlog.batch.worker import init_local_worker, run_one
from pedlog.cores import available_cores
from pedlog.errors import UsageError
from pedlog.paths import remove_leftovers

if TYPE_CHECKING:
    from pedlog.pipeline import RunConfig


class Engine(enum.StrEnum):
    """Where the logs run."""

    LOCAL = "local"  # spawned processes on this machine
    RAY = "ray"  # Ray tasks, on a local Ray instance or a cluster


# Plain strings, for argparse's choices and the messages (argparse shows a choice's repr).
ENGINES = tuple(e.value for e in Engine)
RAY_EXTRA_HINT = "pip install 'pedlog[ray]'"


def default_jobs(threads: int | None) -> int:
    """Return how many logs to run at once: usable cores // threads per log (at least 1)."""
    return max(1, available_cores() // (threads or 1))


def run_batch(
    cfgs: Sequence[RunConfig],
    *,
    engine: str = Engine.LOCAL,
    jobs: int | None = None,
    threads: int | None = None,
    ray_address: str | None = None,
    progress: Callable[[str], None] | None = None,
    events: Callable[[LogEvent], None] | None = None,
) -> list[LogResult]:
    """Run every config (skipping finished outputs unless its force is set) and return the results in input order.

    `progress` gets a line as each log ends; `events` gets each log's start, its frame counts while it runs (local
    engine: the workers send them) and its end (LogStarted, LogFrames, LogEnded).
    """
    if engine not in ENGINES:
        msg = f"--engine must be one of {', '.join(ENGINES)}, not {engine!r}"
        raise UsageError(msg)
    if jobs is not None and jobs < 1:
        msg = f"--jobs must be at least 1, not {jobs}"
        raise UsageError(msg)
    if threads is not None and threads < 1:
        msg = f"--threads must be at least 1, not {threads}"
        raise UsageError(msg)
    say = progress or (lambda _s: None)
    tell = events or (lambda _e: None)
    total = len(cfgs)
    shown = display_names([Path(c.input) for c in cfgs])
    results: dict[int, LogResult] = {}
    todo: list[tuple[int, RunConfig]] = []
    for i, cfg in enumerate(cfgs):
        if not cfg.force and output_resumable(cfg) and (cfg.rerun_save is None or cfg.rerun_save.exists()):
            reason = f"output exists, made with the same options: {cfg.output}"
            results[i] = LogResult(str(cfg.input), str(cfg.output), Status.SKIPPED, reason=reason)
            line = progress_line(len(results), total, shown[i], results[i])
            say(line)
            tell(LogEnded(i, line))
            continue
        if cfg.output.exists() or cfg.output.is_symlink() or (cfg.rerun_save is not None and cfg.rerun_save.exists()):
            # Ours but unfinished (or lacking the recording asked for, or only the recording there): redo it rather
            # than stop at "output exists".
            todo.append((i, replace(cfg, force=True)))
        else:
            todo.append((i, cfg))

    counts = _Counts(shown, tell)

    def finished(i: int, res: LogResult) -> None:
        results[i] = res
        line = progress_line(len(results), total, shown[i], res)
        say(line)
        counts.end(i, LogEnded(i, line))

    if todo:
        if engine == Engine.LOCAL:
            _run_local(todo, jobs, threads, finished, counts)
        else:
            _run_ray(todo, jobs, threads, ray_address, finished, counts)
    return [results[i] for i in range(total)]


# How long the parent waits for a log to finish before it reads the workers' frame counts again.
POLL_S = 0.2


class _Counts:
    """The workers' frame counts, as events: a log's first count is its start; counts after its end are dropped.

    With `slots` set (the local engine: its number of workers), a log's first count waits while that many logs are
    shown running. A worker starts its next log as soon as it has sent the last one's result, so the next log's first
    count can reach the parent before the parent has read that result; told in arrival order, one worker's next log
    would be shown starting before its last one ends.
    """

    def __init__(self, names: list[str], tell: Callable[[LogEvent], None]) -> None:
        self.names = names
        self.tell = tell
        self.started: set[int] = set()
        self.ended: set[int] = set()
        self.slots: int | None = None
        self._held: list[tuple[int, int, int | None]] = []  # counts of logs not shown started yet, in arrival order

    def start(self, i: int, frames: int | None = None) -> None:
        """Tell that log i started (once)."""
        if i not in self.started and i not in self.ended:
            self.started.add(i)
            self.tell(LogStarted(i, self.names[i], frames))

    def end(self, i: int, event: LogEnded) -> None:
        """Tell that log i ended, after any count of it still held (so its start line comes first)."""
        for item in [h for h in self._held if h[0] == i]:
            self._count(*item)
        self._held = [h for h in self._held if h[0] != i]
        self.ended.add(i)
        self.tell(event)

    def _count(self, i: int, done: int, total: int | None) -> None:
        self.start(i, total)
        self.tell(LogFrames(i, self.names[i], done, total))

    def _running(self) -> int:
        return len(self.started - self.ended)

    def drain(self, source: Any) -> None:
        """Tell every count waiting in the workers' queue (a multiprocessing.SimpleQueue), without waiting for more,
        and the held ones whose log may now be shown starting."""
        queued, self._held = self._held, []
        while True:
            try:
                if source.empty():
                    break
                queued.append(source.get())
            except (OSError, EOFError, ValueError):  # the queue is closed
                break
        for i, done, total in queued:
            if i in self.ended:  # a late count of a log that has ended
                continue
            if i not in self.started and self.slots is not None and self._running() >= self.slots:
                self._held.append((i, done, total))  # every worker is still shown busy: its end comes first
                continue
            self._count(i, done, total)


def _run_local(
    todo: list[tuple[int, RunConfig]], jobs: int | None, threads: int | None, finished: Callable[[int, LogResult], None],
    counts: _Counts,
) -> None:
    """Run the logs in spawned worker processes; logs caught in a crashed pool are rerun one per process."""
    import multiprocessing

    jobs = min(jobs or default_jobs(threads), len(todo))
    threads = threads or max(1, available_cores() // jobs)
    counts.slots = jobs
    # spawn: a fresh interpreter per worker, never a fork of a parent holding threads or onnxruntime sessions.
    ctx = multiprocessing.get_context("spawn")
    # The workers' frame counts (pedlog.batch.worker.FrameReporter). A SimpleQueue writes each count to the pipe as it
    # is put (a Queue hands it to a thread), so a log's last count is there before its result: read in order.
    frames = ctx.SimpleQueue()
    broken: list[tuple[int, RunConfig]] = []
    pool = ProcessPoolExecutor(
        max_workers=jobs, mp_context=ctx, initializer=init_local_worker, initargs=(threads, frames, os.getpid())
    )
    try:
        # submit() starts the workers. They start with the stop signals blocked, so that one sent to the whole group
        # (Ctrl-C, `timeout`) before their handlers are installed waits instead of printing a traceback; a signal to
        # this process meanwhile is held until every worker is in the pool's books, then raised.
        with signals.held(), signals.blocked():
            futures: dict[Future[LogResult], tuple[int, RunConfig]] = {
                pool.submit(run_one, cfg, threads, i): (i, cfg) for i, cfg in todo
            }
        pending = set(futures)
        while pending:
            done, pending = wait(pending, timeout=POLL_S, return_when=FIRST_COMPLETED)
            counts.drain(frames)  # before the ends: a log's start line comes before its end line
            for fut in done:
                i, cfg = futures[fut]
                try:
                    finished(i, fut.result())
                except BrokenProcessPool:
                    # A worker died (segfault, out-of-memory kill) and took the pool with it; which log did it is
                    # unknown, so every log it held is rerun below, each in a process of its own.
                    broken.append((i, cfg))
            if done:
                counts.drain(frames)  # the next logs' starts that waited for these ends
    except KeyboardInterrupt:
        _stop_workers()
        # Their results are not needed, but their clean-up is: wait until every worker has removed its outputs.
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    if broken:
        _run_isolated(sorted(broken, key=lambda t: t[0]), jobs, threads, ctx, finished, (frames, counts))


def _run_isolated(
    todo: list[tuple[int, RunConfig]], jobs: int, threads: int, ctx: object, finished: Callable[[int, LogResult], None],
    frame_counts: tuple[object, _Counts],
) -> None:
    """Run each log in a one-process pool of its own, `jobs` at a time, so a crash is pinned on its log."""
    frames, counts = frame_counts

    def one(i: int, cfg: RunConfig) -> LogResult:
        if signals.received() is not None:
            return LogResult(str(cfg.input), str(cfg.output), Status.FAILED, reason="interrupted")
        with ProcessPoolExecutor(
            max_workers=1, mp_context=ctx, initializer=init_local_worker, initargs=(threads, frames, os.getpid())
        ) as p:  # type: ignore[arg-type]
            try:
                with signals.blocked():  # as in _run_local: the worker starts with the stop signals pending
                    fut = p.submit(run_one, cfg, threads, i)
                if signals.received() is not None:  # the batch stopped while this worker started: it may have been
                    _stop_workers()  # missed by the main thread's _stop_workers(), and must not run its log
                return fut.result()
            except BrokenProcessPool:
                return crashed(cfg, "its worker process died (crashed, or killed for lack of memory)")

    with ThreadPoolExecutor(max_workers=jobs) as tp:
        futures = {tp.submit(one, i, cfg): i for i, cfg in todo}
        pending = set(futures)
        try:
            while pending:
                done, pending = wait(pending, timeout=POLL_S, return_when=FIRST_COMPLETED)
                counts.drain(frames)
                for fut in done:
                    finished(futures[fut], fut.result())
                if done:
                    counts.drain(frames)
        except KeyboardInterrupt:
            for fut in pending:
                fut.cancel()
            _stop_workers()
            raise  # leaving the `with` waits for the threads, and so for each worker's clean-up


def _stop_workers() -> None:
    """Send the worker processes the stop signal this process received (Ctrl-C's SIGINT if none was recorded).

    A terminal's Ctrl-C reaches the whole process group, workers included, but `kill PID`, a container's stop or a
    service manager signals this process alone; a worker that is sent it twice only notes the second.
    """
    import multiprocessing

    signum = signals.received() or signal.SIGINT
    for proc in multiprocessing.active_children():  # this process's children: the pools' workers
        if proc.pid is not None:
            with contextlib.suppress(ProcessLookupError):  # it has just ended on its own
                os.kill(proc.pid, signum)


def _import_ray():
    """Return the ray module, or raise a UsageError naming the extra that installs it."""
    try:
        import ray
    except ImportError as err:
        msg = (
            f"--engine ray needs Ray, which is not installed; install it with {RAY_EXTRA_HINT} (or use --engine local)"
        )
        raise UsageError(msg) from err
    return ray


def _run_ray(
    todo: list[tuple[int, RunConfig]],
    jobs: int | None,
    threads: int | None,
    address: str | None,
    finished: Callable[[int, LogResult], None],
    counts: _Counts,
) -> None:
    """Run one Ray task per log (joining the cluster at `address`, or a local one); at most `jobs` in flight.

    A task's frame counts stay on its node; the start line is sent when the task is.
    """
    ray = _import_ray()
    threads = threads or 1
    started = False
    if not ray.is_initialized():
        try:
            if address:
                ray.init(address=address, logging_level="WARNING")
            else:
                ray.init(include_dashboard=False, logging_level="WARNING")
        except Exception as err:  # ray raises ConnectionError, RuntimeError, ValueError, ... for an unreachable cluster
            where = f"the Ray cluster at {address}" if address else "a local Ray instance"
            msg = f"cannot start or join {where}: {one_line(str(err))[:300]}"
            raise UsageError(msg) from err
        started = True
    # Inputs and outputs are absolute paths (plan() resolves them): on a cluster they must be on storage every node
    # mounts at the same path. A worker crash is retried once (a node lost), not three times (a log that crashes).
    task = ray.remote(num_cpus=threads, max_retries=1)(run_one)
    queue = list(todo)
    inflight: dict[object, tuple[int, RunConfig]] = {}
    limit = jobs or len(queue)
    try:
        while queue or inflight:
            while queue and len(inflight) < limit:
                i, cfg = queue.pop(0)
                inflight[task.remote(cfg, threads)] = (i, cfg)
                counts.start(i)
            done, _ = ray.wait(list(inflight), num_returns=1)
            for ref in done:
                i, cfg = inflight.pop(ref)
                try:
                    res = ray.get(ref)
                except Exception as err:  # the task's worker or node died; the others go on
                    res = crashed(cfg, f"its Ray task failed ({type(err).__name__}: {one_line(str(err))[:200]})")
                finished(i, res)
    except KeyboardInterrupt:
        _stop_ray_tasks(ray, list(inflight))
        raise
    except BaseException:
        for ref in inflight:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()
        # A task's result can be in before its worker has finished removing its files, and shutting a local cluster
        # down, or a forced cancel, kills the worker where it stands: the files whose locks are free now go.
        for _i, cfg in inflight.values():
            for path in (cfg.output, cfg.rerun_save):
                if path is not None:
                    remove_leftovers(path, wait_s=RAY_REAP_S)


# How long an interrupted batch waits for its Ray tasks to remove their temporary outputs before it kills them.
RAY_STOP_S = 60.0
# How long it then waits for a killed task's locks to come free (the kernel reaping its worker) before it leaves
# its files to whoever still holds them.
RAY_REAP_S = 5.0


def _stop_ray_tasks(ray: Any, refs: list[Any]) -> None:
    """Interrupt the running tasks and wait for their clean-up, then kill any still running after RAY_STOP_S.

    A terminal's Ctrl-C does not reach Ray's workers (they are not in the terminal's process group), and a forced
    cancel kills a worker where it stands, leaving its log's temporary output behind. A plain cancel raises
    KeyboardInterrupt in the task, as Ctrl-C does in `pedlog run`: the pipeline removes its temporary files.
    """
    for ref in refs:
        with contextlib.suppress(Exception):  # a task that has just finished cannot be cancelled
            ray.cancel(ref, force=False)
    # Later stop signals are only noted (pedlog.signals), so this wait is not cut short; it ends at the deadline.
    _, stuck = ray.wait(refs, num_returns=len(refs), timeout=RAY_STOP_S)
    for ref in stuck:
        with contextlib.suppress(Exception):
            ray.cancel(ref, force=True)
