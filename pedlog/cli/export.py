"""`pedlog export`: the tracks and detections of an annotated MCAP as CSV, Parquet, MOT or KITTI."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pedlog.cli.options import examples
from pedlog.errors import EXIT_DAMAGED, EXIT_OK

# As pedlog.review.exports.FORMATS, written out so that building the parser imports no reader (tests/test_cli_help.py).
FORMATS = ("csv", "parquet", "mot", "kitti")

EXAMPLES = examples(
    "pedlog export drive.annotated.mcap --format csv -o tracks.csv",
    "pedlog export drive.annotated.mcap --format parquet -o tracks.parquet --topic /cam_front/image_raw",
    "pedlog export drive.annotated.mcap --format mot -o front.txt --topic /cam_front/image_raw --all-tracks",
)


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the `export` subcommand to the command line's subparsers."""
    p = sub.add_parser(
        "export", help="export tracks / detections of an annotated MCAP",
        description="Write the detections of an MCAP that `pedlog run` wrote as a table (csv, parquet: every detection "
                    "with its track, box, head and feet, ranges and time to collision) or as tracker results for "
                    "TrackEval (mot: MOTChallenge, 1-based frames; kitti: KITTI tracking, 0-based frames). mot and "
                    "kitti hold one camera's confirmed tracks; the number of rows written, and of detections left "
                    "out, goes to stderr.",
        epilog=EXAMPLES,
    )
    i = p.add_argument_group("input")
    i.add_argument("log", type=Path, help="an MCAP written by pedlog run")
    i.add_argument("--topic", metavar="IMAGE_TOPIC",
                   help="export this camera only (mot and kitti need one when the output has several)")
    i.add_argument("--all-tracks", action="store_true",
                   help="mot and kitti: include tentative (unconfirmed) tracks, which are left out by default")
    o = p.add_argument_group("outputs")
    o.add_argument("--format", required=True, choices=FORMATS, help="what to write")
    o.add_argument("-o", "--output", type=Path, required=True, metavar="PATH", help="the file to write")
    o.add_argument("--force", action="store_true", help="overwrite an existing output file")
    return p


def handle(args: argparse.Namespace) -> int:
    """Write the export; say how many rows it holds, what it left out and what of a damaged log was lost."""
    from pedlog.review.exports import export_log
    from pedlog.review.terminal import printable

    result = export_log(
        args.log, args.format, args.output, topic=args.topic, confirmed_only=not args.all_tracks, force=args.force
    )
    if result.damage:
        print(f"pedlog: warning: {printable(result.damage)}; exported what was readable before it", file=sys.stderr)
    if result.rows:
        line = f"wrote {_count(result.rows, 'row')} to {printable(result.path)}"
    else:
        line = f"pedlog: warning: wrote 0 rows to {printable(result.path)}: {result.note}"
    print(line + left_out(result.tentative, result.untracked), file=sys.stderr)
    return EXIT_DAMAGED if result.damage else EXIT_OK


def left_out(tentative: int, untracked: int) -> str:
    """Return what of a mot / kitti export's detections was left out, as the end of its rows line ("" for nothing)."""
    parts = []
    if tentative:
        parts.append(f"{_count(tentative, 'detection')} on tentative tracks (--all-tracks keeps them)")
    if untracked:
        parts.append(f"{untracked} on no track" if parts else f"{_count(untracked, 'detection')} on no track")
    return f"; left out {' and '.join(parts)}" if parts else ""


def _count(n: int, noun: str) -> str:
    """Return "1 row" or "n rows"."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"
