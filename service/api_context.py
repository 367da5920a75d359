"""What every route needs, built once per app, and the dependencies that hand it to routes.

`build_context(settings)` connects the job and upload stores, storage, the task queue, the
authenticator and the Prometheus metrics; `create_app` keeps it in `app.state.ctx`. Route
functions take `ctx: Ctx` (the context) and `owner: Owner` (the caller's owner id, a 401
problem without a valid API key) as FastAPI dependencies.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Annotated

import redis
from fastapi import Depends, Request

from service.auth import Authenticator
from service.jobs import JobStore, UploadStore
from service.metrics_prom import ApiMetrics
from service.queue import TaskQueue
from service.settings import Settings
from service.storage import Storage, get_storage

logger = logging.getLogger("regiontx.api")
FALLBACK_REDIS_URL = "redis://127.0.0.1:6379/0"


@dataclass
class ApiContext:
    """Everything a request handler needs, built once per app."""

    settings: Settings
    redis: redis.Redis
    jobs: JobStore
    uploads: UploadStore
    storage: Storage
    queue: TaskQueue
    auth: Authenticator
    metrics: ApiMetrics


def build_context(settings: Settings) -> ApiContext:
    """Return the context of an app bound to the settings' Redis and storage (lazy connections)."""
    if settings.redis_url is None:
        logger.warning(
            "REDIS_URL is not set; the API uses %s (`regiontx serve` starts an embedded Redis "
            "and sets it)",
            FALLBACK_REDIS_URL,
        )
    redis_client = redis.Redis.from_url(settings.redis_url or FALLBACK_REDIS_URL)
    jobs = JobStore(redis_client, settings.result_ttl)
    queue = TaskQueue(settings, redis_client)
    ctx = ApiContext(
        settings=settings,
        redis=redis_client,
        jobs=jobs,
        uploads=UploadStore(redis_client, settings.result_ttl),
        storage=get_storage(settings),
        queue=queue,
        auth=Authenticator(settings.all_api_keys()),
        metrics=ApiMetrics(jobs, queue),
    )
    if not ctx.auth.enabled:
        logger.warning(
            "authentication is OFF: no API keys configured (set REGIONTX_API_KEYS or "
            "REGIONTX_API_KEYS_FILE); every request acts as the 'anonymous' owner"
        )
    return ctx


# The dependencies do no I/O: async, so FastAPI calls them inline instead of in a thread.
async def get_context(request: Request) -> ApiContext:
    """Return the app's context."""
    return request.app.state.ctx


async def current_owner(request: Request) -> str:
    """Return the owner id of the request's API key (a 401 problem when it has none)."""
    return request.app.state.ctx.auth.owner_for(request.headers.get("authorization"))


Ctx = Annotated[ApiContext, Depends(get_context)]
Owner = Annotated[str, Depends(current_owner)]
