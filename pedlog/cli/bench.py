"""`pedlog bench`: a whole `pedlog run` against the decode floor, stage shares and peak memory (pedlog.tools.bench)."""

from __future__ import annotations

import argparse
from pathlib import Path

from pedlog.cli.options import examples
from pedlog.cmdline import number_type, positive_int

# As sorted(pedlog.tools.bench.SIZES), written out so that building the parser imports neither OpenCV nor numpy
# (tests/test_cli.py holds the two equal).
SIZES = ("1242x375", "1280x720")
# As pedlog.tools.bench.QUICK (tests/test_bench.py holds the two equal).
QUICK = {"frames": 6, "rig_frames": 2, "repeat": 1}
DEFAULTS = {"frames": 300, "rig_frames": 50, "repeat": 3}
non_negative_int = number_type(int, lambda v: v >= 0, "a whole number of at least 0")


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the `bench` subcommand to the command line's subparsers."""
    p = sub.add_parser(
        "bench", help="time a whole pedlog run against only decoding the log's JPEGs, per stage, with peak memory",
        description="Generate JPEG camera logs of pedestrians in street scenes (1242x375, 1280x720, and a six-camera "
                    "1280x720 rig like nuScenes'), run `pedlog run` on them as a user does, and report the whole "
                    "process's and the loop's time over the decode floor (reading and decoding the same JPEGs once "
                    "with OpenCV), the time to first frame, the share of each stage, the extra cost of saving an .rrd "
                    "and peak memory. For each one-camera log it also times the shipped networks alone and a "
                    "start-up floor (imports and the two onnxruntime sessions), and reports the lowest ratio any run "
                    "of these networks could reach on this machine's cores. Rounds alternate the logs; medians are "
                    "reported with each round's figure.",
        epilog=examples("pedlog bench", "pedlog bench --sizes 1242x375 --repeat 5 --json bench.json",
                        "pedlog bench --quick"),
    )
    p.add_argument("--frames", type=positive_int, metavar="N",
                   help=f"frames per single-camera log (default {DEFAULTS['frames']}; --quick: {QUICK['frames']})")
    p.add_argument("--sizes", nargs="+", choices=SIZES, default=list(SIZES), help="image sizes to run")
    p.add_argument("--rig-frames", type=non_negative_int, metavar="N",
                   help=f"frames per camera of the six-camera 1280x720 log (default {DEFAULTS['rig_frames']}; "
                        f"--quick: {QUICK['rig_frames']}; 0: no rig)")
    p.add_argument("--repeat", type=positive_int, metavar="N",
                   help=f"rounds of every log (floors, plain run, .rrd run); report medians (default "
                        f"{DEFAULTS['repeat']}; --quick: {QUICK['repeat']})")
    p.add_argument("--long-factor", type=positive_int, default=1, metavar="K",
                   help="also run a log K times longer: peak memory against log length, the .rrd's cost split into a "
                        "fixed part and a part per frame, copying against reading; 1 is off")
    p.add_argument("--long-repeat", type=positive_int, default=1, metavar="N",
                   help="alternate the plain and the .rrd runs of the long log this many times")
    p.add_argument("--diagnostics", action="store_true",
                   help="also run each size decoded inline, with the detector's first stage alone, with rerun in the "
                        "pipeline's own process, and stored as H.264 video")
    p.add_argument("--quick", action="store_true",
                   help="tiny logs and one round: checks that every figure is computed; the figures mean nothing")
    p.add_argument("--json", type=Path, metavar="PATH", help="also write the figures as JSON")
    return p


def handle(args: argparse.Namespace) -> int:
    """Run the benchmark and print the report."""
    from pedlog.tools.bench import run_bench

    base = QUICK if args.quick else DEFAULTS
    frames = args.frames if args.frames is not None else base["frames"]
    rig = args.rig_frames if args.rig_frames is not None else base["rig_frames"]
    repeat = args.repeat if args.repeat is not None else base["repeat"]
    return run_bench(frames, args.sizes, args.long_factor, repeat, args.long_repeat, args.json, rig_frames=rig,
                     with_diagnostics=args.diagnostics)
