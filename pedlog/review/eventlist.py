"""`pedlog events`: the events of an annotated output, each with its track's range and time to collision at that frame.

An event (pedlog.Event) carries only the value that crossed its threshold; the listing adds the other one from the
track's pedlog.PedestrianArray entry in the same frame (same image topic, same log time, same track id), so that a
range event shows its time to collision too, and the reverse.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pedlog.errors import InputError
from pedlog.review.annotate import EVENT, PEDESTRIAN_ARRAY
from pedlog.review.reader import decode_message, json_topics, open_output
from pedlog.review.terminal import printable

KIND_NAMES = {"range_below": "range", "ttc_below": "ttc"}  # as the table shows them


@dataclass
class EventListing:
    """The events of an annotated output as far as it could be read, and what of it was lost."""

    rows: list[dict[str, Any]] = field(default_factory=list)
    damage: str | None = None  # the output's damage (LogSource.damage): events after it are lost


def list_events(path: str | Path) -> EventListing:
    """Return every event of an annotated MCAP, in log-time order, with the track's range and TTC at that frame.

    Each row: time_s (seconds from the log's first message, by log time), log_time_ns, timestamp_ns (the event's own
    stamp, by the run's --time-source), image_topic, track_id, kind ('range_below' or 'ttc_below'), value, threshold,
    range_m (the track's smoothed range, else its measured one) and ttc_s (None where it had none). Raises InputError
    for a file that holds no pedlog output.
    """
    path = Path(path)
    listing = EventListing()
    with open_output(path) as src:
        if not json_topics(src, PEDESTRIAN_ARRAY):
            where = f"{src.damage}; no {PEDESTRIAN_ARRAY} channel before the damage" if src.damage else (
                f"{path}: no pedlog output in this log (no {PEDESTRIAN_ARRAY} channel)"
            )
            msg = f"{where}; `pedlog events` reads the MCAP that `pedlog run` writes"
            raise InputError(msg)
        used = [c for c in src.channels() if c.message_count]
        start = min((c.first_log_time for c in used), default=0)
        event_topics = json_topics(src, EVENT)
        events = [
            (message.log_time, decode_message(path, channel.topic, message.log_time, message.data))
            for _s, channel, message in (src.messages(event_topics) if event_topics else ())
        ]
        wanted = {(ev.get("image_topic"), t) for t, ev in events}
        tracks = _track_values(path, src, wanted) if events else {}
        for t, ev in events:
            listing.rows.append(_row(path, t, ev, start, tracks))
        listing.damage = src.damage
    return listing


def _track_values(path: Path, src: Any, wanted: set[tuple[Any, int]]) -> dict[tuple[str, int, int], dict[str, Any]]:
    """Return the pedestrians of the frames that have events, keyed by (image topic, log time, track id)."""
    found: dict[tuple[str, int, int], dict[str, Any]] = {}
    times = {t for _topic, t in wanted}
    for _s, channel, message in src.messages(json_topics(src, PEDESTRIAN_ARRAY)):
        if message.log_time not in times:  # decode only the frames an event points at
            continue
        obj = decode_message(path, channel.topic, message.log_time, message.data)
        topic = obj.get("image_topic")
        if (topic, message.log_time) not in wanted:
            continue
        for p in obj.get("pedestrians", []):
            if isinstance(p, dict) and p.get("track_id") is not None:
                found[(topic, message.log_time, p["track_id"])] = p
    return found


def _row(path: Path, log_time: int, ev: dict[str, Any], start: int, tracks: dict) -> dict[str, Any]:
    """Return one listing row for an event message."""
    try:
        kind, value, topic, track = ev["kind"], float(ev["value"]), ev["image_topic"], int(ev["track_id"])
        stamp = int(ev["timestamp"]["sec"]) * 1_000_000_000 + int(ev["timestamp"]["nsec"])
        threshold = float(ev["threshold"])
    except (KeyError, TypeError, ValueError) as err:
        msg = f"{path}: {EVENT} at log time {log_time} lacks field {printable(err)} or has a wrong type; file is damaged"
        raise InputError(msg) from err
    ped = tracks.get((topic, log_time, track), {})
    rng = ped.get("track_range_m") if ped.get("track_range_m") is not None else ped.get("range_m")
    ttc = ped.get("ttc_s")
    # The event's own value is what crossed the threshold: it wins over the frame's entry for its own column.
    if kind == "range_below":
        rng = value
    elif kind == "ttc_below":
        ttc = value
    return {
        "time_s": (log_time - start) / 1e9,
        "log_time_ns": log_time,
        "timestamp_ns": stamp,
        "image_topic": topic,
        "track_id": track,
        "kind": kind,
        "value": value,
        "threshold": threshold,
        "range_m": rng,
        "ttc_s": ttc,
    }


def _cell(value: float | None, unit: str) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.1f} {unit}"


def format_events(rows: list[dict[str, Any]]) -> str:
    """Return the events as an aligned text table (log strings escaped), and a count line."""
    table = [("time", "camera", "track", "kind", "range", "ttc", "threshold")]
    for r in rows:
        unit = "m" if r["kind"] == "range_below" else "s"
        table.append(
            (
                f"{r['time_s']:.2f} s",
                printable(r["image_topic"]),
                str(r["track_id"]),
                KIND_NAMES.get(r["kind"], printable(r["kind"])),
                _cell(r["range_m"], "m"),
                _cell(r["ttc_s"], "s"),
                f"< {r['threshold']:g} {unit}",
            )
        )
    widths = [max(len(row[c]) for row in table) for c in range(len(table[0]))]
    right = {0, 2, 4, 5}
    lines = []
    for row in table:
        cells = (cell.rjust(w) if c in right else cell.ljust(w) for c, (cell, w) in enumerate(zip(row, widths, strict=True)))
        lines.append("  ".join(cells).rstrip())
    n = len(rows)
    lines.append(f"{n} event" if n == 1 else f"{n} events")
    return "\n".join(lines)


__all__ = ["EventListing", "format_events", "list_events"]
