"""`pedlog bench`: speed, time per stage and peak memory on generated logs (the work is pedlog.tools.bench's)."""

from __future__ import annotations

import argparse
from pathlib import Path

from pedlog.cli.options import examples
from pedlog.cmdline import positive_int

# As sorted(pedlog.tools.bench.SIZES), written out so that building the parser imports neither OpenCV nor numpy
# (tests/test_cli.py holds the two equal).
SIZES = ("1242x375", "1280x720")


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the `bench` subcommand to the command line's subparsers."""
    p = sub.add_parser(
        "bench", help="measure speed, time per stage and peak memory on generated logs",
        description="Generate logs of pedestrians in street scenes, run the pipeline on them with and without a rerun "
                    "recording, and report frames per second, time per stage and peak memory.",
        epilog=examples("pedlog bench", "pedlog bench --frames 100 --sizes 1242x375 --long-factor 1 --json bench.json"),
    )
    p.add_argument("--frames", type=positive_int, default=200, metavar="N", help="frames per log")
    p.add_argument("--sizes", nargs="+", choices=SIZES, default=list(SIZES), help="image sizes to run")
    p.add_argument("--long-factor", type=positive_int, default=10, metavar="K",
                   help="also run a log this many times longer (1: skip)")
    p.add_argument("--repeat", type=positive_int, default=3, metavar="N",
                   help="alternate the plain and the .rrd runs this many times; report medians")
    p.add_argument("--long-repeat", type=positive_int, default=1, metavar="N",
                   help="alternate the plain and the .rrd runs of the long log this many times")
    p.add_argument("--json", type=Path, metavar="PATH", help="also write the figures as JSON")
    return p


def handle(args: argparse.Namespace) -> int:
    """Run the benchmark and print the report."""
    from pedlog.tools.bench import run_bench

    return run_bench(args.frames, args.sizes, args.long_factor, args.repeat, args.long_repeat, args.json)
