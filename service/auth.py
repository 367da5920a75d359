"""API-key authentication: `Authorization: Bearer <key>` maps to an owner id.

Keys come from `REGIONTX_API_KEYS` and `REGIONTX_API_KEYS_FILE`. Records store an owner id
derived from the key (a SHA-256 prefix), never the key itself. With no keys configured auth
is off and every request belongs to the owner `anonymous`.
"""

from __future__ import annotations

import hashlib
from typing import Any

from service.problems import Problem

ANONYMOUS = "anonymous"


def owner_id(key: str) -> str:
    """Return the owner id of API key `key` (stable, not reversible to the key)."""
    return "key-" + hashlib.sha256(key.encode()).hexdigest()[:20]


class Authenticator:
    """Resolves an Authorization header to an owner id, or raises a 401 problem."""

    def __init__(self, keys: list[str]) -> None:
        # Look up by digest: the comparison never touches the secret bytes directly.
        self._owners = {hashlib.sha256(k.encode()).digest(): owner_id(k) for k in keys}

    @property
    def enabled(self) -> bool:
        """Return whether any API key is configured."""
        return bool(self._owners)

    def owner_for(self, authorization: str | None) -> str:
        """Return the owner id of the request's bearer key; raises a 401 Problem."""
        if not self.enabled:
            return ANONYMOUS
        challenge = {"WWW-Authenticate": 'Bearer realm="regiontx"'}
        if not authorization:
            raise Problem(
                401,
                "unauthorized",
                "Authentication required",
                "send your API key as 'Authorization: Bearer <key>'",
                headers=challenge,
            )
        scheme, _, key = authorization.strip().partition(" ")
        owner = self._owners.get(hashlib.sha256(key.strip().encode()).digest())
        if scheme.lower() != "bearer" or owner is None:
            raise Problem(
                401,
                "unauthorized",
                "Invalid API key",
                "the API key in the Authorization header is not valid",
                headers=challenge,
            )
        return owner


# What REGIONTX_REQUIRE_KEY_FOR_OPS protects besides /v1 (the probes /healthz, /readyz stay open).
OPS_PATHS = frozenset({"/metrics", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc"})


class OpsAuthMiddleware:
    """ASGI middleware: requests for OPS_PATHS need a valid API key (401 problem otherwise)."""

    def __init__(self, app: Any, auth: Authenticator) -> None:
        self.app = app
        self.auth = auth

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        """Answer 401 for an OPS_PATHS request without a valid key; pass the rest on."""
        if scope["type"] == "http" and scope.get("path") in OPS_PATHS:
            headers = dict(scope.get("headers") or [])
            raw = headers.get(b"authorization")
            try:
                self.auth.owner_for(raw.decode("latin-1") if raw is not None else None)
            except Problem as problem:
                await problem.response(scope["path"])(scope, receive, send)
                return
        await self.app(scope, receive, send)
