"""Scans finished, counted per scan while a generation run goes, whatever runs its shards.

A shard writes its rows in batches (one per shard on small runs), so rows in the tables advance
a shard at a time. The command that shows a progress bar sets NEUCOV_SCAN_PROGRESS_DIR to a
folder of its own; each shard task then keeps one small file there, named by its shard, holding
how many of its scans it has finished (processed or found already there). A retried shard starts
its file again from zero, so a scan is never counted twice. Threads, worker processes and local
Dask or Ray workers share the folder; a worker on another machine cannot see it and counts
nothing (the command falls back on the rows in the tables).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from pathlib import Path

ENV = "NEUCOV_SCAN_PROGRESS_DIR"


def shard_counter(sequence: str, shard_id: str) -> Callable[[int], None] | None:
    """A `progress(n)` callback for one shard attempt (None when no command is watching)."""
    folder = os.environ.get(ENV)
    if not folder or not Path(folder).is_dir():
        return None
    path = Path(folder) / f"{sequence}-{shard_id}"
    done = 0

    def tick(n: int = 1) -> None:
        nonlocal done
        done += n
        tmp = path.with_name(f".{path.name}.{os.getpid()}")
        with contextlib.suppress(OSError):  # progress is never worth failing a shard for
            tmp.write_text(str(done))
            os.replace(tmp, path)

    tick(0)  # a new attempt of the shard starts from zero
    return tick


def scans_finished(folder: str | Path) -> int:
    """The sum of every shard's count in ``folder``."""
    n = 0
    for path in Path(folder).glob("[!.]*"):
        with contextlib.suppress(OSError, ValueError):
            n += int(path.read_text() or 0)
    return n
