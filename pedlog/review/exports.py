"""Write an annotated MCAP's tracks as CSV, Parquet, MOTChallenge or KITTI tracking text, for tables and TrackEval.

Every export file is written under a temporary name beside it (pedlog.paths) and renamed when complete, so an
interrupted or failed export leaves no half-written file under the name. A log that holds no pedlog output is refused;
a damaged one (cut off, a corrupt chunk) is exported as far as it could be read, and export_log says what was lost.
"""

from __future__ import annotations

import contextlib
import csv
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from pedlog.errors import InputError, OutputError, UsageError
from pedlog.io.source import LogSource
from pedlog.paths import TempFile, check_outputs, hold_outputs
from pedlog.review.annotate import PEDESTRIAN_ARRAY
from pedlog.review.reader import TABLE_COLUMNS, decode_message, frame_rows, json_topics, open_output
from pedlog.review.terminal import printable

FORMATS = ("csv", "parquet", "mot", "kitti")

# KITTI tracking's values for what a 2D tracker does not know (devkit readme): truncated/occluded -1, alpha -10,
# dimensions -1, location -1000, rotation_y -10.
_KITTI_UNKNOWN_3D = "-1 -1 -1 -1000 -1000 -1000 -10"
_PEDLOG_METADATA = "pedlog"  # the metadata record pedlog run writes (pedlog.pipeline.outputs), before its own chunks


@dataclass(frozen=True)
class ExportResult:
    """What an export wrote: its file, the rows in it, what they came from, and what of the input was lost."""

    path: Path
    rows: int
    frames: int  # processed frames (pedlog.PedestrianArray messages) read, of the exported camera(s)
    detections: int  # detections in those frames; mot and kitti keep only the tracked (confirmed) ones as rows
    damage: str | None = None  # the input's damage (LogSource.damage): the rows before it were exported, the rest lost
    note: str | None = None  # why no row was written, when none was
    tentative: int = 0  # mot and kitti: detections on tentative (unconfirmed) tracks left out (confirmed_only)
    untracked: int = 0  # mot and kitti: detections on no track at all, left out (the formats need a track id)


@dataclass
class _Table:
    """The detections of an annotated MCAP as far as it could be read."""

    rows: list[dict[str, Any]] = field(default_factory=list)
    frames: dict[str, int] = field(default_factory=dict)  # processed frames per image topic
    damage: str | None = None


@contextlib.contextmanager
def _replacing(out_path: Path, *, binary: bool) -> Iterator[IO[Any]]:
    """Open a temporary file beside out_path; when the block ends cleanly fsync and rename it onto out_path, else delete it."""
    # Locked for this export alone (pedlog.paths.TempFile): another export or run writing the same name is refused, and
    # one that a killed export left behind is taken over.
    tmp = TempFile(out_path, "export")
    try:
        fd = tmp.take()
        # closefd=False: the descriptor, and with it the lock, stays open until the rename
        with open(fd, "wb", closefd=False) if binary else open(fd, "w", newline="", encoding="utf-8", closefd=False) as f:
            yield f
            f.flush()
        tmp.commit()
    except BaseException:  # KeyboardInterrupt too: no partial file is left, under either name
        tmp.discard()
        raise


def write_csv(rows: list[dict[str, Any]], out_path: Path) -> int:
    """Write table rows as CSV with a header of TABLE_COLUMNS (empty cells where undefined); return the row count."""
    with _replacing(out_path, binary=False) as f:
        writer = csv.DictWriter(f, fieldnames=list(TABLE_COLUMNS))
        writer.writeheader()
        writer.writerows(rows)
    return len(rows)


def _pyarrow() -> tuple[Any, Any]:
    """Return pyarrow and pyarrow.parquet, or raise UsageError saying how to install them."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as err:
        msg = "Parquet export needs pyarrow: pip install 'pedlog[export]' (or export to csv)"
        raise UsageError(msg) from err
    return pa, pq


def write_parquet(rows: list[dict[str, Any]], out_path: Path) -> int:
    """Write table rows as Parquet (nulls where undefined); return the row count."""
    pa, pq = _pyarrow()
    # An explicit schema keeps column types when a column is all null (e.g. no range in a short clip).
    types = {"image_topic": pa.string(), "frame_id": pa.string(), "frame_index": pa.int64(), "log_time_ns": pa.int64()}
    types |= {"track_id": pa.int64(), "confirmed": pa.bool_()}
    schema = pa.schema([(name, types.get(name, pa.float64())) for name in TABLE_COLUMNS])
    table = pa.Table.from_pylist(rows, schema=schema)
    with _replacing(out_path, binary=True) as f:
        pq.write_table(table, f)
    return len(rows)


def _tracked(rows: list[dict[str, Any]], confirmed_only: bool) -> list[dict[str, Any]]:
    """Return the rows that mot and kitti hold (tracked, and confirmed unless not confirmed_only), by frame and id."""
    keep = [r for r in rows if r["track_id"] is not None and (r["confirmed"] or not confirmed_only)]
    return sorted(keep, key=lambda r: (r["frame_index"], r["track_id"]))


def mot_lines(rows: list[dict[str, Any]], *, confirmed_only: bool = True) -> list[str]:
    """Return MOTChallenge lines 'frame,id,bb_left,bb_top,bb_width,bb_height,conf,x,y,z' (1-based frames, world -1)."""
    lines = []
    for r in _tracked(rows, confirmed_only):
        w, h = r["x2"] - r["x1"], r["y2"] - r["y1"]
        lines.append(
            f"{r['frame_index'] + 1},{r['track_id']},{r['x1']:.2f},{r['y1']:.2f},{w:.2f},{h:.2f},{r['score']:.4f},-1,-1,-1"
        )
    return lines


def kitti_lines(rows: list[dict[str, Any]], *, confirmed_only: bool = True) -> list[str]:
    """Return KITTI tracking lines 'frame track_id type truncated occluded alpha bbox(4) dims(3) loc(3) rot_y score'."""
    return [
        f"{r['frame_index']} {r['track_id']} Pedestrian -1 -1 -10 "
        f"{r['x1']:.2f} {r['y1']:.2f} {r['x2']:.2f} {r['y2']:.2f} {_KITTI_UNKNOWN_3D} {r['score']:.4f}"
        for r in _tracked(rows, confirmed_only)
    ]


def _write_lines(lines: list[str], out_path: Path) -> int:
    with _replacing(out_path, binary=False) as f:
        f.write("".join(line + "\n" for line in lines))
    return len(lines)


def _read_table(path: Path) -> _Table:
    """Read the detections of an annotated MCAP up to any damage; raise InputError for a log without pedlog output."""
    table = _Table()
    with open_output(path) as src:
        topics = json_topics(src, PEDESTRIAN_ARRAY)
        if not topics:
            raise InputError(_no_pedlog_output(path, src))
        for _schema, channel, message in src.messages(topics):
            obj = decode_message(path, channel.topic, message.log_time, message.data)
            try:
                image_topic = obj["image_topic"]
                # frame_rows numbers a message that lacks frame_index by the topic's frames so far
                n = table.frames.get(image_topic, 0)
                table.rows.extend(frame_rows(message.log_time, obj, n))
            except (KeyError, TypeError) as err:
                msg = (
                    f"{path}: {PEDESTRIAN_ARRAY} on {printable(channel.topic)} at log time {message.log_time} lacks "
                    f"field {printable(err)}; file is damaged"
                )
                raise InputError(msg) from err
            table.frames[image_topic] = n + 1
        table.damage = src.damage
    return table


def _no_pedlog_output(path: Path, src: LogSource) -> str:
    """Return the one-line error for a log whose readable part holds no pedlog.PedestrianArray channel."""
    if src.damage is None:
        return (
            f"{path}: no pedlog output in this log (no {PEDESTRIAN_ARRAY} channel); export reads the MCAP that "
            "`pedlog run` writes: run pedlog on this log first"
        )
    if any(m.name == _PEDLOG_METADATA for m in src.metadata()):
        return f"{src.damage}; this pedlog output is damaged before its own channels, nothing to export: run pedlog again"
    return (
        f"{src.damage}; no {PEDESTRIAN_ARRAY} channel before the damage, nothing to export (export reads the MCAP that "
        "`pedlog run` writes)"
    )


def _select_topic(table: _Table, topic: str | None, path: Path) -> list[dict[str, Any]]:
    topics = sorted(table.frames)  # from the messages, so a camera without a single detection still counts
    listed = ", ".join(printable(t) for t in topics)  # the log's topics, quoted in a message for the terminal
    if topic is None:
        if len(topics) > 1:
            msg = f"{path} has pedlog output from several cameras ({listed}); choose one with --topic TOPIC"
            raise UsageError(msg)
        return table.rows
    if topic not in topics:
        msg = f"{path} has no pedlog output for image topic {topic!r} (it has: {listed or 'none'})"
        raise InputError(msg)
    return [r for r in table.rows if r["image_topic"] == topic]


def _check_output(out_path: Path, path: Path, *, force: bool) -> None:
    """Refuse an export path that is the input, a folder, inside a missing folder, or an existing file without force."""
    # pedlog.paths' rules. Two are worded here, for export's library callers (force=True, where the CLI has --force):
    # the missing folder, and the existing file (checked after the input and folder cases, which force does not lift).
    if not out_path.parent.is_dir():
        msg = f"{out_path}: folder {out_path.parent} does not exist; create it first"
        raise OutputError(msg)
    # Also refused there: an input under the export's temporary name (it is emptied when writing starts), a FIFO or
    # device, and a name that another pedlog run is writing.
    check_outputs({"export": out_path}, [path], force=True)
    if (out_path.exists() or out_path.is_symlink()) and not force:
        msg = f"{out_path} exists; remove it or pass force (--force) to overwrite"
        raise OutputError(msg)


def _empty_note(fmt: str, frames: int, detections: int, confirmed_only: bool) -> str:
    """Say why an export holds no row."""
    if frames == 0:
        return "no processed frame was read (no pedlog.PedestrianArray message)"
    if detections == 0:
        return f"none of the {frames} processed frames has a detection"
    tracked = "on a confirmed track" if confirmed_only else "on a track"
    return f"none of the {detections} detections in {frames} processed frames is {tracked}"


def export_log(
    path: str | Path,
    fmt: str,
    out_path: str | Path,
    *,
    topic: str | None = None,
    confirmed_only: bool = True,
    force: bool = False,
    allow_damaged: bool = True,
) -> ExportResult:
    """Export an annotated MCAP's detections to `fmt` ('csv', 'parquet', 'mot', 'kitti'); say what was written.

    csv and parquet hold every detection of every camera; mot and kitti hold one camera's tracked detections (only
    confirmed tracks unless confirmed_only is False), numbered by the image's frame_index (MOT 1-based, KITTI 0-based).
    A damaged log's detections before the damage are exported and `damage` says what was lost (allow_damaged=False refuses
    it instead, writing nothing). A log without pedlog output raises InputError and writes nothing.
    """
    path, out_path = Path(path), Path(out_path)
    writers: dict[str, Callable[[list[dict[str, Any]], Path], int]] = {
        "csv": write_csv,
        "parquet": write_parquet,
        "mot": lambda rows, out: _write_lines(mot_lines(rows, confirmed_only=confirmed_only), out),
        "kitti": lambda rows, out: _write_lines(kitti_lines(rows, confirmed_only=confirmed_only), out),
    }
    if fmt not in writers:
        msg = f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}"
        raise UsageError(msg)
    if fmt == "parquet":
        _pyarrow()  # before reading the log, not after
    _check_output(out_path, path, force=force)
    # Held to the end: another export or run writing this name refuses before the log is read.
    with hold_outputs({"export": out_path}):
        table = _read_table(path)
        if table.damage and not allow_damaged:
            msg = f"{table.damage}; the annotated MCAP is damaged: run pedlog again to rewrite it"
            raise InputError(msg)
        rows = table.rows
        if fmt in ("mot", "kitti") or topic is not None:
            rows = _select_topic(table, topic, path)
        frames = sum(n for t, n in table.frames.items() if topic is None or t == topic)
        try:
            written = writers[fmt](rows, out_path)
        except OSError as err:
            msg = f"{out_path}: cannot write ({err.strerror or err})"
            raise OutputError(msg) from err
        note = None if written else _empty_note(fmt, frames, len(rows), confirmed_only)
        tentative = untracked = 0
        if fmt in ("mot", "kitti"):
            untracked = sum(r["track_id"] is None for r in rows)
            tentative = sum(r["track_id"] is not None and not r["confirmed"] for r in rows) if confirmed_only else 0
        return ExportResult(out_path, written, frames, len(rows), table.damage, note, tentative, untracked)


def export(
    path: str | Path,
    fmt: str,
    out_path: str | Path,
    *,
    topic: str | None = None,
    confirmed_only: bool = True,
    force: bool = False,
) -> int:
    """Export an annotated MCAP's detections as export_log does, refusing a damaged log; return the rows written."""
    result = export_log(path, fmt, out_path, topic=topic, confirmed_only=confirmed_only, force=force, allow_damaged=False)
    return result.rows


__all__ = ["FORMATS", "ExportResult", "export", "export_log", "kitti_lines", "mot_lines", "write_csv", "write_parquet"]
