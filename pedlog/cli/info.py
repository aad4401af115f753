"""`pedlog info`: the channels, cameras, calibration and mounting of a log, as a table or JSON."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pedlog.cli.options import examples, finite_number, mounting_angle, positive_number
from pedlog.errors import EXIT_DAMAGED, EXIT_OK


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the `info` subcommand to the command line's subparsers."""
    p = sub.add_parser(
        "info", help="list channels, cameras, calibration and mounting of a log",
        description="Summarise a log: its channels with message counts and rates, and the cameras pedlog can run on "
                    "with their resolution, encoding, calibration and mounting (and where each comes from, as a run "
                    "with the same camera options would take them); times, chunks, attachments and metadata; on an "
                    "output of pedlog run, its model, frames annotated, tracks and events.",
        epilog=examples("pedlog info drive.mcap", "pedlog info drive.mcap --json",
                        "pedlog info drive.mcap --camera-file rig.json --camera-height 1.4"),
    )
    p.add_argument("log", type=Path, help="an MCAP log (an input, or an output of pedlog run)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    # The camera options of `pedlog run`, so that info shows what a run with them would use for each camera.
    g = p.add_argument_group("camera (as for pedlog run: shows what a run with them would use)")
    g.add_argument("--camera-height", type=positive_number, metavar="M", help="camera height above the ground (m)")
    g.add_argument("--camera-pitch", type=mounting_angle, metavar="DEG", help="camera pitch, positive looking down")
    g.add_argument("--camera-roll", type=mounting_angle, metavar="DEG", help="camera roll (degrees)")
    g.add_argument("--camera-file", type=Path, metavar="FILE", help="intrinsics and mounting, per camera (see README)")
    for k in ("fx", "fy", "cx", "cy"):
        g.add_argument(f"--{k}", type=positive_number if k.startswith("f") else finite_number,
                       help="intrinsics in pixels (all four together)")
    g.add_argument("--ground-frame", default="base_footprint", help="tf frame of the ground under the vehicle")
    return p


def handle(args: argparse.Namespace) -> int:
    """Print the log's summary; return 3 when the log is damaged."""
    from pedlog.errors import DecodeError
    from pedlog.io.source import LogSource
    from pedlog.pipeline.cameras import plan_cameras
    from pedlog.pipeline.config import RunConfig
    from pedlog.review.info import format_table, summarize

    cfg = RunConfig(
        input=args.log, output=Path(), camera_height=args.camera_height, camera_pitch_deg=args.camera_pitch,
        camera_roll_deg=args.camera_roll, camera_file=args.camera_file, fx=args.fx, fy=args.fy, cx=args.cx,
        cy=args.cy, ground_frame=args.ground_frame,
    )
    with LogSource(args.log) as src:
        setups = None
        if src.cameras():
            try:
                setups = {s.channel.topic: s.describe() for s in plan_cameras(cfg, src)}
            except DecodeError:  # a damaged calibration or /tf_static message: the summary says what is damaged
                setups = None
        summary = summarize(src, setups)
    # JSON keeps the log's strings exact; ensure_ascii writes every non-ASCII character (bidi overrides included) and
    # every control character as an escape, so the terminal sees only ASCII. The table escapes them visibly instead.
    print(json.dumps(summary, indent=2, ensure_ascii=True) if args.json else format_table(summary))
    return EXIT_DAMAGED if summary.get("damage") else EXIT_OK
