"""Prefect flows that wire neucov's library functions into a DAG. Thin by design: each task calls
one neucov function; retries, task runners and artifacts live here, the work in neucov."""
