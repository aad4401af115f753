"""Numeric options refuse what no run can use: argparse's one-line usage error, exit 2, naming the option."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from pedlog.cli import build_parser, main
from pedlog.cli.options import CHUNK_BYTES, MIN_HEIGHT_PX

# option -> values refused. Every numeric option of `run` (and so of `batch`, which takes the same per-log options).
BAD_RUN_VALUES: dict[str, list[str]] = {
    "--max-frames": ["-5", "0", "2.5", "1e3", "many"],
    "--rerun-thin": ["0", "-1", "1.5"],
    "--chunk-size": ["0", "-1", str(CHUNK_BYTES[0] - 1), str(CHUNK_BYTES[1] + 1), "4MiB"],
    "--min-height": ["0", "-10", str(MIN_HEIGHT_PX - 1), "nan", "inf"],
    "--range-event": ["0", "-3", "nan", "inf"],
    "--ttc-event": ["0", "-1", "nan", "inf"],
    "--camera-height": ["0", "-1.5", "nan", "inf"],
    "--camera-pitch": ["90", "-90", "100", "nan", "inf"],
    "--camera-roll": ["90", "-95", "nan", "inf"],
    "--detector-threshold": ["1.5", "-0.1", "nan"],
    "--fx": ["0", "-260", "nan", "inf"],
    "--fy": ["0", "nan"],
    "--cx": ["nan", "inf"],
    "--cy": ["nan", "-inf"],
}
BAD_BATCH_VALUES: dict[str, list[str]] = {
    "--jobs": ["0", "-2", "1.5"],
    "--threads": ["0", "-1", "two"],
}
# Values at the edges that are accepted, so the checks are not simply "refuse everything".
GOOD_RUN_VALUES: dict[str, list[str]] = {
    "--max-frames": ["1"],
    "--rerun-thin": ["1"],
    "--chunk-size": [str(CHUNK_BYTES[0]), str(CHUNK_BYTES[1])],
    "--min-height": [str(MIN_HEIGHT_PX)],
    "--camera-pitch": ["-89.9", "89.9", "0"],
    "--cx": ["-3.5"],
    "--detector-threshold": ["0", "1"],
}


def _cases(values: dict[str, list[str]]) -> list[tuple[str, str]]:
    return [(option, value) for option, bad in values.items() for value in bad]


def _one_usage_line(capsys: pytest.CaptureFixture[str], option: str, value: str) -> str:
    """Return the single stderr line, after checking that it is a usage error naming the option and the value."""
    out, err = capsys.readouterr()
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert re.search(rf"argument {re.escape(option)}(/\S+)?: expected .+, got '?{re.escape(value)}'?", lines[0]), lines[0]
    return lines[0]


def run_argv(option: str, value: str, tmp: Path) -> list[str]:
    # `--opt=value`: a value starting with "-" that is not a plain negative number ("-inf") would be read as an option.
    return ["run", str(tmp / "in.mcap"), "-o", str(tmp / "out.mcap"), f"{option}={value}"]


def batch_argv(option: str, value: str, tmp: Path) -> list[str]:
    return ["batch", str(tmp / "in.mcap"), "-o", str(tmp / "out"), f"{option}={value}"]


@pytest.mark.parametrize(("option", "value"), _cases(BAD_RUN_VALUES))
def test_run_refuses_a_bad_number(option: str, value: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(run_argv(option, value, tmp_path)) == 2
    line = _one_usage_line(capsys, option, value)
    assert line.startswith("pedlog: error: argument ") and line.endswith("(see pedlog run --help)")
    assert list(tmp_path.iterdir()) == []  # refused before anything is read or written


@pytest.mark.parametrize(("option", "value"), _cases({**BAD_RUN_VALUES, **BAD_BATCH_VALUES}))
def test_batch_refuses_a_bad_number(option: str, value: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(batch_argv(option, value, tmp_path)) == 2
    _one_usage_line(capsys, option, value)
    assert list(tmp_path.iterdir()) == []  # not even the output folder is created


def test_the_minimum_values_are_accepted() -> None:
    """The smallest (and largest) sensible values parse, to what was given."""
    parser = build_parser()
    for option, values in GOOD_RUN_VALUES.items():
        for value in values:
            args = parser.parse_args(["run", "in.mcap", "-o", "out.mcap", f"{option}={value}"])
            assert getattr(args, option.removeprefix("--").replace("-", "_")) == pytest.approx(float(value))


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    (sub,) = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


@pytest.mark.parametrize("command", ["run", "batch", "export", "info", "bench"])
def test_no_numeric_option_takes_a_bare_int_or_float(command: str) -> None:
    """int and float accept -5, 0, nan and inf: every numeric option has a checking type (pedlog.cmdline.number_type)."""
    parser = _subparsers(build_parser())[command]
    bare = [a.option_strings or a.dest for a in parser._actions if a.type in (int, float)]
    assert bare == []
