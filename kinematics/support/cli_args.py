"""Argument types shared by every command line of the project: bounded, finite, with a clear message.

Each factory returns a parser for ``argparse``'s ``type=``; a bad value
becomes an ``argparse`` error (exit 2, no traceback). They live here, at the
bottom of the layering, because the parts' own command lines
(``teleop-rt driver ...`` in ``drivers/cli.py``, ``train``) use them as much
as ``teleop_rt`` does. Pure: no I/O.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def float_in(lo: float, hi: float, what: str = "a number", open_low: bool = False) -> Callable[[str], float]:
    """A finite float in ``[lo, hi]`` (``(lo, hi]`` with ``open_low``)."""
    interval = f"({lo:g}, {hi:g}]" if open_low else f"[{lo:g}, {hi:g}]"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        too_low = value <= lo if open_low else value < lo
        if not math.isfinite(value) or too_low or value > hi:
            raise argparse.ArgumentTypeError(f"expected {what} in {interval}, got {text!r}")
        return value

    return parse


def int_in(lo: int, hi: int, what: str = "an integer") -> Callable[[str], int]:
    """An integer in ``[lo, hi]``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"expected {what} in [{lo}, {hi}], got {value}")
        return value

    return parse


#: A positive finite number (durations, rates, periods), up to 1e6.
positive_float = float_in(0.0, 1e6, "a positive number", open_low=True)
#: A random seed (numpy and torch take 32 bits).
seed = int_in(0, 2**32 - 1, "a seed (a non-negative integer)")
#: A TCP port; 0 asks the OS for a free one.
port = int_in(0, 65535, "a port number")
