"""How a job ends: succeeded (`finish_job`, the one success path of whole and tiled jobs),
failed (`fail_job`, with an RFC 9457 `error` worded for the API's user) or canceled
(`finish`), each announced once through the final hook (the webhook).
"""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path
from typing import Any

import kombu.exceptions
import numpy as np
import redis

from service.jobs import FINAL_STATUSES, FinalStateError, JobNotFoundError
from service.redact import scrub_paths
from worker.context import FinalHook, JobRecord, WorkerContext

logger = logging.getLogger("regiontx.worker")

# The labelled clouds of every succeeded job, results `result_<fmt>`.
RESULT_FORMATS = ("ply", "las", "laz")
# Per-instance geometry files (model.results.instances), results `result_<fmt>` like the clouds.
INSTANCE_FORMATS = ("json", "geojson", "csv")

# The `type` URIs of service.problems (kept here so workers do not import the web framework;
# tests/test_worker.py checks that both agree).
PROBLEM_TYPE_PREFIX = "urn:regiontx:problem:"

# Losing Redis mid-job is the deployment's fault, not the job's (worker.tasks reruns it).
# kombu's OperationalError is a publish to the broker (that same Redis) that failed.
REDIS_ERRORS = (redis.ConnectionError, redis.TimeoutError, kombu.exceptions.OperationalError)


def error_info(slug: str, title: str, detail: str) -> dict[str, str]:
    """Return the `error` member of a job record (RFC 9457 type, title, detail)."""
    return {"type": PROBLEM_TYPE_PREFIX + slug, "title": title, "detail": detail}


def error_for_exception(exc: BaseException) -> dict[str, str]:
    """Return the `error` of a job that stopped with `exc`, worded for the API's user."""
    from celery.exceptions import SoftTimeLimitExceeded, TimeLimitExceeded

    from model.io import PointCloudError
    from model.methods import UnknownMethodError

    if isinstance(exc, PointCloudError):
        return error_info("invalid-input", "The input could not be used", str(exc))
    if isinstance(exc, UnknownMethodError):
        return error_info("unknown-method", "Unknown segmentation method", str(exc))
    if isinstance(exc, SoftTimeLimitExceeded | TimeLimitExceeded):
        return error_info(
            "time-limit",
            "Job ran out of time",
            "segmentation did not finish within the task time limit "
            "(REGIONTX_TASK_SOFT_TIME_LIMIT / REGIONTX_TASK_TIME_LIMIT); try a larger "
            "voxel_size or a faster method",
        )
    if isinstance(exc, MemoryError) or type(exc).__name__ == "OutOfMemoryError":
        return error_info(
            "out-of-memory",
            "Out of memory",
            f"the worker ran out of memory ({exc}); try a larger voxel_size",
        )
    return error_info("segmentation-failed", "Segmentation failed", f"{type(exc).__name__}: {exc}")


def worker_lost_error(attempts: int, max_attempts: int) -> dict[str, str]:
    """Return the `error` of a job whose worker died on every one of its attempts."""
    return error_info(
        "worker-lost",
        "Worker lost",
        f"the worker process running this job exited unexpectedly on all {attempts} attempts "
        f"(REGIONTX_MAX_ATTEMPTS={max_attempts}); the input may need more memory than the "
        "worker has, or triggers a crash in native code",
    )


def instance_statistics(labels: np.ndarray) -> dict[str, Any]:
    """Return instance count and size statistics (points per instance) of predicted labels."""
    valid = labels[labels >= 0]
    sizes = np.bincount(valid) if valid.size else np.zeros(0, dtype=np.int64)
    sizes = sizes[sizes > 0]
    stats: dict[str, Any] = {
        "instances": int(sizes.size),
        "unlabelled_points": int((labels < 0).sum()),
    }
    if sizes.size:
        stats["instance_size"] = {
            "min": int(sizes.min()),
            "median": float(np.median(sizes)),
            "mean": float(sizes.mean()),
            "max": int(sizes.max()),
        }
    return stats


def json_scalars(values: dict[str, Any]) -> dict[str, Any]:
    """Return the scalar members of `values` as plain Python values (numpy ones unwrapped)."""
    out: dict[str, Any] = {}
    for name, value in values.items():
        if isinstance(value, np.generic):
            value = value.item()
        if isinstance(value, bool | int | float | str) or value is None:
            out[str(name)] = value
    return out


def finish(
    ctx: WorkerContext, job_id: str, on_final: FinalHook | None, **fields: Any
) -> JobRecord | None:
    """Move the job to a final state; returns the final record (None if it vanished)."""
    try:
        record = ctx.store.update(job_id, **fields)
    except FinalStateError:
        record = ctx.store.get(job_id)  # canceled (or failed) meanwhile: keep that
    except JobNotFoundError:
        return None
    if record is not None:
        record = announce(ctx, record, on_final)
    return record


def announce(ctx: WorkerContext, record: JobRecord, on_final: FinalHook | None) -> JobRecord:
    """Run the final hook (the webhook) once for a final record; returns the record.

    Raises REDIS_ERRORS when Redis is lost before the hook was marked sent: the task then
    waits for Redis and runs again, and that run announces the still unannounced record.
    """
    if on_final is None or record.final_hook_sent:
        return record
    try:
        record = ctx.store.update(record.id, final_hook_sent=True)
    except JobNotFoundError:
        return record
    except REDIS_ERRORS:
        raise
    except Exception:  # the record could not be marked: do not risk a second webhook
        logger.exception("could not mark the final hook of job %s as sent", record.id)
        return record
    try:
        on_final(record)
    except Exception:  # a webhook problem must not change the job's outcome
        logger.exception("final hook failed for job %s", record.id)
    return record


def fail_job(
    ctx: WorkerContext, job_id: str, error: dict[str, str], on_final: FinalHook | None = None
) -> JobRecord | None:
    """Mark a job failed with `error` unless it is already final; returns the record.

    The error's detail is stored without server paths: the input's storage path reads as the
    client's file name (`service.redact.scrub_paths`).
    """
    record = ctx.store.get(job_id)
    if record is None or record.status in FINAL_STATUSES:
        return record
    error = {**error, "detail": client_detail(record, str(error.get("detail", "")))}
    return finish(ctx, job_id, on_final, status="failed", stage="done", error=error)


def client_detail(record: JobRecord, detail: str) -> str:
    """Return `detail` with the job's storage paths named as the client named its files."""
    summary = record.input or {}
    keys = {}
    if summary.get("key"):
        keys[str(summary["key"])] = str(summary.get("filename") or "the input")
    if summary.get("ground_truth_key"):
        keys[str(summary["ground_truth_key"])] = "the ground truth file"
    return scrub_paths(detail, keys=keys)


def store_instances(
    ctx: WorkerContext, job_id: str, table: Any, prefix: str | None = None
) -> dict[str, str]:
    """Write an InstanceTable as <prefix>/instances.{json,geojson,csv} (prefix: jobs/<id>);
    returns the `results` entries (result_json, result_geojson, result_csv) naming their keys."""
    from model.results.instances import write_instances

    results: dict[str, str] = {}
    ctx.settings.tmp_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f"job-{job_id}-", dir=ctx.settings.tmp_dir) as tmp:
        for fmt in INSTANCE_FORMATS:
            path = Path(tmp) / f"instances.{fmt}"
            write_instances(path, table, fmt)
            key = f"{prefix or f'jobs/{job_id}'}/instances.{fmt}"
            ctx.storage.put_file(key, path, move=True)
            results[f"result_{fmt}"] = key
    return results


def job_metrics(
    labels: np.ndarray, ground_truth: np.ndarray | None, method: str, stats: dict[str, Any]
) -> dict[str, Any]:
    """Return a job's `metrics`: instance statistics, the scores against `ground_truth` when
    there is one (model.eval.metrics.evaluate), the method and the run's scalar `stats`."""
    labels = np.asarray(labels)
    metrics = instance_statistics(labels)
    if ground_truth is not None:
        from model.eval.metrics import evaluate

        metrics.update(json_scalars(evaluate(labels, ground_truth)))
    metrics["method"] = method
    metrics["stats"] = json_scalars(stats)
    return metrics


def finish_job(
    ctx: WorkerContext,
    job_id: str,
    on_final: FinalHook | None,
    *,
    method: str,
    labels: np.ndarray,
    table: Any,
    results: dict[str, str],
    ground_truth: np.ndarray | None,
    stats: dict[str, Any],
) -> str:
    """Finish a job whose labels, result clouds and pictures are stored (`results`): write
    its instance files (`table`, an InstanceTable), compute its metrics (`job_metrics`) and
    move it to succeeded. Returns its final status: "failed" when that fails, "skipped"
    when the job was deleted meanwhile (its files are then removed). Whole and tiled jobs
    both end here."""
    try:
        results = {**results, **store_instances(ctx, job_id, table)}
        metrics = job_metrics(labels, ground_truth, method, stats)
    except REDIS_ERRORS:
        raise  # Redis is down, not the job: the task waits for it and runs the job again
    except Exception as exc:
        logger.exception("job %s failed while finishing", job_id)
        final = fail_job(ctx, job_id, error_for_exception(exc), on_final)
        return "failed" if final is None else str(final.status)
    return succeed_job(
        ctx,
        job_id,
        on_final,
        points=len(labels),
        instances_summary=table.summary(),
        results=results,
        metrics=metrics,
    )


def succeed_job(
    ctx: WorkerContext,
    job_id: str,
    on_final: FinalHook | None,
    *,
    points: int,
    instances_summary: dict[str, Any],
    results: dict[str, str],
    metrics: dict[str, Any],
) -> str:
    """Move a job whose every result (instance files included) is stored to succeeded;
    returns its final status ("skipped" when it was deleted meanwhile: its files are then
    removed). `finish_job` ends here, and so does a tiled job whose results were written by
    tasks side by side (`worker.tiled.finish_written`)."""
    final = finish(
        ctx,
        job_id,
        on_final,
        status="succeeded",
        stage="done",
        progress=1.0,
        points=points,
        instances=metrics["instances"],
        instances_summary=instances_summary,
        results=results,
        metrics=metrics,
        error=None,
    )
    if ctx.store.get(job_id) is None:
        # Deleted while it ran: drop whatever this run wrote after the API cleaned up.
        ctx.storage.delete_prefix(f"jobs/{job_id}")
        return "skipped"
    return "skipped" if final is None else str(final.status)
