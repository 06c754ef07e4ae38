"""Logging and progress bars, set up once for the command line and library alike.

Library code calls ``get_logger(__name__)`` and ``progress(iterable, ...)``; the command line
decides the verbosity. Progress bars go to stderr and switch themselves off when stderr is not a
terminal unless ``LIGHTSTAGE_PROGRESS=1``.
"""

from __future__ import annotations

import logging
import os
import sys

from tqdm import tqdm

_ROOT = "lightstage"


def get_logger(name: str) -> logging.Logger:
    """A logger under the package's root logger (``lightstage.*``)."""
    if not name.startswith(_ROOT):
        name = f"{_ROOT}.{name}"
    return logging.getLogger(name)


def configure(verbosity: int = 0) -> None:
    """Send the package's log to stderr: 0 = info, 1+ = debug, negative = warnings only."""
    level = logging.INFO if verbosity == 0 else logging.DEBUG if verbosity > 0 else logging.WARNING
    root = logging.getLogger(_ROOT)
    root.setLevel(level)
    if not any(getattr(h, "_lightstage", False) for h in root.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
        handler._lightstage = True  # type: ignore[attr-defined]
        root.addHandler(handler)


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is when a record is emitted (tests swap it)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):
        pass


def _progress_enabled() -> bool:
    flag = os.environ.get("LIGHTSTAGE_PROGRESS")
    if flag is not None:
        return flag not in ("0", "", "false", "no")
    return sys.stderr.isatty()


def progress(iterable=None, *, total: int | None = None, desc: str = "", unit: str = "it"):
    """A tqdm progress bar over ``iterable`` (or a manual one when ``iterable`` is None)."""
    return tqdm(iterable, total=total, desc=desc, unit=unit, disable=not _progress_enabled(),
                dynamic_ncols=True, leave=False)
