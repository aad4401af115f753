"""The `pedlog` command: arguments -> pipeline; a PedlogError becomes one line on stderr and an exit code.

Exit status: 0 done; 1 error (nothing written); 2 usage error; 3 done, but the input log was damaged (truncated or
corrupt): everything readable before the damage was processed and copied, and stderr says what was lost;
128 + the signal's number when stopped by SIGINT (Ctrl-C, 130), SIGHUP (129) or SIGTERM (143): one line, nothing
written. `pedlog batch` has its own meaning for 1 and 3 (see pedlog.cli.batch).

One module per subcommand, each with `add_parser(sub)` and `handle(args)`; a handler imports the machinery it needs
(pipeline, batch engines, bench) when it runs, so `pedlog --version` and `pedlog --help` stay light. This module
imports the subcommands only inside main(), after the stop-signal handlers are in place (pedlog.signals): a signal
during any import after that still gives the one line.
"""

from __future__ import annotations

import sys
from types import ModuleType
from typing import TYPE_CHECKING, NoReturn

from pedlog import signals
from pedlog.errors import EXIT_ERROR, EXIT_INTERRUPTED, EXIT_USAGE, PedlogError
from pedlog.review.terminal import printable

if TYPE_CHECKING:
    import argparse


def _commands() -> dict[str, ModuleType]:
    """Return the subcommands' modules, in the order `pedlog --help` lists them."""
    from pedlog.cli import batch, bench, events, export, info, run

    return {"info": info, "run": run, "events": events, "export": export, "batch": batch, "bench": bench}


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    from pedlog.cli.options import Parser, examples
    from pedlog.version import __version__

    epilog = examples(
        "pedlog info drive.mcap",
        "pedlog run drive.mcap -o drive.annotated.mcap --rerun-save drive.rrd",
        "pedlog events drive.annotated.mcap",
        "pedlog export drive.annotated.mcap --format csv -o tracks.csv",
        "pedlog batch drives/ -o annotated/",
    )
    epilog += "\n\nexit status: 0 done; 1 error; 2 usage error; 3 done, but the input was damaged; 130 interrupted"
    p = Parser(prog="pedlog", description="Pedestrians, range and tracks in recorded drives (MCAP). "
               "`pedlog COMMAND --help` describes each command.", epilog=epilog)
    p.add_argument("--version", action="version", version=f"pedlog {__version__}")
    sub = p.add_subparsers(dest="command", parser_class=Parser)
    for module in _commands().values():
        module.add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the exit status.

    Takes over SIGINT, SIGTERM and SIGHUP for the rest of the process: each unwinds the command like Ctrl-C.
    """
    try:
        signals.install()  # first: the imports below (numpy, onnxruntime, ...) can take seconds
        parser = build_parser()
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help(sys.stderr)
            return EXIT_USAGE
        status = _commands()[args.command].handle(args)
    except BaseException as err:  # every exception: one may be a stop signal in disguise (see _failed)
        return _failed(err)
    signum = signals.received()
    if status == EXIT_INTERRUPTED and signum is not None:
        return signals.exit_code(signum)  # `pedlog batch` reports its interrupt itself, as Ctrl-C's status
    return status


def entry() -> NoReturn:
    """The `pedlog` process (the console script and `python -m pedlog`): run main() and exit with its status.

    After a stop signal the process leaves with os._exit, once stdout and stderr are flushed: a signal can cut a C
    extension's start-up short (onnxruntime's import, whose C++ globals are then half built), and destroying those at
    the interpreter's exit calls std::terminate, which aborts the process (status -6, "terminate called without an
    active exception") in place of 128 + the signal. Everything pedlog writes or removes is settled when main()
    returns; what is skipped is the interpreter's and the libraries' own finalisers.
    """
    status = main()
    if signals.received() is not None:
        signals.exit_at_once(status)
    sys.exit(status)


def _failed(err: BaseException) -> int:
    """Print the one line for an exception that ended the command and return its exit status (or re-raise it)."""
    signum = signals.received()
    if signum is not None:
        # Whatever the exception became: an interrupt inside a C extension's start-up surfaces as its ImportError
        # (onnxruntime: "initialization failed"), and the outputs were discarded on the way here all the same.
        print(f"pedlog: interrupted by {signals.signal_name(signum)}; no output written", file=sys.stderr)
        return signals.exit_code(signum)
    if isinstance(err, PedlogError):
        print(f"pedlog: error: {printable(str(err))}", file=sys.stderr)  # messages quote log strings: escaped
        return err.exit_code
    if isinstance(err, KeyboardInterrupt):  # raised without a signal (the handlers are installed in the main thread only)
        print("pedlog: interrupted; no output written", file=sys.stderr)
        return EXIT_INTERRUPTED
    if isinstance(err, BrokenPipeError):
        return EXIT_ERROR
    raise err
