"""`pedlog info`: what a log holds (channels, cameras, calibration, damage) as a dict for JSON or an aligned table."""

from __future__ import annotations

from collections.abc import Set
from typing import Any

from pedlog.errors import DecodeError
from pedlog.io import decode, pixels, video
from pedlog.io.source import CameraChannel, LogSource
from pedlog.review.terminal import printable


def summarize(source: LogSource) -> dict[str, Any]:
    """Describe a log: its channels, its camera channels with resolution and calibration, duration and damage."""
    channels = source.channels()
    cameras = [_camera(source, cam) for cam in source.cameras()]
    return {
        "path": str(source.path),
        "duration_s": round(source.duration_ns / 1e9, 3),
        "message_count": sum(c.message_count for c in channels),
        "indexed": source.indexed,
        "scan_reason": source.scan_reason,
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
        "damage": source.damage,
    }


def _camera(source: LogSource, cam: CameraChannel) -> dict[str, Any]:
    """Describe one camera channel from its first message (read, not pixel-decoded where the header tells enough)."""
    out: dict[str, Any] = {
        "topic": cam.topic,
        "kind": cam.kind,
        "width": None,
        "height": None,
        "encoding": None,
        "frame_id": cam.frame_id,
        "calibration": cam.calibration_topic is not None,
        "calibration_topic": cam.calibration_topic,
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
        return "\n".join(lines)
    cam_rows = []
    for c in summary["cameras"]:
        size = f"{c['width']}x{c['height']}" if c["width"] is not None else "?"
        calib = c["calibration_topic"] if c["calibration"] else "NOT FOUND"
        cam_rows.append([c["topic"], c["kind"], c["encoding"] or "?", size, c["frame_id"] or "-", calib])
    lines.append("cameras:")
    lines += _table(["topic", "kind", "encoding", "size", "frame_id", "calibration"], cam_rows)
    for c in summary["cameras"]:
        if c.get("problem"):
            lines.append(f"  {printable(c['topic'])}: {printable(c['problem'])}")
    return "\n".join(lines)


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
