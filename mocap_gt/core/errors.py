"""The one exception hierarchy of mocap_gt.

Library code raises these; the CLI turns them into one line on stderr and an exit code.
Every message says what is wrong and where (file, key, frame) when that is known.
"""
from __future__ import annotations

from pathlib import Path


def show_path(path) -> str:
    """A path (or any name) as it may be printed on a terminal: a name with control characters
    (newline, terminal escape codes) in repr-like escaped form, others unchanged."""
    s = str(path)
    return s if s.isprintable() else repr(s)[1:-1]


class MocapGtError(Exception):
    """Base class. ``exit_code`` is what the CLI returns."""

    exit_code = 1

    def __init__(self, message: str, *, file: str | Path | None = None,
                 key: str | None = None, frame: int | None = None, line: int | None = None):
        self.message = message
        self.file = None if file is None else str(file)
        self.key = key
        self.frame = frame
        self.line = line
        super().__init__(self.__str__())

    def __str__(self) -> str:
        where = []
        if self.file:
            where.append(show_path(self.file) + (f":{self.line}" if self.line is not None else ""))
        if self.key:
            where.append(f"key '{self.key}'")
        if self.frame is not None:
            where.append(f"frame {self.frame}")
        return (": ".join(where) + ": " if where else "") + self.message


class InputError(MocapGtError):
    """A file or argument given by the user is missing, malformed or inconsistent."""

    exit_code = 2


class ConfigError(InputError):
    """A YAML/JSON configuration (camchain, target, rig, robot) has a bad or missing key."""


class VideoError(InputError):
    """A video cannot be opened or is damaged."""


class CalibrationError(MocapGtError):
    """Calibration could not be computed (no target, too few views, diverged)."""

    exit_code = 3


class ProcessingError(MocapGtError):
    """A stage failed on valid input (e.g. some videos of a batch failed)."""

    exit_code = 4


class AmbiguousAverageError(MocapGtError):
    """A quaternion average is ill-defined (top two eigenvalues nearly equal)."""
