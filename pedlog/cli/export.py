"""`pedlog export`: the tracks and detections of an annotated MCAP as CSV, Parquet, MOT or KITTI."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pedlog.errors import EXIT_DAMAGED, EXIT_OK


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the `export` subcommand to the command line's subparsers."""
    p = sub.add_parser("export", help="export tracks / detections of an annotated MCAP")
    p.add_argument("log", type=Path, help="an MCAP written by pedlog run")
    p.add_argument("--format", required=True, choices=("csv", "parquet", "mot", "kitti"))
    p.add_argument("-o", "--output", type=Path, required=True)
    p.add_argument("--topic", metavar="IMAGE_TOPIC", help="export one camera (mot and kitti need one when there are several)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    return p


def handle(args: argparse.Namespace) -> int:
    """Write the export; say how many rows it holds and what of a damaged log was lost; return 3 when it was damaged."""
    from pedlog.review.exports import export_log
    from pedlog.review.terminal import printable

    result = export_log(args.log, args.format, args.output, topic=args.topic, force=args.force)
    if result.damage:
        print(f"pedlog: warning: {printable(result.damage)}; exported what was readable before it", file=sys.stderr)
    if result.rows:
        rows = "1 row" if result.rows == 1 else f"{result.rows} rows"
        print(f"wrote {rows} to {printable(result.path)}", file=sys.stderr)
    else:
        print(f"pedlog: warning: wrote 0 rows to {printable(result.path)}: {result.note}", file=sys.stderr)
    return EXIT_DAMAGED if result.damage else EXIT_OK
