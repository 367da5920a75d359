"""Idempotency-Key: the same key with the same request replays the job; a different request
with that key is a client error (422), as the IETF idempotency-key draft and Stripe do.

A job created under a key stores `request_hash`, the SHA-256 of a canonical form of the
request: for a multipart submission the text fields (params as canonical JSON) plus each
file part's name and content hash; for a JSON submission the validated body. Two requests
that differ only in multipart framing (the boundary, part order) hash the same.
"""

from __future__ import annotations

import hashlib
import json
import re
from typing import Any

from service.multipart import ParsedForm
from service.problems import Problem
from service.records import JobRecord
from service.schemas import JobFromUpload

IDEMPOTENCY_KEY = re.compile(r"^[\x21-\x7e]{1,200}$")


def _digest(document: dict[str, Any]) -> str:
    text = json.dumps(document, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def _canonical_params(text: str | None) -> Any:
    if text is None or not text.strip():
        return {}
    try:
        return json.loads(text)
    except (ValueError, RecursionError):
        return text


def form_fingerprint(form: ParsedForm) -> str:
    """Return the request hash of a parsed multipart submission (files parsed with hashes)."""
    fields = {name: value for name, value in form.fields.items() if value != ""}
    fields["params"] = _canonical_params(form.fields.get("params"))
    files = {
        name: {"filename": saved.filename, "sha256": saved.sha256, "bytes": saved.size}
        for name, saved in form.files.items()
    }
    return _digest({"kind": "form", "fields": fields, "files": files})


def upload_fingerprint(body: JobFromUpload) -> str:
    """Return the request hash of a JSON submission naming an upload."""
    return _digest({"kind": "upload", "body": body.model_dump(mode="json")})


def check_replay(record: JobRecord, request_hash: str, key: str) -> None:
    """Raise a 422 problem when `record` was created under `key` by a different request.

    Records made before request hashes were stored (no `request_hash`) replay as before.
    """
    stored = record.request_hash
    if stored is not None and stored != request_hash:
        raise Problem(
            422,
            "idempotency-key-reused",
            "Idempotency-Key reused with a different request",
            f"Idempotency-Key {key!r} was already used for job {record.id} with a different "
            "request body; send the same request to get that job again, or use a new key",
            job_id=record.id,
        )


def check_idempotency_key(value: str | None) -> str | None:
    """Return the Idempotency-Key header value (None without one); 400 problem when malformed."""
    if value is None:
        return None
    if not IDEMPOTENCY_KEY.match(value):
        raise Problem(
            400,
            "invalid-idempotency-key",
            "Invalid Idempotency-Key",
            "Idempotency-Key must be 1 to 200 visible ASCII characters",
        )
    return value
