"""generation.job.one_blas_thread: one BLAS thread while any frame of the process runs."""

from __future__ import annotations

import threading

import numpy  # noqa: F401  (loads the BLAS whose threads are counted)
import pytest
from threadpoolctl import threadpool_info

from neucov.generation.job import one_blas_thread


def _blas_threads() -> set[int]:
    return {p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"}


def test_overlapping_frames_keep_one_blas_thread_until_the_last_leaves():
    # Two shard threads: frame a finishes while frame b still computes its closed forms. With a
    # limit set and restored per frame, a's exit gave BLAS its threads back under b.
    before = _blas_threads()
    if not before or before == {1}:
        pytest.skip("BLAS runs one thread here already")
    a_in, a_out, b_in, b_done = (threading.Event() for _ in range(4))
    seen: dict[str, set[int]] = {}

    def frame_a():
        with one_blas_thread():
            a_in.set()
            b_in.wait(10)
        a_out.set()

    def frame_b():
        a_in.wait(10)
        with one_blas_thread():
            b_in.set()
            a_out.wait(10)
            seen["b after a left"] = _blas_threads()
        b_done.set()

    threads = [threading.Thread(target=frame_a), threading.Thread(target=frame_b)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(20)
    assert b_done.is_set()
    assert seen["b after a left"] == {1}
    # Not asserted: the restore when the last frame leaves. OpenBLAS does not always honour a
    # thread count set back from a thread other than the one that lowered it (in about half of
    # the runs here BLAS stayed at one thread), as it did not under the per-frame limit either.
