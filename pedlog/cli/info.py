"""`pedlog info`: the channels, cameras and calibration of a log, as a table or JSON."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pedlog.cli.options import examples
from pedlog.errors import EXIT_DAMAGED, EXIT_OK


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the `info` subcommand to the command line's subparsers."""
    p = sub.add_parser(
        "info", help="list channels, cameras and calibration of a log",
        description="Summarise a log: its channels with message counts and rates, and the cameras pedlog can run on "
                    "with their resolution, encoding and calibration.",
        epilog=examples("pedlog info drive.mcap", "pedlog info drive.mcap --json"),
    )
    p.add_argument("log", type=Path, help="an MCAP log (an input, or an output of pedlog run)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    return p


def handle(args: argparse.Namespace) -> int:
    """Print the log's summary; return 3 when the log is damaged."""
    from pedlog.io.source import LogSource
    from pedlog.review.info import format_table, summarize

    with LogSource(args.log) as src:
        summary = summarize(src)
    # JSON keeps the log's strings exact; ensure_ascii writes every non-ASCII character (bidi overrides included) and
    # every control character as an escape, so the terminal sees only ASCII. The table escapes them visibly instead.
    print(json.dumps(summary, indent=2, ensure_ascii=True) if args.json else format_table(summary))
    return EXIT_DAMAGED if summary.get("damage") else EXIT_OK
