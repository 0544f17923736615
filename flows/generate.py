"""`generate_covariances`: sequences from the catalog -> shards -> Monte Carlo ICP -> Delta tables.

Reads like the method: plan (select reference frames over the whole dataset, cut the requested
ones into shards) -> map `run_shard` over the shards on the configured task runner -> summary
(`generation_summary`).
Each shard task reopens its sequence through the catalog, so it runs the same on a thread, a
process or a Dask/Ray worker. A table that cannot be written stops the run at once.
"""

from typing import Any

from prefect import flow, get_run_logger, task
from prefect.artifacts import (
    create_markdown_artifact,
    create_progress_artifact,
    update_progress_artifact,
)
from prefect.events import emit_event
from prefect.states import Failed
from prefect.tasks import exponential_backoff

from neucov import tables
from neucov.config import NeucovConfig
from neucov.flows.catalog import Catalog
from neucov.flows.runners import make_task_runner
from neucov.flows.scan_progress import shard_counter
from neucov.flows.spec import RunSpec, run_namer
from neucov.generation import eta
from neucov.generation import job as generate
from neucov.generation.dataset_picture import dataset_picture


def table_roots(catalog: Catalog) -> dict[str, str]:
    return {name: catalog.table_uri(name) for name in generate.TABLES}


def _retry_unless_fatal(task, task_run, state) -> bool:
    """Retry a failed shard, except when its table cannot be written (every retry would fail)."""
    try:
        state.result()
    except tables.TableWriteError:
        return False
    except Exception:
        return True
    return True


@task(name="run_shard", task_run_name="shard {shard.sequence}:{shard.shard_id}")
def run_shard(
    shard: generate.Shard, spec: RunSpec, retry_failed: bool = False, rebuild_stale: bool = True
) -> generate.ShardReport:
    catalog = spec.catalog()
    reader = catalog.open_sequence(spec.dataset, shard.sequence)
    tick = shard_counter(shard.sequence, shard.shard_id)  # per-scan progress for the CLI's bar
    report = generate.process_shard(
        reader,
        shard,
        spec.cfg,
        table_roots(catalog),
        progress=tick,
        retry_failed=retry_failed,
        rebuild_stale=rebuild_stale,
    )
    if tick:
        tick(report.skipped)
    get_run_logger().info(
        "shard %s:%s done=%d (rebuilt %d) failed=%d skipped=%d %.1f s",
        shard.sequence,
        shard.shard_id,
        report.done,
        report.rebuilt,
        report.failed,
        report.skipped,
        report.seconds,
    )
    return report


@flow(name="generate_shards")
def generate_shards(
    shards: list[generate.Shard],
    spec: RunSpec,
    retry_failed: bool = False,
    rebuild_stale: bool = True,
) -> tuple[list[generate.ShardReport], list[str]]:
    """Map the shards over the task runner; a shard that still fails after its retries is reported,
    the others go on. A write error is fatal: it is raised at once."""
    cfg = spec.cfg
    # Prefect enforces a task timeout only where the task runs in a process's main thread (the
    # process pool, Ray); in a worker thread (threads, Dask) it would only warn at every shard.
    enforceable = cfg.generation.task_runner in ("processes", "ray")
    shard_task = run_shard.with_options(
        timeout_seconds=cfg.generation.shard_timeout_s if enforceable else None,
        retries=cfg.generation.retries,
        retry_delay_seconds=exponential_backoff(backoff_factor=cfg.generation.retry_delay_s)
        if cfg.generation.retries
        else 0,
        retry_condition_fn=_retry_unless_fatal,
    )
    futures = [shard_task.submit(s, spec, retry_failed, rebuild_stale) for s in shards]
    # The run's progress in the UI (deployed runs have no console): percent of shards finished.
    progress = create_progress_artifact(
        0.0, key="generation-progress", description=f"{len(shards)} shards"
    )
    reports, errors = [], []
    for i, (shard, future) in enumerate(zip(shards, futures, strict=True), 1):
        try:
            reports.append(future.result())
        except tables.TableWriteError:
            _cancel_pending(futures)
            raise
        except Exception as exc:  # reported below; the other shards' work is kept
            errors.append(f"{shard.sequence}:{shard.shard_id}: {type(exc).__name__}: {exc}")
        update_progress_artifact(
            progress,
            100.0 * i / max(len(shards), 1),
            description=f"{i}/{len(shards)} shards, {len(errors)} failed",
        )
    return reports, errors


def _cancel_pending(futures) -> None:
    """Cancel the shards that have not started, on whatever runner they were submitted to.

    Prefect's futures have no cancel of their own; the future each wraps (a concurrent.futures
    future for threads and processes, a Dask future) does. A shard already running finishes
    (or fails at its own next write)."""
    for future in futures:
        wrapped = getattr(future, "wrapped_future", None)
        cancel = getattr(wrapped, "cancel", None)
        if callable(cancel):
            try:
                cancel()
            except Exception as exc:  # cancelling is best effort; the write error is what counts
                get_run_logger().debug("could not cancel %s: %s", future, exc)


@flow(
    name="generate_covariances",
    log_prints=True,
    flow_run_name=run_namer("generate", lambda p: ",".join(p.get("sequences") or ["all"])),
)
def generate_covariances(
    spec: RunSpec = RunSpec(),
    sequences: list[str] | None = None,
    frame_ranges: dict[str, tuple[int, int]] | None = None,
    retry_failed: bool = False,
    rebuild_stale: bool = True,
    allow_failures: bool = False,
) -> dict[str, Any]:
    """Generate the covariance dataset of the named sequences (all of the spec's dataset by
    default).

    `retry_failed` re-runs the frames of the failures table (their rows are marked resolved
    when they succeed). Rows whose inputs changed since they were written are built again
    unless `rebuild_stale` is False. The run fails (IncompleteGenerationError, after its
    summary and artifacts) when a frame failed or was skipped for an unresolved failure,
    unless `allow_failures`, or when a shard failed."""
    logger = get_run_logger()
    spec = spec.resolved()
    catalog, cfg, dataset = spec.catalog(), spec.cfg, spec.dataset
    readers = {seq: catalog.open_sequence(dataset, seq) for seq in catalog.sequences(dataset)}
    roots = table_roots(catalog)
    shards, counts = generate.plan(readers, cfg, sequences, frame_ranges, table_roots=roots)
    for root in roots.values():
        tables.check_writable(root)
        removed = tables.vacuum(root, retention_hours=1)
        if removed:
            logger.info("removed %d file(s) a killed run left in %s", removed, root)
    logger.info("config %s: %d shards, splits %s", cfg.result_hash(), len(shards), counts)
    # Reads what the tables hold for every shard first: a damaged table stops the run here,
    # named, before any work (and the plan's ETA goes to the log).
    # timed on a scan if no rows
    plan = eta.dry_run(readers, shards, cfg, roots, retry_failed, rebuild_stale)
    logger.info("plan:\n%s", plan.markdown())
    # The split plan is stored with the config before any row: a later run over a grown
    # dataset places its frames by it (the first run's plan is the one kept).
    generate.record_split_plan(
        roots, cfg, generate.dataset_candidates(readers, cfg), dataset=dataset
    )
    runner = make_task_runner(cfg.generation)
    reports, errors = generate_shards.with_options(task_runner=runner)(
        shards, spec, retry_failed, rebuild_stale
    )
    summary = generation_summary(reports, errors, cfg, counts)
    announce_rows(summary, dataset)
    picture = dataset_picture(
        catalog.table_uri("covariances"),
        catalog.path("reports") / "dataset" / cfg.result_hash(),
        cfg.result_hash(),
    )
    logger.info("dataset picture: %s", picture.files[0].parent)
    create_markdown_artifact(
        markdown=picture.markdown, key="covariance-dataset", description="The dataset, per sequence"
    )
    create_markdown_artifact(
        markdown=summary["markdown"],
        key="covariance-generation",
        description="Covariance generation summary",
    )
    incomplete = None
    if errors:
        incomplete = f"{len(errors)} shard(s) failed after retries: " + "; ".join(errors)
    elif summary["failed_frames"] and not allow_failures:
        incomplete = (
            f"{len(summary['failed_frames'])} frame(s) have no row: "
            + "; ".join(summary["failed_frames"][:10])
            + (" ..." if len(summary["failed_frames"]) > 10 else "")
        )
    if incomplete:
        # A failed run, told by its state (a caller gets the error raised, its summary on it);
        # returned rather than raised: the cause is in the summary, not in a traceback.
        error = generate.IncompleteGenerationError(incomplete, summary)
        return Failed(message=incomplete, data=error)
    return summary


#: The event a generation run emits when it wrote new covariance rows (what triggers training).
ROWS_WRITTEN = "neucov.generation.rows-written"


def announce_rows(summary: dict[str, Any], dataset: str) -> None:
    """Emit ROWS_WRITTEN with the count, only when the run wrote rows (Prefect relates the event
    to the run, its flow and its deployment)."""
    if summary["done"] > 0:
        emit_event(
            ROWS_WRITTEN,
            resource={
                "prefect.resource.id": f"neucov.covariances.{summary['config_hash']}",
                "prefect.resource.name": f"covariances {dataset}",
            },
            payload={"rows": summary["done"], "config_hash": summary["config_hash"]},
        )


def generation_summary(
    reports, errors, cfg: NeucovConfig, counts: dict[str, int]
) -> dict[str, Any]:
    done = sum(r.done for r in reports)
    failed = sum(r.failed for r in reports)
    rebuilt = sum(r.rebuilt for r in reports)
    failed_frames = [f"{r.sequence}:{f}" for r in reports for f in r.failures]
    known = [f"{r.sequence}:{f}" for r in reports for f in r.known_failures]
    skipped = sum(r.skipped for r in reports)
    trials = sum(r.trials for r in reports)
    busy = sum(r.seconds for r in reports)
    rate = trials / busy if busy else 0.0
    lines = [
        "# Covariance generation",
        f"config hash `{cfg.result_hash()}`, engine `{cfg.icp.engine}`, profile `{cfg.profile}`",
        "",
        "| scans done | failed | skipped (already there) | shards failed | trials/s (per task) |",
        "|---|---|---|---|---|",
        f"| {done} | {failed} | {skipped} | {len(errors)} | {rate:.1f} |",
        "",
        f"splits: {counts}",
    ]
    if rebuilt:
        lines.append(f"rebuilt {rebuilt} stale row(s) (their inputs changed since)")
    lines.extend(f"- failed scan {f}" for f in failed_frames)
    lines.extend(
        f"- skipped scan {f} (failed before from the same inputs; --retry-failed retries it)"
        for f in known
    )
    lines.extend(f"- failed shard {e}" for e in errors)
    return {
        "done": done,
        "failed": failed,
        "failed_frames": failed_frames + known,
        "rebuilt": rebuilt,
        "skipped": skipped,
        "shards_failed": len(errors),
        "trials": trials,
        "trials_per_s": rate,
        "splits": counts,
        "config_hash": cfg.result_hash(),
        "markdown": "\n".join(lines),
    }
