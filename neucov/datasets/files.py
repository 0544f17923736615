"""Files a reader opens: checked with stat first (a FIFO, device or directory named like a scan
is refused without opening it, so it cannot block), text decoded with the file named on error."""

from __future__ import annotations

import stat
from pathlib import Path

from neucov.errors import DataError


def file_kind(path: Path) -> str | None:
    """None for a regular file, else what it is ("missing", "a FIFO", "a directory", ...),
    found with stat: never opened, so a FIFO cannot block the reader."""
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        return "missing"
    except OSError as exc:
        return f"unreadable ({exc.strerror})"
    if stat.S_ISREG(mode):
        return None
    for test, kind in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO (named pipe)"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return kind
    return "not a regular file"


def require_file(path: Path, what: str, frame: int | None = None) -> None:
    kind = file_kind(path)
    if kind == "missing":
        raise DataError(f"{what} is missing", path, frame)
    if kind is not None:
        raise DataError(
            f"{what} is {kind}, not a regular file; refused without reading it", path, frame
        )


def read_text(path: Path, what: str = "the file", frame: int | None = None) -> str:
    """The text of a regular file; DataError naming it when it is not one or is not text."""
    require_file(path, what, frame)
    try:
        return path.read_text()
    except UnicodeDecodeError as exc:
        raise DataError(
            f"not a text file ({exc.reason} at byte {exc.start})", path, frame
        ) from None
