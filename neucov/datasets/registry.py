"""The registry of sequence readers: every stage opens a sequence by kind, behind one Protocol."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from neucov.datasets.kitti import KittiOdometryReader
from neucov.datasets.reader import SequenceReader
from neucov.errors import ConfigError

ReaderFactory = Callable[..., SequenceReader]
"""factory(root, sequence, **kwargs) -> SequenceReader"""

_READERS: dict[str, ReaderFactory] = {}


def register_reader(kind: str, factory: ReaderFactory, *, replace: bool = False) -> None:
    """Make ``open_sequence(kind, ...)`` call ``factory(root, sequence, **kwargs)``.

    Raises
    ------
    ConfigError : ``kind`` is already registered and ``replace`` is False.
    """
    if kind in _READERS and not replace:
        raise ConfigError(f"reader kind {kind!r} is already registered; pass replace=True")
    _READERS[kind] = factory


def available_readers() -> list[str]:
    """The registered reader kinds, sorted."""
    return sorted(_READERS)


def open_sequence(
    kind: str, root: str | Path, sequence: str | int, **kwargs: Any
) -> SequenceReader:
    """Open ``sequence`` under ``root`` with the reader registered as ``kind``.

    Raises
    ------
    ConfigError : unknown ``kind`` (the message lists the known ones), or a factory that returned
        something that does not implement SequenceReader.
    """
    factory = _READERS.get(kind)
    if factory is None:
        raise ConfigError(
            f"unknown dataset reader {kind!r}; known readers: {', '.join(available_readers())}"
        )
    reader = factory(root, sequence, **kwargs)
    if not isinstance(reader, SequenceReader):
        raise ConfigError(f"reader {kind!r} returned {type(reader).__name__}, not a SequenceReader")
    return reader


# Simulated sequences are written in the KITTI odometry layout, so this one reader serves both.
register_reader("kitti_odometry", KittiOdometryReader)
