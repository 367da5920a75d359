"""The one tiling engine: plan overlapping xy tiles, run a method on each, merge the labels.

Tiles are square cells of an xy grid over the cloud (cores, which partition the points),
each grown by `overlap` metres on every side (the expanded tile the method sees). After the
tiles are segmented independently, instances of neighbouring tiles that agree in the
points both tiles saw are joined (union-find, as connected components of a sparse graph),
and every point takes its label from the one tile whose core holds it, so an instance seen
by two tiles is never counted twice.

Three stages, whoever runs them: `plan_for` (the tiles, at most the method's own tile
extent, with the options every tile gets: an "auto" voxel size resolved once, `tile_extent=0`
so a tile is never tiled again), `run_tile` (one tile), `merge_tile_labels`. The executor is
the only thing that differs between callers: `InProcessExecutor` and
`ProcessPoolTileExecutor` (`segment_tiled`/`segment_large`, used by
`model.methods.segment_cloud`, `model.large.streaming.segment_file` and the learned methods' own
tiles in `model.growth.grow`), and the service's Celery chord (`worker.tiled`: the split task
plans, one task per tile runs `run_tile`, the chord's callback merges).

Numpy/scipy only, below the method registry: a method comes in as a `TileMethod`
(`model.methods.tile_method(name)`) or a plain method function.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import current_process, get_context
from typing import Any, Protocol

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from model.geometry.features import BASELINE_AUTO_VOXEL, AutoVoxel, auto_voxel_size, voxelize
from model.growth.threads import TILE_PROCESS_ENV, in_tile_process, usable_cores
from model.method_types import MethodFn, ProgressFn, SegmentationCancelled, SegmentResult

# Defaults (metres / working points), from bench/large.py on a generated 1M-point
# industrial hall (38 x 30 m) with region-growing at 0.1 m voxels: the agreement (ARI)
# with the untiled labels was 0.9997 / 0.9999 for 10 m / 20 m tiles with a 1 m overlap,
# but 0.984 for 20 m tiles with 0.5 m; 2 m gained nothing. 20 m tiles with 1 m overlap
# read 1.21x the points (10 m: 1.44x), so 20 m is the default.
DEFAULT_TILE_SIZE = 20.0
DEFAULT_OVERLAP = 1.0
DEFAULT_MIN_OVERLAP_IOU = 0.5
DEFAULT_MIN_SHARED = 50
DEFAULT_MIN_CONTAINED = 0.5
MAX_TILES = 100_000


class TilingError(ValueError):
    """Raised for unusable tiling parameters or inputs; str(e) is a message for a user."""


@dataclass
class Tile:
    """One tile of a plan.

    `points` are the (ascending) indices of the working-set points inside the expanded
    tile; `in_core[i]` says whether `points[i]` lies in this tile's core (each point is in
    exactly one core). Bounds are (xmin, ymin, xmax, ymax).
    """

    index: int
    bounds: tuple[float, float, float, float]
    core: tuple[float, float, float, float]
    points: np.ndarray
    in_core: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


def _check_params(tile_size: float, overlap: float) -> None:
    if not (isinstance(tile_size, int | float) and math.isfinite(tile_size) and tile_size > 0):
        raise TilingError(f"tile size must be a positive number of metres, got {tile_size!r}")
    if not (isinstance(overlap, int | float) and math.isfinite(overlap) and overlap >= 0):
        raise TilingError(f"tile overlap must be zero or more metres, got {overlap!r}")
    if overlap >= tile_size:
        raise TilingError(
            f"tile overlap ({overlap:g} m) must be smaller than the tile size ({tile_size:g} m)"
        )


def _axis_cells(
    coord: np.ndarray, lo: float, width: float, n: int, overlap: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per point: its core cell, and the first/last cell whose expanded interval holds it."""
    u = coord - lo
    core = np.clip(np.floor(u / width).astype(np.int64), 0, n - 1)
    first = np.clip(np.ceil((u - overlap) / width - 1.0).astype(np.int64), 0, n - 1)
    last = np.clip(np.floor((u + overlap) / width).astype(np.int64), 0, n - 1)
    # floating point at the exact borders: the core cell always counts as containing it
    return core, np.minimum(first, core), np.maximum(last, core)


def plan_tiles(xyz: np.ndarray, tile_size: float, overlap: float) -> list[Tile]:
    """Return the tiles covering `xyz` (N,3): square xy cores of at most `tile_size` metres.

    The grid spans the xy bounding box with ceil(extent / tile_size) equal cells per axis;
    each tile's expanded bounds are its core grown by `overlap` (< tile_size) on every side.
    Tiles whose core holds no point are left out; `index` numbers the remaining tiles
    0..T-1 in row-major (y, then x) order.
    """
    _check_params(tile_size, overlap)
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] < 2:
        raise TilingError(f"points must be an (N, 3) array, got shape {xyz.shape}")
    if len(xyz) == 0:
        return []
    if not np.isfinite(xyz[:, :2]).all():
        raise TilingError("points with non-finite coordinates cannot be tiled; drop them first")
    lo = xyz[:, :2].min(axis=0)
    hi = xyz[:, :2].max(axis=0)
    extent = hi - lo
    n_cells = np.maximum(1, np.ceil(extent / tile_size).astype(np.int64))
    if int(n_cells[0]) * int(n_cells[1]) > MAX_TILES:
        raise TilingError(
            f"{tile_size:g} m tiles would cut this {extent[0]:.0f} x {extent[1]:.0f} m cloud "
            f"into more than {MAX_TILES:,} tiles; use larger tiles"
        )
    width = np.where(extent > 0, extent / n_cells, 1.0)
    nx, ny = int(n_cells[0]), int(n_cells[1])

    cx, fx, lx = _axis_cells(xyz[:, 0], lo[0], width[0], nx, overlap)
    cy, fy, ly = _axis_cells(xyz[:, 1], lo[1], width[1], ny, overlap)
    core_tile = cy * nx + cx

    # every (point, tile) membership: offsets over the few cells an overlap can reach
    span_x = int((lx - fx).max()) + 1
    span_y = int((ly - fy).max()) + 1
    point_parts, tile_parts = [], []
    n = len(xyz)
    all_points = np.arange(n, dtype=np.int64)
    for dy in range(span_y):
        iy = fy + dy
        ok_y = iy <= ly
        for dx in range(span_x):
            ix = fx + dx
            ok = ok_y & (ix <= lx)
            point_parts.append(all_points[ok])
            tile_parts.append(iy[ok] * nx + ix[ok])
    # one int64 sort of tile * n + point: grouped by tile, points ascending inside
    keys = np.concatenate([t * n + p for t, p in zip(tile_parts, point_parts, strict=True)])
    del point_parts, tile_parts
    keys.sort()
    member_tile, member_point = np.divmod(keys, n)
    del keys

    tiles_with_core = np.unique(core_tile)
    starts = np.searchsorted(member_tile, tiles_with_core, side="left")
    ends = np.searchsorted(member_tile, tiles_with_core, side="right")
    tiles: list[Tile] = []
    for index, (grid_id, start, end) in enumerate(
        zip(tiles_with_core.tolist(), starts.tolist(), ends.tolist(), strict=True)
    ):
        gy, gx = divmod(grid_id, nx)
        x0, y0 = lo[0] + gx * width[0], lo[1] + gy * width[1]
        core = (float(x0), float(y0), float(x0 + width[0]), float(y0 + width[1]))
        bounds = (core[0] - overlap, core[1] - overlap, core[2] + overlap, core[3] + overlap)
        points = member_point[start:end]
        tiles.append(Tile(index, bounds, core, points, core_tile[points] == grid_id))
    return tiles


def save_plan(path: str | os.PathLike, tiles: list[Tile], n_points: int) -> None:
    """Write a tile plan (and the size of the point set it indexes) to an .npz file.

    This is how a plan travels between the task that cuts a job into tiles, the tile
    tasks (each reads its own `points`) and the merge callback.
    """
    sizes = np.array([len(t) for t in tiles], dtype=np.int64)
    np.savez(
        path,
        n_points=np.int64(n_points),
        index=np.array([t.index for t in tiles], dtype=np.int64),
        bounds=np.array([t.bounds for t in tiles], dtype=np.float64).reshape(-1, 4),
        core=np.array([t.core for t in tiles], dtype=np.float64).reshape(-1, 4),
        offsets=np.concatenate([[0], np.cumsum(sizes)]),
        points=np.concatenate([t.points for t in tiles]) if tiles else np.empty(0, np.int64),
        in_core=np.concatenate([t.in_core for t in tiles]) if tiles else np.empty(0, bool),
    )


def load_plan(path: str | os.PathLike) -> tuple[list[Tile], int]:
    """Return (tiles, n_points) from a file written by `save_plan`; TilingError if unreadable."""
    try:
        with np.load(path) as data:
            offsets, points, in_core = data["offsets"], data["points"], data["in_core"]
            bounds, core, index = data["bounds"], data["core"], data["index"]
            n_points = int(data["n_points"])
    except (OSError, KeyError, ValueError) as exc:
        raise TilingError(f"cannot read tile plan {path}: {exc}") from exc
    tiles = [
        Tile(
            int(index[i]),
            tuple(float(v) for v in bounds[i]),  # type: ignore[arg-type]
            tuple(float(v) for v in core[i]),  # type: ignore[arg-type]
            points[offsets[i] : offsets[i + 1]],
            in_core[offsets[i] : offsets[i + 1]],
        )
        for i in range(len(index))
    ]
    return tiles, n_points


def _tile_instance_ids(
    tiles: list[Tile], tile_labels: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Global ids of every (point, tile) label: returns point, tile, global id (-1 none), count."""
    if len(tile_labels) != len(tiles):
        raise TilingError(f"{len(tile_labels)} label arrays for {len(tiles)} tiles")
    points, tile_of, gids = [], [], []
    offset = 0
    for tile, labels in zip(tiles, tile_labels, strict=True):
        labels = np.asarray(labels)
        if labels.shape != (len(tile),):
            raise TilingError(
                f"tile {tile.index}: {labels.shape[0] if labels.ndim else 0} labels for "
                f"{len(tile)} points"
            )
        labels = labels.astype(np.int64)
        k = int(labels.max()) + 1 if len(labels) else 0
        points.append(tile.points)
        tile_of.append(np.full(len(tile), tile.index, dtype=np.int64))
        gids.append(np.where(labels >= 0, labels + offset, -1))
        offset += max(k, 0)
    return np.concatenate(points), np.concatenate(tile_of), np.concatenate(gids), offset


def _overlap_pairs(
    point: np.ndarray, tile_of: np.ndarray, gid: np.ndarray, n_ids: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Instance pairs of different tiles that label the same points.

    Returns (a, b, shared, iou, contained): global ids a < b, the number of points both
    tiles saw that a and b share, their IoU over the points both tiles saw, and the shared
    fraction of the smaller of the two (over those points).
    """
    # only points that several tiles saw can pair; the rest (most of them) drop out first
    multi = np.bincount(point)[point] > 1
    point, tile_of, gid = point[multi], tile_of[multi], gid[multi]
    order = np.argsort(point, kind="stable")
    point, tile_of, gid = point[order], tile_of[order], gid[order]
    # entries j and j+k of one point are the same point seen by two tiles
    firsts, seconds = [], []
    k = 1
    while k < len(point):
        same = point[k:] == point[:-k]
        if not same.any():
            break
        j = np.flatnonzero(same)
        firsts.append(j)
        seconds.append(j + k)
        k += 1
    empty = np.empty(0, dtype=np.int64)
    if not firsts:
        return empty, empty, empty, np.empty(0), np.empty(0)
    i, j = np.concatenate(firsts), np.concatenate(seconds)
    ga, gb = gid[i], gid[j]
    ta, tb = tile_of[i], tile_of[j]
    n_tiles = int(tile_of.max()) + 1
    # how many points of instance g the other tile t also saw: keyed (g, t), both directions
    seen_keys = np.concatenate(
        [np.where(ga >= 0, ga * n_tiles + tb, -1), np.where(gb >= 0, gb * n_tiles + ta, -1)]
    )
    seen_keys = seen_keys[seen_keys >= 0]
    seen_unique, seen_count = np.unique(seen_keys, return_counts=True)

    labelled = (ga >= 0) & (gb >= 0)
    ga, gb, ta, tb = ga[labelled], gb[labelled], ta[labelled], tb[labelled]
    lo_id, hi_id = np.minimum(ga, gb), np.maximum(ga, gb)
    pair_keys, shared = np.unique(lo_id * n_ids + hi_id, return_counts=True)
    a, b = pair_keys // n_ids, pair_keys % n_ids
    # the tile of an id is fixed, so look it up from any occurrence
    tile_of_id = np.full(n_ids, -1, dtype=np.int64)
    tile_of_id[ga] = ta
    tile_of_id[gb] = tb

    def seen(g: np.ndarray, t: np.ndarray) -> np.ndarray:
        pos = np.searchsorted(seen_unique, g * n_tiles + t)
        return seen_count[pos]

    size_a = seen(a, tile_of_id[b])
    size_b = seen(b, tile_of_id[a])
    iou = shared / np.maximum(size_a + size_b - shared, 1)
    contained = shared / np.maximum(np.minimum(size_a, size_b), 1)
    return a, b, shared, iou, contained


def merge_tile_labels(
    n_points: int,
    tiles: list[Tile],
    tile_labels: list[np.ndarray],
    min_overlap_iou: float = DEFAULT_MIN_OVERLAP_IOU,
    min_shared: int | None = DEFAULT_MIN_SHARED,
    min_contained: float = DEFAULT_MIN_CONTAINED,
) -> np.ndarray:
    """Return int32 labels (n_points,), instances 0..K-1, -1 where no core tile labelled a point.

    `tile_labels[t]` holds tile t's labels for `tiles[t].points` (0..K_t-1, -1 = none).
    Two instances of different tiles are joined when, over the points both tiles saw, their
    IoU is at least `min_overlap_iou`, or they share at least `min_shared` points that are
    at least `min_contained` of the smaller one (an object one tile sees in pieces; the
    fraction keeps a border shift between two neighbouring segments from joining them;
    min_shared=None: the IoU alone decides). Joins are transitive (connected components).
    Each point then takes the joined label of its core tile. Final ids are numbered by
    their lowest point index, so the result does not depend on how each tile numbered its
    instances.
    """
    if not tiles:
        if tile_labels:
            raise TilingError(f"{len(tile_labels)} label arrays for 0 tiles")
        return np.full(n_points, -1, dtype=np.int32)
    point, tile_of, gid, n_ids = _tile_instance_ids(tiles, tile_labels)
    if len(point) and (point.min() < 0 or point.max() >= n_points):
        raise TilingError(f"tile point indices fall outside the {n_points} points")
    labels = np.full(n_points, -1, dtype=np.int32)
    if n_ids == 0:
        return labels
    a, b, shared, iou, contained = _overlap_pairs(point, tile_of, gid, n_ids)
    join = iou >= min_overlap_iou
    if min_shared is not None:
        join |= (shared >= min_shared) & (contained >= min_contained)
    graph = coo_matrix(
        (np.ones(int(join.sum()), dtype=np.int8), (a[join], b[join])), shape=(n_ids, n_ids)
    )
    _, component = connected_components(graph, directed=False)

    core_entries = np.concatenate([t.in_core for t in tiles])
    core_point, core_gid = point[core_entries], gid[core_entries]
    has_label = core_gid >= 0
    merged = np.full(n_points, -1, dtype=np.int64)
    merged[core_point[has_label]] = component[core_gid[has_label]]
    index = np.flatnonzero(merged >= 0)
    if not len(index):
        return labels
    comp = merged[index]
    # number components by the first point carrying them: deterministic, order-free
    first = np.full(int(component.max()) + 1, n_points, dtype=np.int64)
    np.minimum.at(first, comp, index)
    used = np.flatnonzero(first < n_points)
    rank = np.full(len(first), -1, dtype=np.int64)
    rank[used[np.argsort(first[used], kind="stable")]] = np.arange(len(used))
    labels[index] = rank[comp].astype(np.int32)
    return labels


# ----------------------------------------------------------------------------- the engine


@dataclass(frozen=True)
class TileMethod:
    """A segmentation method as the tiling engine runs it on tiles.

    `run(xyz, rgb, **options)` segments points where they lie (no own-frame step, so every
    tile keeps the voxel grid of the whole cloud); for a process pool it must pickle (a
    module-level function, or a functools.partial of one). `voxel_size` is the method's
    default voxel size (None, metres or "auto"), `auto_voxel` the rule "auto" follows (None:
    the baselines' `BASELINE_AUTO_VOXEL`), and `tile_extent` the default of the method's own
    `tile_extent` option (None: the method has no such option and never tiles by itself).
    `carry(options, colour)` is the fraction of the voxel size at which the tiles carry a
    cloud with colour or without (None: 1, the method's own working set): a learned method's
    surface units and features are computed from the points under each working voxel.
    `model.methods.tile_method(name)` builds one for a registered method.
    """

    run: MethodFn
    voxel_size: float | str | None = None
    auto_voxel: AutoVoxel | None = None
    tile_extent: float | None = None
    carry: Callable[[dict[str, Any], bool], float] | None = None


def as_tile_method(method: TileMethod | MethodFn) -> TileMethod:
    """Return `method` as a TileMethod (a bare function: no defaults, no tiles of its own)."""
    if isinstance(method, TileMethod):
        return method
    if not callable(method):
        raise TilingError(
            f"the method to tile must be a function or model.methods.tile_method(name), "
            f"got {method!r}"
        )
    return TileMethod(run=method)


def own_tile_extent(method: TileMethod, options: dict[str, Any]) -> float:
    """Return the metres of the tiles `method` would cut by itself under `options` (0: none)."""
    if method.tile_extent is None:
        return 0.0
    value = options.get("tile_extent", method.tile_extent)
    try:
        extent = float(value)
    except (TypeError, ValueError):
        extent = float("nan")
    if isinstance(value, bool) or not math.isfinite(extent) or extent < 0:
        raise TilingError(f"option tile_extent must be a number of metres >= 0, got {value!r}")
    return extent


def outer_tile_size(method: TileMethod, options: dict[str, Any], tile_size: float) -> float:
    """Return the tile size the engine cuts for `method`: `tile_size`, but no larger than the
    method's own tile extent when it has one (its tiles then hold at most its trained size)."""
    own = own_tile_extent(method, options)
    if own > 0 and isinstance(tile_size, int | float) and own < tile_size:
        return own
    return tile_size


def tile_options(method: TileMethod, options: dict[str, Any]) -> dict[str, Any]:
    """Return the options every tile of `method` gets: `options`, with `tile_extent=0` (and
    no `tile_workers`) for a method that tiles by itself, so a tile is never tiled again."""
    if method.tile_extent is None:
        return dict(options)
    own_tile_extent(method, options)  # a bad value is an error, not silently replaced
    # The engine's executor runs the tiles, so the method's own tile_workers has no say.
    return {k: v for k, v in options.items() if k != "tile_workers"} | {"tile_extent": 0.0}


def fixed_voxel_size(
    method: TileMethod, xyz: np.ndarray, options: dict[str, Any]
) -> dict[str, Any]:
    """Return options with an "auto" voxel size resolved once, on the whole cloud.

    Left to each tile, "auto" would pick a size from the tile's extent, so neighbouring
    tiles would work at different resolutions and disagree in their overlap.
    """
    if options.get("voxel_size", method.voxel_size) != "auto":
        return options
    return {**options, "voxel_size": auto_voxel_size(xyz, _auto_rule(method))}


def carried_voxel_size(
    method: TileMethod, voxel_size: float, options: dict[str, Any], colour: bool
) -> float:
    """Return the voxel size (metres) of the points a tiled run of `method` at `voxel_size`
    gives the tiles of a cloud with colour or without: `voxel_size` times
    `method.carry(options, colour)`, or `voxel_size` itself."""
    fraction = 1.0 if method.carry is None else float(method.carry(options, colour))
    return float(voxel_size) * min(max(fraction, 1e-3), 1.0)


def _auto_rule(method: TileMethod) -> AutoVoxel:
    return method.auto_voxel or BASELINE_AUTO_VOXEL


@dataclass
class TilePlan:
    """What the engine cut: the tiles, the tile size and overlap used, the tiles' options."""

    tiles: list[Tile]
    tile_size: float
    overlap: float
    options: dict[str, Any]


def plan_for(
    xyz: np.ndarray,
    method: TileMethod,
    tile_size: float,
    overlap: float,
    options: dict[str, Any],
) -> TilePlan:
    """Return the tile plan of finite points `xyz` for `method` under `options`.

    The tiles are at most `outer_tile_size` metres, an "auto" voxel size is resolved once on
    the whole cloud and methods that tile by themselves get `tile_extent=0` (`tile_options`).
    TilingError for bad parameters or points.
    """
    size = outer_tile_size(method, options, tile_size)
    tiles = plan_tiles(xyz, size, overlap)  # checks the parameters and the points
    if not tiles:
        return TilePlan([], float(size), float(overlap), dict(options))
    resolved = tile_options(method, fixed_voxel_size(method, xyz, options))
    return TilePlan(tiles, float(size), float(overlap), resolved)


def run_tile(
    method: TileMethod, xyz: np.ndarray, rgb: np.ndarray | None, options: dict[str, Any]
) -> SegmentResult:
    """Segment one tile's points with `method` (where they lie); returns the method's result.

    Every executor runs its tiles through this function: in this process, in a process
    pool, and in the service's Celery tile tasks (`worker.tiled.run_tile`). The result's
    stats gain `tile_seconds`, the tile's wall time where it ran."""
    started = time.perf_counter()
    result = method.run(xyz, rgb, **options)
    result.stats["tile_seconds"] = time.perf_counter() - started
    return result


TileInput = Callable[[Tile], tuple[np.ndarray, np.ndarray | None]]


class TileExecutor(Protocol):
    """Runs the tiles of a plan; returns their results in tile order.

    `progress` (may be None) hears the fraction of all tile points done; True from it
    cancels (SegmentationCancelled). `workers` is how many tiles run at once.
    """

    workers: int

    def run(
        self,
        method: TileMethod,
        tiles: list[Tile],
        tile_input: TileInput,
        options: dict[str, Any],
        progress: ProgressFn | None,
    ) -> list[SegmentResult]: ...


class InProcessExecutor:
    """Runs the tiles one after another in this process."""

    workers = 1

    def run(
        self,
        method: TileMethod,
        tiles: list[Tile],
        tile_input: TileInput,
        options: dict[str, Any],
        progress: ProgressFn | None,
    ) -> list[SegmentResult]:
        """Return the tiles' results in tile order (see TileExecutor)."""
        total = float(sum(len(t) for t in tiles)) or 1.0
        results: list[SegmentResult] = []
        done = 0.0
        for t in tiles:
            tile_opts = dict(options)
            if progress is not None:
                tile_opts["progress"] = _tile_progress(progress, done, len(t), total, t.index)
            results.append(run_tile(method, *tile_input(t), tile_opts))
            done += len(t)
            if progress is not None and progress(done / total, {"tiles_done": t.index + 1}):
                raise SegmentationCancelled("cancelled between tiles")
        return results


class ProcessPoolTileExecutor:
    """Runs the tiles in `workers` spawned processes, biggest first, each process limited to
    its share of the CPU threads; a tile's input is cut when a process is about to need it."""

    def __init__(self, workers: int) -> None:
        self.workers = workers

    def run(
        self,
        method: TileMethod,
        tiles: list[Tile],
        tile_input: TileInput,
        options: dict[str, Any],
        progress: ProgressFn | None,
    ) -> list[SegmentResult]:
        """Return the tiles' results in tile order (see TileExecutor)."""
        workers = min(self.workers, len(tiles))
        threads = max(1, (os.cpu_count() or 1) // workers)
        sizes = np.array([len(t) for t in tiles], dtype=np.float64)
        total = float(sizes.sum()) or 1.0
        results: list[SegmentResult | None] = [None] * len(tiles)
        done, tiles_done = 0.0, 0
        order = iter(np.argsort(-sizes, kind="stable").tolist())
        with ProcessPoolExecutor(
            max_workers=workers,
            mp_context=get_context("spawn"),  # fork after torch/OpenMP threads can deadlock
            initializer=_limit_threads,
            initargs=(threads,),
        ) as pool:
            pending: dict[Future, int] = {}

            def submit_next() -> None:
                i = next(order, None)
                if i is not None:
                    future = pool.submit(run_tile, method, *tile_input(tiles[i]), dict(options))
                    pending[future] = i

            # One tile waiting beyond the running ones keeps every process busy; the rest
            # are cut from the cloud only when a process frees, so their copies are not
            # all held (and sent) at once.
            for _ in range(workers + 1):
                submit_next()
            try:
                while pending:
                    finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for future in finished:
                        i = pending.pop(future)
                        results[i] = future.result()
                        done += sizes[i]
                        tiles_done += 1
                        if progress is not None and progress(
                            done / total, {"tiles_done": tiles_done}
                        ):
                            raise SegmentationCancelled("cancelled between tiles")
                        submit_next()
            except BaseException:
                for future in pending:
                    future.cancel()
                raise
        return results  # type: ignore[return-value]


def local_executor(workers: int | None = 1) -> TileExecutor:
    """Return the executor for `workers` local tile processes (`local_workers`): in this
    process for 1, else a spawned process pool."""
    count = local_workers(workers)
    return InProcessExecutor() if count == 1 else ProcessPoolTileExecutor(count)


def local_workers(requested: int | None = None) -> int:
    """Return how many tile processes to run here: `requested`, or (None) the usable cores;
    1 inside a daemonic process (a Celery prefork child may not start processes) and inside
    a tile process (its pool already holds the cores)."""
    if current_process().daemon or in_tile_process():
        return 1
    return usable_cores() if requested is None else requested


def _limit_threads(threads: int) -> None:
    """Pool initializer: keep each tile process to its share of the cores."""
    os.environ[TILE_PROCESS_ENV] = "1"  # no pools inside, and one torch thread
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(threads)


def _tile_progress(
    progress: ProgressFn, done: float, size: int, total: float, index: int
) -> ProgressFn:
    """Return a tile's progress callback that reports the fraction of all tile points."""

    def report(fraction: float, info: dict) -> bool | None:
        return progress((done + fraction * size) / total, {**info, "tile": index})

    return report


def segment_tiled(
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    method: TileMethod | MethodFn,
    tile_size: float = DEFAULT_TILE_SIZE,
    overlap: float = DEFAULT_OVERLAP,
    workers: int = 1,
    progress: ProgressFn | None = None,
    min_overlap_iou: float = DEFAULT_MIN_OVERLAP_IOU,
    min_shared: int | None = DEFAULT_MIN_SHARED,
    min_contained: float = DEFAULT_MIN_CONTAINED,
    executor: TileExecutor | None = None,
    **options: Any,
) -> SegmentResult:
    """Segment finite points `xyz` (N,3) tile by tile; returns int32 labels 0..K-1 for all N.

    Plan (`plan_for`), run every tile (`executor`, default `local_executor(workers)`: in
    this process for workers=1, else a spawned pool; 1 inside a daemonic or tile process),
    merge (`merge_tile_labels`). Every tile is segmented where it lies, so all tiles share
    the voxel grid of the whole cloud: the grid `model.large.streaming` builds for files too large
    to load, anchored at the coordinate origin. The tiled paths therefore give the same
    labels in memory, streamed and through the service's tile tasks; unlike a whole-cloud
    run, a translated copy can get other labels (the grid falls elsewhere on the points).

    `method` is `model.methods.tile_method(name)` or a method function; `options` go to it
    (see `plan_for`). `progress` receives the fraction of all tile points done (the sum over
    tiles); returning True cancels (SegmentationCancelled). stats: tiles, workers,
    tile_size, overlap, tile_points, tile_seconds (each tile's wall time, in tile order),
    tile_instances, joined_instances, seconds, and `per_tile` (each tile's own stats).
    """
    started = time.perf_counter()
    xyz = np.asarray(xyz, dtype=np.float64)
    if rgb is not None and len(rgb) != len(xyz):
        raise TilingError(f"{len(rgb)} colours for {len(xyz)} points")
    if not isinstance(workers, int) or workers < 1:
        raise TilingError(f"workers must be a positive integer, got {workers!r}")
    method = as_tile_method(method)
    plan = plan_for(xyz, method, tile_size, overlap, options)
    if not plan.tiles:
        return SegmentResult(np.empty(0, dtype=np.int32), {"tiles": 0, "seconds": 0.0})
    if executor is None:
        executor = local_executor(workers)
    if len(plan.tiles) <= 1:
        executor = InProcessExecutor()

    def tile_input(t: Tile) -> tuple[np.ndarray, np.ndarray | None]:
        return xyz[t.points], None if rgb is None else rgb[t.points]

    results = executor.run(method, plan.tiles, tile_input, plan.options, progress)
    labels = merge_tile_labels(
        len(xyz),
        plan.tiles,
        [r.labels for r in results],
        min_overlap_iou=min_overlap_iou,
        min_shared=min_shared,
        min_contained=min_contained,
    )
    instances_before = sum(int(r.labels.max()) + 1 for r in results if len(r.labels))
    instances = int(labels.max()) + 1 if len(labels) else 0
    stats: dict[str, Any] = {
        "tiles": len(plan.tiles),
        "workers": min(executor.workers, len(plan.tiles)),
        "tile_size": plan.tile_size,
        "overlap": plan.overlap,
        "tile_points": [len(t) for t in plan.tiles],
        "tile_seconds": [float(r.stats.get("tile_seconds", 0.0)) for r in results],
        "tile_instances": instances_before,
        "joined_instances": instances_before - instances,
        "per_tile": [r.stats for r in results],
        "seconds": time.perf_counter() - started,
    }
    return SegmentResult(labels=labels, stats=stats)


def segment_large(
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    method: TileMethod | MethodFn,
    voxel_size: float | str | None = None,
    tile_size: float = DEFAULT_TILE_SIZE,
    overlap: float = DEFAULT_OVERLAP,
    workers: int = 1,
    progress: ProgressFn | None = None,
    executor: TileExecutor | None = None,
    **options: Any,
) -> SegmentResult:
    """Segment a large cloud through a voxel-equalized copy; returns int32 labels for every
    point.

    The voxel size is `voxel_size` metres (None or "auto": the method's numeric default if
    it has one, else its auto-voxel rule on the cloud). The cloud is voxel-equalized once at
    `carried_voxel_size` (the voxel size itself for the baselines, a fraction of it for the
    learned methods on a cloud with colour), that copy is segmented tile by tile
    (`segment_tiled`, the method given the voxel size), and every input point takes the
    label of its carried voxel's representative. stats: those of segment_tiled plus points,
    working_points (the carried points), voxel_size and carried_voxel_size.
    """
    started = time.perf_counter()
    xyz = np.asarray(xyz, dtype=np.float64)
    method = as_tile_method(method)
    if voxel_size is None:
        voxel_size = method.voxel_size
    if voxel_size is None or voxel_size == "auto":
        voxel_size = auto_voxel_size(xyz, _auto_rule(method))
    carried = carried_voxel_size(method, float(voxel_size), options, rgb is not None)
    vox = voxelize(xyz, carried)
    rep = vox.representative
    result = segment_tiled(
        xyz[rep],
        None if rgb is None else rgb[rep],
        method,
        tile_size=tile_size,
        overlap=overlap,
        workers=workers,
        progress=progress,
        executor=executor,
        voxel_size=float(voxel_size),
        **options,
    )
    labels = result.labels[vox.inverse]
    stats = {
        **result.stats,
        "points": len(xyz),
        "working_points": len(rep),
        "voxel_size": float(voxel_size),
        "carried_voxel_size": carried,
        "seconds": time.perf_counter() - started,
    }
    return SegmentResult(labels=labels, stats=stats)
