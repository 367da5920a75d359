"""Queue and task names shared by the worker, `regiontx worker` and anything that sends tasks.

Kept apart from `worker.celery_app` so reading them builds no Celery app (and reads no
settings).
"""

SEGMENT_QUEUE = "segment"
MAINTENANCE_QUEUE = "maintenance"
# Webhook deliveries wait on other people's servers: their own queue, consumed by a worker
# process of its own (`regiontx worker --queues webhooks --pool threads`), never by the
# processes that segment.
WEBHOOK_QUEUE = "webhooks"
DEFAULT_QUEUES = (SEGMENT_QUEUE, MAINTENANCE_QUEUE)
SEGMENT_TASK = "regiontx.segment"
SWEEP_TASK = "regiontx.sweep_expired"
WEBHOOK_TASK = "regiontx.deliver_webhook"
TILE_TASK = "regiontx.segment_tile"
MERGE_TASK = "regiontx.merge_tiles"
TILES_FAILED_TASK = "regiontx.tiles_failed"
WRITE_TASK = "regiontx.write_result"
WRITTEN_TASK = "regiontx.finish_written"
WRITING_FAILED_TASK = "regiontx.writing_failed"
SPLIT_PART_TASK = "regiontx.split_part"
SPLIT_SAMPLE_TASK = "regiontx.merge_split_sample"
SPLIT_SUMS_TASK = "regiontx.merge_split_sums"
SPLIT_DONE_TASK = "regiontx.finish_split"
SPLIT_FAILED_TASK = "regiontx.split_failed"
