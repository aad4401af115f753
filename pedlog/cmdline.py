"""argparse pieces shared by the `pedlog` command and the `python -m pedlog.evaluation.*` / `pedlog.training.*` tools.

They live below the CLI so that those tools, and batch, need not import `pedlog.cli` (tests/test_layering.py).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")


def number_type(convert: Callable[[str], T], ok: Callable[[T], bool], expected: str) -> Callable[[str], T]:
    """Return an argparse type that converts the text and checks it; its errors say what was `expected`."""

    def parse(text: str) -> T:
        try:
            value = convert(text)
        except ValueError:
            msg = f"expected {expected}, got {text!r}"
            raise argparse.ArgumentTypeError(msg) from None
        if not ok(value):
            msg = f"expected {expected}, got {text}"
            raise argparse.ArgumentTypeError(msg)
        return value

    return parse


positive_float = number_type(float, lambda v: v > 0, "a positive number")
probability = number_type(float, lambda v: 0.0 <= v <= 1.0, "a probability between 0 and 1")
positive_int = number_type(int, lambda v: v >= 1, "a whole number of at least 1")


def add_verifier_options(parser: argparse.ArgumentParser | argparse._ArgumentGroup, evaluation: bool = False) -> None:
    """Add --verifier ONNX / --no-verifier (read back with verifier_choice); run, batch and the evaluations share them."""
    v = parser.add_mutually_exclusive_group()
    v.add_argument("--verifier", type=Path, metavar="ONNX",
                   help="second-stage model that rescores the proposals (default: the shipped one with the shipped model)")
    v.add_argument("--no-verifier", action="store_true",
                   help="evaluate the first stage alone" if evaluation else "one stage: report the first model's scores")


def verifier_choice(args: argparse.Namespace) -> Path | str | None:
    """Map --verifier / --no-verifier to RunConfig.verifier ("auto" when neither is given)."""
    if getattr(args, "no_verifier", False):
        return None
    return args.verifier.resolve() if getattr(args, "verifier", None) else "auto"
