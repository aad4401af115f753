"""Tracks -> output messages: pedlog's JSON messages and foxglove.ImageAnnotations. Pure; no I/O besides reading schemas."""

from __future__ import annotations

import colorsys
import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from google.protobuf.descriptor import FileDescriptor
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from google.protobuf.timestamp_pb2 import Timestamp

from pedlog.types import SCHEMA_VERSION, Detections, Frame

PEDESTRIAN_ARRAY = "pedlog.PedestrianArray"
TRACK_RANGES = "pedlog.TrackRanges"
EVENT = "pedlog.Event"
SCHEMA_NAMES = (PEDESTRIAN_ARRAY, TRACK_RANGES, EVENT)
SCHEMA_ENCODING = "jsonschema"  # MCAP schema encoding of the JSON channels
MESSAGE_ENCODING = "json"

# Where the outputs of one camera go, appended to its image topic; events of all cameras share one topic.
TOPIC_SUFFIXES = {
    "pedestrians": "/pedlog/pedestrians",
    "annotations": "/pedlog/annotations",
    "ranges": "/pedlog/ranges",
}
EVENTS_TOPIC = "/pedlog/events"  # the messages themselves: pedlog.tracking.events

# Untracked and unconfirmed detections are drawn grey so that colour always means "a track you can follow".
GREY = (0.6, 0.6, 0.6)
_GOLDEN = 0.618033988749895


def output_topic(image_topic: str, kind: str) -> str:
    """Return the output topic of one kind ('pedestrians', 'annotations', 'ranges') for an image topic."""
    if kind not in TOPIC_SUFFIXES:
        msg = f"unknown output kind {kind!r} (expected one of {', '.join(TOPIC_SUFFIXES)})"
        raise ValueError(msg)
    return image_topic.rstrip("/") + TOPIC_SUFFIXES[kind]


def load_schema(name: str) -> bytes:
    """Return the JSON Schema bytes of one of pedlog's message schemas (e.g. 'pedlog.PedestrianArray')."""
    if name not in SCHEMA_NAMES:
        msg = f"unknown pedlog schema {name!r} (expected one of {', '.join(SCHEMA_NAMES)})"
        raise ValueError(msg)
    filename = f"{name}.json"
    try:
        return resources.files("pedlog.schemas").joinpath(filename).read_bytes()
    except (ModuleNotFoundError, FileNotFoundError):
        # A plain checkout (tests, editable install without the package-dir mapping): schemas/ sits beside pedlog/.
        return (Path(__file__).resolve().parents[2] / "schemas" / filename).read_bytes()


def encode_json(obj: Any) -> bytes:
    """Serialize a message compactly as UTF-8 JSON; NaN or infinity raise ValueError (they must be None by now)."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False, ensure_ascii=False).encode()


def timestamp(time_ns: int) -> dict[str, int]:
    """Return a foxglove-style {sec, nsec} time from integer nanoseconds."""
    sec, nsec = divmod(int(time_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def image_stamp(frame: Frame) -> int:
    """Return the time to stamp a frame's output messages with: its header stamp, or its log time when it has none.

    Viewers pair annotations with their image by the image's header stamp (Lichtblick's "sync annotations"), whatever
    clock the tracker ran on (--time-source).
    """
    return frame.header_stamp if frame.header_stamp is not None else frame.log_time


def track_color(track_id: int | None, confirmed: bool = True) -> tuple[float, float, float]:
    """Return a stable RGB colour (0..1) for a track id; grey for untracked or unconfirmed detections."""
    if track_id is None or track_id < 0 or not confirmed:
        return GREY
    # Golden-ratio hue steps keep consecutive ids far apart on the colour wheel, and the same id always gets one hue.
    hue = (int(track_id) * _GOLDEN) % 1.0
    return colorsys.hsv_to_rgb(hue, 0.75, 0.95)


def label(track_id: int | None, range_m: float | None) -> str:
    """Return the text drawn beside a pedestrian, e.g. 'id 7  12.3 m'."""
    ident = f"id {track_id}" if track_id is not None else "id -"
    return ident if range_m is None else f"{ident}  {range_m:.1f} m"


def _num(value: Any) -> float | None:
    """Return a finite float, or None for NaN, infinity or a missing value."""
    if value is None:
        return None
    v = float(value)
    return v if math.isfinite(v) else None


def _point(xy: np.ndarray) -> dict[str, float] | None:
    x, y = _num(xy[0]), _num(xy[1])
    return None if x is None or y is None else {"x": x, "y": y}


@dataclass(frozen=True)
class _Row:
    """One detection's values as plain Python, NaN already None."""

    track_id: int | None
    confirmed: bool
    range_m: float | None
    range_sigma_m: float | None
    position_m: dict[str, float] | None
    track_range_m: float | None
    track_range_sigma_m: float | None
    range_rate_mps: float | None
    ttc_s: float | None

    @property
    def shown_range(self) -> float | None:
        """The smoothed range where there is one, else this frame's measurement."""
        return self.track_range_m if self.track_range_m is not None else self.range_m


def _rows(dets: Detections) -> list[_Row]:
    def opt(arr: np.ndarray | None, i: int) -> float | None:
        return None if arr is None else _num(arr[i])

    rows = []
    for i in range(len(dets)):
        tid = None if dets.track_id is None or int(dets.track_id[i]) < 0 else int(dets.track_id[i])
        position = None
        if dets.position_m is not None:
            px, pz = _num(dets.position_m[i, 0]), _num(dets.position_m[i, 1])
            if px is not None and pz is not None:
                position = {"x": px, "z": pz}
        rows.append(
            _Row(
                track_id=tid,
                confirmed=bool(dets.confirmed[i]) if dets.confirmed is not None else False,
                range_m=opt(dets.range_m, i),
                range_sigma_m=opt(dets.range_sigma_m, i),
                position_m=position,
                track_range_m=opt(dets.track_range_m, i),
                track_range_sigma_m=opt(dets.track_range_sigma_m, i),
                range_rate_mps=opt(dets.range_rate_mps, i),
                ttc_s=opt(dets.ttc_s, i),
            )
        )
    return rows


def pedestrian_array(frame: Frame, dets: Detections, time_ns: int) -> dict[str, Any]:
    """Return the pedlog.PedestrianArray message (a JSON-ready dict) for one processed frame."""
    pedestrians = []
    for i, row in enumerate(_rows(dets)):
        x1, y1, x2, y2 = (float(v) for v in dets.xyxy[i])
        pedestrians.append(
            {
                "track_id": row.track_id,
                "confirmed": row.confirmed,
                "score": float(dets.score[i]),
                "box": {"x1": x1, "y1": y1, "x2": x2, "y2": y2},
                "head": _point(dets.parts[i, 0]),
                "left_foot": _point(dets.parts[i, 1]),
                "right_foot": _point(dets.parts[i, 2]),
                "range_m": row.range_m,
                "range_sigma_m": row.range_sigma_m,
                "position_m": row.position_m,
                "track_range_m": row.track_range_m,
                "track_range_sigma_m": row.track_range_sigma_m,
                "range_rate_mps": row.range_rate_mps,
                "ttc_s": row.ttc_s,
            }
        )
    return {
        "schema_version": SCHEMA_VERSION,
        "image_topic": frame.topic,
        "frame_id": frame.frame_id,
        "frame_index": int(frame.index),
        "timestamp": timestamp(time_ns),
        "pedestrians": pedestrians,
    }


def track_ranges(frame: Frame, dets: Detections, time_ns: int) -> dict[str, Any]:
    """Return the pedlog.TrackRanges message (a JSON-ready dict): one entry per tracked pedestrian."""
    tracks = [
        {
            "track_id": row.track_id,
            "confirmed": row.confirmed,
            "range_m": row.range_m,
            "track_range_m": row.track_range_m,
            "track_range_sigma_m": row.track_range_sigma_m,
            "range_rate_mps": row.range_rate_mps,
            "ttc_s": row.ttc_s,
        }
        for row in _rows(dets)
        if row.track_id is not None
    ]
    tracks.sort(key=lambda t: t["track_id"])
    return {
        "schema_version": SCHEMA_VERSION,
        "image_topic": frame.topic,
        "timestamp": timestamp(time_ns),
        "tracks": tracks,
    }


def range_series(frame: Frame, dets: Detections, time_ns: int) -> bytes:
    """Return the encoded pedlog.TrackRanges message for the per-camera ranges channel."""
    return encode_json(track_ranges(frame, dets, time_ns))


def _color(rgb: tuple[float, float, float], alpha: float = 1.0) -> Color:
    return Color(r=rgb[0], g=rgb[1], b=rgb[2], a=alpha)


def image_annotations(frame: Frame, dets: Detections, time_ns: int) -> bytes:
    """Return a serialized foxglove.ImageAnnotations: box, part points, head-to-feet line and a label per pedestrian.

    Every shape is clipped to the image (a box or a foot past its edge is drawn on the edge): viewers draw past it
    onto the panel otherwise. The PedestrianArray keeps the unclipped values.
    """
    stamp = Timestamp(seconds=timestamp(time_ns)["sec"], nanos=timestamp(time_ns)["nsec"])
    msg = ImageAnnotations(timestamp=stamp)
    height, width = frame.image.shape[:2]

    def inside(x: float, y: float) -> tuple[float, float]:
        return min(max(x, 0.0), float(width)), min(max(y, 0.0), float(height))

    for i, row in enumerate(_rows(dets)):
        rgb = track_color(row.track_id, row.confirmed)
        (x1, y1), (x2, y2) = (inside(float(x), float(y)) for x, y in dets.xyxy[i].reshape(2, 2))
        msg.points.add(
            timestamp=stamp,
            type=PointsAnnotation.LINE_LOOP,
            points=[Point2(x=x1, y=y1), Point2(x=x2, y=y1), Point2(x=x2, y=y2), Point2(x=x1, y=y2)],
            outline_color=_color(rgb),
            thickness=2.0,
        )
        parts = [inside(float(x), float(y)) for x, y in dets.parts[i] if math.isfinite(x) and math.isfinite(y)]
        if len(parts) == 3:
            head, left, right = (Point2(x=x, y=y) for x, y in parts)
            msg.points.add(
                timestamp=stamp,
                type=PointsAnnotation.POINTS,
                points=[head, left, right],
                outline_color=_color(rgb),
                outline_colors=[_color(rgb)] * 3,
                fill_color=_color(rgb),
                thickness=6.0,  # point diameter in px
            )
            # One strip left foot -> head -> right foot draws both head-to-foot lines.
            msg.points.add(
                timestamp=stamp,
                type=PointsAnnotation.LINE_STRIP,
                points=[left, head, right],
                outline_color=_color(rgb, 0.8),
                thickness=1.5,
            )
        msg.texts.add(
            timestamp=stamp,
            position=Point2(x=x1, y=min(max(y1 - 4.0, 12.0), float(height))),  # bottom-left of the text, above the box
            text=label(row.track_id, row.shown_range),
            font_size=14.0,
            text_color=_color((1.0, 1.0, 1.0)),
            background_color=_color(rgb, 0.7),
        )
    return msg.SerializeToString()


def image_annotations_schema() -> tuple[str, bytes]:
    """Return the schema name and FileDescriptorSet bytes to register for foxglove.ImageAnnotations channels."""
    # Built as mcap_protobuf.schema.build_file_descriptor_set does: dependencies first, each file once.
    fds = FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: FileDescriptor) -> None:
        for dep in fd.dependencies:
            if dep.name not in seen:
                seen.add(dep.name)
                add(dep)
        fd.CopyToProto(fds.file.add())

    add(ImageAnnotations.DESCRIPTOR.file)
    return ImageAnnotations.DESCRIPTOR.full_name, fds.SerializeToString()
