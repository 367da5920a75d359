"""The FastAPI application: uploads, jobs, downloads, health and metrics under `/v1`.

`create_app(settings)` builds an app bound to one Redis and one storage backend; the module
level `app` is built from the environment for `uvicorn service.app:app`. This process never
imports torch: it inspects uploads at header level, records jobs and enqueues them by name.
"""

from __future__ import annotations

import contextlib
import logging
import re
import tempfile
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import redis
from fastapi import Depends, FastAPI, Query, Request, Response
from fastapi.openapi.utils import get_openapi
from fastapi.responses import FileResponse, JSONResponse, StreamingResponse
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from service.auth import Authenticator, OpsAuthMiddleware
from service.cloud_checks import check_voxel_size
from service.console import router as console_router
from service.idempotency import check_replay, form_fingerprint, upload_fingerprint
from service.instances_api import (
    DEFAULT_LIMIT,
    MAX_LIMIT,
    InstancePage,
    InstanceSort,
    instance_page,
    load_instances,
)
from service.jobs import (
    FINAL_STATUSES,
    CursorError,
    JobNotFoundError,
    JobStore,
    UploadStore,
    new_job_id,
    parse_time,
    utcnow,
)
from service.metrics_prom import CONTENT_TYPE, ApiMetrics, RequestMetricsMiddleware
from service.multipart import MalformedFormError, ParsedForm, parse_multipart
from service.openapi_docs import (
    BINARY,
    LABELS_JSON,
    finish_openapi,
    operation_id,
    problems,
)
from service.problems import Problem, install_problem_handlers, not_found
from service.queue import QueueUnavailableError, TaskQueue
from service.schemas import (
    Job,
    JobFromUpload,
    JobList,
    JobStatus,
    LabelFormat,
    ResultFormat,
    Upload,
    has_ground_truth,
    job_view,
    json_safe,
    retry_after,
)
from service.settings import Settings, get_settings
from service.storage import (
    CHUNK_BYTES,
    LocalStorage,
    ObjectNotFoundError,
    Storage,
    UploadTooLargeError,
    get_storage,
    safe_filename,
)
from service.submission import (
    check_ground_truth_field,
    check_ground_truth_file,
    inspect_input,
    params_problem,
    parse_params,
    resolve_params,
)

logger = logging.getLogger("regiontx.api")
API_VERSION = "v1"
FALLBACK_REDIS_URL = "redis://127.0.0.1:6379/0"
MAX_JSON_BYTES = 1024 * 1024
FORM_FIELDS = frozenset({"file", "format", "ground_truth", "ground_truth_field", "params"})
_IDEMPOTENCY_KEY = re.compile(r"^[\x21-\x7e]{1,200}$")
_LABEL_MEDIA = {"npy": "application/octet-stream", "json": "application/json", "csv": "text/csv"}
_RESULT_MEDIA = {
    "ply": "application/octet-stream",
    "las": "application/vnd.las",
    "laz": "application/vnd.laszip",
    "json": "application/json",
    "geojson": "application/geo+json",
    "csv": "text/csv",
}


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


# The dependencies do no I/O: async, so FastAPI calls them inline instead of in a thread.
async def _context(request: Request) -> ApiContext:
    return request.app.state.ctx


async def current_owner(request: Request) -> str:
    """Return the owner id of the request's API key (a 401 problem when it has none)."""
    return request.app.state.ctx.auth.owner_for(request.headers.get("authorization"))


Owner = Annotated[str, Depends(current_owner)]
Ctx = Annotated[ApiContext, Depends(_context)]


# -- helpers ---------------------------------------------------------------------------------


def _job_response(record: dict[str, Any], status_code: int = 200, **headers: str) -> JSONResponse:
    extra = dict(headers)
    wait = retry_after(record)
    if wait is not None:
        extra["Retry-After"] = wait
    return JSONResponse(job_view(record), status_code=status_code, headers=extra)


def _remove_job(ctx: ApiContext, job_id: str) -> None:
    ctx.storage.delete_prefix(f"jobs/{job_id}")
    ctx.jobs.delete(job_id)


def _load_job(ctx: ApiContext, job_id: str, owner: str) -> dict[str, Any]:
    """Return the owner's job; another owner's job, a missing or an expired one is a 404."""
    record = ctx.jobs.get(job_id)
    if record is None or record["owner"] != owner:
        raise not_found("Job", job_id)
    expires = parse_time(record.get("expires_at"))
    if expires is not None and expires <= utcnow() and record["status"] in FINAL_STATUSES:
        _remove_job(ctx, job_id)  # cleanup on access; the periodic sweep gets the rest
        raise Problem(404, "expired", "Job expired", f"job {job_id} and its results have expired")
    return record


def _finished_job(ctx: ApiContext, job_id: str, owner: str) -> dict[str, Any]:
    record = _load_job(ctx, job_id, owner)
    if record["status"] != "succeeded":
        raise Problem(
            409,
            "job-not-succeeded",
            "Job has no results",
            f"job {job_id} is {record['status']}; results exist once it has succeeded",
            job_status=record["status"],
            headers={"Retry-After": retry_after(record) or "0"}
            if record["status"] not in FINAL_STATUSES
            else None,
        )
    return record


def _result_key(record: dict[str, Any], name: str, what: str) -> str:
    key = (record.get("results") or {}).get(name)
    if not key:
        raise Problem(404, "result-missing", "Result not available", f"this job has no {what}")
    return key


def _check_idempotency_key(value: str | None) -> str | None:
    if value is None:
        return None
    if not _IDEMPOTENCY_KEY.match(value):
        raise Problem(
            400,
            "invalid-idempotency-key",
            "Invalid Idempotency-Key",
            "Idempotency-Key must be 1 to 200 visible ASCII characters",
        )
    return value


def _too_large(limit: int) -> Problem:
    return Problem(
        413,
        "upload-too-large",
        "Upload too large",
        f"the upload is larger than the limit of {limit} bytes (REGIONTX_MAX_UPLOAD_BYTES)",
        max_bytes=limit,
    )


def _check_content_length(request: Request, limit: int, allowed: int | None = None) -> None:
    """Refuse a body whose declared length passes `allowed` (default `limit`) before reading."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > (allowed or limit):
        raise _too_large(limit)


def _file_download(
    ctx: ApiContext, key: str, media_type: str, filename: str
) -> FileResponse | StreamingResponse:
    disposition = {"Content-Disposition": f'attachment; filename="{filename}"'}
    if isinstance(ctx.storage, LocalStorage):
        path = ctx.storage.path(key)
        if not path.is_file():
            raise Problem(404, "result-missing", "Result not available", f"{filename} is gone")
        return FileResponse(path, media_type=media_type, headers=disposition)

    def chunks() -> Iterator[bytes]:
        with contextlib.closing(ctx.storage.open_read(key)) as handle:
            while chunk := handle.read(CHUNK_BYTES):
                yield chunk

    if not ctx.storage.exists(key):
        raise Problem(404, "result-missing", "Result not available", f"{filename} is gone")
    return StreamingResponse(chunks(), media_type=media_type, headers=disposition)


def _label_text(labels: np.ndarray, separator: str) -> str:
    """Return the labels as decimal text joined by `separator` (formatted once per value)."""
    values, inverse = np.unique(labels, return_inverse=True)
    words = np.array([str(int(v)) for v in values], dtype=object)[inverse.reshape(-1)]
    return separator.join(words)


def _labels_text_stream(ctx: ApiContext, key: str, fmt: str) -> Iterator[bytes]:
    """Yield the labels as `{"labels": [...]}` (json) or one per line (csv), in chunks.

    Both are what `model.io.write_labels` writes and `model.io.read_labels` reads.
    """
    step = 1 << 20
    with ctx.storage.local_path(key) as path:
        labels = np.load(path, mmap_mode="r", allow_pickle=False).reshape(-1)
        if fmt == "json":
            yield b'{"labels": ['
        for start in range(0, labels.shape[0], step):
            chunk = np.asarray(labels[start : start + step])
            if fmt == "json":
                yield (b", " if start else b"") + _label_text(chunk, ", ").encode()
            else:
                yield _label_text(chunk, "\n").encode() + b"\n"
        if fmt == "json":
            yield b"]}"


# -- submission ------------------------------------------------------------------------------


def _register_job(
    ctx: ApiContext,
    owner: str,
    job_id: str,
    summary: dict[str, Any],
    params: dict[str, Any],
    idempotency_key: str | None,
    request_hash: str | None = None,
) -> tuple[dict[str, Any], bool]:
    """Record and enqueue a job whose files are stored; returns (record, replayed).

    A concurrent request that won the Idempotency-Key race with a different body makes this
    a 422 problem (`service.idempotency.check_replay`).
    """
    try:
        record = ctx.jobs.create(
            {
                "id": job_id,
                "owner": owner,
                "params": params,
                "input": summary,
                "points": summary["points"],
                "request_hash": request_hash,
            }
        )
    except BaseException:
        ctx.storage.delete_prefix(f"jobs/{job_id}")
        raise
    if idempotency_key:
        holder = ctx.jobs.remember_idempotent(owner, idempotency_key, job_id)
        if holder != job_id:  # a concurrent request with the same key won the race
            _remove_job(ctx, job_id)
            winner = ctx.jobs.get(holder)
            if winner is not None:
                check_replay(winner, request_hash or "", idempotency_key)
                return winner, True
    try:
        ctx.queue.enqueue_segment(job_id)
    except QueueUnavailableError as exc:
        logger.error("%s", exc)
        ctx.jobs.update(
            job_id,
            status="failed",
            error={
                "type": "queue-unavailable",
                "title": "Job could not be queued",
                "detail": "the task queue is unavailable; submit again later",
            },
        )
        raise Problem(
            503,
            "queue-unavailable",
            "Service unavailable",
            "the task queue is unavailable; submit again later",
            headers={"Retry-After": "10"},
        ) from exc
    return record, False


def _submit_form(
    ctx: ApiContext,
    owner: str,
    form: ParsedForm,
    idempotency_key: str | None,
    request_hash: str | None = None,
) -> tuple[dict[str, Any], bool]:
    unknown = sorted((set(form.fields) | set(form.files)) - FORM_FIELDS)
    if unknown:
        raise Problem(
            422,
            "invalid-request",
            "Unknown form fields",
            f"unknown form fields: {', '.join(unknown)}; allowed: {', '.join(sorted(FORM_FIELDS))}",
        )
    upload = form.files.get("file")
    if upload is None:
        detail = "the form has no 'file' part with the point cloud"
        if "file" in form.fields:
            detail = "'file' must be a file part (with a filename), not a text field"
        raise Problem(422, "missing-file", "No point cloud file", detail)
    for name in ("format", "ground_truth_field", "params"):
        if name in form.files:
            raise Problem(422, "invalid-request", "Invalid form", f"{name!r} must be a text field")
    ground_truth = form.files.get("ground_truth")
    if ground_truth is None and "ground_truth" in form.fields:
        raise Problem(
            422, "invalid-request", "Invalid form", "'ground_truth' must be a file part (.npy)"
        )
    gt_field = form.fields.get("ground_truth_field") or None
    if ground_truth is not None and gt_field:
        raise Problem(
            422,
            "invalid-request",
            "Conflicting ground truth",
            "send either a ground_truth file or a ground_truth_field, not both",
        )
    summary = inspect_input(upload.path, upload.filename, form.fields.get("format") or None)
    if ground_truth is not None:
        check_ground_truth_file(ground_truth.path, ground_truth.filename, summary["points"])
    if gt_field:
        check_ground_truth_field(summary, gt_field)
    params = resolve_params(parse_params(form.fields.get("params")), ctx.settings)
    check_voxel_size(summary, params["voxel_size"])

    job_id = new_job_id()
    summary["key"] = f"jobs/{job_id}/input.{summary['format']}"
    summary["ground_truth_key"] = None
    summary["ground_truth_field"] = gt_field
    try:
        ctx.storage.put_file(summary["key"], upload.path, move=True)
        if ground_truth is not None:
            suffix = ground_truth.path.suffix.lower() or ".npy"
            summary["ground_truth_key"] = f"jobs/{job_id}/ground_truth{suffix}"
            ctx.storage.put_file(summary["ground_truth_key"], ground_truth.path, move=True)
    except BaseException:
        ctx.storage.delete_prefix(f"jobs/{job_id}")
        raise
    return _register_job(ctx, owner, job_id, summary, params, idempotency_key, request_hash)


def _owned_upload(ctx: ApiContext, owner: str, upload_id: str) -> dict[str, Any]:
    record = ctx.uploads.get(upload_id)
    if record is None or record["owner"] != owner:
        raise not_found("Upload", upload_id)
    return record


def _submit_upload(
    ctx: ApiContext,
    owner: str,
    body: JobFromUpload,
    idempotency_key: str | None,
    request_hash: str | None = None,
) -> tuple[dict[str, Any], bool]:
    upload = _owned_upload(ctx, owner, body.upload_id)
    gt_upload = None
    if body.ground_truth_upload_id:
        gt_upload = _owned_upload(ctx, owner, body.ground_truth_upload_id)
    if gt_upload is not None and body.ground_truth_field:
        raise Problem(
            422,
            "invalid-request",
            "Conflicting ground truth",
            "send either ground_truth_upload_id or ground_truth_field, not both",
        )
    if gt_upload is not None and gt_upload["id"] == upload["id"]:
        raise Problem(
            422, "invalid-request", "Invalid request", "the ground truth is the input itself"
        )
    try:
        with ctx.storage.local_path(upload["key"]) as path:
            summary = inspect_input(path, upload["filename"], body.format)
        summary["bytes"] = upload["bytes"]
        if gt_upload is not None:
            with ctx.storage.local_path(gt_upload["key"]) as path:
                check_ground_truth_file(path, gt_upload["filename"], summary["points"])
    except ObjectNotFoundError as exc:  # swept or deleted meanwhile
        raise not_found("Upload", body.upload_id) from exc
    if body.ground_truth_field:
        check_ground_truth_field(summary, body.ground_truth_field)
    params = resolve_params(body.params, ctx.settings)
    check_voxel_size(summary, params["voxel_size"])

    claimed = [ctx.uploads.claim(upload["id"])]
    if gt_upload is not None:
        claimed.append(ctx.uploads.claim(gt_upload["id"]))
    if any(item is None for item in claimed):
        raise Problem(
            409,
            "upload-consumed",
            "Upload already used",
            "this upload was already used by another job; upload the file again",
        )
    job_id = new_job_id()
    summary["key"] = f"jobs/{job_id}/input.{summary['format']}"
    summary["ground_truth_key"] = None
    summary["ground_truth_field"] = body.ground_truth_field
    try:
        ctx.storage.move(upload["key"], summary["key"])
        ctx.storage.delete_prefix(f"uploads/{upload['id']}")
        if gt_upload is not None:
            suffix = Path(gt_upload["filename"]).suffix.lower() or ".npy"
            summary["ground_truth_key"] = f"jobs/{job_id}/ground_truth{suffix}"
            ctx.storage.move(gt_upload["key"], summary["ground_truth_key"])
            ctx.storage.delete_prefix(f"uploads/{gt_upload['id']}")
    except BaseException:
        ctx.storage.delete_prefix(f"jobs/{job_id}")
        raise
    return _register_job(ctx, owner, job_id, summary, params, idempotency_key, request_hash)


async def _read_json(request: Request) -> Any:
    import json

    chunks: list[bytes] = []
    total = 0
    async for chunk in request.stream():
        total += len(chunk)
        if total > MAX_JSON_BYTES:
            raise Problem(
                413, "body-too-large", "Request body too large", "JSON bodies are limited to 1 MiB"
            )
        chunks.append(chunk)
    try:
        return json.loads(b"".join(chunks) or b"null")
    except (ValueError, RecursionError) as exc:  # bad JSON, bad UTF-8, absurd nesting
        raise Problem(
            400, "invalid-json", "Malformed JSON", f"the body is not JSON: {exc}"
        ) from exc


async def _stream_to_file(stream: AsyncIterator[bytes], path: Path, limit: int) -> int:
    """Write a request body to `path`, counting; raises UploadTooLargeError past `limit`."""
    total = 0
    try:
        with open(path, "wb") as handle:
            async for chunk in stream:
                total += len(chunk)
                if total > limit:
                    raise UploadTooLargeError(limit)
                handle.write(chunk)
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return total


def _job_request_body_docs() -> dict[str, Any]:
    form_schema = {
        "type": "object",
        "required": ["file"],
        "additionalProperties": False,
        "properties": {
            "file": {"type": "string", "format": "binary", "description": "the point cloud"},
            "format": {"type": "string", "description": "override the format from the name"},
            "ground_truth": {
                "type": "string",
                "format": "binary",
                "description": ".npy of per-point instance ids (0 = unannotated)",
            },
            "ground_truth_field": {
                "type": "string",
                "description": "per-point field of the file holding instance ids",
            },
            "params": {"type": "string", "description": "JSON object of JobParams"},
        },
    }
    return {
        "requestBody": {
            "required": True,
            "content": {
                "multipart/form-data": {"schema": form_schema},
                "application/json": {"schema": {"$ref": "#/components/schemas/JobFromUpload"}},
            },
        },
        "parameters": [
            {
                "name": "Idempotency-Key",
                "in": "header",
                "required": False,
                "schema": {"type": "string", "maxLength": 200},
                "description": "same key + same API key = same job, no second run",
            }
        ],
    }


# -- the app ---------------------------------------------------------------------------------


def create_app(settings: Settings | None = None) -> FastAPI:
    """Return the API app bound to the settings' Redis and storage (connections are lazy)."""
    settings = settings or get_settings()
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

    def custom_openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, routes=app.routes)
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            extra = JobFromUpload.model_json_schema(ref_template="#/components/schemas/{model}")
            components.update(extra.pop("$defs", {}))
            components["JobFromUpload"] = extra
            app.openapi_schema = finish_openapi(schema)
        return app.openapi_schema

    app.openapi = custom_openapi  # type: ignore[method-assign]
    app.include_router(console_router)  # web console at /, preview and display-point routes

    @app.get("/healthz", tags=["ops"])
    async def healthz() -> dict[str, str]:
        """Return ok while the process is up."""
        return {"status": "ok"}

    @app.get("/readyz", tags=["ops"], responses=problems(503))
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

    @app.get("/metrics", tags=["ops"], response_class=Response)
    def metrics(ctx: Ctx) -> Response:
        """Return the Prometheus text exposition."""
        return Response(ctx.metrics.render(), media_type=CONTENT_TYPE)

    @app.post(
        "/v1/uploads",
        status_code=201,
        response_model=Upload,
        tags=["uploads"],
        responses=problems(401, 413, 422),
        openapi_extra={
            "requestBody": {
                "required": True,
                "description": "the file's bytes, streamed",
                "content": {"application/octet-stream": BINARY},
            }
        },
    )
    async def create_upload(
        request: Request,
        owner: Owner,
        ctx: Ctx,
        filename: Annotated[
            str | None, Query(description="file name; its extension gives the format")
        ] = None,
    ) -> JSONResponse:
        """Store a raw request body (streamed, never held in memory) as an upload."""
        limit = ctx.settings.max_upload_bytes
        _check_content_length(request, limit)
        name = safe_filename(filename or "upload")
        upload_id = new_job_id()
        ctx.settings.tmp_dir.mkdir(parents=True, exist_ok=True)
        spool = Path(tempfile.mkdtemp(prefix="upload-", dir=ctx.settings.tmp_dir)) / name
        try:
            try:
                size = await _stream_to_file(request.stream(), spool, limit)
            except UploadTooLargeError as exc:
                raise _too_large(limit) from exc
            if size == 0:
                raise Problem(422, "empty-upload", "Empty upload", "the request body is empty")
            key = f"uploads/{upload_id}/{name}"
            await run_in_threadpool(ctx.storage.put_file, key, spool, move=True)
        finally:
            spool.unlink(missing_ok=True)
            with contextlib.suppress(OSError):
                spool.parent.rmdir()
        record = await run_in_threadpool(ctx.uploads.create, owner, key, name, size, upload_id)
        location = f"/v1/uploads/{upload_id}"
        body = {
            "id": record["id"],
            "filename": name,
            "bytes": size,
            "created_at": record["created_at"],
            "expires_at": record["expires_at"],
            "links": {"self": location},
        }
        return JSONResponse(body, status_code=201, headers={"Location": location})

    @app.get(
        "/v1/uploads/{upload_id}",
        response_model=Upload,
        tags=["uploads"],
        responses=problems(401, 404),
    )
    def get_upload(upload_id: str, owner: Owner, ctx: Ctx) -> dict[str, Any]:
        """Return an upload that no job has used yet."""
        record = _owned_upload(ctx, owner, upload_id)
        return {**record, "links": {"self": f"/v1/uploads/{upload_id}"}}

    @app.delete(
        "/v1/uploads/{upload_id}", status_code=204, tags=["uploads"], responses=problems(401, 404)
    )
    def delete_upload(upload_id: str, owner: Owner, ctx: Ctx) -> Response:
        """Remove an unused upload and its file."""
        record = _owned_upload(ctx, owner, upload_id)
        ctx.uploads.delete(upload_id)
        ctx.storage.delete_prefix(f"uploads/{record['id']}")
        return Response(status_code=204)

    @app.post(
        "/v1/jobs",
        status_code=202,
        response_model=Job,
        tags=["jobs"],
        responses=problems(400, 401, 404, 409, 413, 415, 422, 503),
        openapi_extra=_job_request_body_docs(),
    )
    async def create_job(request: Request, owner: Owner, ctx: Ctx) -> JSONResponse:
        """Submit a segmentation job: multipart with the file, or JSON naming an upload."""
        idempotency_key = _check_idempotency_key(request.headers.get("idempotency-key"))
        existing = None
        if idempotency_key:
            existing = await run_in_threadpool(ctx.jobs.find_idempotent, owner, idempotency_key)
        content_type = request.headers.get("content-type", "")
        media = content_type.split(";")[0].strip().lower()
        limit = ctx.settings.max_upload_bytes
        if media == "multipart/form-data":
            # the file and its ground truth may each reach the limit, plus the form framing
            _check_content_length(request, limit, 2 * limit + MAX_JSON_BYTES)
            try:
                form = await parse_multipart(
                    content_type,
                    request.stream(),
                    ctx.settings.tmp_dir,
                    limit,
                    hash_files=idempotency_key is not None,
                )
            except UploadTooLargeError as exc:
                raise _too_large(limit) from exc
            except MalformedFormError as exc:
                raise Problem(400, "malformed-form", "Malformed form", str(exc)) from exc
            try:
                request_hash = form_fingerprint(form) if idempotency_key else None
                if existing is not None and idempotency_key and request_hash:
                    check_replay(existing, request_hash, idempotency_key)
                    return _replayed(existing)
                record, replayed = await run_in_threadpool(
                    _submit_form, ctx, owner, form, idempotency_key, request_hash
                )
            finally:
                form.close()
        elif media == "application/json":
            data = await _read_json(request)
            if not isinstance(data, dict):
                raise Problem(422, "invalid-request", "Invalid request", "expected a JSON object")
            try:
                body = JobFromUpload.model_validate(data)
            except ValidationError as exc:
                raise params_problem(exc) from exc
            request_hash = upload_fingerprint(body) if idempotency_key else None
            if existing is not None and idempotency_key and request_hash:
                check_replay(existing, request_hash, idempotency_key)
                return _replayed(existing)
            record, replayed = await run_in_threadpool(
                _submit_upload, ctx, owner, body, idempotency_key, request_hash
            )
        else:
            raise Problem(
                415,
                "unsupported-media-type",
                "Unsupported media type",
                "POST /v1/jobs takes multipart/form-data (with a file) or application/json "
                f"(naming an upload_id), not {media or 'an untyped body'!r}",
            )
        if replayed:
            return _replayed(record)
        return _job_response(record, 202, Location=f"/v1/jobs/{record['id']}")

    def _replayed(record: dict[str, Any]) -> JSONResponse:
        return _job_response(
            record, 202, Location=f"/v1/jobs/{record['id']}", **{"Idempotent-Replayed": "true"}
        )

    @app.get("/v1/jobs", response_model=JobList, tags=["jobs"], responses=problems(401, 422))
    def list_jobs(
        owner: Owner,
        ctx: Ctx,
        status: JobStatus | None = None,
        limit: Annotated[int, Query(ge=1, le=100)] = 20,
        cursor: str | None = None,
    ) -> dict[str, Any]:
        """Return the caller's jobs, newest first, one page at a time."""
        try:
            items, next_cursor = ctx.jobs.list(owner, status=status, limit=limit, cursor=cursor)
        except CursorError as exc:
            raise Problem(422, "invalid-cursor", "Invalid cursor", str(exc)) from exc
        links = {}
        if next_cursor:
            query = f"limit={limit}&cursor={next_cursor}" + (f"&status={status}" if status else "")
            links["next"] = f"/v1/jobs?{query}"
        return {"items": [job_view(r) for r in items], "next_cursor": next_cursor, "links": links}

    @app.get("/v1/jobs/{job_id}", response_model=Job, tags=["jobs"], responses=problems(401, 404))
    async def get_job(job_id: str, owner: Owner, ctx: Ctx) -> JSONResponse:
        """Return a job's status, progress, stage, times, ETA, error and result links.

        The hot polling path: one Redis GET, run inline (a thread hop per poll costs more
        than the GET on the local socket).
        """
        return _job_response(_load_job(ctx, job_id, owner))

    @app.get(
        "/v1/jobs/{job_id}/labels",
        tags=["results"],
        response_class=Response,
        responses={
            200: {
                "description": "one int32 label per point (npy, json or csv)",
                "content": {
                    "application/octet-stream": BINARY,
                    "application/json": {"schema": LABELS_JSON},
                    "text/csv": {"schema": {"type": "string"}},
                },
            },
            **problems(401, 404, 409, 422),
        },
    )
    def get_labels(job_id: str, owner: Owner, ctx: Ctx, format: LabelFormat = "npy") -> Response:
        """Return one int32 label per input point, in input order (-1 = not processed)."""
        record = _finished_job(ctx, job_id, owner)
        key = _result_key(record, "labels_npy", "labels")
        if format == "npy":
            return _file_download(ctx, key, _LABEL_MEDIA["npy"], f"{job_id}-labels.npy")
        if not ctx.storage.exists(key):
            raise Problem(404, "result-missing", "Result not available", "the labels are gone")
        headers = {"Content-Disposition": f'attachment; filename="{job_id}-labels.{format}"'}
        return StreamingResponse(
            _labels_text_stream(ctx, key, format), media_type=_LABEL_MEDIA[format], headers=headers
        )

    @app.get(
        "/v1/jobs/{job_id}/result",
        tags=["results"],
        response_class=Response,
        responses={
            200: {
                "description": "the labelled cloud (ply, las, laz) or the instance records "
                "(json, geojson, csv)",
                "content": {
                    **{
                        m: BINARY for m in sorted({_RESULT_MEDIA[f] for f in ("ply", "las", "laz")})
                    },
                    "application/json": {"schema": {"type": "object"}},
                    "application/geo+json": {"schema": {"type": "object"}},
                    "text/csv": {"schema": {"type": "string"}},
                },
            },
            **problems(401, 404, 409, 422),
        },
    )
    def get_result(job_id: str, owner: Owner, ctx: Ctx, format: ResultFormat = "ply") -> Response:
        """Return the input cloud with an instance field and per-instance colours (ply, las,
        laz), or the per-instance geometry (json, geojson footprints, csv table)."""
        record = _finished_job(ctx, job_id, owner)
        key = _result_key(record, f"result_{format}", f"{format} result")
        return _file_download(ctx, key, _RESULT_MEDIA[format], f"{job_id}-instances.{format}")

    @app.get(
        "/v1/jobs/{job_id}/instances",
        response_model=InstancePage,
        tags=["results"],
        responses=problems(401, 404, 409, 422),
    )
    def get_instances(
        job_id: str,
        owner: Owner,
        ctx: Ctx,
        min_points: Annotated[int, Query(ge=0, description="skip smaller instances")] = 0,
        limit: Annotated[int, Query(ge=1, le=MAX_LIMIT)] = DEFAULT_LIMIT,
        cursor: Annotated[str | None, Query(description="next_cursor of the last page")] = None,
        sort: Annotated[
            InstanceSort, Query(description="points, volume or height above the floor")
        ] = "points",
    ) -> JSONResponse:
        """Return one page of the job's instances as objects (boxes, axes, shape, ...),
        largest first by `sort` (ids ascending on ties)."""
        record = _finished_job(ctx, job_id, owner)
        document = load_instances(ctx.storage, _result_key(record, "result_json", "instances"))
        page = instance_page(
            document, job_id, sort=sort, min_points=min_points, limit=limit, cursor=cursor
        )
        return JSONResponse(page)

    @app.get("/v1/jobs/{job_id}/metrics", tags=["results"], responses=problems(401, 404, 409))
    def get_metrics(job_id: str, owner: Owner, ctx: Ctx) -> dict[str, Any]:
        """Return ARI, AMI, NMI, precision, recall, mIoU and instance statistics."""
        record = _load_job(ctx, job_id, owner)
        if not has_ground_truth(record):
            raise Problem(
                404,
                "no-ground-truth",
                "No metrics without ground truth",
                "this job was submitted without ground truth; submit with a ground_truth "
                "file or ground_truth_field to get metrics",
            )
        record = _finished_job(ctx, job_id, owner)
        metrics = record.get("metrics")
        if not metrics:
            raise Problem(404, "result-missing", "Result not available", "no metrics recorded")
        return json_safe({"job_id": job_id, "instances": record.get("instances"), **metrics})

    @app.post(
        "/v1/jobs/{job_id}/cancel",
        response_model=Job,
        tags=["jobs"],
        responses={
            202: {"model": Job, "description": "cancel requested; the running job stops soon"},
            **problems(401, 404, 409),
        },
    )
    def cancel_job(job_id: str, owner: Owner, ctx: Ctx) -> JSONResponse:
        """Cancel a job: a queued one never starts, a running one stops at its next step."""
        record = _load_job(ctx, job_id, owner)
        if record["status"] in ("succeeded", "failed"):
            raise Problem(
                409,
                "job-finished",
                "Job already finished",
                f"job {job_id} already {record['status']}; nothing to cancel",
                job_status=record["status"],
            )
        try:
            record = ctx.jobs.request_cancel(job_id)
        except JobNotFoundError as exc:
            raise not_found("Job", job_id) from exc
        return _job_response(record, 202 if record["status"] == "running" else 200)

    @app.delete("/v1/jobs/{job_id}", status_code=204, tags=["jobs"], responses=problems(401, 404))
    def delete_job(job_id: str, owner: Owner, ctx: Ctx) -> Response:
        """Remove a job and all its files (a running job is asked to stop first)."""
        record = _load_job(ctx, job_id, owner)
        if record["status"] not in FINAL_STATUSES:
            with contextlib.suppress(JobNotFoundError):
                ctx.jobs.request_cancel(job_id)
        _remove_job(ctx, job_id)
        return Response(status_code=204)

    return app


app = create_app()
