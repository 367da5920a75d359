"""The one registry of segmentation methods, and the entry point that runs one on a cloud.

Methods register themselves with `@register(name)` in the module that implements them.
`get_method` imports those modules on first use, so looking up a classic baseline does not
import torch.
"""

from __future__ import annotations

import functools
import importlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from model.geometry.coordinate_units import (
    DEFAULT_UNITS,
    CoordinateUnits,
    CoordinateUnitsError,
    check_units,
    in_metres,
    is_finite_cloud,
    resolve_units,
)
from model.method_types import MethodFn, ProgressFn, SegmentationCancelled, SegmentResult

if TYPE_CHECKING:
    from model.geometry.features import AutoVoxel
    from model.io import PointCloud
    from model.large.tiling import TileMethod

__all__ = [
    "MethodFn",
    "ProgressFn",
    "SegmentResult",
    "SegmentationCancelled",
    "Tiling",
    "UnknownMethodError",
    "auto_voxel_rule",
    "cloud_units",
    "get_method",
    "method_defaults",
    "method_in_given_frame",
    "method_names",
    "own_frame",
    "register",
    "segment_cloud",
    "segment_in_given_frame",
    "tile_method",
]


class UnknownMethodError(ValueError):
    """Raised for a method name that is not registered."""


@dataclass(frozen=True)
class Tiling:
    """When and how `segment_cloud` cuts a large cloud into overlapping xy tiles.

    Clouds with more than `above_points` finite points (None: never) are voxel-equalized
    once and their working set is segmented tile by tile (`model.large.tiling.segment_large`),
    `workers` tiles at a time (also the learned methods' own tiles, any size, when given to
    `segment_cloud`); per-tile instances are joined by agreement in the overlaps. For a
    method that tiles by itself (`tile_extent`) the tiles are no larger than its own tile
    extent and are not tiled again.
    Tile size and overlap defaults come from bench/large.py (docs/benchmarks.md).
    """

    above_points: int | None = 5_000_000
    tile_size: float = 20.0
    overlap: float = 1.0
    workers: int = 1


# Modules whose import registers methods. Order is the order `method_names` lists them.
_PROVIDERS: dict[str, str] = {
    "auto": "model.auto",
    "region-transformer": "model.growth.grow",
    "lrgnet": "model.growth.grow",
    "region-growing": "model.baselines.classic",
    "smoothness": "model.baselines.classic",
    "fpfh": "model.baselines.classic",
    "dbscan": "model.baselines.classic",
}
_REGISTRY: dict[str, MethodFn] = {}
_IN_GIVEN_FRAME: dict[str, MethodFn] = {}
_DEFAULTS: dict[str, dict[str, Any]] = {}
_AUTO_VOXEL: dict[str, AutoVoxel] = {}


def own_frame(xyz: np.ndarray) -> np.ndarray:
    """Return float64 `xyz` minus its per-axis minimum, or `xyz` unchanged when it is
    not a non-empty finite (N, 3) array (the method then refuses it with its own message).

    Every registered method works in this frame, so the same scan moved by any offset (UTM,
    ECEF: coordinates in the millions of metres) gets the same voxel grid, the same features
    and the same labels; the subtraction is done in float64, before anything is cast down.
    """
    array = np.asarray(xyz)
    if array.ndim != 2 or array.shape[1] != 3 or len(array) == 0:
        return xyz
    array = array.astype(np.float64, copy=False)
    if not np.isfinite(array).all():
        return xyz
    low = array.min(axis=0)
    # Already in its own frame (a tile, a cloud framed by a caller): no second copy.
    return array if not low.any() else array - low


def cloud_units(units: Any, xyz: np.ndarray) -> CoordinateUnits:
    """Return the CoordinateUnits of cloud `xyz` for the `coordinate_units` parameter
    (`model.geometry.coordinate_units.resolve_units`; "auto" on something that is not a
    finite cloud is metres, and the method refuses it). CoordinateUnitsError for a bad name."""
    if isinstance(units, CoordinateUnits):
        return units
    if check_units(units) == "auto" and not is_finite_cloud(xyz):
        return CoordinateUnits("m", 1.0, "spacing")
    return resolve_units(units, xyz)


def _in_own_frame(fn: MethodFn) -> MethodFn:
    @functools.wraps(fn)
    def run(
        xyz: np.ndarray,
        rgb: np.ndarray | None,
        *,
        coordinate_units: Any = DEFAULT_UNITS,
        **options: Any,
    ) -> SegmentResult:
        framed = own_frame(xyz)
        units = cloud_units(coordinate_units, framed)
        result = fn(in_metres(framed, units), rgb, **options)
        result.stats.update(units.stats())
        return result

    return run


def _in_given_units(fn: MethodFn) -> MethodFn:
    @functools.wraps(fn)
    def run(
        xyz: np.ndarray, rgb: np.ndarray | None, *, coordinate_units: Any = "m", **options: Any
    ) -> SegmentResult:
        if check_units(coordinate_units) == "auto":
            # A tile or a piece of a cloud: its caller decides the units once for the cloud.
            raise CoordinateUnitsError(
                'a method run in a given frame takes explicit units, not "auto": '
                "resolve them once on the whole cloud (model.methods.cloud_units)"
            )
        units = cloud_units(coordinate_units, xyz)
        result = fn(in_metres(xyz, units), rgb, **options)
        if units.factor != 1.0:
            result.stats.update(units.stats())
        return result

    return run


def register(
    name: str, defaults: dict[str, Any] | None = None, auto_voxel: AutoVoxel | None = None
) -> Callable[[MethodFn], MethodFn]:
    """Return a decorator that registers a method under `name` with its documented defaults
    and the rule its "auto" voxel size follows (None: `features.BASELINE_AUTO_VOXEL`).

    The decorated function (what `get_method` returns, and the module's own name for it)
    runs the method on `own_frame(xyz)`: labels do not depend on where the cloud lies."""

    def decorator(fn: MethodFn) -> MethodFn:
        wrapped = _in_own_frame(fn)
        _REGISTRY[name] = wrapped
        _IN_GIVEN_FRAME[name] = _in_given_units(fn)
        _DEFAULTS[name] = dict(defaults or {})
        if auto_voxel is not None:
            _AUTO_VOXEL[name] = auto_voxel
        return wrapped

    return decorator


def method_names() -> list[str]:
    """Return every method name that can be passed to `get_method`."""
    return list(_PROVIDERS)


def get_method(name: str) -> MethodFn:
    """Return the registered function for `name`; raises UnknownMethodError otherwise."""
    if name not in _REGISTRY:
        provider = _PROVIDERS.get(name)
        if provider is None:
            raise UnknownMethodError(
                f"unknown method {name!r}; choose one of: {', '.join(method_names())}"
            )
        importlib.import_module(provider)
    if name not in _REGISTRY:
        raise UnknownMethodError(f"method {name!r} is not available in this installation")
    return _REGISTRY[name]


def method_in_given_frame(name: str) -> MethodFn:
    """Return method `name` without the `own_frame` step: for callers that cut one cloud into
    pieces (tiles) and put every piece in the frame of the whole cloud themselves, so that the
    pieces share one voxel grid. Raises UnknownMethodError as `get_method` does."""
    get_method(name)
    return _IN_GIVEN_FRAME[name]


def auto_voxel_rule(name: str) -> AutoVoxel:
    """Return the rule by which method `name` turns voxel size "auto" into metres."""
    from model.geometry.features import BASELINE_AUTO_VOXEL

    get_method(name)
    return _AUTO_VOXEL.get(name, BASELINE_AUTO_VOXEL)


def method_defaults(name: str) -> dict[str, Any]:
    """Return a copy of the documented default options of method `name`."""
    get_method(name)
    return dict(_DEFAULTS.get(name, {}))


def segment_in_given_frame(
    name: str, xyz: np.ndarray, rgb: np.ndarray | None, **options: Any
) -> SegmentResult:
    """Return method `name`'s result on `xyz` where it lies (`method_in_given_frame`); a
    module-level function, so `functools.partial(segment_in_given_frame, name)` pickles into
    a tile process."""
    return method_in_given_frame(name)(xyz, rgb, **options)


def tile_method(name: str) -> TileMethod:
    """Return method `name` as the tiling engine runs it (`model.large.tiling.TileMethod`): tiles
    segmented where they lie, with the method's default voxel size, auto-voxel rule and (for
    the learned methods) the default of its own `tile_extent`. UnknownMethodError as
    `get_method`."""
    from model.large.tiling import TileMethod

    defaults = method_defaults(name)
    extent = defaults.get("tile_extent") if "tile_extent" in defaults else None
    from model.growth.options import LEARNED_METHODS, carry_fraction

    carry = functools.partial(carry_fraction, name) if name in LEARNED_METHODS else None
    return TileMethod(
        run=functools.partial(segment_in_given_frame, name),
        voxel_size=defaults.get("voxel_size"),
        auto_voxel=auto_voxel_rule(name),
        tile_extent=None if extent is None else float(extent),
        carry=carry,
    )


def segment_cloud(
    cloud: PointCloud,
    method: str,
    *,
    tiling: Tiling | None = None,
    intensity: str | None = None,
    **options: Any,
) -> SegmentResult:
    """Run `method` on the finite points of `cloud`; returns labels for every input point.

    `intensity` "grey" gives a cloud with an intensity field and no colour the grey of its
    intensity as rgb (`model.io.intensity`, percentiles over the finite points), and
    `stats["intensity_as_grey"]` is True; "ignore" or None (the default) leaves rgb alone.

    Points with non-finite coordinates are left out of processing, counted in
    `stats["invalid_points"]`, and get label -1, so the labels stay aligned with the input.
    Clouds larger than `tiling.above_points` (default `Tiling()`) are segmented in tiles.
    `coordinate_units` (default "auto") are decided once on the finite points, also for
    tiled clouds, whose tiles then get metres; stats record them (`units`, `unit_factor`).
    A `tiling` given also sets `tile_workers` of methods that tile by themselves (the
    learned methods' `tile_extent` tiles) unless the options set it.
    """
    from model.growth.options import tiles_by_itself
    from model.io.intensity import check_intensity_mode, intensity_grey

    fn = get_method(method)
    intensity = check_intensity_mode(intensity)
    if tiling is not None and tiles_by_itself(method, options):
        options.setdefault("tile_workers", tiling.workers)  # methods that tile by themselves
    tiling = Tiling() if tiling is None else tiling
    started = time.perf_counter()
    valid = cloud.finite_mask()
    n_valid = int(valid.sum())
    labels = np.full(len(cloud), -1, dtype=np.int32)
    stats: dict[str, Any] = {"points": len(cloud), "invalid_points": len(cloud) - n_valid}
    if n_valid:
        xyz = np.ascontiguousarray(cloud.xyz[valid], dtype=np.float64)
        rgb = None if cloud.rgb is None else np.ascontiguousarray(cloud.rgb[valid])
        if rgb is None and intensity == "grey" and "intensity" in cloud.fields:
            rgb = intensity_grey(cloud.fields["intensity"][valid])
            stats["intensity_as_grey"] = True
        if tiling.above_points is not None and n_valid > tiling.above_points:
            result = _segment_large_in_metres(xyz, rgb, method, tiling, options)
        else:
            result = fn(xyz, rgb, **options)
        labels[valid] = result.labels.astype(np.int32, copy=False)
        stats.update(result.stats)
    stats["instances"] = int(np.unique(labels[labels >= 0]).size)
    stats["seconds"] = time.perf_counter() - started
    return SegmentResult(labels=labels, stats=stats)


def _segment_large_in_metres(
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    method: str,
    tiling: Tiling,
    options: dict[str, Any],
) -> SegmentResult:
    """Return `model.large.tiling.segment_large` of `xyz` converted to metres once for the
    whole cloud (the tile size, overlap and voxel size are metres), units in the stats."""
    from model.large.tiling import segment_large

    units = cloud_units(options.pop("coordinate_units", DEFAULT_UNITS), xyz)
    result = segment_large(
        in_metres(xyz, units),
        rgb,
        tile_method(method),
        tile_size=tiling.tile_size,
        overlap=tiling.overlap,
        workers=tiling.workers,
        **options,
    )
    result.stats.pop("per_tile", None)
    result.stats.update(units.stats())
    return result
