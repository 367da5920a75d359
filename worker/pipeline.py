"""One job from start to end: read the input from storage, segment it, write the outputs.

`run_job` is what the `regiontx.segment` task calls. It is safe to call again for the same
job (Celery redelivers a task whose worker died): a finished job is left alone, and every
start counts one attempt in the job record so a job that keeps killing its worker ends
`failed` after `REGIONTX_MAX_ATTEMPTS` instead of looping. Every way out of a started job
leaves it in a final state (succeeded, failed or canceled), never `running`.

Progress in the record: reading 0-5 %, features and segmenting 5-90 % (the method's own
fraction of working points labelled), writing 90-100 % (labels, result files, then the
display sample and preview pictures of `worker.previews`). A succeeded job ends in
`worker.finish.finish_job`; a tiled job, whose results are written by tasks side by side,
in the same `worker.finish.succeed_job` (`worker.tiled.finish_written`).
"""

from __future__ import annotations

import logging
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import redis

from service.jobs import FINAL_STATUSES, FinalStateError, JobNotFoundError, JobStore
from worker.context import FinalHook, JobRecord, WorkerContext, method_kwargs
from worker.finish import (
    REDIS_ERRORS,
    RESULT_FORMATS,
    announce,
    error_for_exception,
    fail_job,
    finish,
    finish_job,
    worker_lost_error,
)
from worker.previews import store_previews
from worker.read_limit import read_time_limit

logger = logging.getLogger("regiontx.worker")

READ_END = 0.05
SEGMENT_END = 0.90
PROGRESS_INTERVAL_S = 0.5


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


def _start(ctx: WorkerContext, job_id: str, on_final: FinalHook | None) -> JobRecord | None:
    """Count an attempt and mark the job running; returns None when it must not run."""
    record = ctx.store.get(job_id)
    if record is None:
        logger.info("job %s no longer exists; nothing to do", job_id)
        return None
    if record.status in FINAL_STATUSES:
        logger.info("job %s is already %s; not running it again", job_id, record.status)
        if not record.final_hook_sent:
            # Canceled by the API while queued, or Redis was lost right after the job ended:
            # nobody has announced it yet.
            announce(ctx, record, on_final)
        return None
    if record.cancel_requested:
        finish(ctx, job_id, on_final, status="canceled", stage="done")
        return None
    attempts = int(record.attempts or 0) + 1
    max_attempts = ctx.settings.max_attempts
    if attempts > max_attempts:
        # The previous attempts were started but never finished: their worker died.
        error = worker_lost_error(attempts - 1, max_attempts)
        finish(ctx, job_id, on_final, status="failed", stage="done", error=error)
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
    dispatch_split: Callable[[str, str, int], None] | None = None,
) -> str:
    """Run job `job_id` to a final state; returns its final status ("skipped" if not run).

    With `dispatch_tiles`, an input above REGIONTX_TILE_ABOVE_POINTS is split into tiles
    (worker.tiled) and handed to that callable (which sends the chord); the job is then
    still "running" when this returns, and the chord's tasks finish it. With
    `dispatch_split` too, a large input that reads ranges is split by part tasks side by
    side (`worker.tiled.start_split_parts`), whose chords send the tiles.
    """
    from worker import tiled
    from worker.tmp_cleanup import remove_job_tmp

    if remove_job_tmp(ctx.settings.tmp_dir, job_id):  # an earlier attempt was killed mid-way
        logger.info("job %s: removed the temp files of an interrupted attempt", job_id)
    current = ctx.store.get(job_id)
    if (
        current is not None
        and current.status == "running"
        and {"dispatched", "split_dispatched"} & set(current.tiling or {})
    ):
        logger.info("job %s: its tiles or split parts were sent; not splitting again", job_id)
        return "running"
    record = _start(ctx, job_id, on_final)
    if record is None:
        current = ctx.store.get(job_id)
        return "skipped" if current is None else str(current.status)
    if dispatch_tiles is not None and tiled.is_large(ctx, record):
        return tiled.split_job(ctx, job_id, record, on_final, dispatch_tiles, dispatch_split)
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
    from model.methods import SegmentationCancelled, segment_cloud
    from model.results.display import sample_cloud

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
        method, kwargs = method_kwargs(ctx, record.params or {})
        result = segment_cloud(cloud, method, progress=reporter, **kwargs)
        if reporter.report(SEGMENT_END, "writing", force=True):
            raise SegmentationCancelled("canceled after segmentation")
        labels = np.asarray(result.labels, dtype=np.int32)
        results = _write_outputs(ctx, job_id, cloud, labels, reporter)
        from model.results.instances import instance_table

        table = instance_table(cloud.xyz, labels, cloud.rgb)
        results.update(
            store_previews(
                ctx.storage,
                job_id,
                lambda: sample_cloud(cloud.xyz, cloud.rgb, labels),
                ctx.settings.tmp_dir,
            )
        )
    except SegmentationCancelled:
        logger.info("job %s canceled while running", job_id)
        final = finish(ctx, job_id, on_final, status="canceled", stage="done")
        return "canceled" if final is None else str(final.status)
    except REDIS_ERRORS:
        raise  # Redis is down, not the job: the task waits for it and runs the job again
    except Exception as exc:
        logger.exception("job %s failed", job_id)
        final = fail_job(ctx, job_id, error_for_exception(exc), on_final)
        return "failed" if final is None else str(final.status)
    return finish_job(
        ctx,
        job_id,
        on_final,
        method=method,
        labels=labels,
        table=table,
        results=results,
        ground_truth=ground_truth,
        stats=result.stats,
    )
