"""Task runners by configuration: threads, processes, Dask (an existing cluster or a local one)
and Ray. Optional runners are imported where they are used, with the extra to install.

Every runner runs the same shard task, whose frames go through `process_shard`: the per-frame
time limit (generation.frame_timeout_s, neucov.generation.deadline) applies under each of them
alike, threads and Dask included, where Prefect's own task timeout cannot interrupt a thread."""

from __future__ import annotations

import os

from neucov.config import GenerationConfig
from neucov.errors import ConfigError
from neucov.flows.runtime import watch_parent


def make_task_runner(gen: GenerationConfig):
    from prefect.task_runners import ProcessPoolTaskRunner, ThreadPoolTaskRunner

    if gen.task_runner == "sequential":
        return ThreadPoolTaskRunner(max_workers=1)
    if gen.task_runner == "threads":
        return ThreadPoolTaskRunner(max_workers=gen.max_workers)
    if gen.task_runner == "processes":
        # Each worker dies with the command that started it (a `kill -9` leaves none behind).
        return ProcessPoolTaskRunner(
            max_workers=gen.max_workers, initializer=watch_parent, initargs=(os.getpid(),)
        )
    if gen.task_runner == "dask":
        try:
            from prefect_dask import DaskTaskRunner
        except ImportError as exc:
            raise ConfigError(
                "task_runner 'dask' needs the extra: pip install 'neucov[dask]'"
            ) from exc
        if gen.dask_address:
            # A tls:// address connects with the CA and client certificate of Dask's own config
            # (DASK_DISTRIBUTED__COMM__TLS__*, as docker/compose.yaml sets them).
            return DaskTaskRunner(address=gen.dask_address)
        return DaskTaskRunner(
            cluster_kwargs={
                "n_workers": gen.max_workers,
                "threads_per_worker": 1,
                "processes": True,
            }
        )
    if gen.task_runner == "ray":
        try:
            from prefect_ray import RayTaskRunner
        except ImportError as exc:
            raise ConfigError(
                "task_runner 'ray' needs the extra: pip install 'neucov[ray]'"
            ) from exc
        if gen.ray_address:
            return RayTaskRunner(address=gen.ray_address)
        # A local cluster of max_workers CPUs; no dashboard (it would listen on a port).
        return RayTaskRunner(init_kwargs={"num_cpus": gen.max_workers, "include_dashboard": False})
    raise ConfigError(f"generation.task_runner: unknown runner {gen.task_runner!r}")
