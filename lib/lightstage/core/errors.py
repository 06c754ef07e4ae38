"""Errors the user can act on: each names the file and the problem."""

from __future__ import annotations

import os


class LightstageError(Exception):
    """Bad input or a failed step, reported to the user as ``path: problem``.

    The command line prints the message and exits with a non-zero status; nothing else
    in the package catches it.
    """

    def __init__(self, path: str | os.PathLike | None, problem: str):
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)


class CaptureError(LightstageError):
    """A capture directory, manifest or frame that does not follow the capture format."""


class EnvironmentMapError(LightstageError):
    """An environment map that cannot be used (unreadable, wrong shape, NaN, colour space)."""


class FieldError(LightstageError):
    """A reflectance-field store that is missing, incomplete or inconsistent."""


class AssetError(LightstageError):
    """A USD asset that cannot be published, opened or validated."""


def tf_message(e) -> str:
    """The useful part of a USD (Tf) error or diagnostic, on one line: the text after its source
    location (``Error in 'pxr...::UsdStage::Open' at line N in file stage.cpp : 'text'``)."""
    text = " ".join(str(e).split())
    if " : " in text and (" in file " in text or text.startswith("Error in")):
        text = text.split(" : ", 1)[1]
    return text.strip("'\" ")[:500]
