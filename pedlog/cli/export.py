"""`pedlog export`: the tracks and detections of an annotated MCAP as CSV, Parquet, MOT or KITTI."""

from __future__ import annotations

import argparse
from pathlib import Path

from pedlog.errors import EXIT_OK


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the `export` subcommand to the command line's subparsers."""
    p = sub.add_parser("export", help="export tracks / detections of an annotated MCAP")
    p.add_argument("log", type=Path, help="an MCAP written by pedlog run")
    p.add_argument("--format", required=True, choices=("csv", "parquet", "mot", "kitti"))
    p.add_argument("-o", "--output", type=Path, required=True)
    return p


def handle(args: argparse.Namespace) -> int:
    """Write the export."""
    from pedlog.review.exports import export

    export(args.log, args.format, args.output)
    return EXIT_OK
