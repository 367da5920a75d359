"""OpenAPI details that client generators need (openapi-python-client, schemathesis).

- `operation_id(route)`: operation ids are the handler names (`create_job`), so generated
  clients get short function names.
- `problems(*codes)`: the `responses` of a route, one entry per problem status it can answer,
  each with the `ProblemDetails` schema under `application/problem+json`.
- `job_request_body()`: the two request bodies of `POST /v1/jobs` (multipart, JSON) and its
  Idempotency-Key header, which the route reads itself.
- `install_openapi(app)`: the app's schema, built once: FastAPI's, plus the `JobFromUpload`
  component, finished by `finish_openapi`.
- `finish_openapi(schema)`: adds the `ProblemDetails` component and the bearer security
  scheme (required by every `/v1` operation), and replaces FastAPI's generated 422
  (`HTTPValidationError`, which this API never sends: validation errors are problems) by a
  problem, or drops it where only string path parameters could fail (they cannot).
"""

from __future__ import annotations

from http import HTTPStatus
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from fastapi.routing import APIRoute

from service.problems import PROBLEM_MEDIA_TYPE
from service.schemas import JobFromUpload, ProblemDetails

PROBLEM_REF = "#/components/schemas/ProblemDetails"
BEARER_SCHEME = "bearerAuth"
SECURED_PREFIX = "/v1/"
BINARY = {"schema": {"type": "string", "format": "binary"}}
LABELS_JSON = {
    "type": "object",
    "required": ["labels"],
    "properties": {"labels": {"type": "array", "items": {"type": "integer"}}},
}


def operation_id(route: APIRoute) -> str:
    """Return the operationId of a route: its function's name (`create_job`, `get_labels`)."""
    return route.name


def problem_content() -> dict[str, Any]:
    """Return the `content` of a problem response."""
    return {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": PROBLEM_REF}}}


def problems(*codes: int) -> dict[int | str, dict[str, Any]]:
    """Return OpenAPI `responses` entries for the problem statuses `codes` of one route."""
    return {
        code: {"description": HTTPStatus(code).phrase, "content": problem_content()}
        for code in codes
    }


def binary_response(*media_types: str, description: str) -> dict[int | str, dict[str, Any]]:
    """Return the 200 `responses` entry of a download served as any of `media_types`."""
    return {200: {"description": description, "content": {m: BINARY for m in media_types}}}


def _is_validation_error(response: dict[str, Any]) -> bool:
    for media in (response.get("content") or {}).values():
        if media.get("schema", {}).get("$ref", "").endswith("/HTTPValidationError"):
            return True
    return False


def _can_fail_validation(operation: dict[str, Any]) -> bool:
    if "requestBody" in operation:
        return True
    for parameter in operation.get("parameters", []):
        if parameter.get("in") != "path" or parameter.get("schema", {}).get("type") != "string":
            return True
    return False


def finish_openapi(schema: dict[str, Any]) -> dict[str, Any]:
    """Return `schema` with problem schema, bearer security and problem 422s filled in."""
    components = schema.setdefault("components", {})
    schemas = components.setdefault("schemas", {})
    schemas["ProblemDetails"] = ProblemDetails.model_json_schema(
        ref_template="#/components/schemas/{model}"
    )
    components["securitySchemes"] = {
        BEARER_SCHEME: {
            "type": "http",
            "scheme": "bearer",
            "description": "an API key from REGIONTX_API_KEYS (when none is set, auth is off)",
        }
    }
    for path, operations in schema.get("paths", {}).items():
        for operation in operations.values():
            if not isinstance(operation, dict) or "responses" not in operation:
                continue
            if path.startswith(SECURED_PREFIX):
                operation["security"] = [{BEARER_SCHEME: []}]
            invalid = operation["responses"].get("422")
            if invalid is not None and _is_validation_error(invalid):
                if _can_fail_validation(operation):
                    invalid["content"] = problem_content()
                else:  # only string path parameters: FastAPI's 422 can never happen
                    del operation["responses"]["422"]
    still_used = str(schema.get("paths", {}))
    for name in ("HTTPValidationError", "ValidationError"):
        if f"/{name}'" not in still_used:
            schemas.pop(name, None)
    return schema


def job_request_body() -> dict[str, Any]:
    """Return the `openapi_extra` of `POST /v1/jobs`: its two bodies and Idempotency-Key."""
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


def install_openapi(app: FastAPI) -> None:
    """Make `app.openapi()` return this API's finished schema (built on first call)."""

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
