"""The API side of per-instance geometry: response models and one page of instance records.

The worker stores every finished job's records as `jobs/<id>/instances.json`
(model.results.instances.instances_json). `instance_page` reads that document (a few documents are
kept in memory, since results never change once written), filters by point count, sorts by
points, volume or height (largest first, ids ascending on ties) and cuts one page. The
cursor is opaque: base64url of the offset with the sort and min_points it was made for, so a
cursor used with other parameters is refused rather than silently skipping records.
"""

from __future__ import annotations

import base64
import binascii
import contextlib
import json
import threading
from collections import OrderedDict
from typing import Any, Literal

from pydantic import BaseModel, Field

from service.problems import Problem
from service.storage import ObjectNotFoundError, Storage

InstanceSort = Literal["points", "volume", "height"]
SORT_FIELDS = {"points": "points", "volume": "volume", "height": "height_above_floor"}
DEFAULT_LIMIT = 100
MAX_LIMIT = 1000
CACHED_DOCUMENTS = 4

Vector3 = list[float]


class Aabb(BaseModel):
    """Axis-aligned box: lowest and highest coordinate on each axis."""

    min: Vector3
    max: Vector3


class Obb(BaseModel):
    """Oriented (PCA) box: centre, three unit axes (largest spread first, right-handed) and
    the full extent along each."""

    center: Vector3
    axes: list[Vector3]
    extents: Vector3


class Instance(BaseModel):
    """One instance as an object, in the input's frame and units (float64)."""

    id: int = Field(description="the instance's label in the job's labels")
    points: int
    shape: Literal["planar", "linear", "compact"] = Field(
        description="linear when linearity >= 0.7, else planar when planarity >= 0.7"
    )
    centroid: Vector3
    aabb: Aabb
    obb: Obb
    volume: float = Field(description="volume of the oriented box")
    footprint: list[list[float]] = Field(description="xy corners of the oriented footprint")
    normal: Vector3 = Field(description="least-spread axis, largest component positive")
    linearity: float = Field(description="1 - s2/s1 of the PCA standard deviations")
    planarity: float = Field(description="1 - s3/s2 of the PCA standard deviations")
    color: Vector3 | None = Field(description="mean rgb (0..255); null without colour")
    height_above_floor: float = Field(description="lowest z minus the scan's floor level")
    face_fractions: list[float] = Field(
        description="share of points within 5% of the largest extent of each oriented box "
        "face, in the order -axis0, +axis0, -axis1, +axis1, -axis2, +axis2"
    )


class InstanceBrief(BaseModel):
    """One of the largest instances in a job's summary."""

    id: int
    points: int
    shape: str
    centroid: Vector3
    obb_extents: Vector3


class InstancesSummary(BaseModel):
    """What a job's instances are, in short (job status and webhook bodies carry it)."""

    count: int
    floor_z: float | None = Field(description="1st percentile of the z of the instances' points")
    shapes: dict[str, int] = Field(description="instances per shape: planar, linear, compact")
    largest: list[InstanceBrief] = Field(description="the five with most points")


class InstancePage(BaseModel):
    """One page of a job's instances."""

    job_id: str
    count: int = Field(description="instances of the job")
    matching: int = Field(description="instances with at least min_points points")
    floor_z: float | None
    sort: InstanceSort
    items: list[Instance]
    next_cursor: str | None
    links: dict[str, str]


_cache: OrderedDict[str, dict[str, Any]] = OrderedDict()
_cache_lock = threading.Lock()


def load_instances(storage: Storage, key: str) -> dict[str, Any]:
    """Return the instances document stored at `key` (a 404 problem when it is gone)."""
    with _cache_lock:
        if key in _cache:
            _cache.move_to_end(key)
            return _cache[key]
    try:
        with contextlib.closing(storage.open_read(key)) as handle:
            document = json.loads(handle.read())
    except (ObjectNotFoundError, FileNotFoundError) as exc:
        raise Problem(
            404, "result-missing", "Result not available", "the instance records are gone"
        ) from exc
    with _cache_lock:
        _cache[key] = document
        while len(_cache) > CACHED_DOCUMENTS:
            _cache.popitem(last=False)
    return document


def encode_cursor(offset: int, sort: str, min_points: int) -> str:
    """Return the opaque cursor of the page starting at `offset` for these parameters."""
    raw = json.dumps({"o": offset, "s": sort, "m": min_points}, separators=(",", ":"))
    return base64.urlsafe_b64encode(raw.encode()).decode().rstrip("=")


def decode_cursor(cursor: str, sort: str, min_points: int) -> int:
    """Return the offset in `cursor`; a 422 problem when it is malformed or was made for
    another sort or min_points."""
    try:
        padded = cursor + "=" * (-len(cursor) % 4)
        data = json.loads(base64.urlsafe_b64decode(padded.encode()))
        offset, made_sort, made_min = int(data["o"]), data["s"], int(data["m"])
    except (ValueError, TypeError, KeyError, binascii.Error, UnicodeDecodeError) as exc:
        raise Problem(422, "invalid-cursor", "Invalid cursor", "the cursor is malformed") from exc
    if offset < 0 or made_sort != sort or made_min != min_points:
        raise Problem(
            422,
            "invalid-cursor",
            "Invalid cursor",
            f"the cursor belongs to sort={made_sort}&min_points={made_min}; "
            "repeat those parameters with it",
        )
    return offset


def instance_page(
    document: dict[str, Any],
    job_id: str,
    *,
    sort: str = "points",
    min_points: int = 0,
    limit: int = DEFAULT_LIMIT,
    cursor: str | None = None,
) -> dict[str, Any]:
    """Return one InstancePage body of `document` (the stored instances.json)."""
    offset = 0 if cursor is None else decode_cursor(cursor, sort, min_points)
    field = SORT_FIELDS[sort]
    records = [r for r in document["instances"] if r["points"] >= min_points]
    records.sort(key=lambda r: (-r[field], r["id"]))
    items = records[offset : offset + limit]
    end = offset + len(items)
    next_cursor = encode_cursor(end, sort, min_points) if end < len(records) else None
    query = f"sort={sort}&min_points={min_points}&limit={limit}"
    base = f"/v1/jobs/{job_id}/instances?{query}"
    links = {"self": base + (f"&cursor={cursor}" if cursor else "")}
    if next_cursor:
        links["next"] = f"{base}&cursor={next_cursor}"
    return {
        "job_id": job_id,
        "count": int(document["count"]),
        "matching": len(records),
        "floor_z": document.get("floor_z"),
        "sort": sort,
        "items": items,
        "next_cursor": next_cursor,
        "links": links,
    }
