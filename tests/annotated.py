"""Annotated outputs for the review commands' tests, laid out as pedlog's sink writes them (mcap's Writer, annotate).

Per image topic one pedlog.PedestrianArray per frame, and the events that pedlog.tracking's EventDetector fires on those
frames on /pedlog/events, at the frame's log time, as the pipeline writes them.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
from mcap.writer import Writer

from pedlog.review import annotate
from pedlog.tracking.events import EventDetector
from pedlog.types import Detections, Frame

T0 = 1_700_000_000_000_000_000  # the first frame's log time
DT = 100_000_000  # 10 frames/s


def tracked(track_ids: list[int], confirmed: list[bool], ranges: list[float | None] | None = None,
            ttcs: list[float | None] | None = None, shift: int = 0) -> Detections:
    """Return detections side by side with these track ids (-1: none), confirmed flags, smoothed ranges and TTCs."""
    n = len(track_ids)
    x0 = 10.0 + 2 * shift
    xyxy = np.array([[x0 + 30 * i, 5.0, x0 + 20 + 30 * i, 60.0] for i in range(n)]).reshape(n, 4)
    parts = np.array([[[x0 + 10 + 30 * i, 6.0], [x0 + 5 + 30 * i, 59.0], [x0 + 15 + 30 * i, 59.0]] for i in range(n)])

    def col(values: list[float | None] | None) -> np.ndarray:
        return np.array([np.nan if v is None else v for v in (values or [None] * n)], float)

    return Detections(
        xyxy, np.full(n, 0.8), parts.reshape(n, 3, 2), track_id=np.array(track_ids, np.int64),
        confirmed=np.array(confirmed, bool), range_m=col(ranges), track_range_m=col(ranges), ttc_s=col(ttcs),
    )


def json_channels(writer: Writer) -> Callable[[str, str], int]:
    """Register pedlog's JSON Schemas with a started writer; return channel(topic, schema name) -> channel id.

    Channels are registered on first use, as pedlog's sink registers them.
    """
    ids = {
        name: writer.register_schema(name=name, encoding="jsonschema", data=annotate.load_schema(name))
        for name in annotate.SCHEMA_NAMES
    }
    channels: dict[str, int] = {}

    def channel(topic: str, schema: str) -> int:
        if topic not in channels:
            channels[topic] = writer.register_channel(topic=topic, message_encoding="json", schema_id=ids[schema])
        return channels[topic]

    return channel


def write_output(path: Path, frames: dict[str, list[Detections]], *, range_event_m: float = 10.0,
                 ttc_event_s: float = 2.0) -> list[dict]:
    """Write the annotated MCAP; return the events written (EventDetector's messages, in log-time order)."""
    events = EventDetector(range_event_m, ttc_event_s)
    written: list[dict] = []
    with path.open("wb") as f:
        writer = Writer(f)
        writer.start(profile="", library="pedlog-test")
        channel = json_channels(writer)
        timeline = [
            (T0 + i * DT + k, topic, i, d) for k, (topic, per_frame) in enumerate(frames.items()) for i, d in enumerate(per_frame)
        ]
        for t, topic, i, d in sorted(timeline, key=lambda x: x[0]):
            fr = Frame(topic, np.zeros((64, 128, 3), np.uint8), t, t, t, frame_id="cam", index=i)
            cid = channel(annotate.output_topic(topic, "pedestrians"), annotate.PEDESTRIAN_ARRAY)
            writer.add_message(cid, log_time=t, data=annotate.encode_json(annotate.pedestrian_array(fr, d, t)), publish_time=t)
            for ev in events.update(fr, d, t):
                writer.add_message(channel(annotate.EVENTS_TOPIC, annotate.EVENT), log_time=t,
                                   data=annotate.encode_json(ev), publish_time=t)
                written.append(ev)
        writer.finish()
    return written
