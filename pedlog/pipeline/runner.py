"""Wire the stages: log in -> frames -> detections -> ranges -> tracks -> smoothed ranges -> annotated log and rerun.

run() only orders the work: the cameras are set up (pedlog.pipeline.cameras), the log comes as a typed stream of
items (pedlog.pipeline.stream), each frame goes through the stages (pedlog.pipeline.frames), and the outputs are
opened and finished by pedlog.pipeline.outputs.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from pedlog.cores import available_cores
from pedlog.errors import InputError
from pedlog.io.limits import DETECT_PIXELS, MAX_PIXELS
from pedlog.io.pixels import STDERR_LOCK
from pedlog.io.rosbag2 import resolve_log
from pedlog.io.sink import OutputLog, chunk_copy_supported
from pedlog.io.source import LogSource
from pedlog.paths import check_input_path, check_outputs, hold_outputs
from pedlog.perception import search
from pedlog.perception.detector import Detector
from pedlog.pipeline import outputs
from pedlog.pipeline.cameras import CameraRun, open_cameras
from pedlog.pipeline.clock import Clock, NoClock
from pedlog.pipeline.config import RunConfig, RunSummary
from pedlog.pipeline.detecting import Ahead, DetectorPool, ahead
from pedlog.pipeline.frames import FrameStages
from pedlog.pipeline.stream import CameraFrame, CopyChunk, CopyMessage, Notice, Selection, SkippedFrame, StreamItem, stream


def run(cfg: RunConfig, *, detectors: Callable[[RunConfig, int], list[Detector]] | None = None) -> RunSummary:
    """Process one log end to end and return what happened; raises PedlogError for a user's mistake.

    The run takes its detectors (one per detection worker) from `detectors(cfg, workers)` (default: load_detectors),
    after the input and the cameras are checked; a process that runs many logs (pedlog batch's workers) passes one
    that reuses the detectors it loaded for an earlier log with the same detector_options, so that it loads its models
    once.
    """
    cfg.check()
    check_input_path(cfg.input)
    log = resolve_log(cfg.input)  # a rosbag2 folder's one .mcap: the file that no output may be
    outs = {"output log": cfg.output, "rerun recording": cfg.rerun_save}
    check_outputs(outs, [log], force=cfg.force)
    # Held from here to the end: a second run on one of these names refuses before any work (pedlog.paths).
    with hold_outputs(outs):
        return _run(cfg, log, detectors or load_detectors)


def load_detectors(cfg: RunConfig, workers: int) -> list[Detector]:
    """Load the detectors of `workers` detection workers for a run of cfg: its model, verifier, threshold and smallest
    height; single-threaded when there are several (pedlog.pipeline.detecting says why)."""
    return [
        Detector(cfg.model, threshold=cfg.detector_threshold, min_height_px=cfg.min_height_px,
                 threads=1 if workers > 1 else cfg.threads, verifier=cfg.verifier,
                 coarse_threshold=None if cfg.full_pyramid else search.COARSE_THRESHOLD)
        for _ in range(workers)
    ]


def detector_options(cfg: RunConfig, workers: int) -> tuple[object, ...]:
    """Return what load_detectors(cfg, workers) depends on: runs with equal options can share their detectors."""
    return (cfg.model, cfg.verifier, cfg.detector_threshold, cfg.min_height_px, cfg.full_pyramid, cfg.threads, workers)


def _run(cfg: RunConfig, log: Path, detectors: Callable[[RunConfig, int], list[Detector]]) -> RunSummary:
    """Run the checked and locked job on `log` (the input's .mcap)."""
    t_start = time.perf_counter()
    clock = cfg.clock if cfg.clock is not None else NoClock()
    say = _progress(cfg.progress)
    with LogSource(log) as src:
        runs = open_cameras(cfg, src)
        loaded = detectors(cfg, detection_workers(cfg.threads, _largest_frame(runs)))
        detector = loaded[0]
        viz = outputs.open_viz(cfg)
        # An indexed input's chunks are copied verbatim (compression "auto": as they are); otherwise every message is
        # copied one by one.
        verbatim = src.indexed and cfg.compression == "auto" and chunk_copy_supported()
        pool = DetectorPool(loaded) if len(loaded) > 1 else None
        try:
            with outputs.open_output(cfg, src, runs, verbatim) as out:
                stale = str(out.stale_temp) if out.stale_temp is not None else None
                if verbatim:
                    out.declare_input(*src.declared_records())
                stages = FrameStages(detector, out, outputs.add_channels(out, runs), viz, clock, say, pool)
                kinds = {cid: cr.channel.kind for cid, cr in runs.items()}
                selection = _selection(cfg, src, say)
                items = stream(src, kinds, chunks=verbatim, selection=selection,
                               time_source=cfg.time_source, prefetch=cfg.prefetch, clock=clock)
                tick = _ticker(cfg.frame_progress, expected_frames(src, runs, selection))
                # closing(): an error in the loop stops the read-ahead thread at once, not when garbage is collected.
                with contextlib.closing(items), clock.loop():
                    copied = _dispatch(items, runs, stages, out, clock, say, tick)
                    if viz is not None and not cfg.rerun_web:
                        # Before the output log is renamed into place: a recording that fails fails the run.
                        with clock("rerun_close"):  # waiting for the rerun process to finish the recording
                            viz.close()
                summary = _summary(cfg, src, runs, copied, time.perf_counter() - t_start, clock, stale)
                outputs.finish_output(out, src, cfg, detector, runs, summary)
            if viz is not None and cfg.rerun_web:
                outputs.serve_until_interrupted(viz, say)
                viz.close()
        finally:
            if pool is not None:
                pool.close()
            if viz is not None:
                viz.abort()  # after close(), nothing; otherwise the recording is discarded with the output log
    return summary


def detection_workers(threads: int | None, frame_pixels: int = MAX_PIXELS) -> int:
    """Return how many frames to detect at once: `threads` (--threads), else every core this process may use, but
    no more frames of `frame_pixels` than DETECT_PIXELS holds (each worker's memory grows with its frames)."""
    if threads is not None:
        return max(1, threads)
    return max(1, min(available_cores(), DETECT_PIXELS // max(1, frame_pixels)))


def _largest_frame(runs: dict[int, CameraRun]) -> int:
    """Return the pixels of the largest camera's frames by its calibration (MAX_PIXELS when any size is unknown)."""
    sizes = [cr.camera.width * cr.camera.height if cr.camera is not None else 0 for cr in runs.values()]
    return MAX_PIXELS if not sizes or min(sizes) <= 0 else min(max(sizes), MAX_PIXELS)


def _selection(cfg: RunConfig, src: LogSource, say: Callable[[str], None]) -> Selection:
    """Turn --start / --end (seconds from the log's first message) into log times; refuse a start past the log's end."""
    if cfg.start_s is None and cfg.end_s is None:
        return Selection(every=cfg.every, max_frames=cfg.max_frames)
    used = [c for c in src.channels() if c.message_count]
    first = min((c.first_log_time for c in used), default=0)
    span_s = (max((c.last_log_time for c in used), default=0) - first) * 1e-9
    if cfg.start_s is not None and cfg.start_s > span_s:
        msg = (
            f"{cfg.input}: --start {cfg.start_s:g} s is past the log's end (its messages span {span_s:.3f} s); "
            "give a smaller --start"
        )
        raise InputError(msg)
    if cfg.end_s is not None and cfg.end_s > span_s:
        say(f"pedlog: warning: --end {cfg.end_s:g} s is past the log's end ({span_s:.3f} s); processing to the end")
    return Selection(
        start_ns=first + round(cfg.start_s * 1e9) if cfg.start_s is not None else None,
        end_ns=first + round(cfg.end_s * 1e9) if cfg.end_s is not None else None,
        every=cfg.every, max_frames=cfg.max_frames,
    )


def _dispatch(
    items: Iterable[StreamItem], runs: dict[int, CameraRun], stages: FrameStages, out: OutputLog, clock: Clock,
    say: Callable[[str], None], tick: Callable[[], None],
) -> int:
    """Send each item where it goes; return the number of input messages copied.

    With a detector pool, frames are started ahead (pedlog.pipeline.detecting.ahead) and reach the stages in order.
    """
    copied = 0
    if stages.pool is None:
        paired: Iterable[tuple[StreamItem, Ahead | None]] = ((item, None) for item in items)
    else:
        paired = ahead(items, lambda f: stages.start(runs[f.channel_id], f), stages.pool.workers)
    for item, started in paired:
        match item:
            case CameraFrame():
                stages(runs[item.channel_id], item, started)
                clock.frame_done()
                tick()
            case CopyMessage():
                with clock("write"):
                    out.copy_message(item.channel, item.message, item.schema)
                copied += 1
            case CopyChunk():
                with clock("write"):
                    out.copy_chunk(item.chunk)
                copied += item.chunk.message_count
            case SkippedFrame():
                runs[item.channel_id].skipped[item.reason] += 1
                tick()
            case Notice():
                say(item.line)
    return copied


def expected_frames(src: LogSource, runs: dict[int, CameraRun], sel: Selection) -> int | None:
    """Return how many camera messages the run will take, from the index's counts; None where it has none.

    Exact for the whole log, --every and --max-frames; with --start / --end the messages in the range are estimated
    from each camera's count and span (an even rate), as the index gives no count per time range.
    """
    channels = {c.channel_id: c for c in src.channels()}
    if any(cid not in channels for cid in runs):
        return None
    total = 0
    for cid in runs:
        ch = channels[cid]
        n = ch.message_count
        if n and (sel.start_ns is not None or sel.end_ns is not None):
            lo = max(ch.first_log_time, sel.start_ns if sel.start_ns is not None else ch.first_log_time)
            hi = min(ch.last_log_time + 1, sel.end_ns if sel.end_ns is not None else ch.last_log_time + 1)
            n = round(n * max(0, hi - lo) / (ch.last_log_time + 1 - ch.first_log_time))
        n = -(-n // sel.every)  # the first of every `every` in the range
        total += n if sel.max_frames is None else min(n, sel.max_frames)
    return total


def _ticker(report: Callable[[int, int | None], None] | None, total: int | None) -> Callable[[], None]:
    """Return what the loop calls after each camera message it takes: counts them and tells `report` (from the start)."""
    if report is None:
        return lambda: None
    done = 0

    def tick() -> None:
        nonlocal done
        done += 1
        with STDERR_LOCK:  # a bar on stderr: not while the decoding thread has pointed fd 2 at /dev/null
            # An estimated total (--start / --end) may be passed: the count is then the total, not over 100%.
            report(done, None if total is None else max(total, done))

    with STDERR_LOCK:
        report(0, total)
    return tick


def _progress(user_say: Callable[[str], None] | None) -> Callable[[str], None]:
    """Return the run's progress printer: the user's, or nothing."""
    if user_say is None:
        return lambda _line: None

    def say(line: str) -> None:
        with STDERR_LOCK:  # not while the decoding thread has pointed fd 2 at /dev/null
            user_say(line)

    return say


def _summary(
    cfg: RunConfig, src: LogSource, runs: dict[int, CameraRun], copied: int, seconds: float, clock: Clock, stale: str | None
) -> RunSummary:
    """Return what the run did, per camera, with the clock's figures."""
    return RunSummary(
        input=str(cfg.input),
        output=str(cfg.output),
        frames={cr.channel.topic: cr.frames for cr in runs.values()},
        detections={cr.channel.topic: cr.detections for cr in runs.values()},
        skipped={cr.channel.topic: dict(cr.skipped) for cr in runs.values() if cr.skipped},
        messages_copied=copied,
        events=[e for cr in runs.values() for e in cr.events.summary],
        damage=src.damage,
        seconds=seconds,
        stage_seconds=dict(clock.totals),
        loop_seconds=clock.loop_seconds,
        loop_cpu_seconds=clock.loop_cpu_seconds,
        first_frame_seconds=clock.first_frame_seconds,
        removed_stale_temp=stale,
    )
