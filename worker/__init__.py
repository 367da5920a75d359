"""regiontx Celery worker: wraps model/ in idempotent tasks that take job ids."""
