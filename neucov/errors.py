"""Exceptions raised by the library. The CLI alone turns them into exit codes."""

from __future__ import annotations

from pathlib import Path


class NeucovError(Exception):
    """Base class of every error neucov raises on purpose."""


class DataError(NeucovError):
    """Bad input data: the message names the file, the frame (when there is one) and the value.

    Parameters
    ----------
    message : what was wrong, with the offending value.
    path : the file (or folder) that holds the bad data.
    frame : the frame index inside the sequence, when the error concerns one frame.
    """

    def __init__(self, message: str, path: str | Path | None = None, frame: int | None = None):
        self.path = None if path is None else Path(path)
        self.frame = frame
        self.detail = message
        where = []
        if path is not None:
            where.append(str(path))
        if frame is not None:
            where.append(f"frame {frame}")
        super().__init__(f"{': '.join(where)}: {message}" if where else message)


class MissingScanError(DataError):
    """A frame that has a pose but no scan file on disk."""


class ConfigError(NeucovError):
    """An invalid configuration value or an unknown catalog entry."""


class FrameTimeoutError(NeucovError):
    """A frame that ran past its time limit (generation.frame_timeout_s); it becomes a failures
    row with its stage and the seconds, and the other frames go on."""

    def __init__(self, message: str, frame: int, stage: str, seconds: float):
        self.frame = frame
        self.stage = stage
        self.seconds = seconds
        self.neucov_stage = stage
        super().__init__(message)
