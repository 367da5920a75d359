"""What a worker process needs to run jobs (settings, job records, storage), and a job's method.

The bottom of the worker package: `worker.finish`, `worker.pipeline` (whole jobs) and
`worker.tiled` (tiled jobs) all build on it, and none of them imports the others upwards.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import redis

from service.jobs import JobStore
from service.records import JobRecord
from service.settings import Settings
from service.storage import Storage, get_storage

# Called with the final record of a job (to send its webhook).
FinalHook = Callable[[JobRecord], None]


@dataclass
class WorkerContext:
    """What a worker process needs to run jobs: settings, job records, storage."""

    settings: Settings
    store: JobStore
    storage: Storage

    @classmethod
    def from_settings(cls, settings: Settings) -> WorkerContext:
        """Return a context connected to the settings' Redis and storage backend."""
        if not settings.redis_url:
            raise RuntimeError("REDIS_URL is not set: a worker needs the deployment's Redis")
        client = redis.Redis.from_url(settings.redis_url, socket_timeout=30)
        return cls(settings, JobStore(client, settings.result_ttl), get_storage(settings))


def method_kwargs(ctx: WorkerContext, params: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """Return (method name, keyword options) for a job's `params`: its options plus
    voxel_size, coordinate_units (the job's `units`), min_region_points, seed, intensity and
    device ("auto": the worker's device)."""
    method = params.get("method") or ctx.settings.default_method
    kwargs: dict[str, Any] = dict(params.get("options") or {})
    if params.get("voxel_size") is not None:
        kwargs["voxel_size"] = float(params["voxel_size"])
    # a job stored before `units` existed gets the default
    kwargs["coordinate_units"] = params.get("units") or "auto"
    if params.get("min_region_points") is not None:
        kwargs["min_region_points"] = int(params["min_region_points"])
    if params.get("seed") is not None:
        kwargs["seed"] = int(params["seed"])
    if params.get("intensity") is not None:
        kwargs["intensity"] = str(params["intensity"])
    device = params.get("device") or "auto"
    kwargs["device"] = ctx.settings.device if device == "auto" else device
    return method, kwargs
