"""Number arguments of the command line: one-line argparse errors naming the value and its
unit (used by ``gfmav`` and its subcommands)."""

from __future__ import annotations

import argparse
import math

__all__ = ["positive", "fraction"]


def positive(unit: str):
    """An argparse type: a finite number > 0, in ``unit`` (e.g. ``"s"``, ``"days"``)."""
    def convert(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number of {unit}, got {text!r}") from None
        if not (v > 0 and math.isfinite(v)):
            raise argparse.ArgumentTypeError(f"must be > 0 {unit}, got {text!r}")
        return v
    return convert


def fraction(text: str) -> float:
    """An argparse type: a number in [0, 1]."""
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a fraction in [0, 1]")
    return v
