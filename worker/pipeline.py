"""One job from start to end: read the input from storage, segment it, write the outputs.

`run_job` is what the `regiontx.segment` task calls. It is safe to call again for the same
job (Celery redelivers a task whose worker died): a finished job is left alone, and every
start counts one attempt in the job record so a job that keeps killing its worker ends
`failed` after `REGIONTX_MAX_ATTEMPTS` instead of looping. Every way out of a started job
leaves it in a final state (succeeded, failed or canceled), never `running`.

Progress in the record: reading 0-5 %, features and segmenting 5-90 % (the method's own
fraction of working points labelled), writing 90-100 % (labels, result files, then the
display sample and preview pictures of `worker.previews`).
"""

from __future__ import annotations

import logging
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import redis

from service.jobs import FINAL_STATUSES, FinalStateError, JobNotFoundError, JobStore
from service.records import JobRecord
from service.redact import scrub_paths
from service.settings import Settings
from service.storage import Storage, get_storage
from worker.previews import store_previews
from worker.read_limit import read_time_limit

logger = logging.getLogger("regiontx.worker")

READ_END = 0.05
SEGMENT_END = 0.90
PROGRESS_INTERVAL_S = 0.5
RESULT_FORMATS = ("ply", "las", "laz")
# Per-instance geometry files (model.instances), results `result_<fmt>` like the clouds.
INSTANCE_FORMATS = ("json", "geojson", "csv")

# The `type` URIs of service.problems (kept here so workers do not import the web framework;
# tests/test_worker.py checks that both agree).
PROBLEM_TYPE_PREFIX = "urn:regiontx:problem:"

# Called with the final record of a job (to send its webhook).
FinalHook = Callable[[JobRecord], None]


@dataclass
class WorkerContext:
    """What a worker process needs to run jobs: settings, job records, storage."""

    settings: Settings
    store: JobStore
    storage: Storage

    @classmethod
    def from_settings(cls, settings: Settings) -> WorkerContext:
        """Return a context connected to the settings' Redis and storage backend."""
        if not settings.redis_url:
            raise RuntimeError("REDIS_URL is not set: a worker needs the deployment's Redis")
        client = redis.Redis.from_url(settings.redis_url, socket_timeout=30)
        return cls(settings, JobStore(client, settings.result_ttl), get_storage(settings))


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


class ProgressReporter:
    """The progress callback handed to a method; True from it means "stop, canceled".

    It writes the job's progress at most every `interval_s` seconds, and each write returns
    the current record, which tells whether a cancel was requested meanwhile.
    """

    def __init__(self, store: JobStore, job_id: str, interval_s: float = PROGRESS_INTERVAL_S):
        self.store = store
        self.job_id = job_id
        self.interval_s = interval_s
        self.cancel = False
        self._last = 0.0

    def report(self, progress: float, stage: str, force: bool = False) -> bool:
        """Record `progress` (0..1 of the whole job) and `stage`; returns True to cancel."""
        now = time.monotonic()
        if not force and now - self._last < self.interval_s:
            return self.cancel
        self._last = now
        try:
            record = self.store.update(self.job_id, progress=round(progress, 4), stage=stage)
        except FinalStateError:  # pragma: no cover - update only refuses status changes
            return True
        except JobNotFoundError:  # deleted while running: nothing left to work for
            self.cancel = True
            return True
        self.cancel = bool(record.cancel_requested) or record.status in FINAL_STATUSES
        return self.cancel

    def __call__(self, fraction: float, info: dict | None = None) -> bool:
        """Method callback: `fraction` of working points labelled; returns True to cancel."""
        fraction = min(1.0, max(0.0, float(fraction)))
        return self.report(READ_END + (SEGMENT_END - READ_END) * fraction, "segmenting")


def _finish(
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
        record = _announce(ctx, record, on_final)
    return record


def _announce(ctx: WorkerContext, record: JobRecord, on_final: FinalHook | None) -> JobRecord:
    """Run the final hook (the webhook) once for a final record; returns the record."""
    if on_final is None or record.final_hook_sent:
        return record
    try:
        record = ctx.store.update(record.id, final_hook_sent=True)
        on_final(record)
    except JobNotFoundError:
        pass
    except Exception:  # a webhook problem must not change the job's outcome
        logger.exception("final hook failed for job %s", record.id)
    return record


# Losing Redis mid-job is the deployment's fault, not the job's (worker.tasks reruns it).
REDIS_ERRORS = (redis.ConnectionError, redis.TimeoutError)


def wait_for_redis(ctx: WorkerContext, timeout_s: float, interval_s: float = 0.5) -> bool:
    """Return True once the job store's Redis answers PING, False after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            if ctx.store.redis.ping():
                return True
        except redis.RedisError:
            pass
        if time.monotonic() > deadline:
            return False
        time.sleep(interval_s)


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
    return _finish(ctx, job_id, on_final, status="failed", stage="done", error=error)


def client_detail(record: JobRecord, detail: str) -> str:
    """Return `detail` with the job's storage paths named as the client named its files."""
    summary = record.input or {}
    keys = {}
    if summary.get("key"):
        keys[str(summary["key"])] = str(summary.get("filename") or "the input")
    if summary.get("ground_truth_key"):
        keys[str(summary["ground_truth_key"])] = "the ground truth file"
    return scrub_paths(detail, keys=keys)


def _read_ground_truth(ctx: WorkerContext, record: JobRecord, cloud: Any) -> np.ndarray | None:
    from model.io import LabelLengthError, PointCloudError, read_labels

    summary = record.input or {}
    if summary.get("ground_truth_key"):
        with ctx.storage.local_path(summary["ground_truth_key"]) as path:
            return read_labels(path, n_points=len(cloud))
    field = summary.get("ground_truth_field")
    if field:
        if field not in cloud.fields:
            raise PointCloudError(
                f"ground_truth_field {field!r} is not a per-point field of the input "
                f"(it has: {', '.join(sorted(cloud.fields)) or 'none'})"
            )
        values = np.asarray(cloud.fields[field])
        if values.shape != (len(cloud),):
            raise LabelLengthError(f"ground truth field {field!r} is not one value per point")
        return values.astype(np.int64)
    return None


def _method_kwargs(ctx: WorkerContext, params: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    method = params.get("method") or ctx.settings.default_method
    kwargs: dict[str, Any] = dict(params.get("options") or {})
    if params.get("voxel_size") is not None:
        kwargs["voxel_size"] = float(params["voxel_size"])
    if params.get("min_region_points") is not None:
        kwargs["min_region_points"] = int(params["min_region_points"])
    if params.get("seed") is not None:
        kwargs["seed"] = int(params["seed"])
    device = params.get("device") or "auto"
    kwargs["device"] = ctx.settings.device if device == "auto" else device
    return method, kwargs


def _write_outputs(
    ctx: WorkerContext,
    job_id: str,
    cloud: Any,
    labels: np.ndarray,
    reporter: ProgressReporter,
) -> dict[str, str]:
    from model.io import write_labels, write_point_cloud

    results: dict[str, str] = {}
    ctx.settings.tmp_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f"job-{job_id}-", dir=ctx.settings.tmp_dir) as tmp:
        labels_path = Path(tmp) / "labels.npy"
        write_labels(labels_path, labels, "npy")
        key = f"jobs/{job_id}/labels.npy"
        ctx.storage.put_file(key, labels_path, move=True)
        results["labels_npy"] = key
        for index, fmt in enumerate(RESULT_FORMATS, start=1):
            path = Path(tmp) / f"result.{fmt}"
            write_point_cloud(path, cloud, labels, fmt)
            key = f"jobs/{job_id}/result.{fmt}"
            ctx.storage.put_file(key, path, move=True)
            results[f"result_{fmt}"] = key
            progress = SEGMENT_END + (1.0 - SEGMENT_END) * index / (len(RESULT_FORMATS) + 1)
            reporter.report(progress, "writing", force=True)
    return results


def store_instances(ctx: WorkerContext, job_id: str, table: Any) -> dict[str, str]:
    """Write an InstanceTable as jobs/<id>/instances.{json,geojson,csv}; returns the
    `results` entries (result_json, result_geojson, result_csv) naming their keys."""
    from model.instances import write_instances

    results: dict[str, str] = {}
    ctx.settings.tmp_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f"job-{job_id}-", dir=ctx.settings.tmp_dir) as tmp:
        for fmt in INSTANCE_FORMATS:
            path = Path(tmp) / f"instances.{fmt}"
            write_instances(path, table, fmt)
            key = f"jobs/{job_id}/instances.{fmt}"
            ctx.storage.put_file(key, path, move=True)
            results[f"result_{fmt}"] = key
    return results


def _start(ctx: WorkerContext, job_id: str, on_final: FinalHook | None) -> JobRecord | None:
    """Count an attempt and mark the job running; returns None when it must not run."""
    record = ctx.store.get(job_id)
    if record is None:
        logger.info("job %s no longer exists; nothing to do", job_id)
        return None
    if record.status in FINAL_STATUSES:
        logger.info("job %s is already %s; not running it again", job_id, record.status)
        if record.status == "canceled" and not record.final_hook_sent:
            # Canceled by the API while queued: nobody has announced it yet.
            _announce(ctx, record, on_final)
        return None
    if record.cancel_requested:
        _finish(ctx, job_id, on_final, status="canceled", stage="done")
        return None
    attempts = int(record.attempts or 0) + 1
    max_attempts = ctx.settings.max_attempts
    if attempts > max_attempts:
        # The previous attempts were started but never finished: their worker died.
        error = worker_lost_error(attempts - 1, max_attempts)
        _finish(ctx, job_id, on_final, status="failed", stage="done", error=error)
        return None
    try:
        return ctx.store.update(
            job_id, status="running", stage="reading", progress=0.0, attempts=attempts
        )
    except FinalStateError:  # canceled between the read and the update
        return None


def run_job(
    ctx: WorkerContext,
    job_id: str,
    on_final: FinalHook | None = None,
    dispatch_tiles: Callable[[str, int], None] | None = None,
) -> str:
    """Run job `job_id` to a final state; returns its final status ("skipped" if not run).

    With `dispatch_tiles`, an input above REGIONTX_TILE_ABOVE_POINTS is split into tiles
    (worker.tiled) and handed to that callable (which sends the chord); the job is then
    still "running" when this returns, and the chord's tasks finish it.
    """
    from worker import tiled
    from worker.tmp_cleanup import remove_job_tmp

    if remove_job_tmp(ctx.settings.tmp_dir, job_id):  # an earlier attempt was killed mid-way
        logger.info("job %s: removed the temp files of an interrupted attempt", job_id)
    current = ctx.store.get(job_id)
    if (
        current is not None
        and current.status == "running"
        and (current.tiling or {}).get("dispatched")
    ):
        logger.info("job %s: its tiles were already sent; not splitting it again", job_id)
        return "running"
    record = _start(ctx, job_id, on_final)
    if record is None:
        current = ctx.store.get(job_id)
        return "skipped" if current is None else str(current.status)
    if dispatch_tiles is not None and tiled.is_large(ctx, record):
        return tiled.split_job(ctx, job_id, record, on_final, dispatch_tiles)
    status = _run_started(ctx, job_id, record, on_final)
    if ctx.store.get(job_id) is None:
        # Deleted while it ran: drop whatever this run wrote after the API cleaned up.
        ctx.storage.delete_prefix(f"jobs/{job_id}")
        return "skipped"
    return status


def _run_started(
    ctx: WorkerContext, job_id: str, record: JobRecord, on_final: FinalHook | None
) -> str:
    """Run a job already marked running; returns its final status."""
    from model.display import sample_cloud
    from model.methods import SegmentationCancelled, segment_cloud

    reporter = ProgressReporter(ctx.store, job_id)
    try:
        from model.io import read_point_cloud

        summary = record.input or {}
        with (
            ctx.storage.local_path(summary["key"]) as path,
            read_time_limit(ctx.settings.read_time_limit),
        ):
            cloud = read_point_cloud(path, summary.get("format"))
        ground_truth = _read_ground_truth(ctx, record, cloud)
        if reporter.report(READ_END, "features", force=True):
            raise SegmentationCancelled("canceled before segmentation")
        method, kwargs = _method_kwargs(ctx, record.params or {})
        result = segment_cloud(cloud, method, progress=reporter, **kwargs)
        if reporter.report(SEGMENT_END, "writing", force=True):
            raise SegmentationCancelled("canceled after segmentation")
        labels = np.asarray(result.labels, dtype=np.int32)
        results = _write_outputs(ctx, job_id, cloud, labels, reporter)
        from model.instances import instance_table

        table = instance_table(cloud.xyz, labels, cloud.rgb)
        results.update(store_instances(ctx, job_id, table))
        results.update(
            store_previews(
                ctx.storage,
                job_id,
                lambda: sample_cloud(cloud.xyz, cloud.rgb, labels),
                ctx.settings.tmp_dir,
            )
        )
        metrics = instance_statistics(labels)
        if ground_truth is not None:
            from model.metrics import evaluate

            metrics.update(_json_scalars(evaluate(labels, ground_truth)))
        metrics["method"] = method
        metrics["stats"] = _json_scalars(result.stats)
    except SegmentationCancelled:
        logger.info("job %s canceled while running", job_id)
        final = _finish(ctx, job_id, on_final, status="canceled", stage="done")
        return "canceled" if final is None else str(final.status)
    except REDIS_ERRORS:
        raise  # Redis is down, not the job: the task waits for it and runs the job again
    except Exception as exc:
        logger.exception("job %s failed", job_id)
        final = fail_job(ctx, job_id, error_for_exception(exc), on_final)
        return "failed" if final is None else str(final.status)
    final = _finish(
        ctx,
        job_id,
        on_final,
        status="succeeded",
        stage="done",
        progress=1.0,
        points=len(cloud),
        instances=metrics["instances"],
        instances_summary=table.summary(),
        results=results,
        metrics=metrics,
        error=None,
    )
    return "skipped" if final is None else str(final.status)


def _json_scalars(values: dict[str, Any]) -> dict[str, Any]:
    """Return the scalar members of `values` as plain Python values (numpy ones unwrapped)."""
    out: dict[str, Any] = {}
    for name, value in values.items():
        if isinstance(value, np.generic):
            value = value.item()
        if isinstance(value, bool | int | float | str) or value is None:
            out[str(name)] = value
    return out
