"""Argument types shared by the commands: numbers that must be finite and in range.

Each ``number(...)`` is an ``argparse`` type, so a bad value is argparse's usage error (exit 2,
naming the flag); :func:`numbers` parses a comma-separated list and raises
:class:`~lightstage.core.errors.LightstageError` naming the flag (exit 2 as well). NaN and
infinities are never numbers here: no command has a use for them.
"""

from __future__ import annotations

import argparse
import math

from lightstage.core.errors import LightstageError


def _check(value: float, lo, hi, what: str) -> str | None:
    """Why ``value`` is not acceptable (None when it is)."""
    if not math.isfinite(value):
        return f"{what} must be a finite number"
    if lo is not None and value < lo:
        return f"{what} must be at least {lo}"
    if hi is not None and value > hi:
        return f"{what} must be at most {hi}"
    return None


def number(lo: float | None = None, hi: float | None = None, integer: bool = False):
    """An argparse type: a finite float (an int when ``integer``) within ``[lo, hi]``."""
    def parse(text: str):
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r} is not {'an integer' if integer else 'a number'}") from None
        problem = _check(value, lo, hi, repr(text))
        if problem:
            raise argparse.ArgumentTypeError(problem)
        return value
    parse.__name__ = "integer" if integer else "number"   # argparse names it in errors
    return parse


def numbers(text: str, what: str, n: int | None = None, lo: float | None = None,
            hi: float | None = None) -> list[float]:
    """A comma-separated list of finite numbers within ``[lo, hi]`` (exactly ``n`` of them when
    given) from the flag ``what``; LightstageError naming the flag otherwise."""
    try:
        values = [float(x) for x in str(text).split(",") if x.strip() != ""]
    except ValueError:
        raise LightstageError(None, f"{what} {text!r} is not a list of numbers") from None
    if n is not None and len(values) != n:
        raise LightstageError(None, f"{what} {text!r} needs {n} comma-separated values")
    for v in values:
        problem = _check(v, lo, hi, f"{what} value {v}")
        if problem:
            raise LightstageError(None, problem)
    return values
