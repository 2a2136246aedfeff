"""Argparse types the commands share: a finite number, a finite number above 0, a whole number ≥ 1, and an
option's default for a parser that also has a copy of it. Plain (argparse, math)."""

from __future__ import annotations

import argparse
import math
from typing import Any


def finite_float(text: str) -> float:
    """An argparse type: a finite number."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text}: must be finite")
    return value


def positive_float(text: str) -> float:
    """An argparse type: a finite number above 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text}: must be a finite number above 0")
    return value


def positive_int(text: str) -> int:
    """An argparse type: a whole number ≥ 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text}: must be 1 or more")
    return value


def option_default(value: Any, defaults: bool) -> Any:
    """`value`, or with `defaults` False argparse's SUPPRESS: an option not given sets nothing (an action's
    copy of an option its parent parser also takes, so that the parent's value stands)."""
    return value if defaults else argparse.SUPPRESS
