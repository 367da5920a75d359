"""Test-only segmentation methods, loaded into test workers via REGIONTX_WORKER_PLUGINS.

They exercise the worker's failure paths, which no real method triggers on purpose: a slow
method that reports progress (cancel of a running job), one that kills its process (the
attempt counter), one that ignores the soft time limit (the hard limit), one that raises.
Their labels are a coarse xy grid, so a succeeding run still produces real, checkable output.
Never imported by the service or by production workers.
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np
from celery.exceptions import SoftTimeLimitExceeded

from model.methods import ProgressFn, SegmentationCancelled, SegmentResult, register


def grid_labels(xyz: np.ndarray, cell: float) -> np.ndarray:
    """Return int32 labels 0..K-1 numbering the occupied `cell`-sized xy grid squares."""
    keys = np.floor(xyz[:, :2] / cell).astype(np.int64)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    return inverse.reshape(-1).astype(np.int32)


@register("test-slow", defaults={"seconds": 5.0, "steps": 50, "cell": 1.0})
def slow(
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    *,
    progress: ProgressFn | None = None,
    seconds: float = 5.0,
    steps: int = 50,
    cell: float = 1.0,
    **_: Any,
) -> SegmentResult:
    """Return grid labels after `seconds`, reporting progress `steps` times (cancellable)."""
    for step in range(steps):
        time.sleep(seconds / steps)
        if progress is not None and progress((step + 1) / steps, {"step": step}):
            raise SegmentationCancelled(f"canceled at step {step}")
    return SegmentResult(labels=grid_labels(xyz, cell), stats={"steps": steps})


@register("test-crash")
def crash(xyz: np.ndarray, rgb: np.ndarray | None, **_: Any) -> SegmentResult:
    """Kill the worker process outright (like an OOM kill or a segfault); never returns."""
    os._exit(17)


@register("test-hang", defaults={"seconds": 60.0})
def hang(
    xyz: np.ndarray, rgb: np.ndarray | None, *, seconds: float = 60.0, **_: Any
) -> SegmentResult:
    """Sleep `seconds`, swallowing the soft time limit, so only the hard limit stops it."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            time.sleep(0.1)
        except SoftTimeLimitExceeded:
            continue
    return SegmentResult(labels=grid_labels(xyz, 1.0))


@register("test-error")
def error(xyz: np.ndarray, rgb: np.ndarray | None, **_: Any) -> SegmentResult:
    """Raise a RuntimeError from inside the method (a bug in model code)."""
    raise RuntimeError("test-error: the model blew up on purpose")


@register("test-fail-west", defaults={"west": 0.0, "cell": 1.0})
def fail_west(
    xyz: np.ndarray, rgb: np.ndarray | None, *, west: float = 0.0, cell: float = 1.0, **_: Any
) -> SegmentResult:
    """Raise for a tile holding any point with x < `west`; grid labels for the others."""
    if len(xyz) and float(xyz[:, 0].min()) < west:
        raise RuntimeError(f"test-fail-west: a point lies west of x = {west:g}")
    return SegmentResult(labels=grid_labels(xyz, cell))


OWN_TILE_EXTENT = 8.0


@register("test-own-tiles", defaults={"tile_extent": OWN_TILE_EXTENT, "cell": 1.0})
def own_tiles(
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    *,
    tile_extent: float = OWN_TILE_EXTENT,
    cell: float = 1.0,
    **_: Any,
) -> SegmentResult:
    """A method with tiles of its own (like the region-transformer's `tile_extent`): raises
    unless the tiling engine gave it a tile no wider than its own extent (plus a 1 m overlap
    each side) with its own tiles off, so a succeeding tiled job shows no tile was tiled again."""
    if float(tile_extent) != 0.0:
        raise RuntimeError(f"test-own-tiles: asked to tile again (tile_extent={tile_extent})")
    width = float(np.ptp(xyz[:, :2], axis=0).max()) if len(xyz) else 0.0
    if width > OWN_TILE_EXTENT + 2.0 + 1e-6:
        raise RuntimeError(f"test-own-tiles: a {width:.1f} m tile, wider than its own tiles")
    return SegmentResult(labels=grid_labels(xyz, cell), stats={"width": width})


# Writer faults of tiled jobs: the result writers of worker/tiled.py, wrapped so that a job
# of one of these methods writes slowly (cancel while writing, writers side by side) or has
# its LAS writer fail every time (a writer failing for good). Their labels are grid labels.
SLOW_WRITE_STEPS = 16
SLOW_WRITE_STEP_S = 0.1


@register("test-slow-write", defaults={"cell": 1.0})
def slow_write(
    xyz: np.ndarray, rgb: np.ndarray | None, *, cell: float = 1.0, **_: Any
) -> SegmentResult:
    """Grid labels; the job's result writers each take about 1.6 s (cancellable)."""
    return SegmentResult(labels=grid_labels(xyz, cell))


@register("test-write-fails", defaults={"cell": 1.0})
def write_fails(
    xyz: np.ndarray, rgb: np.ndarray | None, *, cell: float = 1.0, **_: Any
) -> SegmentResult:
    """Grid labels; the job's LAS writer raises on every attempt."""
    return SegmentResult(labels=grid_labels(xyz, cell))


def _faulty_writer(part: str, writer: Any) -> Any:
    def write(ctx: Any, job_id: str, record: Any, tmp: Any, progress: Any) -> dict:
        method = (record.params or {}).get("method")
        if method == "test-slow-write":
            for step in range(SLOW_WRITE_STEPS):
                progress(step, SLOW_WRITE_STEPS)  # raises SegmentationCancelled on a cancel
                time.sleep(SLOW_WRITE_STEP_S)
        if method == "test-write-fails" and part == "las":
            raise RuntimeError("test-write-fails: the LAS writer blew up on purpose")
        return writer(ctx, job_id, record, tmp, progress)

    return write


def _wrap_writers() -> None:
    from worker import tiled

    for part, writer in list(tiled.PART_WRITERS.items()):
        tiled.PART_WRITERS[part] = _faulty_writer(part, writer)


_wrap_writers()


# Split faults of tiled jobs split by parts (worker/tiled.py run_split_part), wrapped so
# that a job of one of these methods reads its parts slowly (parts side by side, cancel
# while splitting) or has part 2 of its first pass fail every time. Grid labels.
SLOW_SPLIT_STEPS = 10
SLOW_SPLIT_STEP_S = 0.06


@register("test-slow-split", defaults={"cell": 1.0})
def slow_split(
    xyz: np.ndarray, rgb: np.ndarray | None, *, cell: float = 1.0, **_: Any
) -> SegmentResult:
    """Grid labels; each part task of the job's split waits about 0.6 s before it reads
    (a cancel asked meanwhile stops it at the next step)."""
    return SegmentResult(labels=grid_labels(xyz, cell))


@register("test-split-fails", defaults={"cell": 1.0})
def split_fails(
    xyz: np.ndarray, rgb: np.ndarray | None, *, cell: float = 1.0, **_: Any
) -> SegmentResult:
    """Grid labels; part 2 of the first pass of the job's split raises on every attempt."""
    return SegmentResult(labels=grid_labels(xyz, cell))


def _faulty_split_part(run: Any) -> Any:
    def run_part(ctx: Any, job_id: str, stage: str, index: int, on_final: Any = None) -> str:
        record = ctx.store.get(job_id)
        method = (record.params or {}).get("method") if record is not None else None
        if method == "test-slow-split":
            for _ in range(SLOW_SPLIT_STEPS):
                if ctx.store.get(job_id).cancel_requested:
                    break  # the real part sees the cancel and ends the job canceled
                time.sleep(SLOW_SPLIT_STEP_S)
        if method == "test-split-fails" and stage == "sums" and index == 1:
            raise RuntimeError("test-split-fails: the part reader blew up on purpose")
        return run(ctx, job_id, stage, index, on_final)

    return run_part


def _wrap_split_parts() -> None:
    from worker import tiled

    tiled.run_split_part = _faulty_split_part(tiled.run_split_part)


_wrap_split_parts()


def _register_marker_task() -> None:
    from worker.celery_app import app

    @app.task(name="regiontx-test.mark")
    def mark(path: str, seconds: float = 0.0) -> None:
        """Append "start", sleep `seconds`, append "end" to the file at `path`; returns None.
        The redelivery test counts the lines to see that each task ran exactly once."""
        with open(path, "a") as out:
            out.write("start\n")
        time.sleep(seconds)
        with open(path, "a") as out:
            out.write("end\n")


_register_marker_task()
