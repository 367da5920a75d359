"""RFC 9457 problem details: every error the API returns is `application/problem+json`.

Raise `Problem(status, slug, title, detail)` anywhere in a request; the handlers installed by
`install_problem_handlers` also turn FastAPI/Starlette HTTP errors, request validation errors
and point cloud errors into problems, and any unexpected exception into a 500 problem without
a traceback.
"""

from __future__ import annotations

import logging
from http import HTTPStatus
from typing import Any

import redis
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import iter_route_contexts
from starlette.exceptions import HTTPException as StarletteHTTPException

PROBLEM_MEDIA_TYPE = "application/problem+json"
TYPE_PREFIX = "urn:regiontx:problem:"
logger = logging.getLogger("regiontx.api")


def problem_type(slug: str) -> str:
    """Return the `type` URI of problem `slug` (e.g. `urn:regiontx:problem:not-found`)."""
    return TYPE_PREFIX + slug


class Problem(Exception):  # noqa: N818 - "problem" is the RFC 9457 term
    """An HTTP error with RFC 9457 fields; `extra` members are added to the body."""

    def __init__(
        self,
        status: int,
        slug: str,
        title: str,
        detail: str,
        *,
        headers: dict[str, str] | None = None,
        **extra: Any,
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.slug = slug
        self.title = title
        self.detail = detail
        self.headers = headers or {}
        self.extra = extra

    def body(self, instance: str | None = None) -> dict[str, Any]:
        """Return the problem document."""
        body: dict[str, Any] = {
            "type": problem_type(self.slug),
            "title": self.title,
            "status": self.status,
            "detail": self.detail,
        }
        if instance:
            body["instance"] = instance
        body.update(self.extra)
        return body

    def response(self, instance: str | None = None) -> JSONResponse:
        """Return the problem as a JSONResponse with the problem media type."""
        return JSONResponse(
            self.body(instance),
            status_code=self.status,
            headers=self.headers,
            media_type=PROBLEM_MEDIA_TYPE,
        )


def not_found(what: str, ident: str) -> Problem:
    """Return the 404 problem for a missing (or not visible) resource."""
    return Problem(404, "not-found", f"{what} not found", f"no {what.lower()} with id {ident!r}")


def _slug_for_status(status: int) -> str:
    try:
        return HTTPStatus(status).phrase.lower().replace(" ", "-").replace("'", "")
    except ValueError:
        return "http-error"


def _title_for_status(status: int) -> str:
    try:
        return HTTPStatus(status).phrase
    except ValueError:
        return "HTTP error"


def _validation_errors(exc: RequestValidationError) -> list[dict[str, Any]]:
    return [
        {"loc": [str(part) for part in error.get("loc", ())], "msg": str(error.get("msg", ""))}
        for error in exc.errors()
    ]


def allowed_methods(request: Request) -> list[str]:
    """Return every method some route of the app serves on the request's path, sorted."""
    path = request.scope.get("path", request.url.path)
    methods: set[str] = set()
    for route in iter_route_contexts(request.app.router.routes):  # into included routers
        regex = getattr(route, "path_regex", None)
        if regex is not None and regex.match(path):
            methods |= set(getattr(route, "methods", None) or ())
    return sorted(methods)


def install_problem_handlers(app: FastAPI) -> None:
    """Register the exception handlers that answer every error as a problem document."""

    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem) -> JSONResponse:
        return exc.response(request.url.path)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail if isinstance(exc.detail, str) else _title_for_status(exc.status_code)
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            allowed = allowed_methods(request)
            headers["Allow"] = ", ".join(allowed)
            detail = f"{request.method} is not allowed here; allowed: {', '.join(allowed)}"
        problem = Problem(
            exc.status_code,
            _slug_for_status(exc.status_code),
            _title_for_status(exc.status_code),
            detail,
            headers=headers,
        )
        return problem.response(request.url.path)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = _validation_errors(exc)
        detail = "; ".join(f"{'.'.join(e['loc'])}: {e['msg']}" for e in errors) or "invalid"
        problem = Problem(422, "invalid-request", "Invalid request", detail, errors=errors)
        return problem.response(request.url.path)

    @app.exception_handler(redis.ConnectionError)
    @app.exception_handler(redis.TimeoutError)
    async def _redis_down(request: Request, exc: Exception) -> JSONResponse:
        logger.error("Redis unavailable on %s %s: %s", request.method, request.url.path, exc)
        problem = Problem(
            503,
            "redis-unavailable",
            "Service unavailable",
            "the job store is unavailable; try again shortly",
            headers={"Retry-After": "2"},
        )
        return problem.response(request.url.path)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        logger.exception("unhandled error on %s %s", request.method, request.url.path)
        problem = Problem(
            500,
            "internal-error",
            "Internal server error",
            "the server hit an unexpected error; it has been logged",
        )
        return problem.response(request.url.path)
