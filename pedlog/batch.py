"""`pedlog batch`: run the pipeline over many logs, in parallel processes (local) or as Ray tasks.

Logs are independent: one that fails is reported with its one-line reason and the others go on. Each log's output is
OUTDIR/<stem>.annotated.mcap (stems that collide get a short hash of the input path), so a re-run finds what an earlier
run finished and skips it unless --force. Progress lines go to stderr as logs finish; the table of results goes to
stdout at the end.

Exit status: 0 every log done or skipped; 1 some log failed; 3 some input log was damaged (its readable part was
processed) and none failed; 2 usage error.
"""

from __future__ import annotations

import argparse
import glob
import hashlib
import json
import os
import shlex
import sys
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, ThreadPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING

from pedlog.errors import InputError, OutputError, PedlogError, UsageError

if TYPE_CHECKING:
    from pedlog.pipeline import RunConfig

ENGINES = ("local", "ray")
STATUSES = ("done", "skipped", "failed", "damaged")
OUTPUT_SUFFIX = ".annotated.mcap"
RERUN_SUFFIX = ".rrd"
EXIT_FAILED = 1
EXIT_DAMAGED = 3
EXIT_INTERRUPTED = 130  # as pedlog.cli
RAY_EXTRA_HINT = "pip install 'pedlog[ray]'"
# Glob characters: an input holding one that is not an existing path is expanded by pedlog (quoted or Windows shells).
_GLOB_CHARS = frozenset("*?[")


@dataclass
class LogResult:
    """What happened to one log of a batch: status is done, skipped, failed or damaged."""

    input: str
    output: str
    status: str
    frames: int = 0
    detections: int = 0
    seconds: float = 0.0
    reason: str = ""
    traceback: str = ""  # only for an unexpected exception (a bug), kept for the summary JSON, never printed

    @property
    def name(self) -> str:
        """Return the input's file name, as progress lines show it."""
        return Path(self.input).name


# -- inputs and outputs -------------------------------------------------------------------------------------------------


def discover_logs(inputs: Iterable[str | os.PathLike[str]], exclude: Path | None = None) -> list[Path]:
    """Expand files, folders (every *.mcap inside, recursively) and globs into absolute log paths, in a stable order.

    Order: the inputs as given, each folder's or glob's files sorted; a log named twice is kept once. Files under
    `exclude` (the output folder) and hidden files (`.name`: temporary files, macOS `._name` forks) found inside
    folders are left out, so a re-run never takes pedlog's own outputs for inputs.
    """
    exclude = exclude.resolve() if exclude is not None else None
    out: list[Path] = []
    seen: set[Path] = set()

    def add(p: Path, *, explicit: bool) -> None:
        p = p.resolve()
        if p in seen:
            return
        if not explicit and (_is_within(p, exclude) or p.name.startswith(".")):
            return
        seen.add(p)
        out.append(p)

    for item in inputs:
        text = os.fspath(item)
        p = Path(text).expanduser()
        if p.is_dir():
            found = sorted(q for q in p.rglob("*") if q.suffix.lower() == ".mcap" and q.is_file())
            for q in found:
                add(q, explicit=False)
        elif p.is_file():
            add(p, explicit=True)
        elif _GLOB_CHARS & set(text):
            matches = sorted(Path(m) for m in glob.glob(os.path.expanduser(text), recursive=True))
            if not matches:
                msg = f"{text}: the pattern matches no file; check it (quote it so that pedlog expands it)"
                raise InputError(msg)
            for m in matches:
                if m.is_dir():
                    for q in sorted(q for q in m.rglob("*") if q.suffix.lower() == ".mcap" and q.is_file()):
                        add(q, explicit=False)
                elif m.is_file():
                    add(m, explicit=False)
        else:
            msg = f"{text}: no such file or folder; check the path"
            raise InputError(msg)
    if not out:
        msg = f"no .mcap logs found in {' '.join(os.fspath(i) for i in inputs)}"
        raise InputError(msg)
    return out


def _is_within(p: Path, folder: Path | None) -> bool:
    if folder is None:
        return False
    try:
        p.relative_to(folder)
    except ValueError:
        return False
    return True


def output_names(logs: Sequence[Path]) -> dict[Path, str]:
    """Return each log's output base name: its stem, or stem-<8 hex of sha1(path)> where stems collide.

    Collisions are found case-insensitively (macOS and Windows folders are) and every colliding log gets a hash, so a
    name depends only on the log's own path and on which other logs share its stem, never on the order given.
    """
    stems = Counter(p.stem.casefold() for p in logs)
    names: dict[Path, str] = {}
    for p in logs:
        if stems[p.stem.casefold()] > 1:
            digest = hashlib.sha1(os.fsencode(str(p.resolve()))).hexdigest()[:8]
            names[p] = f"{p.stem}-{digest}"
        else:
            names[p] = p.stem
    return names


def output_complete(path: Path) -> bool:
    """Tell whether `path` is a finished pedlog output: an indexed, undamaged MCAP holding pedlog's metadata record."""
    from pedlog.io.source import LogSource

    if not path.is_file():
        return False
    try:
        with LogSource(path) as src:
            if not src.indexed:
                return False
            has_meta = any(m.name == "pedlog" and "pedlog_version" in m.metadata for m in src.metadata())
            return has_meta and src.damage is None
    except Exception:  # noqa: BLE001 - anything unreadable is simply not a finished output; it is redone
        return False


def plan(logs: Sequence[Path], outdir: Path, base: RunConfig, rerun_save_dir: Path | None = None) -> list[RunConfig]:
    """Return one RunConfig per log, copied from `base` with its input, output (and rerun recording) set."""
    names = output_names(logs)
    outdir = outdir.resolve()
    cfgs = []
    for p in logs:
        rrd = (rerun_save_dir.resolve() / f"{names[p]}{RERUN_SUFFIX}") if rerun_save_dir is not None else None
        cfgs.append(replace(base, input=p, output=outdir / f"{names[p]}{OUTPUT_SUFFIX}", rerun_save=rrd, progress=None))
    return cfgs


# -- running ------------------------------------------------------------------------------------------------------------


_busy = False  # in a worker process: whether a log is being processed (then Ctrl-C must let the pipeline clean up)
_stopping = False  # in a worker process: Ctrl-C was pressed; logs already queued to this worker are not started


def _worker_sigint(_signum: int, _frame: object) -> None:
    """Handle Ctrl-C in a local worker: interrupt the log being processed, or leave quietly when idle."""
    global _stopping
    _stopping = True
    if _busy:
        raise KeyboardInterrupt
    # SystemExit ends a multiprocessing worker without the traceback an uncaught KeyboardInterrupt prints.
    raise SystemExit(EXIT_INTERRUPTED)


def _init_local_worker(threads: int) -> None:
    """Set up a local worker process: quiet Ctrl-C handling and thread pools sized to share the cores."""
    import signal

    signal.signal(signal.SIGINT, _worker_sigint)
    _init_worker(threads)


def _init_worker(threads: int) -> None:
    """Limit a worker process's thread pools so that the workers share the cores instead of oversubscribing them."""
    os.environ["PEDLOG_THREADS"] = str(threads)
    # Read when numpy's BLAS / OpenCV start their pools; setdefault keeps what the user asked for explicitly.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OPENCV_FOR_THREADS_NUM"):
        os.environ.setdefault(var, str(threads))


def _with_threads(cfg: RunConfig, threads: int) -> RunConfig:
    """Set the detector's thread count where RunConfig has the field for it (see PEDLOG_THREADS otherwise)."""
    if any(f.name == "threads" for f in fields(cfg)):
        return replace(cfg, threads=threads)  # type: ignore[call-arg]
    return cfg


def run_one(cfg: RunConfig, threads: int = 1) -> LogResult:
    """Process one log and return its result; never raises for a failing log (only for an interrupt)."""
    global _busy
    from pedlog.pipeline import run

    _init_worker(threads)
    t0 = time.perf_counter()
    res = LogResult(input=str(cfg.input), output=str(cfg.output), status="failed")
    if _stopping:
        res.reason = "interrupted"
        return res
    _busy = True
    try:
        summary = run(_with_threads(cfg, threads))
    except KeyboardInterrupt:
        # The pipeline has removed its temporary output; the parent is stopping the batch and reports it.
        res.reason = "interrupted"
    except PedlogError as err:
        res.reason = _one_line(str(err))
    except Exception as err:  # noqa: BLE001 - a bug on one log must not stop the batch; the reason says it is one
        res.reason = _one_line(f"internal error: {type(err).__name__}: {err}")
        res.traceback = traceback.format_exc()
    else:
        res.frames = sum(summary.frames.values())
        res.detections = sum(summary.detections.values())
        res.status = "damaged" if summary.damage else "done"
        res.reason = _one_line(summary.damage or "")
    finally:
        _busy = False
    res.seconds = time.perf_counter() - t0
    return res


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _crashed(cfg: RunConfig, what: str) -> LogResult:
    msg = f"{cfg.input}: {what}; the log was not processed (run it alone with `pedlog run` to see why)"
    return LogResult(input=str(cfg.input), output=str(cfg.output), status="failed", reason=msg)


def default_jobs(threads: int | None) -> int:
    """Return how many logs to run at once: usable cores // threads per log (at least 1)."""
    return max(1, available_cores() // (threads or 1))


def available_cores() -> int:
    """Return the cores this process may use (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def run_batch(
    cfgs: Sequence[RunConfig],
    *,
    engine: str = "local",
    jobs: int | None = None,
    threads: int | None = None,
    ray_address: str | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[LogResult]:
    """Run every config (skipping finished outputs unless its force is set) and return the results in input order."""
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
    total = len(cfgs)
    shown = _display_names([Path(c.input) for c in cfgs])
    results: dict[int, LogResult] = {}
    todo: list[tuple[int, RunConfig]] = []
    for i, cfg in enumerate(cfgs):
        if not cfg.force and output_complete(cfg.output) and (cfg.rerun_save is None or cfg.rerun_save.exists()):
            results[i] = LogResult(str(cfg.input), str(cfg.output), "skipped", reason=f"output exists: {cfg.output}")
            say(_progress_line(len(results), total, shown[i], results[i]))
            continue
        if cfg.output.exists() or cfg.output.is_symlink() or (cfg.rerun_save is not None and cfg.rerun_save.exists()):
            # Ours but unfinished (or lacking the recording asked for, or only the recording there): redo it rather
            # than stop at "output exists".
            cfg = replace(cfg, force=True)
        todo.append((i, cfg))

    def finished(i: int, res: LogResult) -> None:
        results[i] = res
        say(_progress_line(len(results), total, shown[i], res))

    if todo:
        if engine == "local":
            _run_local(todo, jobs, threads, finished)
        else:
            _run_ray(todo, jobs, threads, ray_address, finished)
    return [results[i] for i in range(total)]


def _display_names(paths: Sequence[Path]) -> list[str]:
    """Return each log's file name, or its full path where two logs share a name."""
    dup = {n for n, c in Counter(p.name for p in paths).items() if c > 1}
    return [str(p) if p.name in dup else p.name for p in paths]


def _progress_line(k: int, total: int, shown: str, res: LogResult) -> str:
    head = f"[{k}/{total}] {shown} {res.status}"
    if res.status == "done":
        return f"{head} {res.frames} frames {res.seconds:.1f} s"
    if res.status == "damaged":
        return f"{head} {res.frames} frames {res.seconds:.1f} s: {res.reason}"
    return f"{head}: {res.reason}"


def _run_local(
    todo: list[tuple[int, RunConfig]], jobs: int | None, threads: int | None, finished: Callable[[int, LogResult], None]
) -> None:
    """Run the logs in spawned worker processes; logs caught in a crashed pool are rerun one per process."""
    import multiprocessing

    jobs = min(jobs or default_jobs(threads), len(todo))
    threads = threads or max(1, available_cores() // jobs)
    # spawn: a fresh interpreter per worker, never a fork of a parent holding threads or onnxruntime sessions.
    ctx = multiprocessing.get_context("spawn")
    broken: list[tuple[int, RunConfig]] = []
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_init_local_worker, initargs=(threads,))
    try:
        futures: dict[Future[LogResult], tuple[int, RunConfig]] = {
            pool.submit(run_one, cfg, threads): (i, cfg) for i, cfg in todo
        }
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                i, cfg = futures[fut]
                try:
                    finished(i, fut.result())
                except BrokenProcessPool:
                    # A worker died (segfault, out-of-memory kill) and took the pool with it; which log did it is
                    # unknown, so every log it held is rerun below, each in a process of its own.
                    broken.append((i, cfg))
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    if broken:
        _run_isolated(sorted(broken, key=lambda t: t[0]), jobs, threads, ctx, finished)


def _run_isolated(
    todo: list[tuple[int, RunConfig]], jobs: int, threads: int, ctx: object, finished: Callable[[int, LogResult], None]
) -> None:
    """Run each log in a one-process pool of its own, `jobs` at a time, so a crash is pinned on its log."""

    def one(cfg: RunConfig) -> LogResult:
        with ProcessPoolExecutor(
            max_workers=1, mp_context=ctx, initializer=_init_local_worker, initargs=(threads,)
        ) as p:  # type: ignore[arg-type]
            try:
                return p.submit(run_one, cfg, threads).result()
            except BrokenProcessPool:
                return _crashed(cfg, "its worker process died (crashed, or killed for lack of memory)")

    with ThreadPoolExecutor(max_workers=jobs) as tp:
        futures = {tp.submit(one, cfg): i for i, cfg in todo}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                finished(futures[fut], fut.result())


def _import_ray():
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
) -> None:
    """Run one Ray task per log (joining the cluster at `address`, or a local one); at most `jobs` in flight."""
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
            msg = f"cannot start or join {where}: {_one_line(str(err))[:300]}"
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
            done, _ = ray.wait(list(inflight), num_returns=1)
            for ref in done:
                i, cfg = inflight.pop(ref)
                try:
                    res = ray.get(ref)
                except Exception as err:  # noqa: BLE001 - the task's worker or node died; the others go on
                    res = _crashed(cfg, f"its Ray task failed ({type(err).__name__}: {_one_line(str(err))[:200]})")
                finished(i, res)
    except BaseException:
        for ref in inflight:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()


def exit_status(results: Iterable[LogResult]) -> int:
    """Return the batch's exit status: 1 if any log failed, else 3 if any was damaged, else 0."""
    statuses = {r.status for r in results}
    if "failed" in statuses:
        return EXIT_FAILED
    if "damaged" in statuses:
        return EXIT_DAMAGED
    return 0


def format_table(results: Sequence[LogResult]) -> str:
    """Return the results as an aligned text table: log, status, frames, detections, seconds, reason."""
    rows = [("log", "status", "frames", "detections", "seconds", "reason")]
    for shown, r in zip(_display_names([Path(r.input) for r in results]), results, strict=True):
        ran = r.status in ("done", "damaged")
        rows.append(
            (
                shown,
                r.status,
                str(r.frames) if ran else "-",
                str(r.detections) if ran else "-",
                f"{r.seconds:.1f}" if r.status != "skipped" else "-",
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
    lines.append(", ".join(f"{counts[s]} {s}" for s in STATUSES if counts[s]) + f" of {len(results)} logs")
    return "\n".join(lines)


# -- command line -------------------------------------------------------------------------------------------------------


def add_batch_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the `batch` subcommand (with every per-log option of `pedlog run`) to cli's subparsers."""
    from pedlog.cli import _add_run_options
    from pedlog.cmdline import positive_int

    p = sub.add_parser("batch", help="run over many logs in parallel (local processes or Ray)")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help=".mcap files, folders (searched recursively) or globs")
    p.add_argument(
        "-o",
        "--output-dir",
        type=Path,
        required=True,
        metavar="OUTDIR",
        help="where OUTDIR/<stem>.annotated.mcap go (created if missing)",
    )
    p.add_argument("--engine", choices=ENGINES, default="local", help="local processes (default) or Ray tasks")
    p.add_argument("--jobs", type=positive_int, metavar="N", help="logs at once (default: cores // --threads)")
    p.add_argument(
        "--threads",
        type=positive_int,
        metavar="N",
        help="detector threads per log (default: local cores // jobs; ray 1)",
    )
    p.add_argument("--ray-address", metavar="ADDR", help="join this Ray cluster (default: start a local one)")
    p.add_argument("--rerun-save-dir", type=Path, metavar="DIR", help="also save OUTDIR-named .rrd recordings here")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.add_argument("--summary-json", type=Path, metavar="PATH", help="also write every log's result as JSON")
    _add_run_options(p)
    return p


def run_config_from_args(args: argparse.Namespace, command_line: str) -> RunConfig:
    """Return the per-log options of a parsed `batch` command as a RunConfig template (input/output unset)."""
    from pedlog.cmdline import verifier_choice
    from pedlog.pipeline import RunConfig

    return RunConfig(
        input=Path(),
        output=Path(),
        force=args.force,
        topics=args.topics,
        camera_height=args.camera_height,
        camera_pitch_deg=args.camera_pitch,
        camera_roll_deg=args.camera_roll,
        camera_file=args.camera_file.resolve() if args.camera_file else None,
        fx=args.fx,
        fy=args.fy,
        cx=args.cx,
        cy=args.cy,
        ground_frame=args.ground_frame,
        detector_threshold=args.detector_threshold,
        model=args.model.resolve() if args.model else None,
        verifier=verifier_choice(args),
        min_height_px=args.min_height,
        max_frames=args.max_frames,
        time_source=args.time_source,
        chunk_size=args.chunk_size,
        compression=args.compression,
        range_event_m=args.range_event,
        ttc_event_s=args.ttc_event,
        rerun_connect=args.rerun_connect,
        rerun_web_host=args.rerun_web_host,
        rerun_thin=args.rerun_thin,
        command_line=command_line,
    )


def run_batch_command(args: argparse.Namespace) -> int:
    """Run `pedlog batch` from parsed arguments; print progress and the results table; return the exit status."""
    # One viewer or one .rrd cannot take many logs at once; --rerun-connect can (each log is its own recording).
    for flag, value in (
        ("--rerun-save", args.rerun_save),
        ("--rerun-spawn", args.rerun_spawn),
        ("--rerun-web", args.rerun_web),
    ):
        if value:
            hint = "; use --rerun-save-dir DIR for one .rrd per log" if flag == "--rerun-save" else ""
            msg = f"pedlog batch: {flag} is for a single log (pedlog run){hint}"
            raise UsageError(msg)
    outdir: Path = args.output_dir
    if outdir.exists() and not outdir.is_dir():
        msg = f"{outdir}: exists and is not a folder; give a folder for -o"
        raise OutputError(msg)
    logs = discover_logs(args.inputs, exclude=outdir)
    for d in (outdir, args.rerun_save_dir):
        if d is None:
            continue
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            msg = f"{d}: cannot create the folder: {err.strerror or err}"
            raise OutputError(msg) from err
    base = run_config_from_args(args, shlex.join(["pedlog", *sys.argv[1:]]))
    cfgs = plan(logs, outdir, base, args.rerun_save_dir)

    def progress(line: str) -> None:
        if not args.quiet:
            print(line, file=sys.stderr, flush=True)

    try:
        results = run_batch(
            cfgs,
            engine=args.engine,
            jobs=args.jobs,
            threads=args.threads,
            ray_address=args.ray_address,
            progress=progress,
        )
    except KeyboardInterrupt:
        msg = (
            "pedlog: interrupted; the logs reported done above have complete outputs, the others none: "
            "run the same command again to do the rest"
        )
        print(msg, file=sys.stderr)
        return EXIT_INTERRUPTED
    print(format_table(results), flush=True)
    if args.summary_json:
        args.summary_json.write_text(json.dumps([asdict(r) for r in results], indent=2))
    return exit_status(results)
