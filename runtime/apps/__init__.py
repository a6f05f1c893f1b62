"""The torch-free applications on top of the runtime: one module per command-line tool.

The small argument helpers every tool shares live here (one HxW parser, one positive-int
parser, one way to shorten an exception to the line a user sees, one error type for bad input).
"""

from __future__ import annotations

import argparse


class UsageError(ValueError):
    """Bad command-line input, or a file a tool refuses before any work: the tool prints it as one
    line and exits with code 2 (sparse4d-run, its Ray path, sparse4d-eval)."""


def parse_size(text: str) -> tuple[int, int]:
    """argparse type of an "HxW" size such as 256x704 -> (256, 704)."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW such as 256x704, got {text!r}") from None
    return h, w


def positive_int(text: str) -> int:
    """argparse type of an int >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive int, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive int, got {text!r}")
    return v


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (its class name when empty)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else exc.__class__.__name__
