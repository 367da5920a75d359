"""The Celery application, configured from `service.settings` for long jobs that are never lost.

The API imports this module to send tasks by name, so it must stay light: no torch, no
`model.nn.network`/`model.growth.grow`, and not even `worker.tasks` (that is only imported by worker
processes, through `include`).

Why each setting:
- `task_acks_late` + `task_reject_on_worker_lost`: a task is acknowledged only after it ran, and
  a worker killed mid-job (OOM, segfault in native code) puts it back on the queue. Our own
  attempt counter in the job record (`worker.pipeline`) stops a job that kills its worker
  every time after `REGIONTX_MAX_ATTEMPTS` tries instead of looping forever.
- `worker_prefetch_multiplier = 1`: a worker busy with a long GPU job holds no other job hostage.
- `RestoreDroppedDeliveries` (a consumer bootstep, `worker.redelivery`): the tasks a worker had
  received but not started when its Redis connection dropped go back on their queues when it
  reconnects, instead of waiting out the visibility timeout.
- `visibility_timeout` (broker and result backend): Redis redelivers an unacknowledged task
  after this many seconds, so it must be longer than the longest job (the hard time limit).
"""

from __future__ import annotations

import os

from celery import Celery

from service.settings import Settings, celery_url, get_settings
from worker.queues import (
    MAINTENANCE_QUEUE,
    MERGE_TASK,
    SEGMENT_QUEUE,
    SEGMENT_TASK,
    SWEEP_TASK,
    TILE_TASK,
    TILES_FAILED_TASK,
    WEBHOOK_QUEUE,
    WEBHOOK_TASK,
    WRITE_TASK,
    WRITING_FAILED_TASK,
    WRITTEN_TASK,
)
from worker.redelivery import RestoreDroppedDeliveries

# Without REDIS_URL (e.g. the API started by hand) this is where a local Redis usually is.
FALLBACK_REDIS_URL = "redis://127.0.0.1:6379/0"
# Comma-separated modules a worker imports at start, e.g. to register extra methods.
PLUGINS_ENV = "REGIONTX_WORKER_PLUGINS"


def worker_plugins() -> list[str]:
    """Return the extra modules named in REGIONTX_WORKER_PLUGINS (may be empty)."""
    return [name.strip() for name in os.environ.get(PLUGINS_ENV, "").split(",") if name.strip()]


def make_celery(settings: Settings | None = None) -> Celery:
    """Return a Celery app wired to the settings' Redis, with the reliability settings above."""
    settings = settings or get_settings()
    url = celery_url(settings.redis_url or FALLBACK_REDIS_URL)
    transport_options = {"visibility_timeout": settings.visibility_timeout}
    celery = Celery("regiontx", include=["worker.tasks", *worker_plugins()])
    celery.conf.update(
        broker_url=url,
        result_backend=url,
        broker_transport_options=transport_options,
        result_backend_transport_options=transport_options,
        broker_connection_retry_on_startup=True,
        task_serializer="json",
        result_serializer="json",
        accept_content=["json"],
        timezone="UTC",
        enable_utc=True,
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        # A task running when Redis drops waits for it and goes on (worker.tasks); its
        # message moves to the new connection (worker.redelivery). Celery 6 would cancel it.
        worker_cancel_long_running_tasks_on_connection_loss=False,
        task_soft_time_limit=settings.task_soft_time_limit,
        task_time_limit=settings.task_time_limit,
        task_default_queue=SEGMENT_QUEUE,
        task_routes={
            SEGMENT_TASK: {"queue": SEGMENT_QUEUE},
            TILE_TASK: {"queue": SEGMENT_QUEUE},
            MERGE_TASK: {"queue": SEGMENT_QUEUE},
            TILES_FAILED_TASK: {"queue": SEGMENT_QUEUE},
            WRITE_TASK: {"queue": SEGMENT_QUEUE},
            WRITTEN_TASK: {"queue": SEGMENT_QUEUE},
            WRITING_FAILED_TASK: {"queue": SEGMENT_QUEUE},
            SWEEP_TASK: {"queue": MAINTENANCE_QUEUE},
            WEBHOOK_TASK: {"queue": WEBHOOK_QUEUE},
        },
        task_track_started=True,
        task_send_sent_event=True,
        worker_send_task_events=True,
        result_expires=settings.result_ttl,
        beat_schedule={
            "sweep-expired-results": {
                "task": SWEEP_TASK,
                "schedule": float(settings.sweep_interval),
            },
        },
    )
    celery.steps["consumer"].add(RestoreDroppedDeliveries)
    return celery


app = make_celery()
