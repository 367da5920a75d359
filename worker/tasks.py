"""Celery tasks: segment a job, deliver its webhook, sweep expired results.

Imported only by worker processes (through the app's `include`). Nothing here imports torch
at module level: the worker's parent process must not initialise CUDA before it forks its
pool children, so the model code is imported lazily inside the child, by the first job.
"""

from __future__ import annotations

import logging
from typing import Any

from celery import Task
from celery.exceptions import TimeLimitExceeded
from celery.signals import worker_process_init

from service.jobs import utcnow
from service.schemas import job_view
from service.settings import get_settings
from worker import webhooks
from worker.celery_app import app
from worker.pipeline import WorkerContext, error_for_exception, fail_job, run_job
from worker.queues import MAINTENANCE_QUEUE, SEGMENT_QUEUE, SEGMENT_TASK, SWEEP_TASK, WEBHOOK_TASK

logger = logging.getLogger("regiontx.worker")

WEBHOOK_MAX_RETRIES = 6
WEBHOOK_BACKOFF_BASE_S = 1.0
WEBHOOK_BACKOFF_CAP_S = 300.0
WEBHOOK_TIMEOUT_S = 10.0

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


def _event_name(record: dict[str, Any]) -> str:
    return f"job.{record['status']}"


def send_final_webhook(record: dict[str, Any]) -> None:
    """Queue the webhook of a job that reached a final state, if it asked for one."""
    url = (record.get("params") or {}).get("webhook_url")
    if not url:
        return
    app.send_task(
        WEBHOOK_TASK,
        args=[record["id"], url, _event_name(record), job_view(record)],
        queue=MAINTENANCE_QUEUE,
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


@app.task(name=SEGMENT_TASK, base=JobTask, bind=True, ignore_result=True, queue=SEGMENT_QUEUE)
def segment(self: Task, job_id: str) -> str:
    """Run segmentation job `job_id`; returns its final status."""
    status = run_job(worker_context(), job_id, on_final=send_final_webhook)
    logger.info("job %s: %s", job_id, status)
    return status


@app.task(name=WEBHOOK_TASK, bind=True, max_retries=WEBHOOK_MAX_RETRIES, acks_late=True)
def deliver_webhook(self: Task, job_id: str, url: str, event: str, payload: dict[str, Any]) -> int:
    """POST the job body to its webhook, retrying with exponential backoff; returns HTTP status.

    Each attempt is signed afresh (new timestamp); the delivery id stays the same, so a
    receiver can drop duplicates.
    """
    secret = get_settings().resolved_webhook_secret()
    delivery_id = self.request.id or job_id
    try:
        return webhooks.post_once(url, payload, event, secret, delivery_id, WEBHOOK_TIMEOUT_S)
    except webhooks.WebhookError as exc:
        attempt = self.request.retries
        if attempt >= WEBHOOK_MAX_RETRIES:
            logger.error("webhook of job %s given up after %d tries: %s", job_id, attempt + 1, exc)
            raise
        delay = webhooks.backoff_delay(attempt, WEBHOOK_BACKOFF_BASE_S, WEBHOOK_BACKOFF_CAP_S)
        logger.warning("webhook of job %s failed (%s); retry in %.0f s", job_id, exc, delay)
        raise self.retry(exc=exc, countdown=delay) from exc


def sweep_expired_now(ctx: WorkerContext) -> dict[str, int]:
    """Delete expired jobs (record and files) and expired unused uploads; returns counts."""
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
    if jobs or uploads:
        logger.info("expiry sweep removed %d jobs and %d uploads", jobs, uploads)
    return {"jobs": jobs, "uploads": uploads}


@app.task(name=SWEEP_TASK, queue=MAINTENANCE_QUEUE)
def sweep_expired() -> dict[str, int]:
    """Celery beat task: remove expired results; returns how many jobs and uploads went."""
    return sweep_expired_now(worker_context())
