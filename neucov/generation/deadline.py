"""A time limit per frame, the same under every task runner (sequential, threads, processes,
Dask, Ray all run frames through `process_shard`, which calls `call_with_timeout`).

The frame runs in a helper thread that the shard's thread waits for; past the limit the wait
ends with FrameTimeoutError (stage and seconds in it) and the shard goes on with its next frame.
Python cannot stop a thread, so the late frame is abandoned, not killed: a frame blocked on a
read costs nothing, one still computing shares the CPU until it returns, and its result is
dropped. The process (or the Prefect shard timeout, for processes and Ray) ends it at the latest.

An abandoned frame must not touch what the next frames use: `run_frame` gives each frame its own
shallow copies of the problem builder (its scan caches) and of the engine (the fast engine caches
its search grid), and writes the builder's caches back only when the frame returned in time.
"""

from __future__ import annotations

import contextvars
import copy
import sys
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

from neucov.errors import FrameTimeoutError

T = TypeVar("T")

#: The automatic limit: AUTO_BASE_S plus AUTO_PER_TRIAL_S per trial and map draw. On real
#: KITTI one Open3D trial takes 0.2-0.37 s on one core (DESIGN.md: 3-6 min for the paper's 1000
#: trials); 2 s per trial is five times the slowest, so only a frame that hangs trips it.
AUTO_BASE_S = 120.0
AUTO_PER_TRIAL_S = 2.0


def frame_timeout_s(cfg) -> float:
    """The limit of one frame of `cfg` (a NeucovConfig): generation.frame_timeout_s when set,
    else AUTO_BASE_S + AUTO_PER_TRIAL_S * n_trials * map_draws (2120 s for the paper's 1000)."""
    explicit = cfg.generation.frame_timeout_s
    if explicit is not None:
        return float(explicit)
    trials = cfg.perturbation.n_trials * cfg.local_map.map_draws
    return AUTO_BASE_S + AUTO_PER_TRIAL_S * trials


def _stage_of(thread: threading.Thread, function: str) -> str:
    """The `stage` local of `function` where `thread` is now (the frame's step: load,
    local_map, icp, baselines), or "unknown"."""
    frame = sys._current_frames().get(thread.ident or -1)
    while frame is not None:
        if frame.f_code.co_name == function:
            return str(frame.f_locals.get("stage", "unknown"))
        frame = frame.f_back
    return "unknown"


def call_with_timeout(
    fn: Callable[..., T], timeout_s: float | None, frame: int, *args: Any, **kwargs: Any
) -> T:
    """fn(frame, *args, **kwargs), or FrameTimeoutError when it has not returned in `timeout_s`
    seconds (None: no limit). Exceptions of fn are raised as they are."""
    if timeout_s is None:
        return fn(frame, *args, **kwargs)
    result: dict[str, Any] = {}
    done = threading.Event()

    def target() -> None:
        try:
            result["value"] = fn(frame, *args, **kwargs)
        except BaseException as exc:  # re-raised in the waiting thread
            result["error"] = exc
        finally:
            done.set()

    t0 = time.perf_counter()
    worker = threading.Thread(
        target=contextvars.copy_context().run,
        args=(target,),
        name=f"neucov-frame-{frame}",
        daemon=True,
    )
    worker.start()
    if not done.wait(timeout_s):
        stage = _stage_of(worker, getattr(fn, "__name__", ""))
        seconds = time.perf_counter() - t0
        raise FrameTimeoutError(
            f"frame {frame}: timeout after {seconds:.1f} s at stage {stage} (limit "
            f"generation.frame_timeout_s = {timeout_s:g} s); the frame was abandoned",
            frame=frame,
            stage=stage,
            seconds=seconds,
        )
    if "error" in result:
        raise result["error"]
    return result["value"]


def _private(obj: T) -> T:
    """A shallow copy whose dicts, lists and sets are copies: what the copy's methods add to or
    delete from its caches does not reach `obj`."""
    twin = copy.copy(obj)
    for name, value in getattr(twin, "__dict__", {}).items():
        if isinstance(value, (dict, list, set)):
            setattr(twin, name, type(value)(value))
    return twin


def run_frame(process_frame: Callable[..., T], frame: int, builder, cfg, engine) -> T:
    """process_frame(frame, builder, cfg, engine) within frame_timeout_s(cfg), on private copies
    of the builder and engine (module docstring); the builder's caches are kept on success."""
    own_builder, own_engine = _private(builder), _private(engine)
    result = call_with_timeout(
        process_frame, frame_timeout_s(cfg), frame, own_builder, cfg, own_engine
    )
    vars(builder).update(vars(own_builder))
    return result
