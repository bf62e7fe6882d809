"""The project's own exceptions. Library code raises these; the CLI turns them into one line."""

from __future__ import annotations


class RadarSlamError(Exception):
    """Base class: a problem with the user's input or data, reported as one clear line."""


class ScenarioError(RadarSlamError, ValueError):
    """A scenario file is invalid: names the file, the key and the problem."""


class LogFormatError(RadarSlamError, ValueError):
    """A log (native, bag, CARMEN, g2o, TUM) is missing, damaged or malformed.

    The message names the file and, where known, the line or frame.
    """

    def __init__(self, path: object, problem: str, *, line: int | None = None, frame: int | None = None):
        where = str(path)
        if line is not None:
            where += f", line {line}"
        if frame is not None:
            where += f", frame {frame}"
        super().__init__(f"{where}: {problem}")
        self.path = str(path)
        self.line = line
        self.frame = frame
        self.problem = problem
