"""Upload routes: store a raw request body as an upload, show it, delete it unused."""

from __future__ import annotations

import contextlib
import tempfile
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from service.api_context import Ctx, Owner
from service.job_access import owned_upload
from service.jobs import new_job_id
from service.openapi_docs import BINARY, problems
from service.problems import Problem
from service.request_body import check_content_length, stream_to_file, too_large
from service.schemas import Upload
from service.storage import UploadTooLargeError, safe_filename

router = APIRouter(prefix="/v1/uploads", tags=["uploads"])


@router.post(
    "",
    status_code=201,
    response_model=Upload,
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
    check_content_length(request, limit)
    name = safe_filename(filename or "upload")
    upload_id = new_job_id()
    ctx.settings.tmp_dir.mkdir(parents=True, exist_ok=True)
    spool = Path(tempfile.mkdtemp(prefix="upload-", dir=ctx.settings.tmp_dir)) / name
    try:
        try:
            size = await stream_to_file(request.stream(), spool, limit)
        except UploadTooLargeError as exc:
            raise too_large(limit) from exc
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


@router.get("/{upload_id}", response_model=Upload, responses=problems(401, 404))
def get_upload(upload_id: str, owner: Owner, ctx: Ctx) -> dict[str, Any]:
    """Return an upload that no job has used yet."""
    record = owned_upload(ctx, owner, upload_id)
    return {**record, "links": {"self": f"/v1/uploads/{upload_id}"}}


@router.delete("/{upload_id}", status_code=204, responses=problems(401, 404))
def delete_upload(upload_id: str, owner: Owner, ctx: Ctx) -> Response:
    """Remove an unused upload and its file."""
    record = owned_upload(ctx, owner, upload_id)
    ctx.uploads.delete(upload_id)
    ctx.storage.delete_prefix(f"uploads/{record['id']}")
    return Response(status_code=204)
