"""Queue and task names shared by the worker, `regiontx worker` and anything that sends tasks.

Kept apart from `worker.celery_app` so reading them builds no Celery app (and reads no
settings).
"""

SEGMENT_QUEUE = "segment"
MAINTENANCE_QUEUE = "maintenance"
DEFAULT_QUEUES = (SEGMENT_QUEUE, MAINTENANCE_QUEUE)
SEGMENT_TASK = "regiontx.segment"
SWEEP_TASK = "regiontx.sweep_expired"
WEBHOOK_TASK = "regiontx.deliver_webhook"
TILE_TASK = "regiontx.segment_tile"
MERGE_TASK = "regiontx.merge_tiles"
TILES_FAILED_TASK = "regiontx.tiles_failed"
