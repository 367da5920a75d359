"""Reading request bodies within limits: JSON up to 1 MiB, streamed uploads to a file.

A body whose declared Content-Length passes the limit is refused before it is read.
"""

from __future__ import annotations

import json
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

from fastapi import Request

from service.problems import Problem
from service.storage import UploadTooLargeError

MAX_JSON_BYTES = 1024 * 1024


def too_large(limit: int) -> Problem:
    """Return the 413 problem of an upload over `limit` bytes."""
    return Problem(
        413,
        "upload-too-large",
        "Upload too large",
        f"the upload is larger than the limit of {limit} bytes (REGIONTX_MAX_UPLOAD_BYTES)",
        max_bytes=limit,
    )


def check_content_length(request: Request, limit: int, allowed: int | None = None) -> None:
    """Refuse a body whose declared length passes `allowed` (default `limit`) before reading."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > (allowed or limit):
        raise too_large(limit)


async def read_json(request: Request) -> Any:
    """Return the decoded JSON body (413 past 1 MiB, 400 when it is not JSON)."""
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


async def stream_to_file(stream: AsyncIterator[bytes], path: Path, limit: int) -> int:
    """Write a request body to `path`; returns its size, raises UploadTooLargeError past `limit`."""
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
