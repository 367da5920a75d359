"""Large jobs as a chord: split into tiles, one task per tile, a merge callback.

A job whose input has more points than `REGIONTX_TILE_ABOVE_POINTS` is not segmented by
its segment task. That task *splits* it instead (`split_job`): it streams the working set
from the input (model.large.streaming, memory bounded by the working set + one chunk), plans
overlapping xy tiles (`model.large.tiling.plan_for`, the tiling engine's plan: tiles no larger
than a learned method's own tile extent), stores the working set, the plan and each
tile's points in storage under `jobs/<id>/tiles/`, and dispatches
`chord(group(tile tasks), merge task)` on the `segment` queue, so every worker of the
deployment takes tiles. An input that reads point ranges (LAS, LAZ, PLY) and holds at least
two parts of `REGIONTX_SPLIT_PART_POINTS` is split by part tasks instead (`split_ranges`):
one task per point range and pass (`run_split_part`) reads its range: the strided sample
"auto" units and voxel sizes are decided on (pass "sample", its callback
`merge_split_sample` fixes the grid: units, voxel size, packing origin), the voxel sums
(pass "sums", `merge_split_sums` merges the centroids), the points nearest them (pass
"picks"; `finish_split` joins the picks into the working set, equal field by field to the
streamed one, and plans, stores and sends the tiles as a one-task split does). Each
callback sends the next pass's chord. A part that fails for good fails the job naming its
range.
The chord is the engine's third executor: each tile task
(`run_tile`) segments one tile through `model.large.tiling.run_tile` with the engine's
`tile_options` (no tile is tiled again) and stores its labels; the merge task
(`merge_job`) joins the tiles' instances (`merge_tile_labels`), streams the labels of every
input point once (labels.npy, the display sample and preview pictures, a ground-truth
field) and sends a second chord: one writer task per result part (`WRITE_PARTS`: result.ply,
result.las, result.laz, the instance table's files, the metrics), each streaming the input
on its own, so the deployment's workers write them side by side. Everything is staged under
the tile prefix; the writers' callback (`finish_written`) moves it to `jobs/<id>/` and
finishes the job through `worker.finish.succeed_job`, the success path whole jobs take too.
A writer that fails for good fails the job naming the part; a cancel stops the writers at
their next chunk. Either way the staged files go with the tile files.

Progress in the record: splitting 0-10 % (split by parts: the mean of the parts' fractions
over its passes, a hash), tiles 10-85 % (the size-weighted sum of the
per-tile fractions, kept in a Redis hash), merging and labels 85-90 %, writers 90-99 % (the
mean of their fractions, another hash), never lowered (`JobStore.raise_progress`).

A tile that fails for good (its retries spent, a hard time limit, a worker lost on every
attempt) records why in a Redis hash and fails the job naming every failed tile; the merge
task refuses to finish a job with a missing tile, so a job never ends `succeeded` with
holes.
"""

from __future__ import annotations

import io
import json
import logging
import tempfile
import time
from collections.abc import Callable
from contextlib import ExitStack, closing, suppress
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from service.jobs import FINAL_STATUSES, FinalStateError, JobNotFoundError
from worker.context import FinalHook, JobRecord, WorkerContext, method_kwargs
from worker.finish import (
    REDIS_ERRORS,
    RESULT_FORMATS,
    announce,
    error_for_exception,
    error_info,
    fail_job,
    finish,
    job_metrics,
    json_scalars,
    store_instances,
    succeed_job,
)
from worker.previews import SampleTap, store_previews

logger = logging.getLogger("regiontx.worker")

SPLIT_END = 0.10
TILES_END = 0.85
PROGRESS_INTERVAL_S = 0.5

# Called with (job id, number of tiles) to send the chord; returns nothing.
Dispatch = Callable[[str, int], None]
# Called with (job id, split pass: "sums" or "picks", number of parts) to send the chord of
# that pass's part tasks; returns nothing.
DispatchSplit = Callable[[str, str, int], None]


def tiles_prefix(job_id: str) -> str:
    """Return the storage prefix of a job's tile files."""
    return f"jobs/{job_id}/tiles"


def _redis_key(job_id: str, what: str) -> str:
    return f"regiontx:tiles:{job_id}:{what}"


def _put_npz(ctx: WorkerContext, key: str, **arrays: np.ndarray) -> None:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    ctx.storage.put_bytes(key, buffer.getvalue())


def _load_npz(ctx: WorkerContext, key: str) -> dict[str, np.ndarray]:
    with closing(ctx.storage.open_read(key)) as handle, np.load(io.BytesIO(handle.read())) as data:
        return {name: data[name] for name in data.files}


def _tile_key(job_id: str, index: int, what: str) -> str:
    return f"{tiles_prefix(job_id)}/{what}-{index:05d}.npy"


def _put_npy(ctx: WorkerContext, key: str, values: np.ndarray) -> None:
    buffer = io.BytesIO()
    np.save(buffer, values)
    ctx.storage.put_bytes(key, buffer.getvalue())


def _load_npy(ctx: WorkerContext, key: str) -> np.ndarray:
    with closing(ctx.storage.open_read(key)) as handle:
        return np.load(io.BytesIO(handle.read()))


# ----------------------------------------------------------------------------- split


def is_large(ctx: WorkerContext, record: JobRecord) -> bool:
    """Return whether the job's input is above the tiling threshold (by its header count)."""
    above = ctx.settings.tile_above_points
    points = int((record.input or {}).get("points") or 0)
    return above > 0 and points > above


def _working_set_in_metres(
    path: Path,
    method: str,
    kwargs: dict[str, Any],
    fmt: str | None,
    progress: Any,
    keep_intensity: bool = False,
) -> tuple[Any, float, Any, np.ndarray]:
    """Return (the input's CoordinateUnits, the voxel size in metres, the streamed working
    set at the voxel the tiles carry, its points in metres). The units are decided once on
    the whole file (and taken out of `kwargs`): the working set's grid is in the file's
    units, the tiles' points in metres."""
    from model.geometry.coordinate_units import in_metres
    from model.large.streaming import stream_working_set, streamed_carry, streamed_units_and_voxel

    units, voxel_size = streamed_units_and_voxel(
        path, method, kwargs.pop("coordinate_units", None), kwargs.get("voxel_size"), format=fmt
    )
    intensity = "grey" if keep_intensity else None
    working = stream_working_set(
        path,
        streamed_carry(path, method, voxel_size, kwargs, fmt, intensity) / units.factor,
        format=fmt,
        progress=progress,
        keep_intensity=keep_intensity,
    )
    return units, voxel_size, working, in_metres(working.xyz, units)


def _store_split(
    ctx: WorkerContext,
    job_id: str,
    working: Any,
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    tiles: list[Any],
) -> None:
    """Store the working set's voxel tables, the tile plan and each tile's points (`xyz`, in
    metres) and rgb (the working set's colours, or the grey of its intensity)."""
    from model.large.tiling import save_plan

    _put_npz(
        ctx,
        f"{tiles_prefix(job_id)}/working.npz",
        voxel_size=np.float64(working.voxel_size),
        origin=working.origin,
        keys=working.keys,
        counts=working.counts,
        points=np.int64(working.points),
        invalid_points=np.int64(working.invalid_points),
        low=working.low,
        high=working.high,
    )
    with tempfile.TemporaryDirectory(dir=_tmp(ctx)) as tmp:
        plan_path = Path(tmp) / "plan.npz"
        save_plan(plan_path, tiles, len(working))
        ctx.storage.put_file(f"{tiles_prefix(job_id)}/plan.npz", plan_path, move=True)
    for tile in tiles:
        _put_npy(ctx, _tile_key(job_id, tile.index, "xyz"), xyz[tile.points])
        if rgb is not None:
            _put_npy(ctx, _tile_key(job_id, tile.index, "rgb"), rgb[tile.points])


def split_job(
    ctx: WorkerContext,
    job_id: str,
    record: JobRecord,
    on_final: FinalHook | None,
    dispatch: Dispatch,
    dispatch_split: DispatchSplit | None = None,
) -> str:
    """Stream the working set, store it with the tile plan and tile inputs, send the chord.

    With `dispatch_split`, an input that reads ranges and holds at least two parts of
    REGIONTX_SPLIT_PART_POINTS is split by part tasks side by side instead (`split_ranges`,
    `start_split_parts`): this task only fixes the grid and sends the first pass's chord.
    Returns "running" once a chord is sent (its tasks finish the job), else the final
    status the job reached here (canceled, failed).
    """
    from model.methods import tile_method

    try:
        summary = record.input or {}
        method, kwargs = method_kwargs(ctx, record.params or {})
        intensity = kwargs.pop("intensity", None)  # becomes the tiles' rgb, here
        tiled_method = tile_method(method)  # an unknown method fails before the input is read
        progress = _streaming_progress(
            ctx,
            job_id,
            lambda done, total: SPLIT_END * done / max(2 * (total or done), 1),
            lambda current: bool(current.cancel_requested) or current.status in FINAL_STATUSES,
            "reading",
        )
        with ctx.storage.local_path(summary["key"]) as path:
            ranges = split_ranges(ctx, record, path) if dispatch_split is not None else []
            if ranges and dispatch_split is not None:
                start_split_parts(ctx, job_id, path, record, ranges, dispatch_split)
                return "running"
            units, voxel_size, working, xyz = _working_set_in_metres(
                path, method, kwargs, summary.get("format"), progress, intensity == "grey"
            )
        n_tiles = _plan_and_send(
            ctx,
            job_id,
            tiled_method,
            (units, voxel_size),
            working,
            xyz,
            intensity,
            kwargs,
            dispatch,
        )
    except REDIS_ERRORS:
        raise  # Redis is down, not the job: the task waits for it and splits the job again
    except Exception as exc:  # SegmentationCancelled included
        return _end_early(ctx, job_id, on_final, exc, "splitting")
    logger.info("job %s: %d tiles sent", job_id, n_tiles)
    return "running"


def _plan_and_send(
    ctx: WorkerContext,
    job_id: str,
    tiled_method: Any,
    grid: tuple[Any, float],
    working: Any,
    xyz: np.ndarray,
    intensity: str | None,
    kwargs: dict[str, Any],
    dispatch: Dispatch,
    extra: dict[str, Any] | None = None,
) -> int:
    """Plan the tiles of `working` for `tiled_method` (its points `xyz` in metres; `grid`:
    the input's CoordinateUnits and the voxel size in metres), store them, record the tiling
    (with `extra`) and send the tile chord; returns the number of tiles.
    SegmentationCancelled when a cancel was asked meanwhile, ValueError when there is
    nothing to tile."""
    from model.large.streaming import working_rgb
    from model.large.tiling import plan_for
    from model.methods import SegmentationCancelled

    store = ctx.store
    units, voxel_size = grid
    rgb = working_rgb(working, intensity)
    # the engine's plan: tiles no larger than a learned method's own tile extent
    plan = plan_for(
        xyz,
        tiled_method,
        ctx.settings.tile_size,
        ctx.settings.tile_overlap,
        {**kwargs, "voxel_size": voxel_size},
    )
    tiles = plan.tiles
    _store_split(ctx, job_id, working, xyz, rgb, tiles)
    pipe = store.redis.pipeline()
    for what in ("progress", "errors", "attempts"):
        pipe.delete(_redis_key(job_id, what))
    pipe.execute()
    current = store.update(
        job_id,
        stage="segmenting",
        progress=SPLIT_END,
        tiling={
            "tiles": len(tiles),
            "tile_points": [len(t) for t in tiles],
            "working_points": len(working),
            "voxel_size": voxel_size,
            "tile_size": plan.tile_size,
            "overlap": plan.overlap,
            **({"intensity_as_grey": True} if rgb is not working.rgb else {}),
            **units.stats(),
            **(extra or {}),
        },
    )
    if current.cancel_requested:
        raise SegmentationCancelled("canceled before the tiles were sent")
    if not tiles:
        raise ValueError("the input has no finite points to tile")
    # Sent with fixed task ids (worker.tasks.dispatch_tiles): when Redis goes away before
    # `dispatched` is recorded, the job is split and sent again, and Celery's chord counts
    # each tile once however often it ran.
    dispatch(job_id, len(tiles))
    store.update(job_id, tiling={**(current.tiling or {}), "dispatched": True})
    return len(tiles)


# ----------------------------------------------------------------------------- split parts

# At most this many part tasks per pass of a split side by side.
SPLIT_MAX_PARTS = 32
# The passes of a split by parts (model.large.streaming): the strided sample (only for "auto"
# units or voxel size), the voxel sums, the nearest points; each one's part tasks share an
# equal slice of the split's 0-10 % of progress.
SPLIT_PASSES = ("sample", "sums", "picks")


def split_ranges(ctx: WorkerContext, record: JobRecord, path: Path) -> list[list[int | None]]:
    """Return the point ranges [start, stop) (the last one's stop None: to the end) of a
    split by part tasks, or [] for a split in one task: an input of fewer than two parts of
    REGIONTX_SPLIT_PART_POINTS, or one whose format reads no ranges (`reads_ranges`).
    Parts of at least a read chunk start on chunk boundaries (no chunk is cut)."""
    from model.io import reads_ranges
    from model.large.streaming import DEFAULT_CHUNK_POINTS

    part = ctx.settings.split_part_points
    points = int((record.input or {}).get("points") or 0)
    if part <= 0 or points < 2 * part:
        return []
    size = -(-points // min(-(-points // part), SPLIT_MAX_PARTS))
    if size >= DEFAULT_CHUNK_POINTS:
        size = -(-size // DEFAULT_CHUNK_POINTS) * DEFAULT_CHUNK_POINTS
    starts = list(range(0, points, size))
    if len(starts) < 2 or not reads_ranges(path, (record.input or {}).get("format")):
        return []
    return [[a, b] for a, b in zip(starts, [*starts[1:], None], strict=True)]


def _split_key(job_id: str, name: str) -> str:
    """Return where the split by parts keeps `name` (under the job's tile prefix)."""
    return f"{tiles_prefix(job_id)}/split/{name}"


def _split_part_key(job_id: str, stage: str, index: int) -> str:
    return _split_key(job_id, f"{stage}-{index:03d}.npz")


def start_split_parts(
    ctx: WorkerContext,
    job_id: str,
    path: Path,
    record: JobRecord,
    ranges: list[list[int | None]],
    dispatch_split: DispatchSplit,
) -> None:
    """Store the part ranges and send the split's first pass: the strided sample that
    "auto" units or voxel size are decided on (pass "sample"), else the voxel sums on the
    grid fixed here (`_send_sums`). SegmentationCancelled when a cancel was asked."""
    from model.io import inspect_point_cloud
    from model.large.streaming import needs_sample, sample_stride, units_and_voxel
    from model.methods import SegmentationCancelled

    summary = record.input or {}
    method, kwargs = method_kwargs(ctx, record.params or {})
    units, voxel_size = kwargs.get("coordinate_units"), kwargs.get("voxel_size")
    meta: dict[str, Any] = {"ranges": ranges, "keep_intensity": kwargs.get("intensity") == "grey"}
    pipe = ctx.store.redis.pipeline()
    for what in ("progress", "errors", "attempts", "splitting"):
        pipe.delete(_redis_key(job_id, what))
    pipe.execute()
    current = ctx.store.update(job_id, tiling={"split_parts": len(ranges)})
    if current.cancel_requested:
        raise SegmentationCancelled("canceled before the split's parts were sent")
    if needs_sample(method, units, voxel_size):
        total = inspect_point_cloud(path, summary.get("format")).points
        meta.update(passes=list(SPLIT_PASSES), stride=sample_stride(total), total=total)
        _put_json(ctx, _split_key(job_id, "meta.json"), meta)
        # Fixed task ids (worker.tasks.dispatch_split): a split sent again after Redis was
        # lost is the same chord; a part already stored returns at once.
        dispatch_split(job_id, "sample", len(ranges))
    else:
        meta["passes"] = list(SPLIT_PASSES[1:])
        found = units_and_voxel(method, units, voxel_size)
        found = _carried(method, kwargs, found, path, summary.get("format"))
        _send_sums(ctx, job_id, meta, path, summary.get("format"), found, dispatch_split)
    ctx.store.update(job_id, tiling={**(current.tiling or {}), "split_dispatched": True})
    logger.info("job %s: split into %d parts side by side", job_id, len(ranges))


def _carried(
    method: str, kwargs: dict[str, Any], found: tuple[Any, float], path: Path, fmt: str | None
) -> tuple[Any, ...]:
    """Return (the coordinate units, the voxel size in metres, the voxel size the tiles
    carry the cloud at) for `method` with the job's `kwargs` and the units and voxel size
    `found`, the carried size as `_working_set_in_metres` takes it (`streamed_carry`)."""
    from model.large.streaming import streamed_carry

    units, voxel_size = found
    carried = streamed_carry(path, method, voxel_size, kwargs, fmt, kwargs.get("intensity"))
    return units, voxel_size, carried


def _send_sums(
    ctx: WorkerContext,
    job_id: str,
    meta: dict[str, Any],
    path: Path,
    fmt: str | None,
    found: tuple[Any, ...],
    dispatch_split: DispatchSplit,
) -> None:
    """Fix the split's grid in `meta` (`found`: the coordinate units, the voxel size in
    metres and the carried one, `_carried`; the packing origin the whole stream would
    take), store it and send the voxel sums' part tasks."""
    from model.large.streaming import stream_origin

    units, voxel_size, carried = found
    grid = carried / units.factor  # the working set's grid is in the file's units
    meta.update(
        voxel_size=voxel_size,
        grid=grid,
        origin=stream_origin(path, grid, format=fmt).tolist(),
        units=[units.name, units.factor, units.source],
    )
    _put_json(ctx, _split_key(job_id, "meta.json"), meta)
    dispatch_split(job_id, "sums", len(meta["ranges"]))


def split_part_done(ctx: WorkerContext, job_id: str, stage: str, index: int) -> bool:
    """Return whether part `index` of split pass `stage` of job `job_id` is stored."""
    return ctx.storage.exists(_split_part_key(job_id, stage, index))


def count_split_attempt(ctx: WorkerContext, job_id: str, stage: str, index: int) -> int:
    """Count one more start of part `index` of split pass `stage`; returns the starts so far."""
    key = _redis_key(job_id, "attempts")
    attempts = int(ctx.store.redis.hincrby(key, f"split-{stage}-{index}", 1))
    ctx.store.redis.expire(key, ctx.settings.result_ttl)
    return attempts


def run_split_part(
    ctx: WorkerContext, job_id: str, stage: str, index: int, on_final: FinalHook | None = None
) -> str:
    """Read part `index` of split pass `stage` ("sample": the strided sample of its point
    range, "sums": its voxel sums, "picks": its points nearest the merged centroids) and
    store it; returns "done" or
    "skipped" (the job ended or was canceled). Raises the reader's exception (the task
    retries it or fails the job, `fail_splitting`)."""
    from model.large.streaming import (
        VoxelCentroids,
        nearest_of_range,
        sample_of_range,
        voxel_sums_of_range,
    )
    from model.methods import SegmentationCancelled

    record = ctx.store.get(job_id)
    if record is None or record.status in FINAL_STATUSES or record.cancel_requested:
        _stop_if_ended(ctx, job_id, record, on_final)
        return "skipped"
    if split_part_done(ctx, job_id, stage, index):
        return "done"
    meta = _load_json(ctx, _split_key(job_id, "meta.json"))
    start, stop = meta["ranges"][index]
    summary = record.input or {}
    size = (int(summary.get("points") or 0) if stop is None else stop) - start
    slices = len(meta["ranges"]) * len(meta["passes"])
    progress = _split_progress(ctx, job_id, stage, index, slices, size)
    try:
        with ctx.storage.local_path(summary["key"]) as path:
            if stage == "sample":
                sample = sample_of_range(
                    path, meta["stride"], start, stop, format=summary.get("format"),
                    progress=progress,
                )  # fmt: skip
                part: Any = PointSample(start, sample)
            elif stage == "sums":
                origin = np.asarray(meta["origin"], dtype=np.int64)
                part = voxel_sums_of_range(
                    path, meta["grid"], origin, start, stop, format=summary.get("format"),
                    progress=progress, keep_intensity=meta["keep_intensity"],
                )  # fmt: skip
            else:
                grid = VoxelCentroids.from_arrays(_load_npz(ctx, _split_key(job_id, "grid.npz")))
                part = nearest_of_range(
                    path, grid, start, stop, format=summary.get("format"), progress=progress
                )
        _put_npz(ctx, _split_part_key(job_id, stage, index), **part.arrays())
        progress(1, 1, force=True)
    except SegmentationCancelled:
        _stop_if_ended(ctx, job_id, ctx.store.get(job_id), on_final)
        return "skipped"
    current = ctx.store.get(job_id)
    if current is None or current.status in FINAL_STATUSES:
        _cleanup(ctx, job_id)  # ended meanwhile (a sibling failed): keep none of this part
        return "skipped"
    return "done"


def _split_progress(
    ctx: WorkerContext, job_id: str, stage: str, index: int, slices: int, size: int
) -> Callable[..., None]:
    """Return the streaming progress `(done, total, force=False)` of a split part of `size`
    points (`total` is ignored; `force`: the part is done): its fraction goes to the job's
    `splitting` hash, the job's progress (0..SPLIT_END over the `slices` parts of every
    pass) only ever rises; raises SegmentationCancelled when the job was canceled or ended
    meanwhile."""
    from model.methods import SegmentationCancelled

    key = _redis_key(job_id, "splitting")
    last = [0.0]

    def progress(done: int, total: int | None, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - last[0] < PROGRESS_INTERVAL_S:
            return
        last[0] = now
        fraction = 1.0 if force else min(max(done / max(size, 1), 0.0), 1.0)
        ctx.store.redis.hset(key, f"{stage}-{index}", f"{fraction:.4f}")
        ctx.store.redis.expire(key, ctx.settings.result_ttl)
        done_parts = sum(float(v) for v in ctx.store.redis.hgetall(key).values())
        share = min(done_parts / max(slices, 1), 1.0)
        current = ctx.store.raise_progress(job_id, round(SPLIT_END * share, 4))
        if current.cancel_requested or current.status in FINAL_STATUSES:
            raise SegmentationCancelled(f"canceled while reading split part {index}")

    return progress


def splitting_error(stage: str, index: int, ranges: list[Any], reason: str) -> dict[str, str]:
    """Return the job `error` of a split part that could not be read."""
    which = {"sample": "the sample", "sums": "the voxel sums"}.get(stage, "the nearest points")
    start, stop = ranges[index] if 0 <= index < len(ranges) else (None, None)
    points = f"points {start:,} to {'the end' if stop is None else f'{stop:,}'}"
    return error_info(
        "segmentation-failed",
        "Splitting the input failed",
        f"part {index + 1} of {len(ranges)} ({points}) could not be read for {which}: {reason}",
    )


def fail_splitting(
    ctx: WorkerContext,
    job_id: str,
    stage: str,
    index: int,
    reason: str,
    on_final: FinalHook | None,
) -> str:
    """Fail the job because part `index` of split pass `stage` failed for good, remove its
    tile files; returns the job's status."""
    logger.error("job %s: split part %s-%d failed for good: %s", job_id, stage, index, reason)
    try:
        ranges = _load_json(ctx, _split_key(job_id, "meta.json"))["ranges"]
    except Exception:  # the meta file is gone (cleaned up meanwhile): name the part alone
        ranges = []
    if 0 <= index < len(ranges):
        error = splitting_error(stage, index, ranges, reason)
    else:
        error = error_info(
            "segmentation-failed",
            "Splitting the input failed",
            f"a part of the split could not be read: {reason}",
        )
    final = fail_job(ctx, job_id, error, on_final)
    _cleanup(ctx, job_id)
    return "failed" if final is None else str(final.status)


def _missing_split_part(ctx: WorkerContext, job_id: str, stage: str, parts: int) -> int | None:
    """Return the first part of split pass `stage` that is not stored, None if all are."""
    return next((i for i in range(parts) if not split_part_done(ctx, job_id, stage, i)), None)


@dataclass
class PointSample:
    """The strided sample of a split part's point range (pass "sample")."""

    start: int
    xyz: np.ndarray

    def arrays(self) -> dict[str, np.ndarray]:
        """Return the fields as numpy arrays (for np.savez)."""
        return {"start": np.int64(self.start), "xyz": self.xyz}


def _after_split_pass(
    ctx: WorkerContext,
    job_id: str,
    stage: str,
    on_final: FinalHook | None,
    then: Callable[[JobRecord, dict[str, Any], int], str],
    done: Callable[[JobRecord], bool] | None = None,
) -> str:
    """Return the status of the chord callback of the split's pass `stage`: the job's final
    status when it has ended, or fails here because a part of `stage` is missing (named);
    "running" when `done(record)` says an earlier run of it finished its work; else what
    `then(record, meta, parts)` returns. An error in it ends the job; a Redis loss is
    raised, so the task waits for Redis and runs the callback again."""
    record = ctx.store.get(job_id)
    stopped = _stop_if_ended(ctx, job_id, record, on_final)
    if stopped is not None:
        return stopped
    if done is not None and done(record):
        return "running"
    try:
        meta = _load_json(ctx, _split_key(job_id, "meta.json"))
        parts = len(meta["ranges"])
        missing = _missing_split_part(ctx, job_id, stage, parts)
        if missing is not None:
            reason = "its task ended without it"
            return fail_splitting(ctx, job_id, stage, missing, reason, on_final)
        return then(record, meta, parts)
    except REDIS_ERRORS:
        raise
    except Exception as exc:  # SegmentationCancelled included
        return _end_early(ctx, job_id, on_final, exc, "splitting")


def merge_split_sample(
    ctx: WorkerContext,
    job_id: str,
    on_final: FinalHook | None = None,
    dispatch_split: DispatchSplit | None = None,
) -> str:
    """Chord callback of the split's sample pass: decide the input's coordinate units and
    voxel size on the parts' samples joined (`file_sample`'s sample), fix the grid and send
    the voxel sums' part tasks; returns "running" once sent, else the job's final status."""
    from model.large.streaming import StreamingError, units_and_voxel

    def then(record: JobRecord, meta: dict[str, Any], parts: int) -> str:
        sample = np.concatenate(
            [_load_npz(ctx, _split_part_key(job_id, "sample", i))["xyz"] for i in range(parts)]
        )
        summary = record.input or {}
        if not len(sample):
            name = summary.get("filename", "the input")
            raise StreamingError(f"{name}: no point has finite coordinates")
        method, kwargs = method_kwargs(ctx, record.params or {})
        found = units_and_voxel(
            method, kwargs.get("coordinate_units"), kwargs.get("voxel_size"), sample,
            meta["total"],
        )  # fmt: skip
        if dispatch_split is None:
            raise RuntimeError("no way to send the split's part tasks was given")
        with ctx.storage.local_path(summary["key"]) as path:
            found = _carried(method, kwargs, found, path, summary.get("format"))
            _send_sums(ctx, job_id, meta, path, summary.get("format"), found, dispatch_split)
        return "running"

    return _after_split_pass(ctx, job_id, "sample", on_final, then)


def merge_split_sums(
    ctx: WorkerContext,
    job_id: str,
    on_final: FinalHook | None = None,
    dispatch_split: DispatchSplit | None = None,
) -> str:
    """Chord callback of the split's first pass: merge the parts' voxel sums into the
    centroids, store them and send the second pass's part tasks; returns "running" once
    they are sent, else the job's final status. A missing part fails the job naming it."""
    from model.large.streaming import VoxelSums, merge_voxel_sums

    def then(record: JobRecord, meta: dict[str, Any], parts: int) -> str:
        grid_key = _split_key(job_id, "grid.npz")
        if not ctx.storage.exists(grid_key):  # merged by an earlier run (Redis was lost)
            sums = (  # one part at a time, in file order
                VoxelSums.from_arrays(_load_npz(ctx, _split_part_key(job_id, "sums", i)))
                for i in range(parts)
            )
            origin = np.asarray(meta["origin"], dtype=np.int64)
            name = (record.input or {}).get("filename", "the input")
            grid = merge_voxel_sums(sums, meta["grid"], origin, name)
            _put_npz(ctx, grid_key, **grid.arrays())
        if dispatch_split is None:
            raise RuntimeError("no way to send the split's part tasks was given")
        dispatch_split(job_id, "picks", parts)
        return "running"

    return _after_split_pass(ctx, job_id, "sums", on_final, then)


def finish_split(
    ctx: WorkerContext,
    job_id: str,
    on_final: FinalHook | None = None,
    dispatch: Dispatch | None = None,
) -> str:
    """Chord callback of the split's second pass: the working set from the parts' picks,
    then the tiles planned, stored and sent as a one-task split sends them; returns
    "running" once they are sent, else the job's final status."""
    from model.geometry.coordinate_units import CoordinateUnits, in_metres
    from model.large.streaming import VoxelCentroids, VoxelPicks, working_set_from_parts
    from model.methods import tile_method

    def then(record: JobRecord, meta: dict[str, Any], parts: int) -> str:
        grid = VoxelCentroids.from_arrays(_load_npz(ctx, _split_key(job_id, "grid.npz")))
        picks = [
            VoxelPicks.from_arrays(_load_npz(ctx, _split_part_key(job_id, "picks", i)))
            for i in range(parts)
        ]
        working = working_set_from_parts(
            grid, picks, (record.input or {}).get("filename", "the input")
        )
        del picks, grid
        method, kwargs = method_kwargs(ctx, record.params or {})
        intensity = kwargs.pop("intensity", None)
        kwargs.pop("coordinate_units", None)  # decided for the whole file: in `meta`
        units = CoordinateUnits(*meta["units"])
        if dispatch is None:
            raise RuntimeError("no way to send the tile tasks was given")
        n_tiles = _plan_and_send(
            ctx, job_id, tile_method(method), (units, float(meta["voxel_size"])), working,
            in_metres(working.xyz, units), intensity, kwargs, dispatch,
            extra={"split_parts": parts},
        )  # fmt: skip
        # kept until the tiles are sent: a run again after Redis was lost reads them again
        ctx.storage.delete_prefix(_split_key(job_id, "").rstrip("/"))
        logger.info("job %s: split by %d parts, %d tiles sent", job_id, parts, n_tiles)
        return "running"

    def sent(record: JobRecord) -> bool:  # run again after Redis was lost: tiles were sent
        return bool((record.tiling or {}).get("dispatched"))

    return _after_split_pass(ctx, job_id, "picks", on_final, then, done=sent)


def _tmp(ctx: WorkerContext) -> Path:
    ctx.settings.tmp_dir.mkdir(parents=True, exist_ok=True)
    return ctx.settings.tmp_dir


def _cleanup(ctx: WorkerContext, job_id: str) -> None:
    """Remove a job's tile files and tile hashes (after it finished, whichever way)."""
    try:
        ctx.storage.delete_prefix(tiles_prefix(job_id))
        hashes = ("progress", "attempts", "writing", "splitting")
        keys = (_redis_key(job_id, w) for w in hashes)
        ctx.store.redis.delete(*keys)
    except Exception:  # cleanup must never change a job's outcome
        logger.exception("could not clean up the tiles of job %s", job_id)


# ----------------------------------------------------------------------------- tiles


class TileCanceled(Exception):  # noqa: N818 (it is not an error)
    """Raised inside a tile when the job was canceled or finished meanwhile."""


def _job_progress(ctx: WorkerContext, job_id: str, sizes: list[int]) -> float:
    """Return the job's progress from the per-tile fractions (size-weighted)."""
    raw = ctx.store.redis.hgetall(_redis_key(job_id, "progress"))
    fractions = np.zeros(len(sizes))
    for key, value in raw.items():
        index = int(key)
        if 0 <= index < len(sizes):
            fractions[index] = float(value)
    weights = np.asarray(sizes, dtype=np.float64)
    done = float((weights * fractions).sum() / max(weights.sum(), 1.0))
    return SPLIT_END + (TILES_END - SPLIT_END) * done


def _report_tile(
    ctx: WorkerContext, job_id: str, index: int, fraction: float, sizes: list[int]
) -> bool:
    """Store tile `index`'s fraction, update the job's progress; returns True to stop."""
    ctx.store.redis.hset(_redis_key(job_id, "progress"), str(index), f"{fraction:.4f}")
    ctx.store.redis.expire(_redis_key(job_id, "progress"), ctx.settings.result_ttl)
    try:
        # tiles report side by side: the job's progress only rises
        record = ctx.store.raise_progress(job_id, round(_job_progress(ctx, job_id, sizes), 4))
    except JobNotFoundError:
        return True
    return bool(record.cancel_requested) or record.status in FINAL_STATUSES


def count_tile_attempt(ctx: WorkerContext, job_id: str, index: int) -> int:
    """Count one more start of tile `index`; returns the number of starts so far."""
    key = _redis_key(job_id, "attempts")
    attempts = int(ctx.store.redis.hincrby(key, str(index), 1))
    ctx.store.redis.expire(key, ctx.settings.result_ttl)
    return attempts


def tile_done(ctx: WorkerContext, job_id: str, index: int) -> bool:
    """Return whether tile `index` of job `job_id` has its labels stored (ran to the end)."""
    return ctx.storage.exists(_tile_key(job_id, index, "labels"))


def run_tile(ctx: WorkerContext, job_id: str, index: int, on_final: FinalHook | None = None) -> str:
    """Segment tile `index` of job `job_id` and store its labels; returns "done"/"skipped".

    Raises the method's exception when the tile fails (the task retries it); a canceled
    job cancels the tile ("skipped").
    """
    from model.large.tiling import run_tile as run_one_tile
    from model.large.tiling import tile_options
    from model.methods import SegmentationCancelled, tile_method

    record = ctx.store.get(job_id)
    if record is None or record.status in FINAL_STATUSES:
        return "skipped"
    if record.cancel_requested:
        finish(ctx, job_id, on_final, status="canceled", stage="done")
        return "skipped"
    tiling = record.tiling or {}
    sizes = list(tiling.get("tile_points") or [])
    method, kwargs = method_kwargs(ctx, record.params or {})
    kwargs.pop("intensity", None)  # split_job stored the tile's rgb with it applied
    tiled_method = tile_method(method)
    kwargs.pop("coordinate_units", None)  # decided by split_job: the tile's points are metres
    kwargs = tile_options(tiled_method, {**kwargs, "voxel_size": float(tiling["voxel_size"])})
    xyz = _load_npy(ctx, _tile_key(job_id, index, "xyz"))
    rgb_key = _tile_key(job_id, index, "rgb")
    rgb = _load_npy(ctx, rgb_key) if ctx.storage.exists(rgb_key) else None
    last = [0.0]

    def progress(fraction: float, info: dict | None = None) -> bool:
        now = time.monotonic()
        if now - last[0] < PROGRESS_INTERVAL_S:
            return False
        last[0] = now
        return _report_tile(ctx, job_id, index, min(max(float(fraction), 0.0), 1.0), sizes)

    try:
        # The tile holds working points on the streamed voxel grid of the whole input: it is
        # segmented where it lies (the engine's run_tile), so every tile keeps that one grid.
        result = run_one_tile(tiled_method, xyz, rgb, {**kwargs, "progress": progress})
    except SegmentationCancelled:
        _cancel_if_requested(ctx, job_id, on_final)
        return "skipped"
    labels = np.asarray(result.labels, dtype=np.int32)
    if labels.shape != (len(xyz),):
        raise ValueError(f"tile {index}: the method returned {len(labels)} labels for {len(xyz)}")
    _put_npy(ctx, _tile_key(job_id, index, "labels"), labels)
    if _report_tile(ctx, job_id, index, 1.0, sizes):
        _cancel_if_requested(ctx, job_id, on_final)
    return "done"


def _cancel_if_requested(ctx: WorkerContext, job_id: str, on_final: FinalHook | None) -> None:
    record = ctx.store.get(job_id)
    if record is not None and record.cancel_requested:
        finish(ctx, job_id, on_final, status="canceled", stage="done")


def record_tile_failure(
    ctx: WorkerContext, job_id: str, index: int, reason: str, on_final: FinalHook | None
) -> JobRecord | None:
    """Note that tile `index` failed for good and fail the job naming every failed tile."""
    key = _redis_key(job_id, "errors")
    ctx.store.redis.hset(key, str(index), reason[:2000])
    ctx.store.redis.expire(key, ctx.settings.result_ttl)
    return fail_for_tiles(ctx, job_id, on_final)


def failed_tiles(ctx: WorkerContext, job_id: str) -> dict[int, str]:
    """Return {tile index: why it failed} for the tiles of job `job_id` that failed for good."""
    raw = ctx.store.redis.hgetall(_redis_key(job_id, "errors"))
    return {int(k): (v.decode() if isinstance(v, bytes) else str(v)) for k, v in raw.items()}


def tiles_error(failures: dict[int, str]) -> dict[str, str]:
    """Return the job `error` naming the failed tiles (indices and reasons)."""
    if not failures:
        return error_info(
            "segmentation-failed",
            "Tiles failed",
            "a tile task failed for good (no reason was recorded)",
        )
    indices = sorted(failures)
    reasons = "; ".join(f"tile {i}: {failures[i]}" for i in indices)
    return error_info(
        "segmentation-failed",
        "Tiles failed",
        f"{len(indices)} tile(s) failed ({', '.join(map(str, indices))}): {reasons}",
    )


def fail_for_tiles(
    ctx: WorkerContext, job_id: str, on_final: FinalHook | None, wait_s: float = 0.0
) -> JobRecord | None:
    """Fail the job with the recorded tile failures (or update the list if already failed).

    `wait_s`: how long to wait for a failure to be recorded (the chord's error callback may
    run before the failing tile's own handler).
    """
    deadline = time.monotonic() + wait_s
    failures = failed_tiles(ctx, job_id)
    while not failures and time.monotonic() < deadline:
        time.sleep(0.2)
        failures = failed_tiles(ctx, job_id)
    error = tiles_error(failures)
    record = ctx.store.get(job_id)
    if record is None:
        return None
    tiling = {**(record.tiling or {}), "failed_tiles": sorted(failures)}
    if record.status == "failed" and (record.tiling or {}).get("failed_tiles"):
        return ctx.store.update(job_id, error=error, tiling=tiling)  # another tile failed too
    if record.status in FINAL_STATUSES:
        return record
    with suppress(FinalStateError, JobNotFoundError):
        ctx.store.update(job_id, tiling=tiling)
    final = fail_job(ctx, job_id, error, on_final)
    _cleanup(ctx, job_id)
    return final


# ----------------------------------------------------------------------------- merge


# Result parts written side by side after the merge, one task each (worker.tasks
# dispatch_writing): the labelled clouds, the instance table's files, the metrics. Sent
# longest first (at 32M points, one process: LAZ 17 s, metrics 16 s, LAS 9 s, table 8 s,
# PLY 4 s), so two workers end about together.
WRITE_PARTS = ("laz", "metrics", "las", "table", "ply")
# Called with (job id, part names) to send the chord of writer tasks; returns nothing.
DispatchWriting = Callable[[str, list[str]], None]


def _out_key(job_id: str, name: str) -> str:
    """Return where a result waits (under the tile prefix) until the job succeeds."""
    return f"{tiles_prefix(job_id)}/out/{name}"


def _ground_truth_key(job_id: str) -> str:
    return f"{tiles_prefix(job_id)}/ground_truth.npy"


def _part_key(job_id: str, part: str) -> str:
    return f"{tiles_prefix(job_id)}/parts/{part}.json"


def _put_json(ctx: WorkerContext, key: str, value: Any) -> None:
    def plain(item: Any) -> Any:  # numpy scalars and arrays in stats, metrics, summaries
        return item.tolist() if isinstance(item, np.ndarray | np.generic) else str(item)

    ctx.storage.put_bytes(key, json.dumps(value, default=plain).encode())


def _load_json(ctx: WorkerContext, key: str) -> Any:
    with closing(ctx.storage.open_read(key)) as handle:
        return json.loads(handle.read())


def merge_job(
    ctx: WorkerContext,
    job_id: str,
    on_final: FinalHook | None = None,
    dispatch_writing: DispatchWriting | None = None,
) -> str:
    """Merge the tiles of job `job_id`, write its labels and send the writer tasks
    (`dispatch_writing`, one per WRITE_PARTS part); returns "running" once they are sent,
    else the job's final status."""
    record = ctx.store.get(job_id)
    stopped = _stop_if_ended(ctx, job_id, record, on_final)
    if stopped is not None:
        return stopped
    started = time.time()
    try:
        failed = _fail_for_missing_tiles(ctx, job_id, record, on_final)
        if failed is not None:
            return failed
        ctx.store.update(job_id, stage="writing")
        ctx.store.raise_progress(job_id, TILES_END)
        with tempfile.TemporaryDirectory(dir=_tmp(ctx)) as tmp:
            _write_labels(ctx, job_id, record, Path(tmp), started)
        stopped = _stop_if_ended(ctx, job_id, ctx.store.get(job_id), on_final)
        if stopped is not None:
            return stopped
        if dispatch_writing is None:
            raise RuntimeError("no way to send the writer tasks was given")
        # Fixed task ids (worker.tasks.dispatch_writing): a merge run again after Redis was
        # lost sends the same chord; a part already written returns at once.
        dispatch_writing(job_id, list(WRITE_PARTS))
    except REDIS_ERRORS:
        raise  # Redis is down, not the job: the task waits for it and merges again
    except Exception as exc:  # SegmentationCancelled included
        return _end_early(ctx, job_id, on_final, exc, "merging its tiles")
    logger.info("job %s: merged, %d writer tasks sent", job_id, len(WRITE_PARTS))
    return "running"


def _stop_if_ended(
    ctx: WorkerContext, job_id: str, record: JobRecord | None, on_final: FinalHook | None
) -> str | None:
    """Return the status of a job that must not be merged or finished (gone, final, cancel
    asked), after removing its tile files; None when it is to go on."""
    if record is None:
        _cleanup(ctx, job_id)
        return "skipped"
    if record.status in FINAL_STATUSES:
        announce(ctx, record, on_final)  # a task that lost Redis right after finishing
        _cleanup(ctx, job_id)
        return str(record.status)
    if record.cancel_requested:
        final = finish(ctx, job_id, on_final, status="canceled", stage="done")
        _cleanup(ctx, job_id)
        return "canceled" if final is None else str(final.status)
    return None


def _fail_for_missing_tiles(
    ctx: WorkerContext, job_id: str, record: JobRecord, on_final: FinalHook | None
) -> str | None:
    """Fail the job when a tile failed or left no labels; returns its status, else None."""
    failures = failed_tiles(ctx, job_id)
    n_tiles = int((record.tiling or {}).get("tiles") or 0)
    missing = [i for i in range(n_tiles) if not ctx.storage.exists(_tile_key(job_id, i, "labels"))]
    if not failures and not missing:
        return None
    for i in missing:
        failures.setdefault(i, "the tile's labels are missing")
    ctx.store.redis.hset(
        _redis_key(job_id, "errors"), mapping={str(k): v for k, v in failures.items()}
    )
    final = fail_for_tiles(ctx, job_id, on_final)
    return "failed" if final is None else str(final.status)


def _merged_working_labels(ctx: WorkerContext, job_id: str, tmp: Path) -> tuple[np.ndarray, int]:
    """Return the working set's labels merged from the stored tiles, and the tile count."""
    from model.large.tiling import load_plan, merge_tile_labels

    plan_path = tmp / "plan.npz"
    with closing(ctx.storage.open_read(f"{tiles_prefix(job_id)}/plan.npz")) as src:
        plan_path.write_bytes(src.read())
    tiles, n_working = load_plan(plan_path)
    tile_labels = [_load_npy(ctx, _tile_key(job_id, t.index, "labels")) for t in tiles]
    return merge_tile_labels(n_working, tiles, tile_labels), len(tiles)


def _stored_working_set(ctx: WorkerContext, job_id: str) -> Any:
    """Return the job's WorkingSet as split_job stored it (voxel tables, no points)."""
    from model.large.streaming import WorkingSet

    stored = _load_npz(ctx, f"{tiles_prefix(job_id)}/working.npz")
    return WorkingSet(
        voxel_size=float(stored["voxel_size"]),
        origin=stored["origin"],
        keys=stored["keys"],
        xyz=np.empty((len(stored["keys"]), 3)),
        rgb=None,
        counts=stored["counts"],
        source_index=np.empty(0, dtype=np.int64),
        points=int(stored["points"]),
        invalid_points=int(stored["invalid_points"]),
        low=stored["low"],
        high=stored["high"],
    )


def _write_labels(
    ctx: WorkerContext, job_id: str, record: JobRecord, tmp: Path, started: float
) -> None:
    """Merge the tiles and stream the labels of every input point (one pass, which also
    samples the pictures and gathers a ground-truth field); store the labels, the pictures
    and what the writer tasks and `finish_written` need."""
    from model.large.streaming import stream_labels

    working_labels, n_tiles = _merged_working_labels(ctx, job_id, tmp)
    working = _stored_working_set(ctx, job_id)
    summary = record.input or {}
    labels_path = tmp / "labels.npy"
    progress = _streaming_progress(
        ctx,
        job_id,
        lambda done, total: TILES_END + (WRITE_START - TILES_END) * done / max(total or 1, 1),
        lambda current: bool(current.cancel_requested),
        "writing",
    )
    tap = SampleTap(job_id, working.points)
    with ctx.storage.local_path(summary["key"]) as path:
        written = stream_labels(
            path,
            working,
            working_labels,
            labels_path,
            "npy",
            format=summary.get("format"),
            collect_field=summary.get("ground_truth_field"),
            progress=progress,
            on_chunk=tap,
        )
    results = store_previews(
        ctx.storage,
        job_id,
        partial(tap.sample, written.instance_sizes),
        _tmp(ctx),
        prefix=_out_key(job_id, "").rstrip("/"),
    )
    results["labels_npy"] = _out_key(job_id, "labels.npy")
    ctx.storage.put_file(results["labels_npy"], labels_path, move=True)
    if written.field is not None:  # as big as the labels: saved to a file, not a buffer
        np.save(tmp / "ground_truth.npy", written.field)
        ctx.storage.put_file(_ground_truth_key(job_id), tmp / "ground_truth.npy", move=True)
    stats = {
        "points": written.points,
        "invalid_points": written.invalid_points,
        "working_points": len(working_labels),
        "voxel_size": (record.tiling or {}).get("voxel_size", working.voxel_size),  # metres
        "tiles": n_tiles,
        **{k: v for k, v in (record.tiling or {}).items() if k.startswith("unit")},
    }
    if (record.tiling or {}).get("intensity_as_grey"):
        stats["intensity_as_grey"] = True
    merged = {"points": written.points, "started": started, "results": results, "stats": stats}
    _put_json(ctx, f"{tiles_prefix(job_id)}/merged.json", merged)
    ctx.store.redis.delete(_redis_key(job_id, "writing"))


# ----------------------------------------------------------------------------- writers

WRITE_START = 0.90
WRITE_END = 0.99

# A part's writer: (ctx, job id, record, temporary folder, streaming progress) -> its
# manifest: {"results": {result name: key under the tile prefix's out/}, ...what else
# finish_written needs}.
PartWriter = Callable[
    [WorkerContext, str, JobRecord, Path, Callable[[int, int | None], None]], dict[str, Any]
]


def _write_cloud(fmt: str) -> PartWriter:
    """Return the writer of result.<fmt>: streams the input with the stored labels.npy
    through the writer the single pass used (`stream_point_labels`), so the bytes agree."""

    def write(
        ctx: WorkerContext, job_id: str, record: JobRecord, tmp: Path, progress: Any
    ) -> dict[str, Any]:
        from model.large.streaming import stream_point_labels

        working = _stored_working_set(ctx, job_id)
        summary = record.input or {}
        out = tmp / f"result.{fmt}"
        with (
            ctx.storage.local_path(_out_key(job_id, "labels.npy")) as labels_path,
            ctx.storage.local_path(summary["key"]) as path,
        ):
            labels = np.load(labels_path, mmap_mode="r")
            stream_point_labels(
                path, working, labels, {fmt: out}, format=summary.get("format"), progress=progress
            )
        key = _out_key(job_id, f"result.{fmt}")
        ctx.storage.put_file(key, out, move=True)
        return {"results": {f"result_{fmt}": key}}

    return write


def _write_table(
    ctx: WorkerContext, job_id: str, record: JobRecord, tmp: Path, progress: Any
) -> dict[str, Any]:
    """Write the instance table's files (instances.json, .geojson, .csv) from the input and
    the stored labels; the manifest carries the table's summary too."""
    from model.results.instances import instance_table_from_file

    summary = record.input or {}
    with (
        ctx.storage.local_path(_out_key(job_id, "labels.npy")) as labels_path,
        ctx.storage.local_path(summary["key"]) as path,
    ):
        labels = np.load(labels_path, mmap_mode="r")
        table = instance_table_from_file(path, labels, format=summary.get("format"))
    results = store_instances(ctx, job_id, table, prefix=_out_key(job_id, "").rstrip("/"))
    return {"results": results, "instances_summary": table.summary()}


def _write_metrics(
    ctx: WorkerContext, job_id: str, record: JobRecord, tmp: Path, progress: Any
) -> dict[str, Any]:
    """Compute the job's metrics (against the ground truth, if any) from the stored labels."""
    from model.io import read_labels

    summary = record.input or {}
    method = method_kwargs(ctx, record.params or {})[0]
    with ExitStack() as stack:
        labels = np.load(
            stack.enter_context(ctx.storage.local_path(_out_key(job_id, "labels.npy")))
        )
        ground_truth = None
        if summary.get("ground_truth_key"):
            gt_path = stack.enter_context(ctx.storage.local_path(summary["ground_truth_key"]))
            ground_truth = read_labels(gt_path, n_points=len(labels))
        elif ctx.storage.exists(_ground_truth_key(job_id)):
            gt_path = stack.enter_context(ctx.storage.local_path(_ground_truth_key(job_id)))
            ground_truth = np.load(gt_path)
        metrics = job_metrics(labels, ground_truth, method, {})
    return {"results": {}, "metrics": metrics}


PART_WRITERS: dict[str, PartWriter] = {
    "ply": _write_cloud("ply"),
    "las": _write_cloud("las"),
    "laz": _write_cloud("laz"),
    "table": _write_table,
    "metrics": _write_metrics,
}


def part_done(ctx: WorkerContext, job_id: str, part: str) -> bool:
    """Return whether result part `part` of job `job_id` is written (its manifest stored)."""
    return ctx.storage.exists(_part_key(job_id, part))


def count_part_attempt(ctx: WorkerContext, job_id: str, part: str) -> int:
    """Count one more start of writer `part`; returns the number of starts so far."""
    key = _redis_key(job_id, "attempts")
    attempts = int(ctx.store.redis.hincrby(key, f"write-{part}", 1))
    ctx.store.redis.expire(key, ctx.settings.result_ttl)
    return attempts


def write_part(
    ctx: WorkerContext, job_id: str, part: str, on_final: FinalHook | None = None
) -> str:
    """Write result part `part` (one of WRITE_PARTS) of a merged job; returns "done" or
    "skipped" (the job ended or was canceled). Raises the writer's exception (the task
    retries it or fails the job, `fail_writing`)."""
    from model.methods import SegmentationCancelled

    record = ctx.store.get(job_id)
    if record is None or record.status in FINAL_STATUSES or record.cancel_requested:
        _stop_if_ended(ctx, job_id, record, on_final)
        return "skipped"
    if part_done(ctx, job_id, part):
        return "done"
    progress = _part_progress(ctx, job_id, part)
    try:
        with tempfile.TemporaryDirectory(prefix=f"job-{job_id}-", dir=_tmp(ctx)) as tmp:
            manifest = PART_WRITERS[part](ctx, job_id, record, Path(tmp), progress)
        _put_json(ctx, _part_key(job_id, part), manifest)
        progress(1, 1, force=True)
    except SegmentationCancelled:
        _stop_if_ended(ctx, job_id, ctx.store.get(job_id), on_final)
        return "skipped"
    current = ctx.store.get(job_id)
    if current is None or current.status in FINAL_STATUSES:
        _cleanup(ctx, job_id)  # ended meanwhile (a sibling failed): keep none of this part
        return "skipped"
    return "done"


def _part_progress(ctx: WorkerContext, job_id: str, part: str) -> Callable[..., None]:
    """Return the streaming progress `(done, total, force=False)` of writer `part`: its
    fraction goes to the job's `writing` hash, the job's progress (the mean over the parts,
    WRITE_START..WRITE_END) only ever rises; raises SegmentationCancelled when the job was
    canceled or ended meanwhile."""
    from model.methods import SegmentationCancelled

    key = _redis_key(job_id, "writing")
    last = [0.0]

    def progress(done: int, total: int | None, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - last[0] < PROGRESS_INTERVAL_S:
            return
        last[0] = now
        fraction = min(max(done / max(total or 1, 1), 0.0), 1.0)
        ctx.store.redis.hset(key, part, f"{fraction:.4f}")
        ctx.store.redis.expire(key, ctx.settings.result_ttl)
        raw = ctx.store.redis.hgetall(key)
        mean = sum(float(v) for v in raw.values()) / len(WRITE_PARTS)
        current = ctx.store.raise_progress(
            job_id, round(WRITE_START + (WRITE_END - WRITE_START) * min(mean, 1.0), 4)
        )
        if current.cancel_requested or current.status in FINAL_STATUSES:
            raise SegmentationCancelled(f"canceled while writing {part}")

    return progress


def writing_error(part: str, reason: str) -> dict[str, str]:
    """Return the job `error` of a result part that could not be written."""
    name = f"result.{part}" if part in RESULT_FORMATS else f"the {part} part"
    return error_info(
        "segmentation-failed",
        "Writing the results failed",
        f"{name} could not be written: {reason}",
    )


def fail_writing(
    ctx: WorkerContext, job_id: str, part: str, reason: str, on_final: FinalHook | None
) -> str:
    """Fail the job because writer `part` failed for good, remove its files; returns the
    job's status."""
    logger.error("job %s: writing %s failed for good: %s", job_id, part, reason)
    final = fail_job(ctx, job_id, writing_error(part, reason), on_final)
    _cleanup(ctx, job_id)
    return "failed" if final is None else str(final.status)


def finish_written(ctx: WorkerContext, job_id: str, on_final: FinalHook | None = None) -> str:
    """Chord callback of the writers: publish every result under jobs/<id>/ and finish the
    job as succeeded (`worker.finish.succeed_job`); returns its status. A missing part
    fails the job naming it; a canceled or ended job only loses its tile files."""
    record = ctx.store.get(job_id)
    stopped = _stop_if_ended(ctx, job_id, record, on_final)
    if stopped is not None:
        return stopped
    try:
        missing = [part for part in WRITE_PARTS if not part_done(ctx, job_id, part)]
        if missing:
            return fail_writing(ctx, job_id, missing[0], "its task ended without it", on_final)
        merged = _load_json(ctx, f"{tiles_prefix(job_id)}/merged.json")
        manifests = {part: _load_json(ctx, _part_key(job_id, part)) for part in WRITE_PARTS}
        staged = dict(merged["results"])
        for manifest in manifests.values():
            staged.update(manifest["results"])
        results = {name: _publish(ctx, job_id, key) for name, key in staged.items()}
        metrics = manifests["metrics"]["metrics"]
        stats = {**merged["stats"], "merge_seconds": time.time() - float(merged["started"])}
        metrics["stats"] = json_scalars(stats)
        status = succeed_job(
            ctx,
            job_id,
            on_final,
            points=int(merged["points"]),
            instances_summary=manifests["table"]["instances_summary"],
            results=results,
            metrics=metrics,
        )
    except REDIS_ERRORS:
        raise  # Redis is down, not the job: the task waits for it and finishes again
    except Exception as exc:
        return _end_early(ctx, job_id, on_final, exc, "finishing its results")
    _cleanup(ctx, job_id)
    return status


def _publish(ctx: WorkerContext, job_id: str, staged: str) -> str:
    """Move a staged result to jobs/<id>/<its name>; returns the new key (already moved by
    an earlier run of the callback: just the key)."""
    target = f"jobs/{job_id}/{staged.rsplit('/', 1)[-1]}"
    if ctx.storage.exists(staged) or not ctx.storage.exists(target):
        ctx.storage.move(staged, target)
    return target


def _end_early(ctx: Any, job_id: str, on_final: Any, exc: Exception, during: str) -> str:
    """End a tiled job that stopped `during` a step (canceled, or failed with `exc`), remove
    its tile files, and return the job's final status."""
    from model.methods import SegmentationCancelled

    if isinstance(exc, SegmentationCancelled):
        final = finish(ctx, job_id, on_final, status="canceled", stage="done")
        fallback = "canceled"
    else:
        logger.exception("job %s failed while %s", job_id, during)
        final = fail_job(ctx, job_id, error_for_exception(exc), on_final)
        fallback = "failed"
    _cleanup(ctx, job_id)
    return fallback if final is None else str(final.status)


def _streaming_progress(
    ctx: WorkerContext,
    job_id: str,
    fraction_of: Callable[[int, int | None], float],
    stop: Callable[[dict], bool],
    doing: str,
) -> Callable[[int, int | None], None]:
    """Return a streaming progress callback `(done, total)`: at most every
    PROGRESS_INTERVAL_S it stores `fraction_of(done, total)` as the job's progress, and
    raises SegmentationCancelled("canceled while <doing>") when `stop(record)` says so."""
    from model.methods import SegmentationCancelled

    last = [0.0]

    def progress(done: int, total: int | None) -> None:
        now = time.monotonic()
        if now - last[0] < PROGRESS_INTERVAL_S:
            return
        last[0] = now
        current = ctx.store.raise_progress(job_id, round(fraction_of(done, total), 4))
        if stop(current):
            raise SegmentationCancelled(f"canceled while {doing}")

    return progress
