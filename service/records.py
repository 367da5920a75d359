"""The job record: one typed model for what the API stores, shows and the worker reads.

`JobRecord` is what `service.jobs.JobStore` hands out and stores (one JSON document per job
in Redis), what the API's responses are made from (`service.schemas.job_view`) and what the
worker reads. It imports only pydantic, so the worker and the API share it without torch
or the web framework.

The stored JSON is one object of the record's fields by name (`to_json`: compact, NaN and
infinities written as Python's json module writes them, so any JSON reader of the old
records reads the new ones); `from_json` also reads records written before a field existed
(the field gets its default) and drops names this version no longer knows. Times are
ISO 8601 UTC strings as `service.jobs.isoformat` writes them.
"""

from __future__ import annotations

import json
from typing import Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationError

JobStatus = Literal["queued", "running", "succeeded", "failed", "canceled"]
JobStage = Literal["queued", "reading", "features", "segmenting", "writing", "done"]
STATUSES: tuple[str, ...] = get_args(JobStatus)
FINAL_STATUSES = frozenset({"succeeded", "failed", "canceled"})
STAGES: tuple[str, ...] = get_args(JobStage)


class JobRecord(BaseModel):
    """One job as stored: status, progress, params, input, results and bookkeeping.

    Frozen: a change is a new record from `JobStore.update`, written atomically.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, ser_json_inf_nan="constants")

    id: str = Field(description="32 hex characters")
    owner: str = Field(description="owner id of the API key (`service.auth.owner_id`)")
    status: JobStatus = "queued"
    progress: float = 0.0
    stage: JobStage = "queued"
    created_at: str
    started_at: str | None = None
    finished_at: str | None = None
    params: dict[str, Any] = Field(
        default_factory=dict,
        description="resolved JobParams: method, voxel_size, units, min_region_points, device, "
        "seed, intensity, options, webhook_url",
    )
    input: dict[str, Any] = Field(
        default_factory=dict,
        description="the input summary: key, filename, format, points, bytes, has_rgb, fields, "
        "bounds, ground_truth_key, ground_truth_field",
    )
    points: int | None = None
    instances: int | None = None
    error: dict[str, Any] | None = Field(default=None, description="type, title, detail")
    results: dict[str, str] = Field(
        default_factory=dict, description="storage keys by name (labels_npy, result_ply, ...)"
    )
    metrics: dict[str, Any] | None = None
    attempts: int = 0
    cancel_requested: bool = False
    expires_at: str | None = None
    idempotency_key: str | None = None
    request_hash: str | None = Field(
        default=None, description="`service.idempotency` hash of the creating request"
    )
    final_hook_sent: bool = Field(default=False, description="the final webhook was queued")
    instances_summary: dict[str, Any] | None = Field(
        default=None, description="`InstanceTable.summary()` of a succeeded job"
    )
    tiling: dict[str, Any] | None = Field(
        default=None, description="the tile plan of a large input (`worker.tiled`)"
    )

    @classmethod
    def from_json(cls, raw: bytes | str) -> JobRecord:
        """Return the record stored as `raw` (fields it lacks get their defaults)."""
        try:
            return cls.model_validate_json(raw)
        except ValidationError as exc:
            if any(error["type"] != "extra_forbidden" for error in exc.errors()):
                raise
        data = json.loads(raw)  # a name this version no longer has: drop it
        return cls.model_validate({k: v for k, v in data.items() if k in cls.model_fields})

    def to_json(self) -> str:
        """Return the JSON stored for this record (NaN and infinities kept as json writes them)."""
        return self.model_dump_json()

    def changed(self, **fields: Any) -> JobRecord:
        """Return a validated copy with `fields` changed (ValueError for an unknown field)."""
        return type(self).model_validate({**self.__dict__, **fields})
