"""Request and response models of the HTTP API, and the public view of a job record."""

from __future__ import annotations

import math
import re
from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from model.geometry.coordinate_units import DEFAULT_UNITS, UNIT_CHOICES
from service.instances_api import InstancesSummary
from service.jobs import parse_time, utcnow
from service.records import FINAL_STATUSES, JobRecord, JobStage, JobStatus
from service.webhook_guard import redact_url

LabelFormat = Literal["npy", "json", "csv"]
# ply, las, laz: the labelled cloud; json, geojson, csv: the per-instance geometry files.
ResultFormat = Literal["ply", "las", "laz", "json", "geojson", "csv"]
RESULT_FORMATS: tuple[str, ...] = ("ply", "las", "laz", "json", "geojson", "csv")
# Options that are separate params (or belong to the worker) and may not hide in `options`.
RESERVED_OPTIONS = frozenset(
    {
        "voxel_size",
        "min_region_points",
        "device",
        "progress",
        "seed",
        "intensity",
        "coordinate_units",
    }
)
# A lower_case identifier, or namespace.identifier (`unit.k`: option k of the unit method).
_OPTION_NAME = re.compile(r"^[a-z_][a-z0-9_]{0,63}(\.[a-z_][a-z0-9_]{0,63})?$")
_DEVICE = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")

OptionValue = bool | int | float | str | None | list[bool | int | float | str]


class JobParams(BaseModel):
    """Segmentation parameters of a job (`params` in a submission)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    method: str | None = Field(
        default=None, description="segmentation method; default REGIONTX_DEFAULT_METHOD"
    )
    voxel_size: float | None = Field(
        default=None, gt=0, le=100, description="working voxel size in metres; default per method"
    )
    units: str = Field(
        default=DEFAULT_UNITS,
        description="unit of the input coordinates: auto (millimetres when the median point "
        "spacing is above 0.4 units, else metres), m, cm, mm, ft, us-ft or in; voxel_size and "
        "options stay in metres",
        json_schema_extra={"enum": list(UNIT_CHOICES)},
    )
    min_region_points: int = Field(default=8, ge=1, le=1_000_000)
    device: str | None = Field(
        default=None, description="auto | cpu | cuda | cuda:N; default REGIONTX_DEVICE"
    )
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    intensity: Literal["ignore", "grey"] = Field(
        default="ignore",
        description="grey: an input with an intensity field and no colour gets the grey of its "
        "intensity as colour (opt-in: not measured on labelled intensity scans)",
    )
    options: dict[str, OptionValue] = Field(
        default_factory=dict, description="method-specific options (names as the method takes)"
    )
    webhook_url: str | None = Field(
        default=None, description="http(s) URL POSTed the job body when it finishes"
    )

    @field_validator("device")
    @classmethod
    def _device(cls, value: str | None) -> str | None:
        if value is not None and not _DEVICE.match(value):
            raise ValueError("device must be auto, cpu, cuda or cuda:N")
        return value

    @field_validator("options")
    @classmethod
    def _option_names(cls, value: dict[str, OptionValue]) -> dict[str, OptionValue]:
        for name in value:
            if not _OPTION_NAME.match(name):
                raise ValueError(
                    f"option name {name!r} is not a lower_case identifier (or namespace.identifier)"
                )
            if name in RESERVED_OPTIONS:
                raise ValueError(f"{name!r} is a top-level parameter, not a method option")
        return value


class JobFromUpload(BaseModel):
    """JSON body of `POST /v1/jobs` for a file sent before through `POST /v1/uploads`."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    upload_id: str = Field(description="id returned by POST /v1/uploads")
    format: str | None = Field(default=None, description="override the format from the name")
    ground_truth_upload_id: str | None = Field(
        default=None, description="an upload holding per-point instance ids (.npy)"
    )
    ground_truth_field: str | None = Field(
        default=None, description="a per-point field of the input file with instance ids"
    )
    params: JobParams = Field(default_factory=JobParams)


class ErrorInfo(BaseModel):
    """Why a job failed."""

    type: str
    title: str
    detail: str


class InputSummary(BaseModel):
    """What was uploaded, as seen by the header-level inspection at submit time."""

    filename: str
    format: str
    points: int
    bytes: int
    has_rgb: bool = False
    fields: list[str] = Field(default_factory=list)
    ground_truth: str | None = Field(
        default=None, description="'file' or 'field:<name>' when ground truth was given"
    )


class ResolvedParams(BaseModel):
    """The parameters a job runs with: what was submitted, defaults filled in."""

    method: str | None = None
    voxel_size: float | None = None
    units: str | None = Field(default=None, description="unit of the input coordinates")
    min_region_points: int | None = None
    device: str | None = None
    seed: int | None = None
    intensity: str | None = None
    options: dict[str, Any] = Field(default_factory=dict)
    webhook_url: str | None = Field(default=None, description="credentials shown as ***")


class Job(BaseModel):
    """A segmentation job as the API shows it."""

    id: str
    status: JobStatus
    progress: float = Field(ge=0, le=1)
    stage: JobStage
    params: ResolvedParams
    input: InputSummary
    points: int | None
    instances: int | None
    instances_summary: InstancesSummary | None = Field(
        default=None, description="count, shapes and largest instances once succeeded"
    )
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    expires_at: datetime | None
    eta_seconds: float | None = Field(description="estimated seconds left while running")
    attempts: int
    cancel_requested: bool
    error: ErrorInfo | None
    links: dict[str, str]


class JobList(BaseModel):
    """One page of the caller's jobs, newest first."""

    items: list[Job]
    next_cursor: str | None
    links: dict[str, str]


class Upload(BaseModel):
    """A file received by `POST /v1/uploads`, ready to be named in `POST /v1/jobs`."""

    id: str
    filename: str
    bytes: int
    created_at: datetime
    expires_at: datetime
    links: dict[str, str]


class ProblemDetails(BaseModel):
    """RFC 9457 problem document (media type application/problem+json).

    Problems may carry more members (e.g. `errors`, `field`, `smallest_voxel_size`).
    """

    model_config = ConfigDict(extra="allow")

    type: str = Field(description="urn:regiontx:problem:<slug>")
    title: str
    status: int
    detail: str
    instance: str | None = Field(default=None, description="the request path")


def json_safe(value: Any) -> Any:
    """Return `value` with NaN and infinite floats (not valid JSON) replaced by None."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def eta_seconds(record: JobRecord) -> float | None:
    """Return the estimated seconds left of a running job (linear in progress), or None."""
    if record.status != "running":
        return None
    started = parse_time(record.started_at)
    progress = float(record.progress or 0.0)
    if started is None or progress <= 0.0:
        return None
    elapsed = (utcnow() - started).total_seconds()
    return round(max(0.0, elapsed * (1.0 - progress) / progress), 1)


def retry_after(record: JobRecord) -> str | None:
    """Return the Retry-After seconds to suggest for an unfinished job, None when final."""
    if record.status in FINAL_STATUSES:
        return None
    eta = eta_seconds(record)
    if eta is None:
        return "2"
    return str(int(min(30.0, max(1.0, eta / 4.0))))


def job_links(record: JobRecord, base: str = "/v1/jobs") -> dict[str, str]:
    """Return the links of a job: itself, cancel, and the downloads that exist."""
    job = f"{base}/{record.id}"
    links = {"self": job, "cancel": f"{job}/cancel"}
    if record.status == "succeeded":
        results = record.results or {}
        if "labels_npy" in results:
            for fmt in ("npy", "json", "csv"):
                links[f"labels_{fmt}"] = f"{job}/labels?format={fmt}"
        for fmt in RESULT_FORMATS:
            if f"result_{fmt}" in results:
                links[f"result_{fmt}"] = f"{job}/result?format={fmt}"
        if "result_json" in results:
            links["instances"] = f"{job}/instances"
        for view in ("top", "perspective"):
            if f"preview_{view}" in results:
                links[f"preview_{view}"] = f"{job}/preview.png?view={view}"
        if "display" in results:
            links["points"] = f"{job}/points"
        if has_ground_truth(record):
            links["metrics"] = f"{job}/metrics"
    return links


def has_ground_truth(record: JobRecord) -> bool:
    """Return whether the job was submitted with ground truth (a file or a field)."""
    summary = record.input or {}
    return bool(summary.get("ground_truth_key") or summary.get("ground_truth_field"))


def public_params(params: dict[str, Any]) -> dict[str, Any]:
    """Return the job params as shown to clients: credentials in the webhook URL redacted."""
    url = params.get("webhook_url")
    if not url:
        return params
    return {**params, "webhook_url": redact_url(str(url))}


def job_view(record: JobRecord) -> dict[str, Any]:
    """Return the public JSON of a job record (no owner key material, no storage keys)."""
    summary = record.input or {}
    if summary.get("ground_truth_key"):
        ground_truth = "file"
    elif summary.get("ground_truth_field"):
        ground_truth = f"field:{summary['ground_truth_field']}"
    else:
        ground_truth = None
    view = {
        "id": record.id,
        "status": record.status,
        "progress": float(record.progress or 0.0),
        "stage": record.stage or "queued",
        "params": public_params(record.params or {}),
        "input": {
            "filename": summary.get("filename", ""),
            "format": summary.get("format", ""),
            "points": int(summary.get("points") or 0),
            "bytes": int(summary.get("bytes") or 0),
            "has_rgb": bool(summary.get("has_rgb", False)),
            "fields": list(summary.get("fields") or []),
            "ground_truth": ground_truth,
        },
        "points": record.points,
        "instances": record.instances,
        "instances_summary": record.instances_summary,
        "created_at": record.created_at,
        "started_at": record.started_at,
        "finished_at": record.finished_at,
        "expires_at": record.expires_at,
        "eta_seconds": eta_seconds(record),
        "attempts": int(record.attempts or 0),
        "cancel_requested": bool(record.cancel_requested),
        "error": record.error,
        "links": job_links(record),
    }
    return json_safe(view)
