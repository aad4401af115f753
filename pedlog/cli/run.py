"""`pedlog run`: one log in, an annotated MCAP (and optionally a rerun recording) out, a summary on stderr."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from pedlog import signals
from pedlog.cli.options import add_run_options, examples, per_log_config, run_option_groups
from pedlog.cmdline import positive_int
from pedlog.errors import EXIT_DAMAGED, EXIT_OK
from pedlog.paths import check_input_path, check_outputs, hold_outputs, write_atomic
from pedlog.review.terminal import printable

if TYPE_CHECKING:
    from pedlog.pipeline import RunSummary


EXAMPLES = examples(
    "pedlog run drive.mcap -o drive.annotated.mcap",
    "pedlog run drive.mcap -o out.mcap --rerun-save out.rrd --force",
    "pedlog run drive.mcap -o out.mcap --topics /cam_front/image_raw --camera-height 1.65 --camera-pitch 2",
    "pedlog run drive.mcap -o out.mcap --range-event 15 --ttc-event 3 --max-frames 500",
)


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the `run` subcommand to the command line's subparsers."""
    p = sub.add_parser(
        "run", help="detect, range and track pedestrians; write an annotated MCAP",
        description="Detect pedestrians in every frame of a log's cameras, estimate their range, track them and write "
                    "an annotated copy of the log (and optionally a rerun recording). Progress goes to stderr: a bar "
                    "on a terminal, a line every few percent otherwise.",
        epilog=EXAMPLES,
    )
    groups = run_option_groups(p)
    groups["input"].add_argument("log", type=Path, help="the MCAP log to process (or a rosbag2 folder holding one)")
    o = groups["outputs"]
    o.add_argument("-o", "--output", type=Path, required=True, metavar="OUT.mcap", help="the annotated copy to write")
    o.add_argument("--summary-json", type=Path, metavar="PATH", help="also write the run summary as JSON")
    o.add_argument("--quiet", action="store_true", help="no progress or summary on stderr")
    add_run_options(groups)
    groups["performance"].add_argument("--threads", type=positive_int, metavar="N",
                                       help="frames detected at once, each by a single-threaded detector "
                                            "(default: every core)")
    return p


def handle(args: argparse.Namespace) -> int:
    """Run the pipeline over one log; print the summary and warnings; return the exit status."""
    if (args.rerun_save or args.rerun_spawn or args.rerun_web or args.rerun_connect) and not args.rerun_in_process:
        from pedlog.review import viz_process

        viz_process.prestart()  # rerun's import beside the pipeline's, not beside its first frames
    from pedlog.cli.progress import FrameProgress
    from pedlog.pipeline import RunConfig, run

    shown = None if args.quiet else FrameProgress(sys.stderr)  # a bar on a terminal, plain lines otherwise

    def progress(line: str) -> None:
        if shown is not None:
            shown.write(printable(line))  # lines name the log's topics: escaped

    cfg = RunConfig(
        input=args.log,
        output=args.output,
        **per_log_config(args),
        rerun_save=args.rerun_save,
        rerun_spawn=args.rerun_spawn,
        rerun_web=args.rerun_web,
        rerun_in_process=args.rerun_in_process,
        threads=args.threads,
        command_line=shlex.join(["pedlog", *sys.argv[1:]]),
        progress=progress,
        frame_progress=shown,
    )
    # Every file this run writes, checked together before any work (the pipeline checks its own two again).
    from pedlog.io.rosbag2 import resolve_log

    check_input_path(args.log)
    outs = {"output log": args.output, "rerun recording": args.rerun_save, "summary JSON": args.summary_json}
    check_outputs(outs, [resolve_log(args.log)], force=args.force)  # a rosbag2 folder: its .mcap must not be overwritten
    # Every name locked before any work, to the end of the report (pedlog.paths): a second run refuses now.
    with hold_outputs(outs) as locks:
        try:
            summary = run(cfg)
        finally:
            if shown is not None:
                shown.close()  # before the summary or the error line, which go below the bar
        # The outputs are complete and in place: a stop signal now would only cut their report short (and could not
        # honestly say "no output written"), so it is noted and the report finished.
        with signals.held(release=False):
            return _report(args, summary, locks.removed)


def _report(args: argparse.Namespace, summary: RunSummary, removed: list[Path]) -> int:
    """Print a finished run's summary, events, skipped frames and damage; write --summary-json; return the status."""
    for stale in removed:  # killed runs' temporary files of these outputs, removed when their names were locked
        print(f"pedlog: warning: removed {printable(str(stale))}, left by an earlier run that was killed", file=sys.stderr)
    if args.summary_json:
        write_atomic(args.summary_json, summary.to_json(), what="summary JSON")
    if not args.quiet:
        frames = sum(summary.frames.values())
        dets = sum(summary.detections.values())
        print(
            f"wrote {printable(summary.output)}: {frames} frames, {dets} detections, {summary.messages_copied} input messages "
            f"copied, {len(summary.events)} events, {summary.seconds:.1f} s "
            f"({frames / max(summary.seconds, 1e-9):.1f} frames/s)",
            file=sys.stderr,
        )
        for ev in summary.events:
            print(f"  event: {printable(describe_event(ev))}", file=sys.stderr)
        for topic, reasons in summary.skipped.items():
            for reason, n in reasons.items():
                print(f"  skipped {n} frame(s) of {printable(topic)}: {printable(reason)}", file=sys.stderr)
    if summary.damage:
        print(f"pedlog: warning: {printable(summary.damage)}", file=sys.stderr)
        return EXIT_DAMAGED
    return EXIT_OK


def describe_event(ev: dict) -> str:
    """Return one line for an event: when, which track, what crossed which threshold."""
    ts = ev.get("timestamp") or {}
    t = ts.get("sec", 0) + ts.get("nsec", 0) * 1e-9
    what = {"range_below": ("range", "m"), "ttc_below": ("time to collision", "s")}.get(ev.get("kind"), (ev.get("kind"), ""))
    return (
        f"t={t:.2f} {ev.get('image_topic', '')} track {ev.get('track_id')}: {what[0]} {ev.get('value', float('nan')):.1f}"
        f" {what[1]} < {ev.get('threshold')} {what[1]}"
    )
