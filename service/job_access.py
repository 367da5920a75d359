"""A caller's jobs and uploads as the routes see them: owned, not expired, finished.

Another owner's job, a missing one or an expired one is a 404 problem; results of a job
that has not succeeded are a 409 problem with a Retry-After while it may still succeed.
"""

from __future__ import annotations

from typing import Any

from fastapi.responses import JSONResponse

from service.api_context import ApiContext
from service.jobs import FINAL_STATUSES, parse_time, utcnow
from service.problems import Problem, not_found
from service.records import JobRecord
from service.schemas import job_view, retry_after


def job_response(record: JobRecord, status_code: int = 200, **headers: str) -> JSONResponse:
    """Return the public JSON of a job, with a Retry-After while it is not final."""
    extra = dict(headers)
    wait = retry_after(record)
    if wait is not None:
        extra["Retry-After"] = wait
    return JSONResponse(job_view(record), status_code=status_code, headers=extra)


def remove_job(ctx: ApiContext, job_id: str) -> None:
    """Delete a job's files and its record."""
    ctx.storage.delete_prefix(f"jobs/{job_id}")
    ctx.jobs.delete(job_id)


def load_job(ctx: ApiContext, job_id: str, owner: str) -> JobRecord:
    """Return the owner's job; another owner's job, a missing or an expired one is a 404."""
    record = ctx.jobs.get(job_id)
    if record is None or record.owner != owner:
        raise not_found("Job", job_id)
    expires = parse_time(record.expires_at)
    if expires is not None and expires <= utcnow() and record.status in FINAL_STATUSES:
        remove_job(ctx, job_id)  # cleanup on access; the periodic sweep gets the rest
        raise Problem(404, "expired", "Job expired", f"job {job_id} and its results have expired")
    return record


def finished_job(ctx: ApiContext, job_id: str, owner: str) -> JobRecord:
    """Return the owner's succeeded job (`load_job`'s 404s; a 409 problem before success)."""
    record = load_job(ctx, job_id, owner)
    if record.status != "succeeded":
        raise Problem(
            409,
            "job-not-succeeded",
            "Job has no results",
            f"job {job_id} is {record.status}; results exist once it has succeeded",
            job_status=record.status,
            headers={"Retry-After": retry_after(record) or "0"}
            if record.status not in FINAL_STATUSES
            else None,
        )
    return record


def result_key(record: JobRecord, name: str, what: str) -> str:
    """Return the storage key of result `name` of a job (a 404 problem naming `what`)."""
    key = record.results.get(name)
    if not key:
        raise Problem(404, "result-missing", "Result not available", f"this job has no {what}")
    return key


def owned_upload(ctx: ApiContext, owner: str, upload_id: str) -> dict[str, Any]:
    """Return the owner's unused upload record; anything else is a 404 problem."""
    record = ctx.uploads.get(upload_id)
    if record is None or record["owner"] != owner:
        raise not_found("Upload", upload_id)
    return record
