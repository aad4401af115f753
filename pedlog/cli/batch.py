"""`pedlog batch`: run the pipeline over many logs, in parallel processes (local) or as Ray tasks.

Progress goes to stderr: a line as each log starts (with its frame count) and ends, and meanwhile a bar per running log
on a terminal or its plain progress lines otherwise (local engine; a Ray task reports its start and end only); the
table of results goes to stdout at the end.

Exit status: 0 every log done or skipped; 1 some log failed; 3 some input log was damaged (its readable part was
processed) and none failed; 2 usage error; 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

from pedlog.cli.options import add_run_options, examples, per_log_config, run_option_groups
from pedlog.cli.sidecar import add_override_mounting, apply_sidecars
from pedlog.cmdline import positive_int
from pedlog.errors import EXIT_INTERRUPTED, OutputError, UsageError
from pedlog.paths import check_outputs, hold_outputs, write_atomic
from pedlog.review.terminal import printable

if TYPE_CHECKING:
    from pedlog.pipeline import RunConfig

# As pedlog.batch.ENGINES, written out so that building the parser imports no engine.
ENGINES = ("local", "ray")


EXAMPLES = examples(
    "pedlog batch drives/ -o annotated/",
    "pedlog batch 'drives/2024-*.mcap' -o annotated/ --jobs 2 --rerun-save-dir rrd/",
    "pedlog batch drives/ -o annotated/ --engine ray --ray-address auto --summary-json batch.json",
)


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the `batch` subcommand (with every per-log option of `pedlog run`) to the command line's subparsers."""
    p = sub.add_parser(
        "batch", help="run over many logs in parallel (local processes or Ray)",
        description="Run `pedlog run` over many logs, several at once. A log that fails is reported and the others go "
                    "on; a log whose output is already complete is skipped, so running the same command again "
                    "finishes an interrupted batch. Each log's options are those of `pedlog run`.",
        epilog=EXAMPLES,
    )
    groups = run_option_groups(p)
    groups["input"].add_argument("inputs", nargs="+", metavar="INPUT",
                                 help=".mcap files, folders (searched recursively) or globs")
    o = groups["outputs"]
    o.add_argument("-o", "--output-dir", type=Path, required=True, metavar="OUTDIR",
                   help="where OUTDIR/<stem>.annotated.mcap go (created if missing)")
    o.add_argument("--summary-json", type=Path, metavar="PATH", help="also write every log's result as JSON")
    o.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    groups["rerun"].add_argument("--rerun-save-dir", type=Path, metavar="DIR",
                                 help="save one .rrd recording per log here, named like its output")
    perf = groups["performance"]
    perf.add_argument("--engine", choices=ENGINES, default="local", help="local processes or Ray tasks")
    perf.add_argument("--jobs", type=positive_int, metavar="N", help="logs at once (default: cores // --threads)")
    perf.add_argument("--threads", type=positive_int, metavar="N",
                      help="detector threads per log (default: local cores // jobs; ray 1)")
    perf.add_argument("--ray-address", metavar="ADDR", help="join this Ray cluster (default: start a local one)")
    add_run_options(groups, single_log=False)
    add_override_mounting(groups["mounting"])
    return p


def run_config_from_args(args: argparse.Namespace, command_line: str) -> RunConfig:
    """Return the per-log options of a parsed `batch` command as a RunConfig template (input/output unset)."""
    from pedlog.pipeline import RunConfig

    options = per_log_config(args)
    # Absolute, so that every worker (on any Ray node) finds the same files.
    options["camera_file"] = args.camera_file.resolve() if args.camera_file else None
    options["model"] = args.model.resolve() if args.model else None
    options["override_mounting"] = args.override_mounting  # the mounting flags are a fallback unless this is set
    return RunConfig(
        input=Path(), output=Path(), **options, rerun_in_process=args.rerun_in_process, command_line=command_line
    )


def handle(args: argparse.Namespace) -> int:
    """Run `pedlog batch` from parsed arguments; print progress and the results table; return the exit status."""
    from pedlog.batch import discover_logs

    # One viewer or one .rrd cannot take many logs at once; --rerun-connect can (each log is its own recording).
    for flag, value in (
        ("--rerun-save", args.rerun_save),
        ("--rerun-spawn", args.rerun_spawn),
        ("--rerun-web", args.rerun_web),
    ):
        if value:
            hint = "; use --rerun-save-dir DIR for one .rrd per log" if flag == "--rerun-save" else ""
            msg = f"{flag} is for a single log (pedlog run){hint}"
            raise UsageError(msg)
    outdir: Path = args.output_dir
    if outdir.exists() and not outdir.is_dir():
        msg = f"{outdir}: exists and is not a folder; give a folder for -o"
        raise OutputError(msg)
    logs = discover_logs(args.inputs, exclude=outdir)
    for d in (outdir, args.rerun_save_dir):
        if d is None:
            continue
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            msg = f"{d}: cannot create the folder: {err.strerror or err}"
            raise OutputError(msg) from err
    # The report is rewritten by every run of the batch (a resumed batch is the same command again), so an existing one
    # needs no --force; every other rule holds (never an input, never a FIFO or device, the folder must exist).
    check_outputs({"summary JSON": args.summary_json}, list(logs), force=True)
    with hold_outputs({"summary JSON": args.summary_json}):  # to the end: another batch writing it refuses now
        return _run(args, logs, outdir)


def _run(args: argparse.Namespace, logs: list[Path], outdir: Path) -> int:
    """Plan and run the batch, print the table, write the summary JSON; return the exit status."""
    from pedlog.batch import exit_status, format_table, plan, run_batch
    from pedlog.batch.results import LogEvent, LogFrames, LogStarted
    from pedlog.cli.progress import BatchProgress

    base = run_config_from_args(args, shlex.join(["pedlog", *sys.argv[1:]]))
    cfgs = plan(logs, outdir, base, args.rerun_save_dir)
    cfgs = apply_sidecars(cfgs, args)  # LOG.pedlog.json beside a log sets its own options; checked before any log runs

    shown = None if args.quiet else BatchProgress(sys.stderr)  # bars on a terminal, plain lines otherwise

    def event(ev: LogEvent) -> None:
        # Lines name logs and quote their errors: escaped.
        if shown is None:
            return
        if isinstance(ev, LogStarted):
            shown.started(ev.index, printable(ev.name), printable(ev.line))
        elif isinstance(ev, LogFrames):
            shown.frames(ev.index, ev.done, ev.total)
        else:
            shown.ended(ev.index, printable(ev.line))

    try:
        results = run_batch(
            cfgs,
            engine=args.engine,
            jobs=args.jobs,
            threads=args.threads,
            ray_address=args.ray_address,
            events=event,
        )
    except KeyboardInterrupt:
        if shown is not None:
            shown.close()
        msg = (
            "pedlog: interrupted; the logs reported done above have complete outputs, the others none: "
            "run the same command again to do the rest"
        )
        print(msg, file=sys.stderr)
        return EXIT_INTERRUPTED
    if shown is not None:
        shown.close()
    # Each row escaped on its own: a log's name or error with a newline in it cannot forge a row.
    print("\n".join(printable(row) for row in format_table(results).splitlines()), flush=True)
    if args.summary_json:
        write_atomic(args.summary_json, json.dumps([asdict(r) for r in results], indent=2), what="summary JSON")
    return exit_status(results)
