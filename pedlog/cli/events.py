"""`pedlog events`: list the events of an annotated MCAP (time, camera, track, kind, range, time to collision)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pedlog.cli.options import examples
from pedlog.errors import EXIT_DAMAGED, EXIT_OK

EXAMPLES = examples(
    "pedlog events drive.annotated.mcap",
    "pedlog events drive.annotated.mcap --json > events.json",
)


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the `events` subcommand to the command line's subparsers."""
    p = sub.add_parser(
        "events", help="list the events (close pedestrians, short times to collision) of an annotated MCAP",
        description="List the events that `pedlog run` wrote to /pedlog/events, in time order: the time (seconds from "
                    "the log's start), the camera, the track, the kind (range: closer than --range-event; ttc: time "
                    "to collision under --ttc-event), and the track's range and time to collision in that frame.",
        epilog=EXAMPLES,
    )
    p.add_argument("log", type=Path, help="an MCAP written by pedlog run")
    p.add_argument("--json", action="store_true", help="print JSON (one object per event, exact strings) instead of a table")
    return p


def handle(args: argparse.Namespace) -> int:
    """Print the output's events; return 3 when the output is damaged (the events before the damage are listed)."""
    import sys

    from pedlog.review.eventlist import format_events, list_events
    from pedlog.review.terminal import printable

    listing = list_events(args.log)
    # As `pedlog info --json`: ensure_ascii keeps the terminal to ASCII while the strings stay exact.
    print(json.dumps(listing.rows, indent=2, ensure_ascii=True) if args.json else format_events(listing.rows))
    if listing.damage:
        print(f"pedlog: warning: {printable(listing.damage)}; listed the events before it", file=sys.stderr)
        return EXIT_DAMAGED
    return EXIT_OK
