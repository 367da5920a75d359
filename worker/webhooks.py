"""Signed webhook delivery: one POST of a job body, signed with the deployment secret.

The signature is HMAC-SHA256 over `<timestamp>.<body>` with `REGIONTX_WEBHOOK_SECRET`, sent as
`X-Regiontx-Signature: sha256=<hex>` next to `X-Regiontx-Timestamp` (unix seconds). A receiver
recomputes it with `verify_signature` and rejects stale timestamps, which stops replays.
Retrying with backoff is the Celery task's job (`worker.tasks.deliver_webhook`); this module
makes one attempt and says whether it worked.

Every attempt first passes the SSRF guard (`service.webhook_guard`) and then connects to the
address the guard checked (the URL's host goes in the Host header and, for https, in SNI and
certificate verification), so DNS that changes between the check and the connection cannot
redirect it. Redirects are not followed and proxy variables are ignored, for the same reason.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import time
from typing import Any

import httpx

from service.webhook_guard import (
    CheckedUrl,
    WebhookAllowList,
    WebhookUrlError,
    check_webhook_url,
    redact_url,
)

SIGNATURE_HEADER = "X-Regiontx-Signature"
TIMESTAMP_HEADER = "X-Regiontx-Timestamp"
EVENT_HEADER = "X-Regiontx-Event"
DELIVERY_HEADER = "X-Regiontx-Delivery"
USER_AGENT = "regiontx-webhook/1"


class WebhookError(Exception):
    """One delivery attempt failed (connection error, timeout or a non-2xx answer)."""


__all__ = ["WebhookError", "WebhookUrlError", "post_once", "sign", "verify_signature"]


def pinned_request_url(checked: CheckedUrl) -> httpx.URL:
    """Return the URL to request: the checked one with its host replaced by a checked address."""
    address = checked.addresses[0]
    return httpx.URL(checked.url).copy_with(host=address)


def sign(secret: str, timestamp: str, body: bytes) -> str:
    """Return the signature header value `sha256=<hex>` of `timestamp.body` under `secret`."""
    mac = hmac.new(secret.encode(), timestamp.encode() + b"." + body, hashlib.sha256)
    return "sha256=" + mac.hexdigest()


def verify_signature(
    secret: str,
    timestamp: str,
    body: bytes,
    signature: str,
    *,
    tolerance_s: float = 300.0,
    now: float | None = None,
) -> bool:
    """Return True when `signature` matches and `timestamp` is within `tolerance_s` of now."""
    try:
        sent = float(timestamp)
    except (TypeError, ValueError):
        return False
    current = time.time() if now is None else now
    if abs(current - sent) > tolerance_s:
        return False
    return hmac.compare_digest(sign(secret, timestamp, body), signature)


def encode_body(payload: dict[str, Any]) -> bytes:
    """Return the exact bytes that are POSTed (and signed) for `payload`."""
    return json.dumps(payload, separators=(",", ":"), sort_keys=True, default=str).encode()


def build_headers(
    body: bytes, event: str, secret: str | None, delivery_id: str, now: float | None = None
) -> dict[str, str]:
    """Return the request headers for one attempt; signed when a secret is configured."""
    timestamp = str(int(time.time() if now is None else now))
    headers = {
        "Content-Type": "application/json",
        "User-Agent": USER_AGENT,
        EVENT_HEADER: event,
        DELIVERY_HEADER: delivery_id,
        TIMESTAMP_HEADER: timestamp,
    }
    if secret:
        headers[SIGNATURE_HEADER] = sign(secret, timestamp, body)
    return headers


def post_once(
    url: str,
    payload: dict[str, Any],
    event: str,
    secret: str | None,
    delivery_id: str,
    timeout_s: float = 10.0,
    allow: WebhookAllowList | None = None,
) -> int:
    """POST `payload` to `url` once; returns the HTTP status.

    Raises WebhookUrlError (before any connection) when the guard refuses the URL now, and
    WebhookError when the attempt fails or the answer is not 2xx.
    """
    checked = check_webhook_url(url, allow)
    body = encode_body(payload)
    headers = build_headers(body, event, secret, delivery_id)
    headers["Host"] = checked.host_header
    extensions = {"sni_hostname": checked.host} if checked.scheme == "https" else {}
    shown = redact_url(url)
    try:
        with httpx.Client(timeout=timeout_s, trust_env=False, follow_redirects=False) as client:
            response = client.post(
                pinned_request_url(checked), content=body, headers=headers, extensions=extensions
            )
    except httpx.HTTPError as exc:
        raise WebhookError(f"webhook POST to {shown} failed: {exc}") from exc
    if not 200 <= response.status_code < 300:
        raise WebhookError(f"webhook POST to {shown} answered HTTP {response.status_code}")
    return response.status_code


def backoff_delay(attempt: int, base_s: float, cap_s: float) -> float:
    """Return the wait before retry number `attempt` (0-based): base * 2**attempt, capped."""
    return float(min(cap_s, base_s * (2.0 ** max(0, attempt))))
