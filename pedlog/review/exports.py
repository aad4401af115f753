"""Write an annotated MCAP's tracks as CSV, Parquet, MOTChallenge or KITTI tracking text, for tables and TrackEval."""

from __future__ import annotations

import csv
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pedlog.errors import InputError, OutputError, UsageError
from pedlog.io.reader import TABLE_COLUMNS, pedestrian_topics, tracks_table

FORMATS = ("csv", "parquet", "mot", "kitti")

# KITTI tracking's values for what a 2D tracker does not know (devkit readme): truncated/occluded -1, alpha -10,
# dimensions -1, location -1000, rotation_y -10.
_KITTI_UNKNOWN_3D = "-1 -1 -1 -1000 -1000 -1000 -10"


def write_csv(rows: list[dict[str, Any]], out_path: Path) -> int:
    """Write table rows as CSV with a header of TABLE_COLUMNS (empty cells where undefined); return the row count."""
    with out_path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(TABLE_COLUMNS))
        writer.writeheader()
        writer.writerows(rows)
    return len(rows)


def write_parquet(rows: list[dict[str, Any]], out_path: Path) -> int:
    """Write table rows as Parquet (nulls where undefined); return the row count."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as err:
        msg = "Parquet export needs pyarrow: pip install 'pedlog[export]' (or export to csv)"
        raise UsageError(msg) from err
    # An explicit schema keeps column types when a column is all null (e.g. no range in a short clip).
    types = {"image_topic": pa.string(), "frame_id": pa.string(), "frame_index": pa.int64(), "log_time_ns": pa.int64()}
    types |= {"track_id": pa.int64(), "confirmed": pa.bool_()}
    schema = pa.schema([(name, types.get(name, pa.float64())) for name in TABLE_COLUMNS])
    table = pa.Table.from_pylist(rows, schema=schema)
    pq.write_table(table, out_path)
    return len(rows)


def _tracked(rows: list[dict[str, Any]], confirmed_only: bool) -> list[dict[str, Any]]:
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
    out_path.write_text("".join(line + "\n" for line in lines), encoding="utf-8")
    return len(lines)


def _select_topic(rows: list[dict[str, Any]], topic: str | None, path: Path) -> list[dict[str, Any]]:
    topics = pedestrian_topics(path)  # from the messages, so a camera without a single detection still counts
    if topic is None:
        if len(topics) > 1:
            msg = f"{path} has detections from several cameras ({', '.join(topics)}); choose one image topic to export"
            raise UsageError(msg)
        return rows
    if topic not in topics:
        msg = f"{path} has no pedlog output for image topic {topic!r} (it has: {', '.join(topics) or 'none'})"
        raise InputError(msg)
    return [r for r in rows if r["image_topic"] == topic]


def export(
    path: str | Path,
    fmt: str,
    out_path: str | Path,
    *,
    topic: str | None = None,
    confirmed_only: bool = True,
    force: bool = False,
) -> int:
    """Export an annotated MCAP's detections to `fmt` ('csv', 'parquet', 'mot', 'kitti'); return the rows written.

    csv and parquet hold every detection of every camera; mot and kitti hold one camera's tracked detections (only
    confirmed tracks unless confirmed_only is False), numbered by the image's frame_index (MOT 1-based, KITTI 0-based).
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
    if out_path.exists() and not force:
        msg = f"{out_path} exists; remove it or pass force (--force) to overwrite"
        raise OutputError(msg)
    if not out_path.parent.is_dir():
        msg = f"{out_path}: folder {out_path.parent} does not exist; create it first"
        raise OutputError(msg)
    rows = tracks_table(path)
    if fmt in ("mot", "kitti") or topic is not None:
        rows = _select_topic(rows, topic, path)
    try:
        return writers[fmt](rows, out_path)
    except OSError as err:
        msg = f"{out_path}: cannot write ({err.strerror or err})"
        raise OutputError(msg) from err
