"""The argparse types of every subcommand: a one-line error naming the value and the valid
range (argparse prefixes the flag)."""

from __future__ import annotations

import argparse
import math


def int_at_least(low: int):
    """An argparse type: an integer ≥ `low`, with a one-line error naming the value."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"{v} is invalid: must be an integer >= {low}")
        return v

    return parse


positive_int = int_at_least(1)
nonneg_int = int_at_least(0)


def positive_seconds(text: str) -> float:
    """An argparse type: a finite duration > 0 [s]."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"{text!r} is invalid: must be finite and > 0 [s]")
    return v
