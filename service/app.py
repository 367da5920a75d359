"""The FastAPI application: uploads, jobs, downloads, health and metrics under `/v1`.

`create_app(settings)` builds an app bound to one Redis and one storage backend; the module
level `app` is built from the environment for `uvicorn service.app:app`. This process never
imports torch: it inspects uploads at header level, records jobs and enqueues them by name.
The routes live in `service.routes` (one router per concern) and `service.console`.
"""

from __future__ import annotations

from fastapi import FastAPI

from service.api_context import build_context
from service.auth import OpsAuthMiddleware
from service.console import router as console_router
from service.metrics_prom import RequestMetricsMiddleware
from service.openapi_docs import install_openapi, operation_id
from service.problems import install_problem_handlers
from service.routes import health, jobs, results, uploads
from service.settings import Settings, get_settings


def create_app(settings: Settings | None = None) -> FastAPI:
    """Return the API app bound to the settings' Redis and storage (connections are lazy)."""
    settings = settings or get_settings()
    ctx = build_context(settings)
    app = FastAPI(
        title="regiontx",
        version="0.1.0",
        description="Class-agnostic point cloud instance segmentation (Region-Transformer).",
        generate_unique_id_function=operation_id,
    )
    app.state.ctx = ctx
    install_problem_handlers(app)
    app.add_middleware(RequestMetricsMiddleware, metrics=ctx.metrics)
    if settings.require_key_for_ops:
        app.add_middleware(OpsAuthMiddleware, auth=ctx.auth)
    install_openapi(app)
    app.include_router(console_router)  # web console at /, preview and display-point routes
    for routes in (health, uploads, jobs, results):
        app.include_router(routes.router)
    return app


app = create_app()
