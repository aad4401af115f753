"""`pedlog info`: what a log holds (channels, cameras, calibration, mounting, records, damage; on an annotated output
what pedlog found) as a dict for JSON or an aligned table."""

from __future__ import annotations

import json
from collections.abc import Mapping, Set
from datetime import UTC, datetime
from typing import Any

from pedlog.errors import DecodeError, InputError
from pedlog.io import decode, pixels, video
from pedlog.io.source import CameraChannel, LogSource
from pedlog.review.annotate import EVENT, EVENTS_TOPIC, PEDESTRIAN_ARRAY
from pedlog.review.terminal import printable

# The metadata record pedlog writes into its outputs (pedlog.pipeline.outputs).
PEDLOG_METADATA = "pedlog"


def summarize(source: LogSource, setups: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """Describe a log: channels, cameras with resolution, calibration and mounting, times, records and damage.

    `setups` maps a camera's topic to what a run would use for it (pedlog.pipeline.cameras.CameraSetup.describe()):
    the calibration's and the mounting's source and values, and what is missing. On one of pedlog's outputs the
    summary has a "pedlog" section: the model, the frames annotated, the tracks and the events.
    """
    channels = source.channels()
    cameras = [_camera(source, cam, (setups or {}).get(cam.topic)) for cam in source.cameras()]
    used = [c for c in channels if c.message_count]
    start = min((c.first_log_time for c in used), default=None)
    end = max((c.last_log_time for c in used), default=None)
    compressions = source.chunk_compressions()
    metadata = list(source.metadata())
    summary = {
        "path": str(source.path),
        "duration_s": round(source.duration_ns / 1e9, 3),
        "start_time_ns": start,
        "end_time_ns": end,
        "start_time": _iso(start),
        "end_time": _iso(end),
        "message_count": sum(c.message_count for c in channels),
        "indexed": source.indexed,
        "scan_reason": source.scan_reason,
        "chunk_count": sum(compressions.values()) if compressions is not None else None,
        "compression": compressions,  # chunks per compression; None when the log has no index to tell
        "attachment_count": sum(1 for _ in source.attachments()),
        "metadata_count": len(metadata),
        "metadata_names": [m.name for m in metadata],
        "channels": [
            {
                "channel_id": c.channel_id,
                "topic": c.topic,
                "schema": c.schema_name,
                "schema_encoding": c.schema_encoding,
                "message_encoding": c.message_encoding,
                "messages": c.message_count,
                "rate_hz": round(c.rate_hz, 2),
                "kind": c.kind,
            }
            for c in channels
        ],
        "cameras": cameras,
        "pedlog": None,
        "damage": source.damage,
    }
    record = next((m.metadata for m in metadata if m.name == PEDLOG_METADATA and "pedlog_version" in m.metadata), None)
    if record is not None:
        summary["pedlog"] = _pedlog_section(source, record)
        summary["damage"] = source.damage  # reading pedlog's channels may have met damage the summary did not show
    return summary


def _iso(ns: int | None) -> str | None:
    """Return a log time (ns since the epoch) as ISO 8601 UTC, None for none."""
    if ns is None:
        return None
    return datetime.fromtimestamp(ns / 1e9, tz=UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _pedlog_section(source: LogSource, record: Mapping[str, str]) -> dict[str, Any]:
    """Describe what pedlog wrote: its version, the model, per camera the frames annotated and tracks, the events."""
    section: dict[str, Any] = {
        "version": record.get("pedlog_version", ""),
        "model_name": record.get("model_name", ""),
        "model_sha256": record.get("model_sha256", ""),
        "verifier_sha256": record.get("verifier_sha256", ""),
        "detector_threshold": record.get("detector_threshold", ""),
        "time_source": record.get("time_source", ""),
        "options_sha256": record.get("options_sha256", ""),
        "command_line": record.get("command_line", ""),
        "cameras": {},
        "events": 0,
        "events_by_kind": {},
        "problem": None,
    }
    chans = source.channels()
    topics = [c.topic for c in chans if c.schema_name == PEDESTRIAN_ARRAY and c.message_encoding == "json"]
    event_topics = [c.topic for c in chans if c.schema_name == EVENT and c.message_encoding == "json"]
    cams: dict[str, dict[str, Any]] = {}
    tracks: dict[str, dict[int, bool]] = {}  # image topic -> track id -> confirmed at least once
    kinds: dict[str, int] = {}
    try:
        for _schema, channel, message in source.messages(topics + event_topics):
            obj = json.loads(message.data)
            if channel.topic in event_topics:
                kind = str(obj.get("kind", "?"))
                kinds[kind] = kinds.get(kind, 0) + 1
                continue
            image = str(obj.get("image_topic", channel.topic))
            cam = cams.setdefault(image, {"frames": 0, "detections": 0})
            cam["frames"] += 1
            seen = tracks.setdefault(image, {})
            for ped in obj.get("pedestrians", []):
                cam["detections"] += 1
                tid = ped.get("track_id")
                if isinstance(tid, int) and tid >= 0:
                    seen[tid] = seen.get(tid, False) or bool(ped.get("confirmed"))
    except (ValueError, AttributeError, TypeError) as err:  # a damaged or foreign message: say so, keep the rest
        section["problem"] = f"a pedlog message could not be read ({err})"
    except InputError as err:
        section["problem"] = str(err)
    for image, cam in cams.items():
        seen = tracks.get(image, {})
        cam["tracks_confirmed"] = sum(seen.values())
        cam["tracks_tentative"] = len(seen) - cam["tracks_confirmed"]
    section["cameras"] = cams
    section["events"] = sum(kinds.values())
    section["events_by_kind"] = kinds
    section["events_topic"] = EVENTS_TOPIC if event_topics else None
    return section


def _camera(source: LogSource, cam: CameraChannel, setup: Mapping[str, Any] | None) -> dict[str, Any]:
    """Describe one camera channel from its first message (read, not pixel-decoded where the header tells enough)."""
    setup = setup or {}
    out: dict[str, Any] = {
        "topic": cam.topic,
        "kind": cam.kind,
        "width": None,
        "height": None,
        "encoding": None,
        "frame_id": cam.frame_id,
        "calibration": cam.calibration_topic is not None,
        "calibration_topic": cam.calibration_topic,
        # What a run would use: "log" (the calibration channel), "flags", "camera file" or "none".
        "calibration_source": setup.get("calibration_source"),
        "intrinsics": setup.get("intrinsics"),
        # height_m, pitch_deg, roll_deg and source: "flags", "camera file", "tf", "flags + tf", ... or "none".
        "mounting": setup.get("mounting"),
        "run_problems": list(setup.get("problems", [])),  # what `pedlog run` would report missing for this camera
        "problem": None,
    }
    if cam.kind == decode.ChannelKind.COMPRESSED_VIDEO:
        return {**out, **_video(source, cam)}
    first = source.first_message(cam.topic)
    if first is None:
        out["problem"] = "no messages"
        return out
    schema, channel, message = first
    try:
        obj = decode.MessageDecoder().decode(schema, channel, message.data)
        if cam.kind == "image":
            out["width"], out["height"] = int(_field(obj, "width")), int(_field(obj, "height"))
            out["encoding"] = str(_field(obj, "encoding") or "")
        else:
            fmt = str(_field(obj, "format") or "")
            parsed = pixels.compressed_kind(fmt)
            out["encoding"] = parsed[0] if parsed else fmt
            data = _field(obj, "data")
            if isinstance(data, str):  # JSON carries bytes base64-encoded: decode the frame to learn its size
                frame = decode.frame_from(cam.kind, obj, cam.topic, message.log_time, message.publish_time, 0)
                out["height"], out["width"] = frame.image.shape[:2]
            elif parsed and data is not None:
                size = pixels.jpeg_size(data) if parsed[0] == "jpeg" else pixels.png_size(data)
                if size:
                    out["width"], out["height"] = size
    except DecodeError as err:
        out["problem"] = str(err)
    except (TypeError, ValueError) as err:
        out["problem"] = f"{cam.topic}: first message lacks a usable width/height ({err})"
    return out


def _video(source: LogSource, cam: CameraChannel) -> dict[str, Any]:
    """Describe a video channel: its codec, and its size from its first keyframe (decoded alone)."""
    problems: list[str] = []

    def packets() -> Any:
        dec = decode.MessageDecoder()
        for schema, channel, message in source.topic_messages(cam.topic):
            try:
                yield decode.video_packet_from(dec.decode(schema, channel, message.data), cam.topic, message.log_time,
                                               message.publish_time)
            except DecodeError as err:
                problems.append(str(err))
                return

    fmt, size, problem = video.describe(packets())
    return {
        "encoding": fmt, "width": size[0] if size else None, "height": size[1] if size else None,
        "problem": problems[0] if problems else (f"{cam.topic}: {problem}" if problem else None),
    }


def _field(obj: Any, name: str) -> Any:
    """Return a field of a decoded message (object attribute or JSON key), None when absent."""
    if isinstance(obj, dict):
        return obj.get(name)
    return getattr(obj, name, None)


def format_table(summary: dict[str, Any]) -> str:
    """Render a summary as aligned plain-text tables, every string from the log escaped for the terminal."""
    # Topics, frame ids, encodings, the path and the messages quoting them come from the log (or its name): a newline
    # in one would forge a row, an escape sequence or bidi override would rewrite what the reader sees. printable()
    # shows them as \n, \x1b, \u202e; --json carries the exact strings.
    lines = [f"{printable(summary['path'])}: {summary['message_count']} messages over {summary['duration_s']:.3f} s"]
    if summary.get("start_time"):
        lines.append(f"start: {summary['start_time']}  end: {summary['end_time']}")
    comp = summary.get("compression")
    if comp is not None:
        how = ", ".join(f"{printable(k)} {v}" for k, v in sorted(comp.items())) or "-"
        lines.append(f"chunks: {summary['chunk_count']} ({how})")
    else:
        lines.append("chunks: ? (no index)")
    names = ", ".join(printable(n) for n in summary.get("metadata_names", []))
    lines.append(
        f"attachments: {summary.get('attachment_count', 0)}  metadata: {summary.get('metadata_count', 0)}"
        + (f" ({names})" if names else "")
    )
    if not summary.get("indexed", True):
        lines.append(f"read by linear scan: {printable(summary.get('scan_reason') or 'no index')}")
    if summary.get("damage"):
        lines.append(f"DAMAGED: {printable(summary['damage'])}")
    lines.append("")
    rows = [
        [c["topic"], c["schema"] or "-", c["message_encoding"], str(c["messages"]), f"{c['rate_hz']:.2f}", c["kind"] or ""]
        for c in summary["channels"]
    ]
    lines += _table(["topic", "schema", "encoding", "messages", "rate_hz", "kind"], rows, right={3, 4})
    lines.append("")
    if not summary["cameras"]:
        lines.append("cameras: none (no sensor_msgs Image/CompressedImage or foxglove RawImage/CompressedImage/"
                     "CompressedVideo channel)")
    else:
        lines += _cameras_table(summary["cameras"])
    if summary.get("pedlog"):
        lines.append("")
        lines += _pedlog_lines(summary["pedlog"])
    return "\n".join(lines)


def _cameras_table(cameras: list[dict[str, Any]]) -> list[str]:
    """Return the cameras' table (resolution, calibration and mounting with their sources) and their problems."""
    rows = []
    for c in cameras:
        size = f"{c['width']}x{c['height']}" if c["width"] is not None else "?"
        source = c.get("calibration_source")
        if source in (None, "log"):
            calib = c["calibration_topic"] if c["calibration"] else "NOT FOUND"
        else:
            calib = "NOT FOUND" if source == "none" else source
        m = c.get("mounting") or {}
        if m.get("height_m") is not None:
            mount = [f"{m['height_m']:.2f}", f"{m['pitch_deg']:.1f}", f"{m['roll_deg']:.1f}", m["source"]]
        else:
            mount = ["-", "-", "-", m.get("source") or ("none" if m else "?")]
        rows.append([c["topic"], c["kind"], c["encoding"] or "?", size, c["frame_id"] or "-", *mount, calib])
    header = ["topic", "kind", "encoding", "size", "frame_id", "height_m", "pitch", "roll", "mounting", "calibration"]
    lines = ["cameras:", *_table(header, rows, right={5, 6, 7})]
    for c in cameras:
        if c.get("problem"):
            lines.append(f"  {printable(c['topic'])}: {printable(c['problem'])}")
        lines.extend(f"  {printable(c['topic'])}: run would stop: {printable(p)}" for p in c.get("run_problems", []))
    return lines


def _pedlog_lines(p: dict[str, Any]) -> list[str]:
    """Return the lines of the pedlog section: the model, per camera frames and tracks, the events."""
    sha = (p.get("model_sha256") or "")[:12]
    lines = [
        f"pedlog {printable(p['version'])} output: model {printable(p['model_name'])}"
        + (f" (sha256 {printable(sha)}...)" if sha else "")
        + (f", threshold {printable(p['detector_threshold'])}" if p.get("detector_threshold") else "")
        + (f", time source {printable(p['time_source'])}" if p.get("time_source") else ""),
    ]
    rows = [
        [topic, str(c["frames"]), str(c["detections"]), str(c["tracks_confirmed"]), str(c["tracks_tentative"])]
        for topic, c in sorted(p["cameras"].items())
    ]
    if rows:
        lines += _table(["image topic", "frames", "detections", "confirmed", "tentative"], rows, right={1, 2, 3, 4})
    else:
        lines.append("no frames annotated")
    kinds = ", ".join(f"{printable(k)} {v}" for k, v in sorted(p.get("events_by_kind", {}).items()))
    lines.append(f"events: {p['events']}" + (f" ({kinds})" if kinds else ""))
    if p.get("problem"):
        lines.append(f"  problem: {printable(p['problem'])}")
    return lines


def _table(header: list[str], rows: list[list[str]], right: Set[int] = frozenset()) -> list[str]:
    """Return the lines of a table whose columns are padded to their widest cell (every row has a cell per column).

    Each cell is escaped with printable(), so that a log's string cannot break the table.
    """
    # Escaped before measuring, so that a column is as wide as what the terminal shows.
    cells = [[printable(c) for c in r] for r in [header, *rows]]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]

    def line(row: list[str]) -> str:
        parts = [c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths, strict=True))]
        return "  ".join(parts).rstrip()

    return [line(cells[0]), line(["-" * w for w in widths]), *(line(r) for r in cells[1:])]


__all__ = ["format_table", "summarize"]
