"""The `pedlog` command: arguments -> pipeline; a PedlogError becomes one line on stderr and an exit code.

Exit status: 0 done; 1 error (nothing written); 2 usage error; 3 done, but the input log was damaged (truncated or
corrupt): everything readable before the damage was processed and copied, and stderr says what was lost;
130 interrupted (nothing written).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from pedlog import __version__
from pedlog.batch import add_batch_parser, run_batch_command
from pedlog.tools.bench import add_bench_parser, run_bench_command
from pedlog.cmdline import add_verifier_options, positive_float, positive_int, probability, verifier_choice
from pedlog.errors import PedlogError, UsageError

EXIT_DAMAGED = 3
T = TypeVar("T")
EXIT_INTERRUPTED = 130


class _Parser(argparse.ArgumentParser):
    """argparse that raises UsageError instead of exiting, so every error takes the same one-line path."""

    def error(self, message: str) -> None:  # type: ignore[override]
        msg = f"{self.prog}: {message} (see {self.prog} --help)"
        raise UsageError(msg)


def _add_run_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("camera")
    g.add_argument("--topics", nargs="+", metavar="T", help="camera topics to process (default: every camera channel)")
    g.add_argument("--camera-height", type=positive_float, metavar="M", help="camera height above the ground (m)")
    g.add_argument("--camera-pitch", type=float, metavar="DEG", help="camera pitch, positive looking down (degrees)")
    g.add_argument("--camera-roll", type=float, metavar="DEG", help="camera roll (degrees)")
    g.add_argument("--camera-file", type=Path, metavar="JSON", help="intrinsics and mounting (see README)")
    for k in ("fx", "fy", "cx", "cy"):
        g.add_argument(f"--{k}", type=float, help="intrinsics in pixels (all four together), overriding the log's")
    g.add_argument("--ground-frame", default="base_footprint", help="tf frame of the ground under the vehicle")
    g.add_argument("--time-source", choices=("log", "publish", "header"), default="log",
                   help="which timestamp orders and labels the output (default: log)")
    d = p.add_argument_group("detector")
    d.add_argument("--detector-threshold", type=probability, default=None, metavar="P",
                   help="final pedestrian score a detection needs (default: the model's validated operating point, "
                        "recorded in its metadata; see pedlog/models/MODEL_CARD.md)")
    d.add_argument("--model", type=Path, help="an ONNX model following pedlog's model contract (default: shipped)")
    add_verifier_options(d)
    d.add_argument("--min-height", type=positive_float, default=50.0, metavar="PX",
                   help="smallest pedestrian height searched for (px)")
    d.add_argument("--max-frames", type=int, metavar="N", help="process at most N frames per camera (all messages are still copied)")
    e = p.add_argument_group("events")
    e.add_argument("--range-event", type=positive_float, default=10.0, metavar="M", help="mark pedestrians closer than M metres")
    e.add_argument("--ttc-event", type=positive_float, default=2.0, metavar="S", help="mark time to collision below S seconds")
    o = p.add_argument_group("output")
    o.add_argument("--force", action="store_true", help="overwrite an existing output")
    o.add_argument("--chunk-size", type=int, default=4 * 1024 * 1024, metavar="BYTES")
    o.add_argument("--compression", choices=("auto", "none", "lz4", "zstd"), default="auto",
                   help="chunk compression (auto: an indexed input's chunks are copied as they are and pedlog's own "
                        "channels get lz4; an unindexed input is rewritten, none for JPEG/PNG logs and lz4 for raw "
                        "images; none/lz4/zstd rewrite every chunk)")
    r = p.add_argument_group("rerun")
    r.add_argument("--rerun-save", type=Path, metavar="PATH.rrd", help="save a rerun recording")
    r.add_argument("--rerun-spawn", action="store_true", help="spawn a rerun viewer")
    r.add_argument("--rerun-connect", metavar="URL", help="stream to a running viewer (e.g. rerun+http://127.0.0.1:9876/proxy)")
    r.add_argument("--rerun-web", action="store_true", help="serve the web viewer")
    r.add_argument("--rerun-web-host", default="127.0.0.1", help="address the web viewer binds to (default localhost)")
    r.add_argument("--rerun-thin", type=int, default=1, metavar="N", help="send every Nth image to rerun (long logs)")
    r.add_argument("--rerun-in-process", action="store_true",
                   help="run rerun in pedlog's own process (default: a child process beside the pipeline)")


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    p = _Parser(prog="pedlog", description="Pedestrians, range and tracks in recorded drives (MCAP).")
    p.add_argument("--version", action="version", version=f"pedlog {__version__}")
    sub = p.add_subparsers(dest="command", parser_class=_Parser)
    info = sub.add_parser("info", help="list channels, cameras and calibration of a log")
    info.add_argument("log", type=Path)
    info.add_argument("--json", action="store_true", help="print JSON instead of a table")
    run = sub.add_parser("run", help="detect, range and track pedestrians; write an annotated MCAP")
    run.add_argument("log", type=Path)
    run.add_argument("-o", "--output", type=Path, required=True, metavar="OUT.mcap")
    run.add_argument("--quiet", action="store_true", help="no progress or summary on stderr")
    run.add_argument("--summary-json", type=Path, metavar="PATH", help="also write the run summary as JSON")
    _add_run_options(run)
    exp = sub.add_parser("export", help="export tracks / detections of an annotated MCAP")
    exp.add_argument("log", type=Path, help="an MCAP written by pedlog run")
    exp.add_argument("--format", required=True, choices=("csv", "parquet", "mot", "kitti"))
    exp.add_argument("-o", "--output", type=Path, required=True)
    add_batch_parser(sub)
    add_bench_parser(sub)
    return p


def _run(args: argparse.Namespace) -> int:
    from pedlog.pipeline import RunConfig, run

    def progress(line: str) -> None:
        if not args.quiet:
            print(line, file=sys.stderr, flush=True)

    cfg = RunConfig(
        input=args.log, output=args.output, force=args.force, topics=args.topics,
        camera_height=args.camera_height, camera_pitch_deg=args.camera_pitch, camera_roll_deg=args.camera_roll,
        camera_file=args.camera_file, fx=args.fx, fy=args.fy, cx=args.cx, cy=args.cy, ground_frame=args.ground_frame,
        detector_threshold=args.detector_threshold, model=args.model, verifier=verifier_choice(args),
        min_height_px=args.min_height,
        max_frames=args.max_frames, time_source=args.time_source, chunk_size=args.chunk_size,
        compression=args.compression, range_event_m=args.range_event, ttc_event_s=args.ttc_event,
        rerun_save=args.rerun_save, rerun_spawn=args.rerun_spawn, rerun_connect=args.rerun_connect,
        rerun_web=args.rerun_web, rerun_web_host=args.rerun_web_host, rerun_thin=args.rerun_thin,
        rerun_in_process=args.rerun_in_process,
        command_line=shlex.join(["pedlog", *sys.argv[1:]]), progress=progress,
    )
    summary = run(cfg)
    if summary.removed_stale_temp:
        print(f"pedlog: warning: removed {summary.removed_stale_temp}, left by an earlier run that was killed", file=sys.stderr)
    if args.summary_json:
        args.summary_json.write_text(summary.to_json())
    if not args.quiet:
        frames = sum(summary.frames.values())
        dets = sum(summary.detections.values())
        print(
            f"wrote {summary.output}: {frames} frames, {dets} detections, {summary.messages_copied} input messages "
            f"copied, {len(summary.events)} events, {summary.seconds:.1f} s ({frames / max(summary.seconds, 1e-9):.1f} frames/s)",
            file=sys.stderr,
        )
        for ev in summary.events:
            print(f"  event: {_describe_event(ev)}", file=sys.stderr)
        for topic, reasons in summary.skipped.items():
            for reason, n in reasons.items():
                print(f"  skipped {n} frame(s) of {topic}: {reason}", file=sys.stderr)
    if summary.damage:
        print(f"pedlog: warning: {summary.damage}", file=sys.stderr)
        return EXIT_DAMAGED
    return 0


def _describe_event(ev: dict) -> str:
    """One line for an event: when, which track, what crossed which threshold."""
    ts = ev.get("timestamp") or {}
    t = ts.get("sec", 0) + ts.get("nsec", 0) * 1e-9
    what = {"range_below": ("range", "m"), "ttc_below": ("time to collision", "s")}.get(ev.get("kind"), (ev.get("kind"), ""))
    return (
        f"t={t:.2f} {ev.get('image_topic', '')} track {ev.get('track_id')}: {what[0]} {ev.get('value', float('nan')):.1f} {what[1]}"
        f" < {ev.get('threshold')} {what[1]}"
    )


def _info(args: argparse.Namespace) -> int:
    from pedlog.review.info import format_table, summarize
    from pedlog.io.source import LogSource

    with LogSource(args.log) as src:
        summary = summarize(src)
    print(json.dumps(summary, indent=2) if args.json else format_table(summary))
    return EXIT_DAMAGED if summary.get("damage") else 0


def _export(args: argparse.Namespace) -> int:
    from pedlog.review.exports import export

    export(args.log, args.format, args.output)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the exit status."""
    try:
        args = build_parser().parse_args(argv)
        if args.command is None:
            build_parser().print_help(sys.stderr)
            return 2
        return {"info": _info, "run": _run, "export": _export, "batch": run_batch_command, "bench": run_bench_command}[args.command](args)
    except PedlogError as err:
        print(f"pedlog: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print("pedlog: interrupted; no output written", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return 1
