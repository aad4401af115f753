"""Read pedlog's annotated output MCAP back: its JSON channels as dicts, and flat per-detection rows for tables."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from pedlog.errors import InputError
from pedlog.io.source import LogSource
from pedlog.review.annotate import EVENT, PEDESTRIAN_ARRAY, TRACK_RANGES
from pedlog.types import SCHEMA_VERSION

# Columns of tracks_table(), in order; exports write them in this order too.
TABLE_COLUMNS = (
    "image_topic",
    "frame_index",
    "log_time_ns",
    "time_s",
    "frame_id",
    "track_id",
    "confirmed",
    "score",
    "x1",
    "y1",
    "x2",
    "y2",
    "head_x",
    "head_y",
    "left_foot_x",
    "left_foot_y",
    "right_foot_x",
    "right_foot_y",
    "range_m",
    "range_sigma_m",
    "position_x_m",
    "position_z_m",
    "track_range_m",
    "track_range_sigma_m",
    "range_rate_mps",
    "ttc_s",
)
SERIES_FIELDS = ("range_m", "range_sigma_m", "track_range_m", "track_range_sigma_m", "range_rate_mps", "ttc_s")
_MAJOR = SCHEMA_VERSION.split(".")[0]


def open_output(path: Path) -> LogSource:
    """Open an annotated MCAP for reading; raise InputError naming the file when it is missing or not an MCAP."""
    if not path.is_file():
        msg = f"{path}: no such file; give the annotated MCAP that pedlog wrote"
        raise InputError(msg)
    # LogSource, not mcap's reader: the same bounded decompression and damage handling as pedlog's input side.
    try:
        return LogSource(path)
    except InputError as err:
        reason = str(err).removeprefix(f"{path}: ")
        msg = f"{path}: not a readable MCAP file ({reason}); give the annotated MCAP that pedlog wrote"
        raise InputError(msg) from err


def json_topics(src: LogSource, schema_name: str) -> list[str]:
    """Return the topics whose channels carry one of pedlog's JSON schemas (a drive log holds far more image bytes)."""
    return sorted({c.topic for c in src.channels() if c.schema_name == schema_name and c.message_encoding == "json"})


def read_messages(path: str | Path, schema_name: str) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """Yield (topic, log_time_ns, message) for every JSON message of one pedlog schema, in log-time order."""
    path = Path(path)
    with open_output(path) as src:
        topics = json_topics(src, schema_name)
        if not topics:
            return
        for _schema, channel, message in src.messages(topics):
            yield channel.topic, message.log_time, decode_message(path, channel.topic, message.log_time, message.data)
        if src.damage:
            msg = f"{path}: {src.damage_note()}; the annotated MCAP is damaged, run pedlog again to rewrite it"
            raise InputError(msg)


def decode_message(path: Path, topic: str, log_time: int, data: bytes) -> dict[str, Any]:
    """Parse one of pedlog's JSON messages; raise InputError for invalid JSON or another major schema version."""
    try:
        obj = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        msg = f"{path}: message on {topic} at log time {log_time} is not valid JSON ({err})"
        raise InputError(msg) from err
    version = str(obj.get("schema_version", "")) if isinstance(obj, dict) else ""
    if version.split(".")[0] != _MAJOR:
        msg = (
            f"{path}: message on {topic} has schema_version {version or 'missing'!s}, this pedlog reads "
            f"{_MAJOR}.x; use the pedlog version that wrote the file"
        )
        raise InputError(msg)
    return obj


def pedestrian_topics(path: str | Path) -> list[str]:
    """Return the image topics that have pedlog.PedestrianArray messages in an annotated MCAP."""
    return sorted({msg["image_topic"] for _, _, msg in read_pedestrians(path)})


def read_pedestrians(path: str | Path) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """Yield (topic, log_time_ns, pedlog.PedestrianArray dict) for every processed frame, in log-time order."""
    yield from read_messages(path, PEDESTRIAN_ARRAY)


def read_ranges(path: str | Path) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """Yield (topic, log_time_ns, pedlog.TrackRanges dict) in log-time order."""
    yield from read_messages(path, TRACK_RANGES)


def read_events(path: str | Path) -> list[dict[str, Any]]:
    """Return every pedlog.Event in the file, in log-time order."""
    return [msg for _, _, msg in read_messages(path, EVENT)]


def _time_s(stamp: dict[str, int]) -> float:
    return stamp["sec"] + stamp["nsec"] * 1e-9


def _xy(point: dict[str, float] | None, key: str) -> float | None:
    return None if point is None else point[key]


def frame_rows(log_time: int, msg: dict[str, Any], frame_index: int = 0) -> list[dict[str, Any]]:
    """Flatten one PedestrianArray message into rows, one per pedestrian (TABLE_COLUMNS); frame_index if it has none."""
    rows = []
    for p in msg["pedestrians"]:
        pos = p.get("position_m")
        rows.append(
            {
                "image_topic": msg["image_topic"],
                "frame_index": msg.get("frame_index", frame_index),
                "log_time_ns": log_time,
                "time_s": _time_s(msg["timestamp"]),
                "frame_id": msg.get("frame_id", ""),
                "track_id": p["track_id"],
                "confirmed": p["confirmed"],
                "score": p["score"],
                **p["box"],
                "head_x": _xy(p["head"], "x"),
                "head_y": _xy(p["head"], "y"),
                "left_foot_x": _xy(p["left_foot"], "x"),
                "left_foot_y": _xy(p["left_foot"], "y"),
                "right_foot_x": _xy(p["right_foot"], "x"),
                "right_foot_y": _xy(p["right_foot"], "y"),
                "range_m": p["range_m"],
                "range_sigma_m": p["range_sigma_m"],
                "position_x_m": _xy(pos, "x"),
                "position_z_m": _xy(pos, "z"),
                "track_range_m": p["track_range_m"],
                "track_range_sigma_m": p["track_range_sigma_m"],
                "range_rate_mps": p["range_rate_mps"],
                "ttc_s": p["ttc_s"],
            }
        )
    return rows


def tracks_table(path: str | Path) -> list[dict[str, Any]]:
    """Return one row per detection per frame (columns TABLE_COLUMNS; None where undefined), in log-time order."""
    rows: list[dict[str, Any]] = []
    seen: dict[str, int] = {}  # frames per topic so far: the frame number when a message lacks frame_index
    for topic, log_time, msg in read_pedestrians(path):
        n = seen.get(topic, 0)
        seen[topic] = n + 1
        try:
            rows.extend(frame_rows(log_time, msg, n))
        except (KeyError, TypeError) as err:
            msg_ = (
                f"{path}: pedlog.PedestrianArray on {topic} at log time {log_time} lacks field {err}; file is damaged"
            )
            raise InputError(msg_) from err
    return rows


def track_series(rows: list[dict[str, Any]]) -> dict[tuple[str, int], dict[str, np.ndarray]]:
    """Group tracks_table rows by (image_topic, track_id) into float arrays: time_s, frame_index, SERIES_FIELDS (NaN = none)."""
    grouped: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for row in rows:
        if row["track_id"] is not None:
            grouped.setdefault((row["image_topic"], row["track_id"]), []).append(row)
    out = {}
    for key, track_rows in sorted(grouped.items()):
        series = {"time_s": np.array([r["time_s"] for r in track_rows], dtype=float)}
        series["frame_index"] = np.array([r["frame_index"] for r in track_rows], dtype=np.int64)
        series["confirmed"] = np.array([bool(r["confirmed"]) for r in track_rows])
        for name in SERIES_FIELDS:
            series[name] = np.array([math.nan if r[name] is None else r[name] for r in track_rows], dtype=float)
        out[key] = series
    return out


def confirmed_tracks(
    series: dict[tuple[str, int], dict[str, np.ndarray]], limit: int | None = None
) -> list[tuple[str, int]]:
    """Return the keys of track_series' tracks that were confirmed at some frame, longest first (at most `limit`)."""
    keys = [key for key, s in series.items() if bool(s["confirmed"].any())]
    # Most detections first; ties by topic and id, so that the order is the same on every run.
    keys.sort(key=lambda key: (-len(series[key]["time_s"]), key))
    return keys if limit is None else keys[:limit]
