"""Job routes: submit, list, status, cancel and delete a caller's segmentation jobs."""

from __future__ import annotations

import contextlib
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from service.api_context import Ctx, Owner
from service.idempotency import check_idempotency_key
from service.job_access import job_response, load_job, remove_job
from service.job_creation import create_from_form, create_from_json, created_response
from service.jobs import FINAL_STATUSES, CursorError, JobNotFoundError
from service.openapi_docs import job_request_body, problems
from service.problems import Problem, not_found
from service.schemas import Job, JobList, JobStatus, job_view

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])


@router.post(
    "",
    status_code=202,
    response_model=Job,
    responses=problems(400, 401, 404, 409, 413, 415, 422, 503),
    openapi_extra=job_request_body(),
)
async def create_job(request: Request, owner: Owner, ctx: Ctx) -> JSONResponse:
    """Submit a segmentation job: multipart with the file, or JSON naming an upload."""
    idempotency_key = check_idempotency_key(request.headers.get("idempotency-key"))
    existing = None
    if idempotency_key:
        existing = await run_in_threadpool(ctx.jobs.find_idempotent, owner, idempotency_key)
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if media == "multipart/form-data":
        record, replayed = await create_from_form(request, ctx, owner, idempotency_key, existing)
    elif media == "application/json":
        record, replayed = await create_from_json(request, ctx, owner, idempotency_key, existing)
    else:
        raise Problem(
            415,
            "unsupported-media-type",
            "Unsupported media type",
            "POST /v1/jobs takes multipart/form-data (with a file) or application/json "
            f"(naming an upload_id), not {media or 'an untyped body'!r}",
        )
    return created_response(record, replayed)


@router.get("", response_model=JobList, responses=problems(401, 422))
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


@router.get("/{job_id}", response_model=Job, responses=problems(401, 404))
async def get_job(job_id: str, owner: Owner, ctx: Ctx) -> JSONResponse:
    """Return a job's status, progress, stage, times, ETA, error and result links.

    The hot polling path: one Redis GET, run inline (a thread hop per poll costs more
    than the GET on the local socket).
    """
    return job_response(load_job(ctx, job_id, owner))


@router.post(
    "/{job_id}/cancel",
    response_model=Job,
    responses={
        202: {"model": Job, "description": "cancel requested; the running job stops soon"},
        **problems(401, 404, 409),
    },
)
def cancel_job(job_id: str, owner: Owner, ctx: Ctx) -> JSONResponse:
    """Cancel a job: a queued one never starts, a running one stops at its next step."""
    record = load_job(ctx, job_id, owner)
    if record.status in ("succeeded", "failed"):
        raise Problem(
            409,
            "job-finished",
            "Job already finished",
            f"job {job_id} already {record.status}; nothing to cancel",
            job_status=record.status,
        )
    try:
        record = ctx.jobs.request_cancel(job_id)
    except JobNotFoundError as exc:
        raise not_found("Job", job_id) from exc
    return job_response(record, 202 if record.status == "running" else 200)


@router.delete("/{job_id}", status_code=204, responses=problems(401, 404))
def delete_job(job_id: str, owner: Owner, ctx: Ctx) -> Response:
    """Remove a job and all its files (a running job is asked to stop first)."""
    record = load_job(ctx, job_id, owner)
    if record.status not in FINAL_STATUSES:
        with contextlib.suppress(JobNotFoundError):
            ctx.jobs.request_cancel(job_id)
    remove_job(ctx, job_id)
    return Response(status_code=204)
