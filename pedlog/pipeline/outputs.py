"""Where a run's results go: the output log (its options, channels and metadata record) and the rerun sinks."""

from __future__ import annotations

import json
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from typing import Protocol

from pedlog.io.sink import OutputLog
from pedlog.io.source import LogSource
from pedlog.perception.detector import Detector
from pedlog.pipeline.cameras import CameraRun
from pedlog.pipeline.config import RunConfig, RunSummary
from pedlog.review import annotate
from pedlog.types import Detections, Frame
from pedlog.version import __version__


class Viz(Protocol):
    """A rerun sink: pedlog.review.viz.RerunSink, or RerunProcess running one in a child process."""

    web_url: str | None

    def log_frame(self, frame: Frame, dets: Detections, time_ns: int, events: Sequence[dict] = ()) -> None:
        """Log one processed frame and the events that fired on it."""
        ...

    def close(self) -> None:
        """Finish the recording (and fail the run if it cannot be finished)."""
        ...

    def abort(self) -> None:
        """Discard the recording, unless it was closed."""
        ...


def open_output(cfg: RunConfig, src: LogSource, runs: dict[int, CameraRun], verbatim: bool) -> OutputLog:
    """Return the output log (not yet entered); with `verbatim` the input's chunks are copied as they are."""
    # pedlog's own JSON and protobuf channels then go into lz4 chunks of their own.
    return OutputLog(
        cfg.output, force=cfg.force, input_path=cfg.input, chunk_size=cfg.chunk_size,
        compression="lz4" if verbatim else cfg.compression, image_payload=_payload_kind(runs), profile=src.profile,
    )


def _payload_kind(runs: dict[int, CameraRun]) -> str:
    """Tell the sink whether the bulk of the log is already-compressed images (then chunks are not compressed)."""
    encoded = ("compressed_image", "compressed_video")
    return "compressed" if all(cr.channel.kind in encoded for cr in runs.values()) else "raw"


def add_channels(out: OutputLog, runs: dict[int, CameraRun]) -> int:
    """Add pedlog's channels for each camera (into its out_ids) and the shared events channel; return the latter's id."""
    ann_name, ann_schema = annotate.image_annotations_schema()
    for cr in runs.values():
        # The sink registers each schema once.
        topic = cr.channel.topic
        meta = {"image_topic": topic}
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
    return out.add_channel(
        annotate.EVENTS_TOPIC, "json", annotate.EVENT, "jsonschema", annotate.load_schema(annotate.EVENT)
    )


def finish_output(
    out: OutputLog, src: LogSource, cfg: RunConfig, detector: Detector, runs: dict[int, CameraRun], summary: RunSummary
) -> None:
    """Copy the input's attachments and metadata records, then add pedlog's own metadata record."""
    # After the messages; readers find them by index.
    for att in src.attachments():
        out.add_attachment(att)
    for meta in src.metadata():
        out.add_metadata(meta.name, meta.metadata)
    out.add_metadata("pedlog", _metadata(cfg, detector, runs, summary))


def _metadata(cfg: RunConfig, detector: Detector, runs: dict[int, CameraRun], summary: RunSummary) -> dict[str, str]:
    """Build the metadata record: version, model, camera parameters used, command line, events, skips."""
    cams = {
        cr.channel.topic: {
            "camera": asdict(cr.camera) if cr.camera else None,
            "mounting": asdict(cr.mounting) if cr.mounting else None,
        }
        for cr in runs.values()
    }
    return {
        "pedlog_version": __version__,
        "model_name": detector.name,
        "model_sha256": detector.sha256,
        "detector_threshold": str(detector.threshold),
        "verifier_sha256": detector.verifier.sha256 if detector.verifier is not None else "",
        "detector_search": "full pyramid" if detector.coarse_threshold is None else "coarse to fine",
        # What the reported scores are of (the calibration belongs to it): pedlog.perception.contract SCORE_SOURCES.
        "detector_score": "refined" if detector.rescore else "window",
        "time_source": cfg.time_source,
        "options_sha256": cfg.options_digest(),  # a batch resumes an output only when its options are the same
        "cameras": json.dumps(cams, default=float),
        "command_line": cfg.command_line or shlex.join(sys.argv),
        "events": json.dumps(summary.events),
        "skipped": json.dumps(summary.skipped),
        "damage": summary.damage or "",
    }


def open_viz(cfg: RunConfig) -> Viz | None:
    """Open the rerun sinks the run asked for, or return None."""
    if not (cfg.rerun_save or cfg.rerun_spawn or cfg.rerun_connect or cfg.rerun_web):
        return None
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


def serve_until_interrupted(viz: Viz, say: Callable[[str], None]) -> None:
    """Keep the web viewer up after the output is complete, until Ctrl-C (the viewer dies with the process)."""
    say(f"rerun web viewer at {getattr(viz, 'web_url', '?')}; the output is written; press Ctrl-C to stop serving")
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
