"""The web console at `/` and the picture routes it uses: preview PNGs and display points.

`router` is included by `service.app.create_app`. The console is static HTML/JS/CSS shipped
as package data under `service/static/console/` (no CDN, no build step); it talks to the
ordinary `/v1` routes with the API key it keeps in the browser's session storage.

`GET /v1/jobs/{id}/preview.png` serves the PNG the worker rendered when the job finished
(`worker.previews`); another width/height is rendered here from the stored display sample
(`model.results.preview`: numpy + matplotlib, no torch) and stored beside the job's results, so it
expires with them. `GET /v1/jobs/{id}/points` serves the first `limit` points of the stored
display sample (`model.results.display`: random order, so a prefix is a uniform subsample).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query
from fastapi.responses import HTMLResponse, Response, StreamingResponse

from model.results.display import (
    DISPLAY_POINTS,
    HEADER_BYTES,
    DisplayError,
    decode_sample,
    read_header,
)
from model.results.preview import DEFAULT_HEIGHT, DEFAULT_WIDTH, MAX_SIZE, MIN_SIZE, PREVIEW_POINTS
from service.api_context import ApiContext, Ctx, Owner
from service.job_access import finished_job, result_key
from service.openapi_docs import BINARY, problems
from service.problems import Problem
from service.records import JobRecord
from service.storage import CHUNK_BYTES, ObjectNotFoundError

STATIC = Path(__file__).resolve().parent / "static" / "console"
ASSETS = {
    "console.js": "text/javascript; charset=utf-8",
    "viewer.js": "text/javascript; charset=utf-8",
    "console.css": "text/css; charset=utf-8",
}
DEFAULT_POINT_LIMIT = 500_000
PreviewView = Literal["top", "perspective"]

router = APIRouter()


def _asset(name: str) -> bytes:
    try:
        return (STATIC / name).read_bytes()
    except FileNotFoundError as exc:  # a broken install: say so instead of a 500 traceback
        raise Problem(404, "not-found", "Console file missing", f"{name} is not installed") from exc


@router.get("/", response_class=HTMLResponse, include_in_schema=False)
def console_page() -> HTMLResponse:
    """Return the web console's page."""
    return HTMLResponse(_asset("index.html"), headers={"Cache-Control": "no-cache"})


@router.get("/console/config.json", include_in_schema=False)
def console_config(ctx: Ctx) -> dict[str, Any]:
    """Return what the console's form needs: method names, the params schema, every method's
    options model, limits."""
    from model.growth.options import method_options, option_methods
    from model.methods import method_names
    from model.results.preview import VIEWS
    from service.schemas import JobParams

    names = method_names()
    methods = names + [m for m in ctx.settings.extra_methods if m not in names]
    return {
        "methods": methods,
        "default_method": ctx.settings.default_method,
        "params_schema": JobParams.model_json_schema(),
        # each method's options model (model.growth.options): the console builds its fields from it
        "method_options": {m: method_options(m).schema() for m in option_methods()},
        "auth_required": ctx.auth.enabled,
        "max_upload_bytes": ctx.settings.max_upload_bytes,
        "display_points": DISPLAY_POINTS,
        "default_point_limit": DEFAULT_POINT_LIMIT,
        "preview_views": list(VIEWS),
    }


@router.get("/console/{name}", include_in_schema=False)
def console_asset(name: str) -> Response:
    """Return one of the console's scripts or its style sheet."""
    if name not in ASSETS:
        raise Problem(404, "not-found", "Not found", f"the console has no file {name!r}")
    return Response(_asset(name), media_type=ASSETS[name], headers={"Cache-Control": "no-cache"})


def _read_prefix(ctx: ApiContext, key: str, length: int) -> bytes:
    """Return the first `length` bytes of stored object `key` (fewer if it is shorter)."""
    with contextlib.closing(ctx.storage.open_read(key)) as handle:
        parts, left = [], length
        while left > 0 and (chunk := handle.read(min(left, CHUNK_BYTES))):
            parts.append(chunk)
            left -= len(chunk)
    return b"".join(parts)


def _png(data: bytes) -> Response:
    return Response(data, media_type="image/png", headers={"Cache-Control": "private, max-age=60"})


def _render_stored(
    ctx: ApiContext, job_id: str, record: JobRecord, view: str, width: int, height: int
) -> bytes:
    """Render a preview size that was not pre-rendered, store it with the job; returns PNG."""
    from model.results.preview import render_preview

    display_key = result_key(record, "display", "display sample")
    try:
        head = read_header(_read_prefix(ctx, display_key, HEADER_BYTES))
        count = min(head.count, PREVIEW_POINTS)
        sample = decode_sample(
            head.pack(count)
            + _read_prefix(ctx, display_key, head.byte_length(count))[HEADER_BYTES:]
        )
    except (ObjectNotFoundError, DisplayError) as exc:
        raise Problem(
            404, "result-missing", "Result not available", "the display sample is gone"
        ) from exc
    png = render_preview(sample, view, width, height)
    key = f"jobs/{job_id}/preview-{view}-{width}x{height}.png"
    ctx.storage.put_stream(key, [png])
    if ctx.jobs.get(job_id) is None:  # deleted while rendering: leave nothing behind
        ctx.storage.delete_prefix(f"jobs/{job_id}")
    return png


@router.get(
    "/v1/jobs/{job_id}/preview.png",
    tags=["results"],
    response_class=Response,
    responses={
        200: {"content": {"application/octet-stream": BINARY, "image/png": BINARY}},
        **problems(401, 404, 409, 422),
    },
)
def get_preview(
    job_id: str,
    owner: Owner,
    ctx: Ctx,
    view: PreviewView = "top",
    width: Annotated[int | None, Query(ge=MIN_SIZE, le=MAX_SIZE)] = None,
    height: Annotated[int | None, Query(ge=MIN_SIZE, le=MAX_SIZE)] = None,
) -> Response:
    """Return a PNG of the labelled cloud in instance colours (top or perspective) with a legend.

    Default size 960x720 (rendered by the worker when the job finished); other sizes
    (64..2048 pixels) are rendered on first request and kept until the job expires.
    """
    record = finished_job(ctx, job_id, owner)
    width, height = width or DEFAULT_WIDTH, height or DEFAULT_HEIGHT
    if (width, height) == (DEFAULT_WIDTH, DEFAULT_HEIGHT):
        key = result_key(record, f"preview_{view}", f"{view} preview")
    else:
        key = f"jobs/{job_id}/preview-{view}-{width}x{height}.png"
        if not ctx.storage.exists(key):
            return _png(_render_stored(ctx, job_id, record, view, width, height))
    try:
        with contextlib.closing(ctx.storage.open_read(key)) as handle:
            return _png(handle.read())
    except ObjectNotFoundError as exc:
        raise Problem(404, "result-missing", "Result not available", "the preview is gone") from exc


@router.get(
    "/v1/jobs/{job_id}/points",
    tags=["results"],
    response_class=Response,
    responses={
        200: {"content": {"application/octet-stream": BINARY}},
        **problems(401, 404, 409, 422),
    },
)
def get_points(
    job_id: str,
    owner: Owner,
    ctx: Ctx,
    limit: Annotated[int, Query(ge=1, le=DISPLAY_POINTS)] = DEFAULT_POINT_LIMIT,
) -> Response:
    """Return up to `limit` points of the labelled result for display (binary, see
    `model/results/display.py`): a uniform random subsample with labels, input and instance colours,
    and the point count of every instance over the whole cloud. The labels are untouched."""
    record = finished_job(ctx, job_id, owner)
    key = result_key(record, "display", "display sample")
    try:
        head = read_header(_read_prefix(ctx, key, HEADER_BYTES))
    except (ObjectNotFoundError, DisplayError) as exc:
        raise Problem(
            404, "result-missing", "Result not available", "the display sample is gone"
        ) from exc
    count = min(limit, head.count)
    length = head.byte_length(count)

    def body() -> Iterator[bytes]:
        yield head.pack(count)
        with contextlib.closing(ctx.storage.open_read(key)) as handle:
            handle.read(HEADER_BYTES)
            left = length - HEADER_BYTES
            while left > 0 and (chunk := handle.read(min(left, CHUNK_BYTES))):
                left -= len(chunk)
                yield chunk

    headers = {"Content-Length": str(length), "X-Points": str(count)}
    return StreamingResponse(body(), media_type="application/octet-stream", headers=headers)
