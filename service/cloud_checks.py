"""Submit-time geometry checks: the cloud's extent, all-non-finite clouds, the voxel size.

The extent comes from the header where it records one (LAS/LAZ); other files up to
DECODE_LIMIT_BYTES (TEXT_DECODE_LIMIT_BYTES for text) are decoded once in the API process
(numpy only), which also finds a cloud whose points are all NaN/Inf. Larger files of other
formats are not decoded here: their voxel size and finiteness are checked by the worker.

A voxel size is refused when it is
- too small: below `smallest_voxel_size` (the voxel grid's 2**21 cells per axis, or a tenth of
  the point spacing the cloud would have if all its points lay on one square of its largest
  extent; below that nearly every point is a voxel of its own and its own instance), or
- too large: above a quarter of the largest extent (a handful of voxels, one instance).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from service.problems import Problem

DECODE_LIMIT_BYTES = 32 * 1024**2
TEXT_DECODE_LIMIT_BYTES = 8 * 1024**2
GRID_CELLS_PER_AXIS = 2**21  # model.large.streaming packs 21 bits per axis
SPACING_FRACTION = 0.1
MIN_VOXELS_ALONG_EXTENT = 4

Bounds = tuple[tuple[float, float, float], tuple[float, float, float]]


def _finite_bounds(bounds: Any) -> Bounds | None:
    if bounds is None:
        return None
    low, high = (np.asarray(b, dtype=np.float64).reshape(-1) for b in bounds)
    if low.shape != (3,) or high.shape != (3,):
        return None
    if not (np.isfinite(low).all() and np.isfinite(high).all() and (high >= low).all()):
        return None
    return (tuple(float(v) for v in low), tuple(float(v) for v in high))  # type: ignore[return-value]


def cloud_bounds(path: Path, format: str, header_bounds: Any, filename: str) -> Bounds | None:
    """Return the (min xyz, max xyz) of the finite points, or None when not known cheaply.

    Header bounds are used when present; otherwise a file under the decode limit is read.
    Raises a 422 empty-cloud problem when every point has a NaN or infinite coordinate.
    """
    bounds = _finite_bounds(header_bounds)
    if bounds is not None:
        return bounds
    limit = TEXT_DECODE_LIMIT_BYTES if format == "xyz" else DECODE_LIMIT_BYTES
    if path.stat().st_size > limit:
        return None
    import model.io as io
    from service.read_problems import point_cloud_problem

    try:
        cloud = io.read_point_cloud(path, format)
    except Exception as exc:
        raise point_cloud_problem(exc, filename, path) from exc
    finite = cloud.xyz[cloud.finite_mask()]
    if finite.shape[0] == 0:  # read_point_cloud refuses these; kept as a guard
        raise Problem(
            422,
            "empty-cloud",
            "The point cloud has no points",
            f"{filename}: every point has a NaN or infinite coordinate",
        )
    return _finite_bounds((finite.min(axis=0), finite.max(axis=0)))


def _round(value: float, up: bool) -> float:
    """Return `value` rounded to two significant digits, up or down."""
    if value <= 0:
        return value
    step = 10.0 ** (math.floor(math.log10(value)) - 1)
    steps = math.ceil(value / step) if up else math.floor(value / step)
    return float(f"{steps * step:.3g}")


def smallest_voxel_size(extent: float, points: int) -> float:
    """Return the smallest sensible voxel size (m) for a cloud of `points` over `extent` m."""
    spacing = extent / math.sqrt(max(points, 1))
    return max(extent / GRID_CELLS_PER_AXIS, SPACING_FRACTION * spacing)


def largest_voxel_size(extent: float) -> float:
    """Return the largest sensible voxel size (m) for a cloud whose largest extent is `extent`."""
    return extent / MIN_VOXELS_ALONG_EXTENT


def check_voxel_size(summary: dict[str, Any], voxel_size: float | None, units: str = "m") -> None:
    """Raise a 422 problem when `voxel_size` (metres) is far too small or too large for the
    cloud, whose coordinates are in `units` (a model.geometry.coordinate_units name).

    Nothing is checked without a voxel size (the method picks one) or without known bounds.
    "auto" units are decided by the worker on the points; here they are checked as metres
    (the too-small problem then says to set `units` for a cloud in millimetres).
    """
    from model.geometry.coordinate_units import UNIT_FACTORS

    bounds = summary.get("bounds")
    if voxel_size is None or bounds is None:
        return
    low, high = np.asarray(bounds[0], dtype=float), np.asarray(bounds[1], dtype=float)
    extent = float((high - low).max())
    if not extent > 0:
        return
    factor = 1.0 if units == "auto" else UNIT_FACTORS[units]
    problem = _voxel_problem(summary, voxel_size, extent * factor, units == "auto")
    if problem is not None:
        raise problem


def _voxel_problem(
    summary: dict[str, Any], voxel_size: float, extent: float, hint_units: bool
) -> Problem | None:
    """Return the 422 problem of `voxel_size` for a cloud of largest extent `extent` metres,
    or None when it fits; `hint_units` adds the advice to name millimetre units."""
    name, points = summary.get("filename", "the input"), int(summary.get("points") or 0)
    smallest = _round(smallest_voxel_size(extent, points), up=True)
    if voxel_size < smallest * (1 - 1e-9):
        return Problem(
            422,
            "voxel-size-too-small",
            "Voxel size too small for this cloud",
            f"voxel_size {voxel_size:g} m is too small for {name}: its largest extent is "
            f"{extent:.3g} m over {points:,} points, so nearly every point would be a voxel "
            f"and an instance of its own; use at least {smallest:g} m, or leave voxel_size "
            "unset for the method's own choice"
            + (" (if its coordinates are in millimetres, set units to mm)" if hint_units else ""),
            field="voxel_size",
            smallest_voxel_size=smallest,
        )
    largest = _round(largest_voxel_size(extent), up=False)
    if voxel_size > largest * (1 + 1e-9):
        return Problem(
            422,
            "voxel-size-too-large",
            "Voxel size too large for this cloud",
            f"voxel_size {voxel_size:g} m is too large for {name}: its largest extent is "
            f"{extent:.3g} m, so the whole cloud would fall into a handful of voxels and one "
            f"instance; use at most {largest:g} m, or leave voxel_size unset",
            field="voxel_size",
            largest_voxel_size=largest,
        )
    return None
