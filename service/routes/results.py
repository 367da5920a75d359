"""Result routes of a succeeded job: labels, the labelled cloud or instance files, the
instances page by page, and the metrics against ground truth."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Response
from fastapi.responses import JSONResponse, StreamingResponse

from service.api_context import Ctx, Owner
from service.downloads import LABEL_MEDIA, RESULT_MEDIA, file_download, labels_text_stream
from service.instances_api import (
    DEFAULT_LIMIT,
    MAX_LIMIT,
    InstancePage,
    InstanceSort,
    instance_page,
    load_instances,
)
from service.job_access import finished_job, load_job, result_key
from service.openapi_docs import BINARY, LABELS_JSON, problems
from service.problems import Problem
from service.schemas import LabelFormat, ResultFormat, has_ground_truth, json_safe

router = APIRouter(prefix="/v1/jobs/{job_id}", tags=["results"])


@router.get(
    "/labels",
    response_class=Response,
    responses={
        200: {
            "description": "one int32 label per point (npy, json or csv)",
            "content": {
                "application/octet-stream": BINARY,
                "application/json": {"schema": LABELS_JSON},
                "text/csv": {"schema": {"type": "string"}},
            },
        },
        **problems(401, 404, 409, 422),
    },
)
def get_labels(job_id: str, owner: Owner, ctx: Ctx, format: LabelFormat = "npy") -> Response:
    """Return one int32 label per input point, in input order (-1 = not processed)."""
    record = finished_job(ctx, job_id, owner)
    key = result_key(record, "labels_npy", "labels")
    if format == "npy":
        return file_download(ctx.storage, key, LABEL_MEDIA["npy"], f"{job_id}-labels.npy")
    if not ctx.storage.exists(key):
        raise Problem(404, "result-missing", "Result not available", "the labels are gone")
    headers = {"Content-Disposition": f'attachment; filename="{job_id}-labels.{format}"'}
    return StreamingResponse(
        labels_text_stream(ctx.storage, key, format),
        media_type=LABEL_MEDIA[format],
        headers=headers,
    )


@router.get(
    "/result",
    response_class=Response,
    responses={
        200: {
            "description": "the labelled cloud (ply, las, laz) or the instance records "
            "(json, geojson, csv)",
            "content": {
                **{m: BINARY for m in sorted({RESULT_MEDIA[f] for f in ("ply", "las", "laz")})},
                "application/json": {"schema": {"type": "object"}},
                "application/geo+json": {"schema": {"type": "object"}},
                "text/csv": {"schema": {"type": "string"}},
            },
        },
        **problems(401, 404, 409, 422),
    },
)
def get_result(job_id: str, owner: Owner, ctx: Ctx, format: ResultFormat = "ply") -> Response:
    """Return the input cloud with an instance field and per-instance colours (ply, las,
    laz), or the per-instance geometry (json, geojson footprints, csv table)."""
    record = finished_job(ctx, job_id, owner)
    key = result_key(record, f"result_{format}", f"{format} result")
    return file_download(ctx.storage, key, RESULT_MEDIA[format], f"{job_id}-instances.{format}")


@router.get("/instances", response_model=InstancePage, responses=problems(401, 404, 409, 422))
def get_instances(
    job_id: str,
    owner: Owner,
    ctx: Ctx,
    min_points: Annotated[int, Query(ge=0, description="skip smaller instances")] = 0,
    limit: Annotated[int, Query(ge=1, le=MAX_LIMIT)] = DEFAULT_LIMIT,
    cursor: Annotated[str | None, Query(description="next_cursor of the last page")] = None,
    sort: Annotated[
        InstanceSort, Query(description="points, volume or height above the floor")
    ] = "points",
) -> JSONResponse:
    """Return one page of the job's instances as objects (boxes, axes, shape, ...),
    largest first by `sort` (ids ascending on ties)."""
    record = finished_job(ctx, job_id, owner)
    document = load_instances(ctx.storage, result_key(record, "result_json", "instances"))
    page = instance_page(
        document, job_id, sort=sort, min_points=min_points, limit=limit, cursor=cursor
    )
    return JSONResponse(page)


@router.get("/metrics", responses=problems(401, 404, 409))
def get_metrics(job_id: str, owner: Owner, ctx: Ctx) -> dict[str, Any]:
    """Return ARI, AMI, NMI, precision, recall, mIoU and instance statistics."""
    record = load_job(ctx, job_id, owner)
    if not has_ground_truth(record):
        raise Problem(
            404,
            "no-ground-truth",
            "No metrics without ground truth",
            "this job was submitted without ground truth; submit with a ground_truth "
            "file or ground_truth_field to get metrics",
        )
    record = finished_job(ctx, job_id, owner)
    metrics = record.metrics
    if not metrics:
        raise Problem(404, "result-missing", "Result not available", "no metrics recorded")
    return json_safe({"job_id": job_id, "instances": record.instances, **metrics})
