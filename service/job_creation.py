"""Creating a job: from a multipart form with the file, or from JSON naming an upload.

Both paths check everything a client can get wrong before anything is stored
(`service.submission`, `service.cloud_checks`), move the files under `jobs/<id>/`, record
the job and enqueue it. An Idempotency-Key with the same request replays the job it made.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from fastapi import Request
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from service.api_context import ApiContext
from service.cloud_checks import check_voxel_size
from service.idempotency import check_replay, form_fingerprint, upload_fingerprint
from service.job_access import job_response, owned_upload, remove_job
from service.jobs import new_job_id
from service.multipart import MalformedFormError, ParsedForm, parse_multipart
from service.problems import Problem, not_found
from service.queue import QueueUnavailableError
from service.records import JobRecord
from service.request_body import MAX_JSON_BYTES, check_content_length, read_json, too_large
from service.schemas import JobFromUpload
from service.storage import ObjectNotFoundError, UploadTooLargeError
from service.submission import (
    check_ground_truth_field,
    check_ground_truth_file,
    inspect_input,
    params_problem,
    parse_params,
    resolve_params,
)

logger = logging.getLogger("regiontx.api")
FORM_FIELDS = frozenset({"file", "format", "ground_truth", "ground_truth_field", "params"})

# (the job record, whether it is an earlier job replayed for the same Idempotency-Key)
Created = tuple[JobRecord, bool]


def created_response(record: JobRecord, replayed: bool) -> JSONResponse:
    """Return the 202 answer of a submission (`Idempotent-Replayed: true` for a replay)."""
    headers = {"Location": f"/v1/jobs/{record.id}"}
    if replayed:
        headers["Idempotent-Replayed"] = "true"
    return job_response(record, 202, **headers)


async def create_from_form(
    request: Request,
    ctx: ApiContext,
    owner: str,
    idempotency_key: str | None,
    existing: JobRecord | None,
) -> Created:
    """Parse a multipart submission (streamed to temporary files) and create its job."""
    limit = ctx.settings.max_upload_bytes
    # the file and its ground truth may each reach the limit, plus the form framing
    check_content_length(request, limit, 2 * limit + MAX_JSON_BYTES)
    try:
        form = await parse_multipart(
            request.headers.get("content-type", ""),
            request.stream(),
            ctx.settings.tmp_dir,
            limit,
            hash_files=idempotency_key is not None,
        )
    except UploadTooLargeError as exc:
        raise too_large(limit) from exc
    except MalformedFormError as exc:
        raise Problem(400, "malformed-form", "Malformed form", str(exc)) from exc
    try:
        request_hash = form_fingerprint(form) if idempotency_key else None
        if existing is not None and idempotency_key and request_hash:
            check_replay(existing, request_hash, idempotency_key)
            return existing, True
        return await run_in_threadpool(submit_form, ctx, owner, form, idempotency_key, request_hash)
    finally:
        form.close()


async def create_from_json(
    request: Request,
    ctx: ApiContext,
    owner: str,
    idempotency_key: str | None,
    existing: JobRecord | None,
) -> Created:
    """Validate a JSON submission naming an upload and create its job."""
    data = await read_json(request)
    if not isinstance(data, dict):
        raise Problem(422, "invalid-request", "Invalid request", "expected a JSON object")
    try:
        body = JobFromUpload.model_validate(data)
    except ValidationError as exc:
        raise params_problem(exc) from exc
    request_hash = upload_fingerprint(body) if idempotency_key else None
    if existing is not None and idempotency_key and request_hash:
        check_replay(existing, request_hash, idempotency_key)
        return existing, True
    return await run_in_threadpool(submit_upload, ctx, owner, body, idempotency_key, request_hash)


def register_job(
    ctx: ApiContext,
    owner: str,
    job_id: str,
    summary: dict[str, Any],
    params: dict[str, Any],
    idempotency_key: str | None,
    request_hash: str | None = None,
) -> Created:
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
            remove_job(ctx, job_id)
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


def _check_form_parts(form: ParsedForm) -> None:
    """Refuse unknown fields, a missing file, and parts of the wrong kind (422 problems)."""
    unknown = sorted((set(form.fields) | set(form.files)) - FORM_FIELDS)
    if unknown:
        raise Problem(
            422,
            "invalid-request",
            "Unknown form fields",
            f"unknown form fields: {', '.join(unknown)}; allowed: {', '.join(sorted(FORM_FIELDS))}",
        )
    if form.files.get("file") is None:
        detail = "the form has no 'file' part with the point cloud"
        if "file" in form.fields:
            detail = "'file' must be a file part (with a filename), not a text field"
        raise Problem(422, "missing-file", "No point cloud file", detail)
    for name in ("format", "ground_truth_field", "params"):
        if name in form.files:
            raise Problem(422, "invalid-request", "Invalid form", f"{name!r} must be a text field")
    if form.files.get("ground_truth") is None and "ground_truth" in form.fields:
        raise Problem(
            422, "invalid-request", "Invalid form", "'ground_truth' must be a file part (.npy)"
        )
    if form.files.get("ground_truth") is not None and form.fields.get("ground_truth_field"):
        raise Problem(
            422,
            "invalid-request",
            "Conflicting ground truth",
            "send either a ground_truth file or a ground_truth_field, not both",
        )


def submit_form(
    ctx: ApiContext,
    owner: str,
    form: ParsedForm,
    idempotency_key: str | None,
    request_hash: str | None = None,
) -> Created:
    """Check a parsed multipart submission, store its files and register its job."""
    _check_form_parts(form)
    upload = form.files["file"]
    ground_truth = form.files.get("ground_truth")
    gt_field = form.fields.get("ground_truth_field") or None
    summary = inspect_input(upload.path, upload.filename, form.fields.get("format") or None)
    if ground_truth is not None:
        check_ground_truth_file(ground_truth.path, ground_truth.filename, summary["points"])
    if gt_field:
        check_ground_truth_field(summary, gt_field)
    params = resolve_params(parse_params(form.fields.get("params")), ctx.settings)
    check_voxel_size(summary, params["voxel_size"], params["units"])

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
    return register_job(ctx, owner, job_id, summary, params, idempotency_key, request_hash)


def _uploads_of(
    ctx: ApiContext, owner: str, body: JobFromUpload
) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Return the owner's input upload and ground-truth upload (or None), checked together."""
    upload = owned_upload(ctx, owner, body.upload_id)
    gt_upload = None
    if body.ground_truth_upload_id:
        gt_upload = owned_upload(ctx, owner, body.ground_truth_upload_id)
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
    return upload, gt_upload


def _inspect_uploads(
    ctx: ApiContext,
    body: JobFromUpload,
    upload: dict[str, Any],
    gt_upload: dict[str, Any] | None,
) -> dict[str, Any]:
    """Return the input summary of a stored upload, its ground truth checked against it."""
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
    return summary


def submit_upload(
    ctx: ApiContext,
    owner: str,
    body: JobFromUpload,
    idempotency_key: str | None,
    request_hash: str | None = None,
) -> Created:
    """Check a JSON submission, move its uploads under the new job and register the job."""
    upload, gt_upload = _uploads_of(ctx, owner, body)
    summary = _inspect_uploads(ctx, body, upload, gt_upload)
    params = resolve_params(body.params, ctx.settings)
    check_voxel_size(summary, params["voxel_size"], params["units"])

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
    return register_job(ctx, owner, job_id, summary, params, idempotency_key, request_hash)
