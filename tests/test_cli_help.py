"""`pedlog COMMAND --help`: defaults, examples and grouped options; usage errors name pedlog once."""

from __future__ import annotations

import argparse
import re
import shlex
from pathlib import Path

import pytest

from pedlog.cli import build_parser, main
from pedlog.cli.options import RANGE_EVENT_M, TTC_EVENT_S
from pedlog.pipeline import RunConfig

COMMANDS = ["info", "run", "events", "export", "batch", "bench"]
# The groups of run and batch, in the order --help lists them.
RUN_GROUPS = ["input", "detection", "geometry and mounting", "tracking and events", "outputs", "rerun"]


def _help(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    """Return what `pedlog ARGV --help` prints (argparse exits 0 after printing it)."""
    with pytest.raises(SystemExit) as exit_:
        main([*argv, "--help"])
    assert exit_.value.code == 0
    out, err = capsys.readouterr()
    assert err == ""
    return out


def _sections(text: str) -> list[str]:
    """Return the titles of the help's sections (lines like 'input:' at the left margin), in order."""
    return [m.group(1) for m in re.finditer(r"^([a-z][a-z ]*):$", text, re.MULTILINE)]


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    (sub,) = (a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_examples_that_parse(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    """Each --help ends with examples of that command, and every example is a command line its parser accepts."""
    text = _help(capsys, command)
    examples = text.split("examples:\n", 1)[1].splitlines()
    lines = [line.strip() for line in examples if line.startswith(f"  pedlog {command} ")]
    assert lines, text
    parser = build_parser()
    for line in lines:
        argv = shlex.split(line.split(" > ")[0])[1:]  # as a shell splits it, without a redirection
        assert parser.parse_args(argv).command == command, line


def test_the_top_level_help_lists_every_command_and_examples(capsys: pytest.CaptureFixture[str]) -> None:
    text = _help(capsys)
    for command in COMMANDS:
        assert re.search(rf"^    {command} +\S", text, re.MULTILINE), command
    assert "examples:\n  pedlog info drive.mcap\n" in text
    assert "3 done, but the input was damaged" in " ".join(text.split())


def _entries(text: str) -> dict[str, str]:
    """Return each option's entry in a help text (its first option string -> its lines joined), as argparse lays it out."""
    entries: dict[str, str] = {}
    current: list[str] | None = None
    for line in text.splitlines():
        if re.match(r"^  -", line):
            current = [line]
            entries[line.split()[0].rstrip(",")] = ""
        elif current is not None and line.startswith("    "):
            current.append(line)
        else:
            current = None
        if current is not None:
            entries[current[0].split()[0].rstrip(",")] = " ".join(" ".join(current).split())
    return entries


@pytest.mark.parametrize("command", COMMANDS)
def test_every_default_is_shown(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    """Every option with a default worth saying (not None or False) shows it in its help."""
    entries = _entries(_help(capsys, command))
    parser = _subparsers()[command]
    shown = [a for a in parser._actions if a.help != argparse.SUPPRESS and a.default not in (None, False, argparse.SUPPRESS)]
    assert shown or command in ("info", "events", "export")  # these have no option with a default
    for action in shown:
        entry = entries[action.option_strings[0]]
        assert "(default: " in entry, entry


def test_run_help_shows_defaults_and_groups(capsys: pytest.CaptureFixture[str]) -> None:
    text = _help(capsys, "run")
    flat = " ".join(text.split())
    assert "--min-height PX smallest pedestrian height searched for, in pixels (at least 16) (default: 50.0)" in flat
    assert "--time-source {log,publish,header} which timestamp orders the frames" in flat
    assert "(default: log)" in flat and "(default: base_footprint)" in flat and "(default: 4 MiB" in flat
    sections = _sections(text)
    assert [s for s in sections if s in RUN_GROUPS] == RUN_GROUPS
    assert "positional arguments" not in sections  # the log is listed under input
    assert re.search(r"^input:\n  log ", text, re.MULTILINE)


@pytest.mark.parametrize("command", ["run", "batch"])
def test_help_says_events_are_on_by_default_and_at_which_values(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    flat = " ".join(_help(capsys, command).split())
    assert (
        "Events are on by default: a pedestrian closer than --range-event (10 m) or with a time to collision under "
        "--ttc-event (2 s)"
    ) in flat
    assert "--range-event M mark pedestrians closer than M metres (default: 10.0)" in flat
    assert "--ttc-event S mark a time to collision below S seconds (default: 2.0)" in flat
    # What the help says is what a run does without the flags.
    args = build_parser().parse_args([command, "in.mcap", "-o", "out"])
    assert (args.range_event, args.ttc_event) == (RANGE_EVENT_M, TTC_EVENT_S)
    cfg = RunConfig(input=Path("in.mcap"), output=Path("out"))
    assert (cfg.range_event_m, cfg.ttc_event_s) == (RANGE_EVENT_M, TTC_EVENT_S)


def test_batch_help_lists_only_what_batch_takes(capsys: pytest.CaptureFixture[str]) -> None:
    text = _help(capsys, "batch")
    for flag in ("--rerun-save ", "--rerun-spawn", "--rerun-web", "--rerun-save PATH"):
        assert flag not in text, flag
    assert "--rerun-save-dir DIR" in text and "--rerun-connect URL" in text
    sections = _sections(text)
    assert [s for s in sections if s in [*RUN_GROUPS, "performance"]] == [*RUN_GROUPS, "performance"]
    perf = text.split("\nperformance:\n", 1)[1].split("\n\n", 1)[0]
    assert all(f in perf for f in ("--engine", "--jobs N", "--threads N", "--ray-address"))


@pytest.mark.parametrize("flag", [["--rerun-save", "x.rrd"], ["--rerun-spawn"], ["--rerun-web"]])
def test_batch_refuses_the_single_log_viewers_in_one_line(
    flag: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["batch", str(tmp_path), "-o", str(tmp_path / "out"), *flag]) == 2
    err = capsys.readouterr().err
    assert err == f"pedlog: error: {flag[0]} is for a single log (pedlog run)" + (
        "; use --rerun-save-dir DIR for one .rrd per log\n" if flag[0] == "--rerun-save" else "\n"
    )
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["run", "x.mcap"], "pedlog: error: the following arguments are required: -o/--output (see pedlog run --help)"),
        (["frobnicate"], "pedlog: error: argument command: invalid choice: 'frobnicate'"),
        (["export", "x.mcap", "-o", "y", "--format", "xls"], "pedlog: error: argument --format: invalid choice: 'xls'"),
        (["batch", "-o", "out"], "pedlog: error: the following arguments are required: INPUT (see pedlog batch --help)"),
    ],
)
def test_a_usage_error_names_pedlog_once(argv: list[str], expected: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith(expected), err
    assert err.count("pedlog:") == 1 and "pedlog run:" not in err and "pedlog batch:" not in err
