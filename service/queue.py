"""The API's only link to Celery: send a segment task by name, ask whether workers live.

The Celery app comes from `worker.celery_app.make_celery`, which imports neither torch nor
the task code, so the API process stays small. Sending never waits on a result.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import redis

from service.settings import Settings

if TYPE_CHECKING:
    from celery import Celery

SEGMENT_TASK = "regiontx.segment"
SEGMENT_QUEUE = "segment"
# kombu's Redis transport keeps one list per priority step: "segment", "segment\x06\x163", ...
_PRIORITY_SEPARATOR = "\x06\x16"
_PRIORITY_STEPS = (3, 6, 9)


class QueueUnavailableError(RuntimeError):
    """The broker could not take the task (Redis down or refusing writes)."""


class TaskQueue:
    """Enqueues segmentation jobs on the `segment` queue of the settings' Redis."""

    def __init__(self, settings: Settings, redis_client: redis.Redis) -> None:
        self.settings = settings
        self.redis = redis_client
        self._celery: Celery | None = None
        self._alive_cache: tuple[float, int] = (0.0, 0)

    @property
    def celery(self) -> Celery:
        """Return the Celery app (built on first use)."""
        if self._celery is None:
            from worker.celery_app import make_celery

            self._celery = make_celery(self.settings)
        return self._celery

    def enqueue_segment(self, job_id: str) -> str:
        """Send `regiontx.segment(job_id)` to the segment queue; returns the task id."""
        try:
            result = self.celery.send_task(
                SEGMENT_TASK,
                args=[job_id],
                queue=SEGMENT_QUEUE,
                task_id=job_id,
                # The job record is the source of truth; no result-backend subscription.
                ignore_result=True,
            )
        except Exception as exc:  # kombu raises many connection error types
            raise QueueUnavailableError(f"could not enqueue job {job_id}: {exc}") from exc
        return str(result.id)

    def depth(self) -> int:
        """Return the number of task messages waiting in the segment queue (all priorities)."""
        names = [SEGMENT_QUEUE] + [
            f"{SEGMENT_QUEUE}{_PRIORITY_SEPARATOR}{step}" for step in _PRIORITY_STEPS
        ]
        pipe = self.redis.pipeline(transaction=False)
        for name in names:
            pipe.llen(name)
        return int(sum(pipe.execute()))

    def workers_alive(self, timeout_s: float = 1.0, cache_s: float = 5.0) -> int:
        """Return how many Celery workers answered a ping (cached for `cache_s` seconds)."""
        checked_at, count = self._alive_cache
        now = time.monotonic()
        if count and now - checked_at < cache_s:
            return count
        try:
            replies = self.celery.control.ping(timeout=timeout_s) or []
        except Exception:
            replies = []
        self._alive_cache = (now, len(replies))
        return len(replies)
