"""Put back the tasks a worker held but had not started when it lost its Redis connection.

When the connection to the broker drops, Celery's consumer forgets every task it had
received but not started (prefetched, or waiting for its countdown), expecting the broker
to deliver them again. Kombu's Redis transport keeps each delivered task in its `unacked`
hash and pushes them back when the channel closes, which fails with Redis gone (and on a
second lost connection, fails with an AttributeError that stops the worker: "Unrecoverable
error"); Redis then redelivers them only after the visibility timeout (12 hours). A tile task
caught so left its job `running` that long (the chord waits for it), an ordinary job too.
When Redis did answer at that moment, the push also put back the tasks still running,
which then ran twice.

`RestoreDroppedDeliveries`, a consumer bootstep, takes this over for the worker's channels:
- when a channel closes, it pushes back only the tasks not running in this worker, and a
  failure leaves them held instead of stopping the worker;
- each time the consumer connects again, the tasks the old channel still holds go back on
  their queues through the new connection, except those still running: their messages move
  to the new channel, so they are acknowledged there when they end.
Only this worker's own deliveries are touched, so a task another worker runs is never sent
twice. A task that ended while Redis was gone could not be acknowledged, so it is put back
too and runs once more: the segmentation tasks return at once for work already done (a job
already final, a tile whose labels are stored), and a webhook is posted again under the same
delivery id, which receivers drop as a duplicate (webhooks are at least once).
"""

from __future__ import annotations

import logging
from typing import Any

from celery import bootsteps
from celery.worker import state

logger = logging.getLogger(__name__)


def _held(qos: Any) -> tuple[list[str], list[str]]:
    """Return (running, idle): the delivery tags `qos` holds unacknowledged, split by whether
    this worker's pool is running their task now."""
    running = set()
    for request in tuple(state.active_requests):
        message = getattr(request, "message", None)
        if message is not None and message.delivery_tag is not None:
            running.add(str(message.delivery_tag))
    tags = list(qos._delivered)
    return [t for t in tags if str(t) in running], [t for t in tags if str(t) not in running]


def restore_idle(qos: Any, through: Any) -> int:
    """Push back on their queues, through channel `through`, the deliveries `qos` holds
    whose tasks are not running in this worker, and forget them; returns how many.

    A task acknowledged in Redis meanwhile has no `unacked` entry left and is skipped by
    kombu itself, so repeating this is safe. Raises the connection's error when Redis is gone.
    """
    _, idle = _held(qos)
    if idle:
        with through.conn_or_acquire() as client:
            for tag in idle:
                through.qos.restore_by_tag(tag, client)
                qos._delivered.pop(tag, None)
    return len(idle)


def move_running(qos: Any, to: Any) -> None:
    """Move the deliveries `qos` holds of tasks running here to channel `to`, so their
    acknowledgements go through it."""
    running, _ = _held(qos)
    for tag in running:
        message = qos._delivered.pop(tag)
        message.channel = to
        to.qos._delivered[tag] = message


def guard_channel_close(channel: Any) -> None:
    """Make `channel`'s push-back at close spare running tasks and never raise (below)."""
    qos = channel.qos

    def restore_unacked(client: Any = None) -> None:
        try:
            restore_idle(qos, channel)
        except Exception as exc:  # Redis gone: RestoreDroppedDeliveries does it later
            logger.warning(
                "could not put back %d task(s) as the broker connection closed (%r); "
                "they go back when it is open again",
                len(_held(qos)[1]),
                exc,
            )

    qos.restore_unacked = restore_unacked


class RestoreDroppedDeliveries(bootsteps.StartStopStep):
    """Consumer bootstep: guards each channel's close and, on every reconnection, puts back
    what the earlier channels still hold (module docstring)."""

    requires = ("celery.worker.consumer.tasks:Tasks",)

    def __init__(self, parent: Any, **kwargs: Any) -> None:
        super().__init__(parent, **kwargs)
        self.channel: Any = None
        self.earlier: list[Any] = []  # channels of lost connections still holding tasks

    def start(self, parent: Any) -> None:
        """Take over the new channel's close, then put back what the old channels hold."""
        consumer = getattr(parent, "task_consumer", None)
        channel = getattr(consumer, "channel", None)
        if channel is None or not hasattr(channel, "conn_or_acquire"):
            return  # not the Redis transport
        if channel is self.channel:
            return
        if self.channel is not None:
            self.earlier.append(self.channel)
        self.channel = channel
        guard_channel_close(channel)
        restored = 0
        for old in tuple(self.earlier):
            try:
                move_running(old.qos, channel)
                restored += restore_idle(old.qos, channel)
            except Exception:  # Redis gone again: the next reconnection tries again
                logger.exception("could not put back the tasks held when the connection dropped")
                continue
            self.earlier.remove(old)
        if restored:
            logger.warning(
                "put back on their queues %d task(s) received before the broker connection "
                "was lost and not started",
                restored,
            )
