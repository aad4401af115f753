"""The `pedlog` command: arguments -> pipeline; a PedlogError becomes one line on stderr and an exit code.

Exit status: 0 done; 1 error (nothing written); 2 usage error; 3 done, but the input log was damaged (truncated or
corrupt): everything readable before the damage was processed and copied, and stderr says what was lost;
130 interrupted (nothing written). `pedlog batch` has its own meaning for 1 and 3 (see pedlog.cli.batch).

One module per subcommand, each with `add_parser(sub)` and `handle(args)`; a handler imports the machinery it needs
(pipeline, batch engines, bench) when it runs, so `pedlog --version` and `pedlog --help` stay light.
"""

from __future__ import annotations

import argparse
import sys

from pedlog.cli import batch, bench, export, info, run
from pedlog.cli.options import Parser
from pedlog.errors import EXIT_ERROR, EXIT_INTERRUPTED, EXIT_USAGE, PedlogError
from pedlog.version import __version__

# In the order `pedlog --help` lists them.
_COMMANDS = {"info": info, "run": run, "export": export, "batch": batch, "bench": bench}


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    p = Parser(prog="pedlog", description="Pedestrians, range and tracks in recorded drives (MCAP).")
    p.add_argument("--version", action="version", version=f"pedlog {__version__}")
    sub = p.add_subparsers(dest="command", parser_class=Parser)
    for module in _COMMANDS.values():
        module.add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the exit status."""
    try:
        args = build_parser().parse_args(argv)
        if args.command is None:
            build_parser().print_help(sys.stderr)
            return EXIT_USAGE
        return _COMMANDS[args.command].handle(args)
    except PedlogError as err:
        print(f"pedlog: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print("pedlog: interrupted; no output written", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return EXIT_ERROR
