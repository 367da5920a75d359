"""Signed webhook delivery: one POST of a job body, signed with the deployment secret.

The signature is HMAC-SHA256 over `<timestamp>.<body>` with `REGIONTX_WEBHOOK_SECRET`, sent as
`X-Regiontx-Signature: sha256=<hex>` next to `X-Regiontx-Timestamp` (unix seconds). A receiver
recomputes it with `verify_signature` and rejects stale timestamps, which stops replays.
Retrying with backoff is the Celery task's job (`worker.tasks.deliver_webhook`); this module
makes one attempt and says whether it worked.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import time
from typing import Any
from urllib.parse import urlsplit

import httpx

SIGNATURE_HEADER = "X-Regiontx-Signature"
TIMESTAMP_HEADER = "X-Regiontx-Timestamp"
EVENT_HEADER = "X-Regiontx-Event"
DELIVERY_HEADER = "X-Regiontx-Delivery"
USER_AGENT = "regiontx-webhook/1"


class WebhookError(Exception):
    """One delivery attempt failed (connection error, timeout or a non-2xx answer)."""


class WebhookUrlError(ValueError):
    """The webhook URL cannot be delivered to (not http/https, or no host)."""


def validate_webhook_url(url: str) -> str:
    """Return `url` unchanged when it is an absolute http(s) URL; raises WebhookUrlError."""
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise WebhookUrlError(
            f"webhook_url must be an absolute http:// or https:// URL, got {url!r}"
        )
    return url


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
) -> int:
    """POST `payload` to `url` once; returns the HTTP status, raises WebhookError unless 2xx."""
    body = encode_body(payload)
    headers = build_headers(body, event, secret, delivery_id)
    try:
        response = httpx.post(url, content=body, headers=headers, timeout=timeout_s)
    except httpx.HTTPError as exc:
        raise WebhookError(f"webhook POST to {url} failed: {exc}") from exc
    if not 200 <= response.status_code < 300:
        raise WebhookError(f"webhook POST to {url} answered HTTP {response.status_code}")
    return response.status_code


def backoff_delay(attempt: int, base_s: float, cap_s: float) -> float:
    """Return the wait before retry number `attempt` (0-based): base * 2**attempt, capped."""
    return float(min(cap_s, base_s * (2.0 ** max(0, attempt))))
