"""Wire the stages: log in -> frames -> detections -> ranges -> tracks -> smoothed ranges -> annotated log and rerun.

The only module that imports every stage. Everything here is orchestration: which calibration and mounting apply to
which camera, what to count when a frame is skipped, and the order in which records reach the output.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import shlex
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TypeVar

from pedlog import __version__
from pedlog.io import decode
from pedlog.perception import geometry
from pedlog.review import annotate
from pedlog.perception.detector import Detector
from pedlog.errors import CalibrationError, DecodeError, InputError, OutputError, UsageError
from pedlog.pipeline.prefetch import Prefetcher
from pedlog.paths import check_output_path, same_file
from pedlog.io.sink import OutputLog, chunk_copy_supported
from pedlog.tracking.smoothing import RangeSmoother
from pedlog.io.source import CameraChannel, LogSource, RawChunk
from pedlog.tracking.events import EventDetector
from pedlog.tracking.tracker import Tracker
from pedlog.types import CameraModel, Detections, Frame, Mounting, Transform

TIME_SOURCES = ("log", "publish", "header")
T = TypeVar("T")


class StageClock:
    """Add up wall time per stage (read, decode, detect, geometry, track, write, rerun) for the run's summary."""

    def __init__(self) -> None:
        self.totals: dict[str, float] = {}

    def add(self, stage: str, seconds: float) -> None:
        """Charge `seconds` to `stage`."""
        self.totals[stage] = self.totals.get(stage, 0.0) + seconds

    @contextlib.contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(stage, time.perf_counter() - t0)

    def iterate(self, stage: str, items: Iterable[T]) -> Iterator[T]:
        """Yield from `items`, charging the time spent producing each one to `stage`."""
        it = iter(items)
        while True:
            t0 = time.perf_counter()
            try:
                item = next(it)
            except StopIteration:
                return
            finally:
                self.add(stage, time.perf_counter() - t0)
            yield item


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
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    ground_frame: str = "base_footprint"
    detector_threshold: float | None = None  # None: the model's operating point (its metadata), see cli.py
    model: Path | None = None
    verifier: Path | str | None = "auto"  # "auto": the shipped verifier with the shipped model; None: one stage
    min_height_px: float = 50.0
    threads: int | None = None  # onnxruntime intra-op threads (None: all cores); batch sets it per worker
    max_frames: int | None = None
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


@dataclass
class CameraRun:
    """Per-camera state of one run: its geometry, its tracker and filter, its output channels and counters."""

    channel: CameraChannel
    camera: CameraModel | None
    mounting: Mounting | None
    tracker: Tracker
    smoother: RangeSmoother
    events: EventDetector
    out_ids: dict[str, int] = field(default_factory=dict)
    frames: int = 0
    detections: int = 0
    skipped: Counter[str] = field(default_factory=Counter)
    last_time: int | None = None

    feet_rows: Callable[[float], tuple[float, float]] | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        # One partial per camera: the detector caches its row bands per (equal) constraint.
        if self.camera is not None and self.mounting is not None:
            self.feet_rows = functools.partial(geometry.feet_rows, self.camera, self.mounting)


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
    stage_seconds: dict[str, float] = field(default_factory=dict)  # read and decode overlap the rest when read ahead
    loop_seconds: float = 0.0  # wall time of the message loop: the run without start-up and finishing
    loop_cpu_seconds: float = 0.0  # CPU time of the process (all its threads) during the message loop
    removed_stale_temp: str | None = None  # a temporary file left by a killed run, removed by this one

    def to_json(self) -> str:
        """Return the summary as JSON."""
        return json.dumps(asdict(self), indent=2)


def _camera_for(cfg: RunConfig, src: LogSource, cam: CameraChannel, decoder: decode.MessageDecoder) -> CameraModel | None:
    """Pick the intrinsics: flags, then the camera file, then the log's calibration channel."""
    flags = (cfg.fx, cfg.fy, cfg.cx, cfg.cy)
    if any(v is not None for v in flags):
        if any(v is None for v in flags):
            msg = "--fx, --fy, --cx and --cy must be given together"
            raise UsageError(msg)
        return CameraModel(0, 0, cfg.fx, cfg.fy, cfg.cx, cfg.cy, frame_id=cam.frame_id, source="--fx/--fy/--cx/--cy")
    if cfg.camera_file is not None:
        model, _ = geometry.load_camera_file(cfg.camera_file)
        if model is not None:
            return model
    if cam.calibration_topic is None:
        return None
    first = src.first_message(cam.calibration_topic)
    if first is None:
        return None
    schema, channel, message = first
    obj = decoder.decode(schema, channel, message.data)
    model = decode.camera_from(obj, schema.name if schema else "", cam.calibration_topic)
    problem = model.problem()
    if problem:
        msg = (
            f"{cfg.input}: calibration on {cam.calibration_topic} is unusable: {problem}; "
            "give the intrinsics with --fx --fy --cx --cy or --camera-file"
        )
        raise CalibrationError(msg)
    return model


def _static_transforms(src: LogSource, decoder: decode.MessageDecoder) -> list[Transform]:
    """Collect every transform on /tf_static (they are few, and latched at the start of a recording)."""
    out: list[Transform] = []
    for ch in src.channels():
        if ch.kind == "tf" and ch.topic.endswith("tf_static"):
            for schema, channel, message in src.topic_messages(ch.topic):
                obj = decoder.decode(schema, channel, message.data)
                out.extend(decode.transforms_from(obj, schema.name if schema else "", static=True))
    return out


def _mounting_for(cfg: RunConfig, cam: CameraChannel, frame_id: str, tfs: list[Transform]) -> Mounting:
    """Pick the mounting: flags, then the camera file, then /tf_static from the ground frame to the camera."""
    file_mount = geometry.load_camera_file(cfg.camera_file)[1] if cfg.camera_file is not None else None
    tf_mount = geometry.mounting_from_transforms(tfs, cfg.ground_frame, frame_id) if tfs and frame_id else None
    return geometry.resolve_mounting(
        height_m=cfg.camera_height, pitch_deg=cfg.camera_pitch_deg, roll_deg=cfg.camera_roll_deg,
        file_mounting=file_mount, tf_mounting=tf_mount, what=f"camera {cam.topic} of {cfg.input}",
    )


def _register_outputs(out: OutputLog, cr: CameraRun) -> None:
    """Add pedlog's channels for one camera (the sink registers each schema once)."""
    topic = cr.channel.topic
    meta = {"image_topic": topic}
    ann_name, ann_schema = annotate.image_annotations_schema()
    cr.out_ids["pedestrians"] = out.add_channel(
        annotate.output_topic(topic, "pedestrians"), "json", annotate.PEDESTRIAN_ARRAY, "jsonschema",
        annotate.load_schema(annotate.PEDESTRIAN_ARRAY), meta,
    )
    cr.out_ids["annotations"] = out.add_channel(
        annotate.output_topic(topic, "annotations"), "protobuf", ann_name, "protobuf", ann_schema, meta
    )
    cr.out_ids["ranges"] = out.add_channel(
        annotate.output_topic(topic, "ranges"), "json", annotate.TRACK_RANGES, "jsonschema",
        annotate.load_schema(annotate.TRACK_RANGES), meta,
    )


def _try_decode(decoder: decode.MessageDecoder, kind: str, schema, channel, message) -> Frame | str:
    """Decode one image message: the Frame, or why it cannot be decoded (a DecodeError's one line)."""
    try:
        obj = decoder.decode(schema, channel, message.data)
        return decode.frame_from(kind, obj, channel.topic, message.log_time, message.publish_time, 0)
    except DecodeError as err:
        return str(err)


def _messages_with_frames(
    cfg: RunConfig, src: LogSource, decoder: decode.MessageDecoder, runs: dict[int, CameraRun], clock: StageClock,
    chunks: bool,
) -> Iterator[tuple[RawChunk | tuple[object, object, object], Frame | str | None]]:
    """Yield every message of the log with its decoded frame (or why not), None for messages not decoded.

    With `chunks`, each input chunk comes first as a RawChunk (with None), for the output to copy verbatim.
    With cfg.prefetch, reading and decoding run ahead on a worker thread (pedlog.pipeline.prefetch); the decoder is then used
    only there. A camera message past --max-frames is not decoded (the caller decodes it inline if it still needs a
    frame, which happens only when frames were skipped for their timestamps).
    """
    kinds = {cid: cr.channel.kind for cid, cr in runs.items()}
    attempts: Counter[int] = Counter()
    items = src.messages_and_chunks() if chunks else src.messages()

    def work(item: RawChunk | tuple[object, object, object]) -> Frame | str | None:
        if isinstance(item, RawChunk):
            return None
        schema, channel, message = item
        kind = kinds.get(channel.id)  # type: ignore[attr-defined]
        if kind is None or (cfg.max_frames is not None and attempts[channel.id] >= cfg.max_frames):  # type: ignore[attr-defined]
            return None
        attempts[channel.id] += 1  # type: ignore[attr-defined]
        return _try_decode(decoder, kind, schema, channel, message)

    # Reading ahead pays only where there is decoding to overlap; otherwise the thread hand-off is pure overhead.
    if cfg.prefetch <= 0 or not kinds or cfg.max_frames == 0:
        for item in clock.iterate("read", items):
            with clock("decode"):
                result = work(item)
            yield item, result
        return
    with Prefetcher(items, work, depth=cfg.prefetch) as pre:
        try:
            yield from pre
        finally:
            # Worker time, overlapping the network's: charged to read and decode as the inline path charges it.
            clock.add("read", pre.read_seconds)
            clock.add("decode", pre.work_seconds)


def _process(frame: Frame, cr: CameraRun, detector: Detector, clock: StageClock, t: int) -> Detections:
    """Run detection, range, tracking and smoothing on one frame."""
    with clock("detect"):
        dets = detector.detect(frame.image, cr.feet_rows)
    with clock("geometry"):
        if cr.camera is not None and cr.mounting is not None:
            dets = geometry.estimate_range(dets, cr.camera, cr.mounting, (frame.image.shape[1], frame.image.shape[0]))
    with clock("track"):
        dets = cr.tracker.update(dets, t)
        cr.smoother.drop(cr.tracker.removed_ids)  # keep the filters in step with the tracks
        dets = cr.smoother.update(dets, t)
    return dets


def run(cfg: RunConfig) -> RunSummary:
    """Process one log end to end and return what happened; raises PedlogError for a user's mistake."""
    if cfg.time_source not in TIME_SOURCES:
        msg = f"--time-source must be one of {', '.join(TIME_SOURCES)}, not {cfg.time_source!r}"
        raise UsageError(msg)
    t_start = time.perf_counter()
    user_say = cfg.progress or (lambda _s: None)

    def say(line: str) -> None:
        with decode.STDERR_LOCK:  # not while the decoding thread has pointed fd 2 at /dev/null
            user_say(line)

    decoder = decode.MessageDecoder()
    with LogSource(cfg.input) as src:
        cams = src.cameras(cfg.topics)
        if not cams:
            msg = f"{cfg.input}: no camera channels (sensor_msgs Image/CompressedImage or foxglove RawImage/CompressedImage) found; see `pedlog info {cfg.input}`"
            raise InputError(msg)
        tfs = _static_transforms(src, decoder)
        runs: dict[int, CameraRun] = {}
        for cam in cams:
            model = _camera_for(cfg, src, cam, decoder)
            if model is None:
                msg = (
                    f"{cfg.input}: camera channel {cam.topic} has no calibration (no camera_info / calibration channel "
                    "found); give --fx --fy --cx --cy or --camera-file"
                )
                raise CalibrationError(msg)
            mounting = _mounting_for(cfg, cam, cam.frame_id or model.frame_id, tfs)
            runs[cam.channel_id] = CameraRun(
                cam, model, mounting, Tracker(), RangeSmoother(),
                EventDetector(range_threshold_m=cfg.range_event_m, ttc_threshold_s=cfg.ttc_event_s),
            )
        detector = Detector(
            cfg.model, threshold=cfg.detector_threshold, min_height_px=cfg.min_height_px, threads=cfg.threads,
            verifier=cfg.verifier,
        )
        viz = _open_viz(cfg)
        clock = StageClock()
        inline_decoder = decode.MessageDecoder()  # the main thread's own: `decoder` may be busy on the worker
        copied = 0
        # An indexed input's chunks are copied verbatim (compression "auto": as they are); pedlog's own JSON and
        # protobuf channels then go into lz4 chunks of their own. Otherwise every message is copied one by one.
        verbatim = src.indexed and cfg.compression == "auto" and chunk_copy_supported()
        try:
            with contextlib.ExitStack() as stack, OutputLog(
                cfg.output, force=cfg.force, input_path=cfg.input, chunk_size=cfg.chunk_size,
                compression="lz4" if verbatim else cfg.compression, image_payload=_payload_kind(cams),
                profile=src.profile,
            ) as out:
                stale = str(out.stale_temp) if out.stale_temp is not None else None
                if verbatim:
                    out.declare_input(*src.declared_records())
                for cr in runs.values():
                    _register_outputs(out, cr)
                events_id = out.add_channel(
                    annotate.EVENTS_TOPIC, "json", annotate.EVENT, "jsonschema", annotate.load_schema(annotate.EVENT)
                )
                # closing(): an error in this loop stops the read-ahead thread at once, not when garbage is collected.
                stream = contextlib.closing(_messages_with_frames(cfg, src, decoder, runs, clock, verbatim))
                t_loop, cpu_loop = time.perf_counter(), time.process_time()
                for item, decoded in stack.enter_context(stream):
                    if isinstance(item, RawChunk):
                        with clock("write"):
                            out.copy_chunk(item)
                        copied += item.message_count
                        continue
                    schema, channel, message = item
                    if not verbatim:
                        with clock("write"):
                            out.copy_message(channel, message, schema)
                        copied += 1
                    cr = runs.get(channel.id)
                    if cr is None or (cfg.max_frames is not None and cr.frames >= cfg.max_frames):
                        continue
                    if decoded is None:  # past the worker's --max-frames count: decode here (see the generator)
                        with clock("decode"):
                            decoded = _try_decode(inline_decoder, cr.channel.kind, schema, channel, message)
                    if isinstance(decoded, str):
                        cr.skipped[decoded] += 1
                        continue
                    frame = dataclasses.replace(decoded, index=cr.frames)
                    t = frame.time(cfg.time_source)
                    if cr.last_time is not None and t <= cr.last_time:
                        cr.skipped[f"{channel.topic}: {cfg.time_source} time did not advance (went backwards or repeated)"] += 1
                        continue
                    cr.last_time = t
                    dets = _process(frame, cr, detector, clock, t)
                    cr.frames += 1
                    cr.detections += len(dets)
                    lt, pt = message.log_time, message.publish_time
                    with clock("write"):
                        out.write(cr.out_ids["pedestrians"], lt, pt, annotate.encode_json(annotate.pedestrian_array(frame, dets, t)))
                        out.write(cr.out_ids["annotations"], lt, pt, annotate.image_annotations(frame, dets, t))
                        out.write(cr.out_ids["ranges"], lt, pt, annotate.range_series(frame, dets, t))
                        for ev in cr.events.update(frame, dets, t):
                            out.write(events_id, lt, pt, annotate.encode_json(ev))
                    if viz is not None:
                        with clock("rerun"):
                            viz.log_frame(frame, dets, t)
                    if cr.frames % 50 == 0:
                        say(f"{channel.topic}: {cr.frames} frames")
                if viz is not None and not cfg.rerun_web:
                    # Before the output log is renamed into place: a recording that fails fails the run.
                    with clock("rerun_close"):  # waiting for the rerun process to finish the recording
                        viz.close()
                summary = RunSummary(
                    input=str(cfg.input),
                    output=str(cfg.output),
                    frames={cr.channel.topic: cr.frames for cr in runs.values()},
                    detections={cr.channel.topic: cr.detections for cr in runs.values()},
                    skipped={cr.channel.topic: dict(cr.skipped) for cr in runs.values() if cr.skipped},
                    messages_copied=copied,
                    events=[e for cr in runs.values() for e in cr.events.summary],
                    damage=src.damage,
                    seconds=time.perf_counter() - t_start,
                    stage_seconds=clock.totals,
                    loop_seconds=time.perf_counter() - t_loop,
                    loop_cpu_seconds=time.process_time() - cpu_loop,
                    removed_stale_temp=stale,
                )
                # Attachments and metadata records are copied after the messages; readers find them by index.
                for att in src.attachments():
                    out.add_attachment(att)
                for meta in src.metadata():
                    out.add_metadata(meta.name, meta.metadata)
                out.add_metadata("pedlog", _metadata(cfg, detector, runs, summary))
            if viz is not None and cfg.rerun_web:
                _serve_until_interrupted(viz, say)
                viz.close()
        finally:
            if viz is not None:
                viz.abort()  # after close(), nothing; otherwise the recording is discarded with the output log
    return summary


def _serve_until_interrupted(viz: object, say: Callable[[str], None]) -> None:
    """Keep the web viewer up after the output is complete, until Ctrl-C (the viewer dies with the process)."""
    say(f"rerun web viewer at {getattr(viz, 'web_url', '?')}; the output is written; press Ctrl-C to stop serving")
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass


def _payload_kind(cams: list[CameraChannel]) -> str:
    """Tell the sink whether the bulk of the log is already-compressed images (then chunks are not compressed)."""
    return "compressed" if all(c.kind == "compressed_image" for c in cams) else "raw"


def _metadata(cfg: RunConfig, detector: Detector, runs: dict[int, CameraRun], summary: RunSummary) -> dict[str, str]:
    """Build the metadata record: version, model, camera parameters used, command line, events, skips."""
    cams = {
        cr.channel.topic: {"camera": asdict(cr.camera) if cr.camera else None, "mounting": asdict(cr.mounting) if cr.mounting else None}
        for cr in runs.values()
    }
    return {
        "pedlog_version": __version__,
        "model_name": detector.name,
        "model_sha256": detector.sha256,
        "detector_threshold": str(detector.threshold),
        "verifier_sha256": detector.verifier.sha256 if detector.verifier is not None else "",
        "time_source": cfg.time_source,
        "cameras": json.dumps(cams, default=float),
        "command_line": cfg.command_line or shlex.join(sys.argv),
        "events": json.dumps(summary.events),
        "skipped": json.dumps(summary.skipped),
        "damage": summary.damage or "",
    }


def _open_viz(cfg: RunConfig):
    """Open the rerun sinks the run asked for, or return None."""
    if not (cfg.rerun_save or cfg.rerun_spawn or cfg.rerun_connect or cfg.rerun_web):
        return None
    if cfg.rerun_save is not None:
        check_output_path(cfg.rerun_save, force=cfg.force, input_path=cfg.input, what="rerun recording")
        if same_file(cfg.rerun_save, cfg.output):
            msg = f"{cfg.rerun_save}: is also the output log; give the rerun recording a path of its own"
            raise OutputError(msg)
    options = {
        "save": cfg.rerun_save, "spawn": cfg.rerun_spawn, "connect": cfg.rerun_connect, "serve_web": cfg.rerun_web,
        "web_host": cfg.rerun_web_host, "thin": cfg.rerun_thin,
    }
    if cfg.rerun_in_process:
        from pedlog.review.viz import RerunSink

        return RerunSink(**options)
    # rerun's import and its work per frame then run beside the pipeline, not in it (see pedlog.review.viz_process).
    from pedlog.review.viz_process import RerunProcess

    return RerunProcess(**options)
