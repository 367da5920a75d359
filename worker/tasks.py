"""Celery tasks: segment a job, deliver its webhook, sweep expired results.

Imported only by worker processes (through the app's `include`). Nothing here imports torch
at module level: the worker's parent process must not initialise CUDA before it forks its
pool children, so the model code is imported lazily inside the child, by the first job.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from celery import Task, chord
from celery.exceptions import SoftTimeLimitExceeded, TimeLimitExceeded
from celery.signals import worker_process_init

from service.jobs import FINAL_STATUSES, utcnow
from service.records import JobRecord
from service.schemas import job_view
from service.settings import get_settings
from service.webhook_guard import WebhookAllowList
from worker import tiled, webhooks
from worker.celery_app import app
from worker.context import WorkerContext
from worker.finish import REDIS_ERRORS, error_for_exception, fail_job
from worker.pipeline import run_job, wait_for_redis
from worker.queues import (
    MAINTENANCE_QUEUE,
    MERGE_TASK,
    SEGMENT_QUEUE,
    SEGMENT_TASK,
    SPLIT_DONE_TASK,
    SPLIT_FAILED_TASK,
    SPLIT_PART_TASK,
    SPLIT_SAMPLE_TASK,
    SPLIT_SUMS_TASK,
    SWEEP_TASK,
    TILE_TASK,
    TILES_FAILED_TASK,
    WEBHOOK_QUEUE,
    WEBHOOK_TASK,
    WRITE_TASK,
    WRITING_FAILED_TASK,
    WRITTEN_TASK,
)
from worker.tmp_cleanup import sweep_tmp

logger = logging.getLogger("regiontx.worker")

WEBHOOK_MAX_RETRIES = 6
WEBHOOK_BACKOFF_BASE_S = 1.0
WEBHOOK_BACKOFF_CAP_S = 300.0
WEBHOOK_TIMEOUT_S = 10.0
REDIS_WAIT_S = 120.0
# How a task's own publishes (the merge task when the last tile ends, a final webhook) ride
# out a broker (Redis) restart: retried every 0.5-2 s for about two minutes.
PUBLISH_RETRY_POLICY = {
    "max_retries": 60,
    "interval_start": 0.5,
    "interval_step": 0.5,
    "interval_max": 2.0,
}

_context: WorkerContext | None = None


def worker_context() -> WorkerContext:
    """Return this process's WorkerContext (created on first use, after any fork)."""
    global _context
    if _context is None:
        _context = WorkerContext.from_settings(get_settings())
    return _context


@worker_process_init.connect
def _reset_after_fork(**_: Any) -> None:
    # A pool child must open its own Redis connections rather than share the parent's.
    global _context
    _context = None


def _event_name(record: JobRecord) -> str:
    return f"job.{record.status}"


def send_final_webhook(record: JobRecord) -> None:
    """Queue the webhook of a job that reached a final state, if it asked for one."""
    url = (record.params or {}).get("webhook_url")
    if not url:
        return
    app.send_task(
        WEBHOOK_TASK,
        args=[record.id, url, _event_name(record), job_view(record)],
        queue=WEBHOOK_QUEUE,
        retry=True,
        retry_policy=PUBLISH_RETRY_POLICY,
    )


class JobTask(Task):
    """Base of the segment task: a job whose task dies of a hard time limit ends `failed`.

    Celery calls `on_failure` in the worker's parent process when the hard time limit kills
    the child, so no code of ours ran in the child to record it. (Exceptions inside the job
    are handled by `run_job` itself; a lost worker requeues the task, and the attempt
    counter ends that loop.)
    """

    def on_failure(self, exc: Exception, task_id: str, args: Any, kwargs: Any, einfo: Any) -> None:
        """Record the failure in the job record; returns nothing."""
        job_id = (args[0] if args else None) or (kwargs or {}).get("job_id")
        if not job_id:
            return
        if isinstance(exc, TimeLimitExceeded):
            logger.error("job %s killed by the hard time limit", job_id)
        try:
            fail_job(worker_context(), job_id, error_for_exception(exc), send_final_webhook)
        except Exception:
            logger.exception("could not record the failure of job %s", job_id)


def tile_task_id(job_id: str, index: int) -> str:
    """Return the Celery task id of tile `index` of job `job_id` (the same every dispatch)."""
    return f"{job_id}-tile-{index:05d}"


def dispatch_tiles(job_id: str, n_tiles: int) -> None:
    """Send chord(group(one tile task per tile), merge task) for job `job_id` to `segment`.

    The merge task's error callback (`tiles_failed`) runs when a tile fails for good, so
    the chord never waits forever on a failed tile. Every id is fixed by the job id (tile
    tasks `tile_task_id`, the group `<id>-tiles`, the merge `<id>-merge`): a job sent again
    after Redis was lost mid-dispatch is the same chord, whose Redis backend counts each
    tile once however often it ran. The merge task's publish (when the last tile ends)
    retries through a broker restart (PUBLISH_RETRY_POLICY).
    """
    header = [
        segment_tile.si(job_id, index).set(queue=SEGMENT_QUEUE, task_id=tile_task_id(job_id, index))
        for index in range(n_tiles)
    ]
    errback = tiles_failed.si(job_id).set(queue=SEGMENT_QUEUE, retry_policy=PUBLISH_RETRY_POLICY)
    body = (
        merge_tiles.si(job_id)
        .set(queue=SEGMENT_QUEUE, retry=True, retry_policy=PUBLISH_RETRY_POLICY)
        .on_error(errback)
    )
    # a chord's own task_id option names its header group; the call's names the body
    chord(header).set(task_id=f"{job_id}-tiles")(body, task_id=f"{job_id}-merge")


@app.task(name=SEGMENT_TASK, base=JobTask, bind=True, ignore_result=True, queue=SEGMENT_QUEUE)
def segment(self: Task, job_id: str) -> str:
    """Run segmentation job `job_id` (a large input: split into tile tasks); returns its status.

    When Redis goes away mid-job (killed, restarting), the job is not failed: the task waits
    up to REDIS_WAIT_S for Redis and runs the job again (counting an attempt).
    """
    ctx = worker_context()
    while True:
        try:
            status = run_job(
                ctx,
                job_id,
                on_final=send_final_webhook,
                dispatch_tiles=dispatch_tiles,
                dispatch_split=dispatch_split,
            )
            break
        except REDIS_ERRORS as exc:
            logger.warning("job %s: lost Redis (%s); waiting to run it again", job_id, exc)
            if not wait_for_redis(ctx, REDIS_WAIT_S):
                raise
    logger.info("job %s: %s", job_id, status)
    return status


class TileFailedError(RuntimeError):
    """Raised by a tile task whose tile failed for good (fails the chord)."""


class TileTask(Task):
    """Base of the tile task: a tile killed by the hard time limit fails its job, naming it."""

    def on_failure(self, exc: Exception, task_id: str, args: Any, kwargs: Any, einfo: Any) -> None:
        """Record the tile's failure and fail its job; returns nothing."""
        job_id = args[0] if args else (kwargs or {}).get("job_id")
        index = args[1] if len(args) > 1 else (kwargs or {}).get("index")
        if job_id is None or index is None:
            return
        try:
            ctx = worker_context()
            if int(index) not in tiled.failed_tiles(ctx, job_id):
                reason = error_for_exception(exc)["detail"]
                tiled.record_tile_failure(ctx, job_id, int(index), reason, send_final_webhook)
        except Exception:
            logger.exception("could not record the failure of tile %s of job %s", index, job_id)


@app.task(name=TILE_TASK, base=TileTask, bind=True, queue=SEGMENT_QUEUE, max_retries=None)
def segment_tile(self: Task, job_id: str, index: int) -> str:
    """Segment tile `index` of job `job_id`; returns "done" or "skipped".

    A tile whose labels are stored is done already (a task sent or delivered again). Every
    other start counts in the tile's attempt counter (redeliveries after a lost worker
    too): an error is retried until REGIONTX_MAX_ATTEMPTS starts, then the tile fails for
    good and its job ends failed naming it. When Redis goes away meanwhile, the tile is not
    failed: the task waits up to REDIS_WAIT_S for it and runs the tile again (the same
    start), and it returns only with Redis answering, so Celery can count the tile in the
    chord.
    """
    ctx = worker_context()
    attempts: list[int] = []  # this start's count, once it was counted
    return _run_through_redis_loss(
        ctx,
        lambda: _segment_tile_once(self, ctx, job_id, index, attempts),
        f"tile {index} of job {job_id}",
    )


def _run_through_redis_loss(ctx: WorkerContext, once: Callable[[], str], what: str) -> str:
    """Return the status of `once()` once Redis answers after it; while Redis is lost, wait
    up to REDIS_WAIT_S for it and run `once` again. Raises when Redis does not come back."""
    while True:
        try:
            status = once()
            if wait_for_redis(ctx, REDIS_WAIT_S):
                return status
        except REDIS_ERRORS as exc:
            logger.warning("%s: lost Redis (%s); waiting", what, exc)
            if not wait_for_redis(ctx, REDIS_WAIT_S):
                raise
            continue
        raise TimeoutError(f"Redis did not come back within {REDIS_WAIT_S:.0f} s")


def _segment_tile_once(
    task: Task, ctx: WorkerContext, job_id: str, index: int, attempts: list[int]
) -> str:
    """Run tile `index` once (counting its start into `attempts` the first time); returns
    its status. Raises REDIS_ERRORS when Redis is lost, TileFailedError when it failed for
    good, Celery's Retry to try it again."""
    if tiled.tile_done(ctx, job_id, index):
        return "done"
    if not attempts:
        attempts.append(tiled.count_tile_attempt(ctx, job_id, index))
    attempt, limit = attempts[0], ctx.settings.max_attempts
    if attempt > limit:
        reason = f"the worker running it was lost on all {attempt - 1} attempts"
        tiled.record_tile_failure(ctx, job_id, index, reason, send_final_webhook)
        raise TileFailedError(f"tile {index} of job {job_id}: {reason}")
    try:
        return tiled.run_tile(ctx, job_id, index, on_final=send_final_webhook)
    except REDIS_ERRORS:
        raise
    except (SoftTimeLimitExceeded, TimeLimitExceeded) as exc:
        reason = error_for_exception(exc)["detail"]
        tiled.record_tile_failure(ctx, job_id, index, reason, send_final_webhook)
        raise TileFailedError(f"tile {index} of job {job_id}: {reason}") from exc
    except Exception as exc:
        reason = error_for_exception(exc)["detail"]
        if attempt >= limit:
            logger.error("tile %d of job %s failed for good: %s", index, job_id, reason)
            tiled.record_tile_failure(ctx, job_id, index, reason, send_final_webhook)
            raise TileFailedError(f"tile {index} of job {job_id}: {reason}") from exc
        logger.warning("tile %d of job %s failed (attempt %d): %s", index, job_id, attempt, reason)
        raise task.retry(exc=exc, countdown=1.0, retry_policy=PUBLISH_RETRY_POLICY) from exc


@app.task(name=MERGE_TASK, base=JobTask, bind=True, ignore_result=True, queue=SEGMENT_QUEUE)
def merge_tiles(self: Task, job_id: str) -> str:
    """Chord callback: merge the tiles of job `job_id`, write its labels and send its writer
    tasks (`dispatch_writing`); returns "running", or the job's status when it ended here.

    When Redis goes away mid-merge, the job is not failed: the task waits up to
    REDIS_WAIT_S for Redis and merges again (a merge only reads the stored tiles).
    """
    ctx = worker_context()
    status = _again_after_redis_loss(
        ctx,
        lambda: tiled.merge_job(
            ctx, job_id, on_final=send_final_webhook, dispatch_writing=dispatch_writing
        ),
        f"job {job_id}: lost Redis while merging",
    )
    logger.info("job %s: %s", job_id, status)
    return status


def _again_after_redis_loss(ctx: WorkerContext, once: Callable[[], str], what: str) -> str:
    """Return the status of `once()`, run again each time Redis is lost and back within
    REDIS_WAIT_S; raises the Redis error when it does not come back."""
    while True:
        try:
            return once()
        except REDIS_ERRORS as exc:
            logger.warning("%s (%s); waiting", what, exc)
            if not wait_for_redis(ctx, REDIS_WAIT_S):
                raise


@app.task(name=TILES_FAILED_TASK, ignore_result=True, queue=SEGMENT_QUEUE)
def tiles_failed(job_id: str) -> str:
    """Chord error callback: fail job `job_id` naming its failed tiles; returns its status."""
    record = tiled.fail_for_tiles(worker_context(), job_id, send_final_webhook, wait_s=5.0)
    return "skipped" if record is None else str(record.status)


def write_task_id(job_id: str, part: str) -> str:
    """Return the Celery task id of result part `part` of job `job_id` (fixed per job)."""
    return f"{job_id}-write-{part}"


def dispatch_writing(job_id: str, parts: list[str]) -> None:
    """Send chord(group(one writer task per result part), finish_results) to `segment`.

    The parts (worker.tiled.WRITE_PARTS: each labelled cloud, the instance table, the
    metrics) each stream the input on their own, so the deployment's workers write them
    side by side. Ids are fixed by the job id, as in `dispatch_tiles`: a merge run again
    after Redis was lost sends the same chord. The error callback (`writing_failed`) ends
    a job whose writer task died (hard time limit) so the chord never waits forever.
    """
    header = [
        write_result.si(job_id, part).set(queue=SEGMENT_QUEUE, task_id=write_task_id(job_id, part))
        for part in parts
    ]
    errback = writing_failed.si(job_id).set(queue=SEGMENT_QUEUE, retry_policy=PUBLISH_RETRY_POLICY)
    body = (
        finish_results.si(job_id)
        .set(queue=SEGMENT_QUEUE, retry=True, retry_policy=PUBLISH_RETRY_POLICY)
        .on_error(errback)
    )
    chord(header).set(task_id=f"{job_id}-writes")(body, task_id=f"{job_id}-finish")


class WriteTask(Task):
    """Base of the writer task: one killed by the hard time limit fails its job."""

    def on_failure(self, exc: Exception, task_id: str, args: Any, kwargs: Any, einfo: Any) -> None:
        """Fail the job naming the part that could not be written; returns nothing."""
        job_id = args[0] if args else (kwargs or {}).get("job_id")
        part = args[1] if len(args) > 1 else (kwargs or {}).get("part")
        if job_id is None or part is None:
            return
        try:
            reason = error_for_exception(exc)["detail"]
            tiled.fail_writing(worker_context(), job_id, str(part), reason, send_final_webhook)
        except Exception:
            logger.exception("could not record the failure of writer %s of job %s", part, job_id)


@app.task(name=WRITE_TASK, base=WriteTask, bind=True, queue=SEGMENT_QUEUE, max_retries=None)
def write_result(self: Task, job_id: str, part: str) -> str:
    """Write result part `part` of merged job `job_id`; returns "done", "skipped", "failed".

    Like a tile task: a part already written is done; every other start counts an attempt,
    an error is retried until REGIONTX_MAX_ATTEMPTS starts and then fails the job naming
    the part (the task returns, so the chord's callback runs and removes the job's tile
    files); when Redis goes away the task waits for it and writes the part again.
    """
    ctx = worker_context()
    attempts: list[int] = []
    return _run_through_redis_loss(
        ctx,
        lambda: _write_result_once(self, ctx, job_id, part, attempts),
        f"writer {part} of job {job_id}",
    )


def _write_result_once(
    task: Task, ctx: WorkerContext, job_id: str, part: str, attempts: list[int]
) -> str:
    """Write part `part` once (counting its start into `attempts` the first time); returns
    its status. Raises REDIS_ERRORS when Redis is lost, Celery's Retry to try it again."""
    if tiled.part_done(ctx, job_id, part):
        return "done"
    if not attempts:
        attempts.append(tiled.count_part_attempt(ctx, job_id, part))
    attempt, limit = attempts[0], ctx.settings.max_attempts
    if attempt > limit:
        reason = f"the worker writing it was lost on all {attempt - 1} attempts"
        return tiled.fail_writing(ctx, job_id, part, reason, send_final_webhook)
    try:
        return tiled.write_part(ctx, job_id, part, on_final=send_final_webhook)
    except REDIS_ERRORS:
        raise
    except (SoftTimeLimitExceeded, TimeLimitExceeded) as exc:
        reason = error_for_exception(exc)["detail"]
        return tiled.fail_writing(ctx, job_id, part, reason, send_final_webhook)
    except Exception as exc:
        reason = error_for_exception(exc)["detail"]
        if attempt >= limit:
            return tiled.fail_writing(ctx, job_id, part, reason, send_final_webhook)
        logger.warning("writer %s of job %s failed (attempt %d): %s", part, job_id, attempt, reason)
        raise task.retry(exc=exc, countdown=1.0, retry_policy=PUBLISH_RETRY_POLICY) from exc


@app.task(name=WRITTEN_TASK, base=JobTask, bind=True, ignore_result=True, queue=SEGMENT_QUEUE)
def finish_results(self: Task, job_id: str) -> str:
    """Chord callback of the writers: publish the results of job `job_id` and finish it;
    returns its status. Waits for Redis when it goes away, then finishes again."""
    ctx = worker_context()
    status = _again_after_redis_loss(
        ctx,
        lambda: tiled.finish_written(ctx, job_id, on_final=send_final_webhook),
        f"job {job_id}: lost Redis while finishing",
    )
    logger.info("job %s: %s", job_id, status)
    return status


@app.task(name=WRITING_FAILED_TASK, ignore_result=True, queue=SEGMENT_QUEUE)
def writing_failed(job_id: str) -> str:
    """Writers' chord error callback: fail job `job_id` (unless it ended) and remove its
    tile files; returns its status."""
    status = tiled.fail_writing(
        worker_context(), job_id, "result", "a writer task failed", send_final_webhook
    )
    return status


def split_task_id(job_id: str, stage: str, index: int) -> str:
    """Return the Celery task id of part `index` of split pass `stage` of job `job_id`."""
    return f"{job_id}-split-{stage}-{index:03d}"


def dispatch_split(job_id: str, stage: str, parts: int) -> None:
    """Send chord(group(one part task per point range), the pass's callback) to `segment`.

    Pass "sample" (only for "auto" units or voxel size) ends in `merge_split_sample`
    (which sends pass "sums"), pass "sums" in `merge_split_sums` (which sends pass "picks"),
    pass "picks" in `finish_split` (which sends the tiles, `dispatch_tiles`). Ids are fixed
    by the job id as in `dispatch_tiles`: a split sent again after Redis was lost is the
    same chord. The error callback (`split_failed`) ends a job whose part task died (hard
    time limit), so the chord never waits forever.
    """
    header = [
        split_part.si(job_id, stage, index).set(
            queue=SEGMENT_QUEUE, task_id=split_task_id(job_id, stage, index)
        )
        for index in range(parts)
    ]
    callback = {"sample": merge_split_sample, "sums": merge_split_sums}.get(stage, finish_split)
    errback = split_failed.si(job_id, stage).set(
        queue=SEGMENT_QUEUE, retry_policy=PUBLISH_RETRY_POLICY
    )
    body = (
        callback.si(job_id)
        .set(queue=SEGMENT_QUEUE, retry=True, retry_policy=PUBLISH_RETRY_POLICY)
        .on_error(errback)
    )
    chord(header).set(task_id=f"{job_id}-split-{stage}")(
        body, task_id=f"{job_id}-split-{stage}-done"
    )


class SplitPartTask(Task):
    """Base of the split part task: one killed by the hard time limit fails its job."""

    def on_failure(self, exc: Exception, task_id: str, args: Any, kwargs: Any, einfo: Any) -> None:
        """Fail the job naming the part that could not be read; returns nothing."""
        job_id = args[0] if args else (kwargs or {}).get("job_id")
        stage = args[1] if len(args) > 1 else (kwargs or {}).get("stage")
        index = args[2] if len(args) > 2 else (kwargs or {}).get("index")
        if job_id is None or stage is None or index is None:
            return
        try:
            reason = error_for_exception(exc)["detail"]
            ctx = worker_context()
            tiled.fail_splitting(ctx, job_id, str(stage), int(index), reason, send_final_webhook)
        except Exception:
            logger.exception("could not record the failure of split part %s of %s", index, job_id)


@app.task(
    name=SPLIT_PART_TASK, base=SplitPartTask, bind=True, queue=SEGMENT_QUEUE, max_retries=None
)
def split_part(self: Task, job_id: str, stage: str, index: int) -> str:
    """Read part `index` of split pass `stage` of job `job_id`; returns "done", "skipped" or
    "failed".

    Like a writer task: a part already stored is done; every other start counts an attempt,
    an error is retried until REGIONTX_MAX_ATTEMPTS starts and then fails the job naming
    the part (the task returns, so the chord's callback runs and removes the job's tile
    files); when Redis goes away the task waits for it and reads the part again.
    """
    ctx = worker_context()
    attempts: list[int] = []
    return _run_through_redis_loss(
        ctx,
        lambda: _split_part_once(self, ctx, job_id, stage, index, attempts),
        f"split part {stage}-{index} of job {job_id}",
    )


def _split_part_once(
    task: Task, ctx: WorkerContext, job_id: str, stage: str, index: int, attempts: list[int]
) -> str:
    """Read split part `index` of pass `stage` once (counting its start into `attempts` the
    first time); returns its status. Raises REDIS_ERRORS when Redis is lost, Celery's Retry
    to try it again."""
    if tiled.split_part_done(ctx, job_id, stage, index):
        return "done"
    if not attempts:
        attempts.append(tiled.count_split_attempt(ctx, job_id, stage, index))
    attempt, limit = attempts[0], ctx.settings.max_attempts

    def fail(reason: str) -> str:
        return tiled.fail_splitting(ctx, job_id, stage, index, reason, send_final_webhook)

    if attempt > limit:
        return fail(f"the worker reading it was lost on all {attempt - 1} attempts")
    try:
        return tiled.run_split_part(ctx, job_id, stage, index, on_final=send_final_webhook)
    except REDIS_ERRORS:
        raise
    except (SoftTimeLimitExceeded, TimeLimitExceeded) as exc:
        return fail(error_for_exception(exc)["detail"])
    except Exception as exc:
        reason = error_for_exception(exc)["detail"]
        if attempt >= limit:
            return fail(reason)
        logger.warning(
            "split part %s-%d of job %s failed (attempt %d): %s",
            stage, index, job_id, attempt, reason,
        )  # fmt: skip
        raise task.retry(exc=exc, countdown=1.0, retry_policy=PUBLISH_RETRY_POLICY) from exc


@app.task(name=SPLIT_SAMPLE_TASK, base=JobTask, bind=True, ignore_result=True, queue=SEGMENT_QUEUE)
def merge_split_sample(self: Task, job_id: str) -> str:
    """Chord callback of the split's sample pass: decide the units and voxel size of job
    `job_id` and send the voxel sums; returns "running", or the job's status when it ended
    here. Waits for Redis when it goes away, then merges again."""
    ctx = worker_context()
    status = _again_after_redis_loss(
        ctx,
        lambda: tiled.merge_split_sample(
            ctx, job_id, on_final=send_final_webhook, dispatch_split=dispatch_split
        ),
        f"job {job_id}: lost Redis while merging the split's sample",
    )
    logger.info("job %s: %s", job_id, status)
    return status


@app.task(name=SPLIT_SUMS_TASK, base=JobTask, bind=True, ignore_result=True, queue=SEGMENT_QUEUE)
def merge_split_sums(self: Task, job_id: str) -> str:
    """Chord callback of the split's first pass: merge the voxel sums of job `job_id` and
    send the second pass; returns "running", or the job's status when it ended here. Waits
    for Redis when it goes away, then merges again."""
    ctx = worker_context()
    status = _again_after_redis_loss(
        ctx,
        lambda: tiled.merge_split_sums(
            ctx, job_id, on_final=send_final_webhook, dispatch_split=dispatch_split
        ),
        f"job {job_id}: lost Redis while merging the split's sums",
    )
    logger.info("job %s: %s", job_id, status)
    return status


@app.task(name=SPLIT_DONE_TASK, base=JobTask, bind=True, ignore_result=True, queue=SEGMENT_QUEUE)
def finish_split(self: Task, job_id: str) -> str:
    """Chord callback of the split's second pass: build the working set of job `job_id`
    from its parts and send its tiles; returns "running", or the job's status when it ended
    here. Waits for Redis when it goes away, then finishes the split again."""
    ctx = worker_context()
    status = _again_after_redis_loss(
        ctx,
        lambda: tiled.finish_split(
            ctx, job_id, on_final=send_final_webhook, dispatch=dispatch_tiles
        ),
        f"job {job_id}: lost Redis while finishing the split",
    )
    logger.info("job %s: %s", job_id, status)
    return status


@app.task(name=SPLIT_FAILED_TASK, ignore_result=True, queue=SEGMENT_QUEUE)
def split_failed(job_id: str, stage: str) -> str:
    """Split chord error callback: fail job `job_id` (unless it ended) and remove its tile
    files; returns its status."""
    return tiled.fail_splitting(
        worker_context(), job_id, stage, -1, "a split part task failed", send_final_webhook
    )


@app.task(
    name=WEBHOOK_TASK,
    bind=True,
    max_retries=WEBHOOK_MAX_RETRIES,
    acks_late=True,
    queue=WEBHOOK_QUEUE,
)
def deliver_webhook(self: Task, job_id: str, url: str, event: str, payload: dict[str, Any]) -> int:
    """POST the job body to its webhook, retrying with exponential backoff; returns HTTP status.

    Returns 0 without retrying when the SSRF guard refuses the URL at delivery time. Runs on
    the `webhooks` queue, in its own worker process, so no delivery delays a segmentation.

    Each attempt is signed afresh (new timestamp); the delivery id stays the same, so a
    receiver can drop duplicates.
    """
    settings = get_settings()
    secret = settings.resolved_webhook_secret()
    allow = WebhookAllowList.parse(settings.webhook_allowed_hosts)
    delivery_id = self.request.id or job_id
    try:
        return webhooks.post_once(
            url, payload, event, secret, delivery_id, WEBHOOK_TIMEOUT_S, allow=allow
        )
    except webhooks.WebhookUrlError as exc:
        # refused by the SSRF guard at delivery time (e.g. DNS now points inside): final
        logger.error("webhook of job %s refused, not delivered: %s", job_id, exc)
        return 0
    except webhooks.WebhookError as exc:
        attempt = self.request.retries
        if attempt >= WEBHOOK_MAX_RETRIES:
            logger.error("webhook of job %s given up after %d tries: %s", job_id, attempt + 1, exc)
            raise
        delay = webhooks.backoff_delay(attempt, WEBHOOK_BACKOFF_BASE_S, WEBHOOK_BACKOFF_CAP_S)
        logger.warning("webhook of job %s failed (%s); retry in %.0f s", job_id, exc, delay)
        raise self.retry(exc=exc, countdown=delay) from exc


def sweep_expired_now(ctx: WorkerContext) -> dict[str, int]:
    """Delete expired jobs (record and files), expired unused uploads and temp leftovers of
    killed processes (`worker.tmp_cleanup.sweep_tmp`); returns the counts."""
    from service.jobs import UploadStore

    now = utcnow()
    jobs = 0
    for job_id in ctx.store.expired(now):
        ctx.storage.delete_prefix(f"jobs/{job_id}")
        ctx.store.delete(job_id)
        jobs += 1
    uploads_store = UploadStore(ctx.store.redis, ctx.settings.result_ttl)
    uploads = 0
    for upload_id in uploads_store.expired(now):
        ctx.storage.delete_prefix(f"uploads/{upload_id}")
        uploads_store.delete(upload_id)
        uploads += 1
    tmp = sweep_tmp(ctx.settings.tmp_dir, lambda job_id: _job_is_live(ctx, job_id))
    if jobs or uploads or tmp:
        logger.info(
            "expiry sweep removed %d jobs, %d uploads, %d temp leftovers", jobs, uploads, tmp
        )
    return {"jobs": jobs, "uploads": uploads, "tmp": tmp}


def _job_is_live(ctx: WorkerContext, job_id: str) -> bool:
    record = ctx.store.get(job_id)
    return record is not None and record.status not in FINAL_STATUSES


@app.task(name=SWEEP_TASK, queue=MAINTENANCE_QUEUE)
def sweep_expired() -> dict[str, int]:
    """Celery beat task: remove expired results; returns how many jobs, uploads, temp went."""
    return sweep_expired_now(worker_context())
