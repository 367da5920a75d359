"""Ops routes: liveness, readiness (Redis and a worker answer) and Prometheus metrics."""

from __future__ import annotations

from typing import Any

import redis
from fastapi import APIRouter, Response

from service.api_context import Ctx
from service.metrics_prom import CONTENT_TYPE
from service.openapi_docs import problems
from service.problems import Problem

router = APIRouter(tags=["ops"])


@router.get("/healthz")
async def healthz() -> dict[str, str]:
    """Return ok while the process is up."""
    return {"status": "ok"}


@router.get("/readyz", responses=problems(503))
def readyz(ctx: Ctx) -> dict[str, Any]:
    """Return ready when Redis answers and at least one worker answers a ping."""
    try:
        ctx.redis.ping()
    except redis.RedisError as exc:
        raise Problem(503, "not-ready", "Not ready", f"Redis is not reachable: {exc}") from exc
    workers = ctx.queue.workers_alive()
    if workers < 1:
        raise Problem(
            503,
            "not-ready",
            "Not ready",
            "no worker answered (start one with `regiontx worker`)",
            headers={"Retry-After": "5"},
        )
    return {"status": "ready", "redis": "ok", "workers": workers}


@router.get("/metrics", response_class=Response)
def metrics(ctx: Ctx) -> Response:
    """Return the Prometheus text exposition."""
    return Response(ctx.metrics.render(), media_type=CONTENT_TYPE)
