"""Logging and progress bars, set up once for the command line and library alike.

Library code calls ``get_logger(__name__)`` and ``progress(iterable, ...)``; the command line
decides the verbosity. Progress bars go to stderr and switch themselves off when stderr is not a
terminal unless ``LIGHTSTAGE_PROGRESS=1``.
"""

from __future__ import annotations

import logging
import os
import sys
import tempfile
import threading
from contextlib import contextmanager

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


class _NativeStderr:
    """The process's file descriptor 2 sent to a temporary file while any :func:`native_messages`
    block runs (nested and concurrent blocks share one redirection)."""

    lock = threading.Lock()
    depth = 0
    saved: int | None = None
    sink = None
    python_stderr = None


@contextmanager
def native_messages(logger: logging.Logger, source: str):
    """Catch what C and C++ libraries (USD's diagnostics, libpng, OpenEXR) print straight on
    stderr while the block runs, and log it through ``logger`` instead: as warnings naming
    ``source`` when the block succeeds, at debug level (``-v`` shows it) when it raises, since
    the error then says what went wrong. So no stray library line follows a clean error.

    logger:  where the caught lines go
    source:  what the block reads (a file), named in the logged lines
    """
    s = _NativeStderr
    with s.lock:
        if s.depth == 0:
            try:
                sys.stderr.flush()
                s.sink = tempfile.TemporaryFile()
                s.saved = os.dup(2)
                os.dup2(s.sink.fileno(), 2)
            except OSError:             # no descriptor 2, or none to spare: leave it as it is
                s.sink = None
            else:
                if _writes_fd2(sys.stderr):  # Python's own output keeps going to the terminal
                    s.python_stderr = sys.stderr
                    sys.stderr = open(s.saved, "w", closefd=False, buffering=1,
                                      encoding=getattr(sys.stderr, "encoding", None) or "utf-8",
                                      errors="backslashreplace")
        s.depth += 1
    failed = True
    try:
        yield
        failed = False
    finally:
        text = b""
        with s.lock:
            s.depth -= 1
            if s.depth == 0 and s.sink is not None:
                os.dup2(s.saved, 2)
                os.close(s.saved)
                if s.python_stderr is not None:
                    sys.stderr.flush()
                    sys.stderr = s.python_stderr
                    s.python_stderr = None
                s.sink.seek(0)
                text = s.sink.read()
                s.sink.close()
                s.sink = None
        level = logging.DEBUG if failed else logging.WARNING
        for line in text.decode("utf-8", "replace").splitlines():
            if line.strip():
                logger.log(level, "%s: %s", source, line.strip())


def _writes_fd2(stream) -> bool:
    try:
        return stream.fileno() == 2
    except (AttributeError, OSError, ValueError):
        return False
