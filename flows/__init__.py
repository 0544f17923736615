"""Prefect flows that wire neucov's library functions into a DAG. Thin by design: each task calls
one neucov function; retries, task runners and artifacts live here, the work in neucov.

Flow modules do not use `from __future__ import annotations`: a served flow is pickled by value
into each run's subprocess, where string annotations such as "NeucovConfig" no longer resolve and
Prefect's parameter validation fails."""

from neucov.flows.runtime import configure_logging, watch_parent_from_env

# In a worker process of a neucov command (a process pool's or Dask's), which imports `flows`
# to run its tasks: the library's log lines at the command's level, and death with the command.
if watch_parent_from_env():
    configure_logging()
