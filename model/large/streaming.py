"""Large files without loading them: a streamed working set, and labels streamed back out.

`stream_working_set` reads a point cloud file chunk by chunk (model.io.iter_point_chunks:
LAS/LAZ decode per chunk, binary PLY slices a memory map, text parses per block) and
builds the same working set as `model.geometry.features.voxelize` would on the whole cloud: one
representative per occupied voxel, the input point nearest to its voxel's centroid (ties:
the earliest). It takes two passes (the centroids must be complete before the nearest
point can be chosen), and holds only the per-voxel tables plus one chunk.

`stream_labels` re-reads the input chunk by chunk, gives every point its voxel's label
and writes labels and labelled clouds chunk by chunk (PLY with the final count in the
header, LAS/LAZ through laspy's chunked writer, .npy through a memory map), so the whole
path from file to result holds the working set and one chunk, never the raw cloud.

Voxel keys are packed into one int64 (21 bits per axis, around the first chunk's
points), whose order is the lexicographic (x, y, z) order voxelize uses, so the working
points come out in the same order as `xyz[voxelize(xyz).representative]`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Self

import numpy as np

from model.geometry.coordinate_units import (
    DEFAULT_UNITS,
    CoordinateUnits,
    check_units,
    in_metres,
    resolve_units,
)
from model.io import PointCloud, PointCloudError, iter_point_chunks
from model.io.cloud import PathLike
from model.io.intensity import check_intensity_mode, grey_from_intensity

if TYPE_CHECKING:
    from model.geometry.features import AutoVoxel

DEFAULT_CHUNK_POINTS = 1_000_000
AXIS_BITS = 21
AXIS_SPAN = 1 << AXIS_BITS
LABEL_FORMATS = ("npy", "csv", "txt", "json")
CLOUD_FORMATS = ("ply", "las", "laz")
AUTO_SAMPLE_POINTS = 2_000_000

# Called after each chunk with (points read so far, total points or None).
ChunkProgress = Callable[[int, int | None], None]


class StreamingError(PointCloudError):
    """Raised when a file cannot be streamed as asked; str(e) is a message for a user."""


@dataclass
class WorkingSet:
    """The voxel representatives of a whole file, in voxel-key order.

    `keys` are the sorted packed voxel codes (see `pack`), `xyz`/`rgb` the representative
    points (rgb None when the file has no colour), `counts` the input points per voxel and
    `source_index` the representative's index in the file. `points` counts every input
    point, `invalid_points` those with non-finite coordinates; `low`/`high` bound the
    finite coordinates.
    """

    voxel_size: float
    origin: np.ndarray
    keys: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray | None
    counts: np.ndarray
    source_index: np.ndarray
    points: int
    invalid_points: int
    low: np.ndarray
    high: np.ndarray
    intensity: np.ndarray | None = None  # the representatives' intensity, when asked for

    def __len__(self) -> int:
        return len(self.keys)

    def voxel_of(self, xyz: np.ndarray) -> np.ndarray:
        """Return each finite point's index into the working set (-1 where none holds it)."""
        codes = pack(voxel_keys(xyz, self.voxel_size), self.origin)
        if not len(self.keys):
            return np.full(len(codes), -1, dtype=np.int64)
        pos = np.minimum(searchsorted_unordered(self.keys, codes), len(self.keys) - 1)
        return np.where((codes >= 0) & (self.keys[pos] == codes), pos, -1)


def searchsorted_unordered(table: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Return `np.searchsorted(table, values)` (the same indices) for values in any order.

    numpy starts each binary search from the one before when the values come sorted, so
    sorting a chunk's codes first and putting the answers back in their order is an order
    of magnitude faster against a table of millions of voxels than searching them as they
    come (0.05 s against 0.6 s for 500,000 codes in 10M): it was half of a 32M-point
    streamed segmentation.
    """
    order = np.argsort(values)
    pos = np.empty(len(values), dtype=np.intp)
    pos[order] = np.searchsorted(table, values[order])
    return pos


def voxel_keys(xyz: np.ndarray, voxel_size: float) -> np.ndarray:
    """Return the integer (N, 3) voxel keys floor(xyz / voxel_size), as voxelize computes them."""
    return np.floor(xyz / voxel_size).astype(np.int64)


def pack(keys: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Return int64 codes of voxel `keys` relative to `origin`; -1 for keys out of range."""
    rel = keys - origin
    ok = ((rel >= 0) & (rel < AXIS_SPAN)).all(axis=1)
    codes = (rel[:, 0] << (2 * AXIS_BITS)) | (rel[:, 1] << AXIS_BITS) | rel[:, 2]
    return np.where(ok, codes, -1)


def _finite_chunks(
    path: PathLike,
    chunk_points: int,
    format: str | None,
    start: int = 0,
    stop: int | None = None,
) -> Iterator[tuple[int, PointCloud, np.ndarray]]:
    """Yield (index of the chunk's first point, chunk, finite mask) over the file's points
    [start, stop) (stop None: to the end)."""
    for chunk in iter_point_chunks(path, chunk_points, format, start, stop):
        yield start, chunk, chunk.finite_mask()
        start += len(chunk)


def _check_voxel_size(voxel_size: float) -> float:
    if not isinstance(voxel_size, int | float) or not np.isfinite(voxel_size) or voxel_size <= 0:
        raise StreamingError(f"voxel size must be a positive number of metres, got {voxel_size!r}")
    return float(voxel_size)


def estimate_voxel_size(
    path: PathLike,
    chunk_points: int = DEFAULT_CHUNK_POINTS,
    format: str | None = None,
    rule: AutoVoxel | None = None,
) -> float:
    """Return `auto_voxel_size` (by `rule`, None: the baselines' rule) of an evenly strided
    sample of the file's finite points.

    One extra pass; the sample keeps at most about AUTO_SAMPLE_POINTS points of each chunk
    scaled so the whole sample stays bounded whatever the file size.
    """
    from model.geometry.features import BASELINE_AUTO_VOXEL, auto_voxel_size

    sample, _ = file_sample(path, chunk_points, format)
    return auto_voxel_size(sample, rule or BASELINE_AUTO_VOXEL)


def file_sample(
    path: PathLike, chunk_points: int = DEFAULT_CHUNK_POINTS, format: str | None = None
) -> tuple[np.ndarray, int]:
    """Return (an evenly strided sample of about AUTO_SAMPLE_POINTS of the file's finite
    points, the file's point count); one pass. StreamingError when no point is finite."""
    from model.io import inspect_point_cloud

    total = inspect_point_cloud(path, format).points
    sample = sample_of_range(path, sample_stride(total), 0, None, chunk_points, format)
    if not len(sample):
        raise StreamingError(f"{path}: no point has finite coordinates")
    return sample, int(total)


def sample_stride(total: int) -> int:
    """Return the stride of `file_sample` for a file of `total` points (by its header)."""
    return max(1, total // AUTO_SAMPLE_POINTS)


def sample_of_range(
    path: PathLike,
    stride: int,
    start: int,
    stop: int | None,
    chunk_points: int = DEFAULT_CHUNK_POINTS,
    format: str | None = None,
    progress: ChunkProgress | None = None,
) -> np.ndarray:
    """Return the (K, 3) finite points of the file's range [start, stop) (stop None: to the
    end) whose index in the file is a multiple of `stride`, in file order: the ranges'
    samples of consecutive ranges, joined, are `file_sample`'s sample. `progress` hears
    (points done, points in the range or None) after each chunk."""
    parts = [np.empty((0, 3))]
    done = 0
    for first, chunk, finite in _finite_chunks(path, chunk_points, format, start, stop):
        take = finite & ((np.arange(len(chunk)) + first) % stride == 0)
        parts.append(chunk.xyz[take])
        done += len(chunk)
        if progress is not None:
            progress(done, None if stop is None else stop - start)
    return np.concatenate(parts)


def needs_sample(method: str, units: object, voxel_size: float | str | None) -> bool:
    """Return whether the file's units or voxel size for `method` are decided on a sample
    ("auto" units, or an "auto" voxel size, the method's default one included)."""
    from model.methods import method_defaults

    if voxel_size is None:
        voxel_size = method_defaults(method).get("voxel_size")
    return check_units(units) == "auto" or voxel_size is None or voxel_size == "auto"


def units_and_voxel(
    method: str,
    units: object,
    voxel_size: float | str | None,
    sample: np.ndarray | None = None,
    total: int | None = None,
) -> tuple[CoordinateUnits, float]:
    """Return (the coordinate units, the voxel size in metres) of a file of `total` points
    for `method`, "auto" ones decided on `sample` (`file_sample`'s; needed only where
    `needs_sample`). CoordinateUnitsError for a bad unit."""
    from model.geometry.features import auto_voxel_size
    from model.methods import auto_voxel_rule, method_defaults

    name = check_units(units)
    if voxel_size is None:
        voxel_size = method_defaults(method).get("voxel_size")
    auto_voxel = voxel_size is None or voxel_size == "auto"
    if name != "auto" and not auto_voxel:
        return resolve_units(name, np.empty((0, 3))), _check_voxel_size(voxel_size)
    if sample is None:
        raise ValueError("auto units or an auto voxel size need the file's sample")
    found = resolve_units(name, sample, points_in_cloud=total)
    if not auto_voxel:
        return found, _check_voxel_size(voxel_size)
    return found, auto_voxel_size(in_metres(sample, found), auto_voxel_rule(method))


def streamed_units_and_voxel(
    path: PathLike,
    method: str,
    units: object,
    voxel_size: float | str | None,
    chunk_points: int = DEFAULT_CHUNK_POINTS,
    format: str | None = None,
) -> tuple[CoordinateUnits, float]:
    """Return (the file's coordinate units, the voxel size in metres) for a streamed run of
    `method`: "auto" units are decided once on a strided sample of the whole file (the pass
    an "auto" voxel size needs too), never per chunk or tile. CoordinateUnitsError for a
    bad unit."""
    if not needs_sample(method, units, voxel_size):
        return units_and_voxel(method, units, voxel_size)
    sample, total = file_sample(path, chunk_points, format)
    return units_and_voxel(method, units, voxel_size, sample, total)


def _merge_sorted(
    keys: np.ndarray, tables: list[np.ndarray], new_keys: np.ndarray, new_tables: list[np.ndarray]
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Add per-voxel `new_tables` (at sorted unique `new_keys`) into the running tables."""
    pos = np.searchsorted(keys, new_keys)
    found = pos < len(keys)
    found[found] = keys[pos[found]] == new_keys[found]
    for table, add in zip(tables, new_tables, strict=True):
        table[pos[found]] += add[found]
    fresh = ~found
    if not fresh.any():
        return keys, tables
    at = pos[fresh]
    keys = np.insert(keys, at, new_keys[fresh])
    tables = [
        np.insert(table, at, add[fresh], axis=0)
        for table, add in zip(tables, new_tables, strict=True)
    ]
    return keys, tables


def _voxel_sums(codes: np.ndarray, local: np.ndarray) -> tuple[np.ndarray, ...]:
    """Return (sorted unique codes, per-code sums of `local` (V, 3), per-code counts)."""
    unique, inverse = np.unique(codes, return_inverse=True)
    sums = np.stack(
        [np.bincount(inverse, weights=local[:, a], minlength=len(unique)) for a in range(3)],
        axis=1,
    )
    return unique, sums, np.bincount(inverse, minlength=len(unique))


def stream_working_set(
    path: PathLike,
    voxel_size: float,
    chunk_points: int = DEFAULT_CHUNK_POINTS,
    format: str | None = None,
    progress: ChunkProgress | None = None,
    keep_intensity: bool = False,
) -> WorkingSet:
    """Return the working set of the file at `path` (see WorkingSet), read chunk by chunk.

    `keep_intensity` also keeps the representatives' `intensity` field (float64; None when
    the file has none), for `model.io.intensity`.

    The representatives equal those of `model.geometry.features.voxelize` on the whole file's
    finite points; memory is the per-voxel tables plus one chunk. `progress` hears after
    each chunk of both passes (points done out of twice the file's points).
    Raises StreamingError when no point is finite or the cloud spans more than 2^21
    voxels along an axis, and the readers' PointCloudError for a bad file.
    """
    voxel_size = _check_voxel_size(voxel_size)
    origin: np.ndarray | None = None
    keys = np.empty(0, dtype=np.int64)
    sums = np.empty((0, 3), dtype=np.float64)
    counts = np.empty(0, dtype=np.int64)
    low = np.full(3, np.inf)
    high = np.full(3, -np.inf)
    total = invalid = 0
    has_rgb = has_intensity = False
    for _, chunk, finite in _finite_chunks(path, chunk_points, format):
        total += len(chunk)
        invalid += int(len(chunk) - finite.sum())
        has_rgb = has_rgb or chunk.rgb is not None
        has_intensity = has_intensity or (keep_intensity and "intensity" in chunk.fields)
        xyz = chunk.xyz[finite]
        if len(xyz):
            low = np.minimum(low, xyz.min(axis=0))
            high = np.maximum(high, xyz.max(axis=0))
            if origin is None:
                origin = _origin_of(xyz, voxel_size)
            unique, chunk_sums, chunk_counts = _voxel_sums(
                *_codes_and_offsets(path, xyz, voxel_size, origin)
            )
            keys, (sums, counts) = _merge_sorted(
                keys, [sums, counts], unique, [chunk_sums, chunk_counts]
            )
        if progress is not None:
            progress(total, None)
    if origin is None:
        raise StreamingError(f"{path}: none of its {total:,} points has finite coordinates")
    centroid = sums / counts[:, None].astype(np.float64)
    del sums
    picks = _Picks.empty(len(keys), has_rgb, has_intensity)
    corner = _key_corners(keys, origin, voxel_size)
    done = 0
    for start, chunk, finite in _finite_chunks(path, chunk_points, format):
        picks.add(chunk, start, finite, keys, origin, voxel_size, corner, centroid)
        done += len(chunk)
        if progress is not None:
            progress(total + done, 2 * total)
    if done != total:
        raise StreamingError(f"{path}: the second read gave {done:,} points, the first {total:,}")
    return WorkingSet(
        voxel_size=voxel_size,
        origin=origin,
        keys=keys,
        xyz=picks.xyz,
        rgb=picks.rgb,
        counts=counts,
        source_index=picks.index,
        points=total,
        invalid_points=invalid,
        low=low,
        high=high,
        intensity=picks.intensity,
    )


def _codes_and_offsets(
    path: PathLike, xyz: np.ndarray, voxel_size: float, origin: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Return (the packed voxel codes of finite points `xyz`, their offsets from their voxel's
    corner); StreamingError when a key falls outside the packable range."""
    point_keys = voxel_keys(xyz, voxel_size)
    return _checked_codes(path, point_keys, origin, voxel_size), xyz - point_keys * voxel_size


@dataclass
class _Picks:
    """The point nearest its voxel's centroid so far, per voxel (pass 2 of the working set):
    squared distance (inf: none yet), coordinates, colour, intensity, index in the file."""

    best: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray | None
    intensity: np.ndarray | None
    index: np.ndarray

    @classmethod
    def empty(cls, m: int, has_rgb: bool, has_intensity: bool) -> _Picks:
        """Return the picks of `m` voxels before any point was seen."""
        return cls(
            best=np.full(m, np.inf),
            xyz=np.zeros((m, 3)),
            rgb=np.zeros((m, 3), dtype=np.uint8) if has_rgb else None,
            intensity=np.full(m, np.nan) if has_intensity else None,
            index=np.full(m, -1, dtype=np.int64),
        )

    def add(
        self,
        chunk: PointCloud,
        start: int,
        finite: np.ndarray,
        keys: np.ndarray,
        origin: np.ndarray,
        voxel_size: float,
        corner: np.ndarray,
        centroid: np.ndarray,
    ) -> None:
        """Take the chunk's points (the first at index `start` of the file) nearer their
        voxel's centroid than the picks so far; a tie keeps the earlier pick."""
        index = np.flatnonzero(finite)
        xyz = chunk.xyz[index]
        voxel = searchsorted_unordered(keys, pack(voxel_keys(xyz, voxel_size), origin))
        local = xyz - corner[voxel]
        local -= centroid[voxel]
        dist = np.einsum("ij,ij->i", local, local)
        # per voxel of this chunk: the nearest point, the earliest among equals
        v, pick = nearest_per_voxel(voxel, dist, len(self.best))
        better = dist[pick] < self.best[v]  # strict: an earlier chunk's point wins a tie
        v, pick = v[better], pick[better]
        self.best[v] = dist[pick]
        self.xyz[v] = xyz[pick]
        self.index[v] = start + index[pick]
        if self.rgb is not None and chunk.rgb is not None:
            self.rgb[v] = chunk.rgb[index[pick]]
        if self.intensity is not None and "intensity" in chunk.fields:
            self.intensity[v] = chunk.fields["intensity"][index[pick]]


def nearest_per_voxel(voxel: np.ndarray, dist: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Return (the sorted distinct values of `voxel`, each one's position in `voxel` of its
    smallest `dist`, the first position among equal ones), for voxel indices in [0, m).

    Two unbuffered minimums (`np.minimum.at`) instead of a sort: over dense (m,) tables
    when m is at most four times the points, else over the distinct voxels."""
    n = len(voxel)
    if m <= 4 * n:
        slot, slots = voxel, m
    else:
        distinct, slot = np.unique(voxel, return_inverse=True)
        slots = len(distinct)
    best = np.full(slots, np.inf)
    np.minimum.at(best, slot, dist)
    candidate = np.flatnonzero(dist == best[slot])
    first = np.full(slots, n, dtype=np.int64)
    np.minimum.at(first, slot[candidate], candidate)
    if m <= 4 * n:
        v = np.flatnonzero(first < n)
        return v, first[v]
    return distinct, first


def _origin_of(xyz: np.ndarray, voxel_size: float) -> np.ndarray:
    """Return the packing origin the working set takes from its first finite points: their
    smallest voxel key less half the packable span on each axis."""
    return voxel_keys(xyz, voxel_size).min(axis=0) - AXIS_SPAN // 2


# ----------------------------------------------------------------------------- in parts
#
# The working set of a file in parts, for workers side by side: pass 1 per point range
# (`voxel_sums_of_range`), merged (`merge_voxel_sums`), pass 2 per range
# (`nearest_of_range`), merged (`working_set_from_parts`), equal field by field to
# `stream_working_set` of the whole file with the same chunk_points. The sums are floating
# point, so they are added in the whole stream's order: each of the file's chunks (points
# [k * chunk_points, (k + 1) * chunk_points)) is summed on its own and the chunks' tables
# are folded in file order; a range keeps the tables of the chunks it holds whole and the
# raw codes and offsets of the chunks it cuts, which the merge joins before summing. The
# nearest points need no order: the nearest to the centroid wins, the earliest in the file
# among equals, in a part as across parts.


def stream_origin(
    path: PathLike,
    voxel_size: float,
    chunk_points: int = DEFAULT_CHUNK_POINTS,
    format: str | None = None,
) -> np.ndarray:
    """Return the packing origin `stream_working_set` gives the file (from its first chunk
    with a finite point), reading only up to that chunk. StreamingError when no point is
    finite."""
    voxel_size = _check_voxel_size(voxel_size)
    total = 0
    for _, chunk, finite in _finite_chunks(path, chunk_points, format):
        total += len(chunk)
        if finite.any():
            return _origin_of(chunk.xyz[finite], voxel_size)
    raise StreamingError(f"{path}: none of its {total:,} points has finite coordinates")


class _SavedArrays:
    """A dataclass of a split part's results, stored as an .npz and read back."""

    def arrays(self) -> dict[str, np.ndarray]:
        """Return the fields as numpy arrays (for np.savez)."""
        return {name: np.asarray(value) for name, value in vars(self).items()}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> Self:
        """Return the instance whose `arrays()` gave `arrays` (0-d arrays become scalars)."""
        fields: dict[str, Any] = {}
        for name in cls.__dataclass_fields__:  # type: ignore[attr-defined]
            value = np.asarray(arrays[name])
            fields[name] = value.item() if value.ndim == 0 and value.dtype != object else value
        return cls(**fields)


@dataclass
class VoxelSums(_SavedArrays):
    """Pass 1 of the working set over the points [start, start + points) of a file.

    `chunks` are the file's chunks the range holds whole, their per-voxel tables stacked in
    `keys`/`sums`/`counts` (chunk j's rows at bounds[j]:bounds[j + 1], `sums` of the
    points' offsets from their voxel corner); `piece_chunks` the chunks it holds only part
    of, their finite points' codes and offsets stacked likewise (`piece_bounds`).
    """

    start: int
    points: int
    invalid_points: int
    low: np.ndarray
    high: np.ndarray
    has_rgb: bool
    has_intensity: bool
    chunks: np.ndarray
    bounds: np.ndarray
    keys: np.ndarray
    sums: np.ndarray
    counts: np.ndarray
    piece_chunks: np.ndarray
    piece_bounds: np.ndarray
    piece_codes: np.ndarray
    piece_offsets: np.ndarray


def voxel_sums_of_range(
    path: PathLike,
    voxel_size: float,
    origin: np.ndarray,
    start: int,
    stop: int | None,
    chunk_points: int = DEFAULT_CHUNK_POINTS,
    format: str | None = None,
    progress: ChunkProgress | None = None,
    keep_intensity: bool = False,
) -> VoxelSums:
    """Return pass 1 of the working set over the file's points [start, stop) (stop None: to
    the end) on the grid of `voxel_size` packed around `origin` (`stream_origin`).

    `progress` hears (points done, points in the range or None) after each chunk.
    StreamingError when a point falls outside the packable range.
    """
    voxel_size = _check_voxel_size(voxel_size)
    tables: list[tuple[int, tuple[np.ndarray, ...]]] = []
    pieces: list[tuple[int, np.ndarray, np.ndarray]] = []
    low, high = np.full(3, np.inf), np.full(3, -np.inf)
    done = invalid = 0
    has_rgb = has_intensity = False
    for first, chunk, finite in _finite_chunks(path, chunk_points, format, start, stop):
        done += len(chunk)
        invalid += int(len(chunk) - finite.sum())
        has_rgb = has_rgb or chunk.rgb is not None
        has_intensity = has_intensity or (keep_intensity and "intensity" in chunk.fields)
        xyz = chunk.xyz[finite]
        index, last = divmod(first, chunk_points)[0], first + len(chunk)
        # whole: from the chunk's first point to its last, or to the file's end
        whole = first % chunk_points == 0 and (
            last % chunk_points == 0 or stop is None or last < stop
        )
        if len(xyz):
            low, high = np.minimum(low, xyz.min(axis=0)), np.maximum(high, xyz.max(axis=0))
            codes, offsets = _codes_and_offsets(path, xyz, voxel_size, origin)
            if whole:
                tables.append((index, _voxel_sums(codes, offsets)))
            else:
                pieces.append((index, codes, offsets))
        if progress is not None:
            progress(done, None if stop is None else stop - start)
    return VoxelSums(
        start=start,
        points=done,
        invalid_points=invalid,
        low=low,
        high=high,
        has_rgb=has_rgb,
        has_intensity=has_intensity,
        chunks=np.array([i for i, _ in tables], dtype=np.int64),
        bounds=_bounds([len(t[0]) for _, t in tables]),
        keys=_stack([t[0] for _, t in tables], (0,), np.int64),
        sums=_stack([t[1] for _, t in tables], (0, 3), np.float64),
        counts=_stack([t[2] for _, t in tables], (0,), np.int64),
        piece_chunks=np.array([i for i, _, _ in pieces], dtype=np.int64),
        piece_bounds=_bounds([len(c) for _, c, _ in pieces]),
        piece_codes=_stack([c for _, c, _ in pieces], (0,), np.int64),
        piece_offsets=_stack([o for _, _, o in pieces], (0, 3), np.float64),
    )


def _bounds(lengths: list[int]) -> np.ndarray:
    """Return the (len + 1,) offsets of consecutive blocks of `lengths` rows."""
    return np.concatenate([[0], np.cumsum(lengths, dtype=np.int64)]).astype(np.int64)


def _stack(blocks: list[np.ndarray], empty: tuple[int, ...], dtype: type) -> np.ndarray:
    """Return `blocks` stacked along their first axis (an empty `empty`-shaped array if none)."""
    return np.concatenate(blocks).astype(dtype, copy=False) if blocks else np.empty(empty, dtype)


@dataclass
class VoxelCentroids(_SavedArrays):
    """Pass 1 of a whole file merged from its parts: the sorted voxel codes, each voxel's
    centroid (as offsets from its corner) and point count, and the file's totals."""

    voxel_size: float
    origin: np.ndarray
    keys: np.ndarray
    centroid: np.ndarray
    counts: np.ndarray
    points: int
    invalid_points: int
    low: np.ndarray
    high: np.ndarray
    has_rgb: bool
    has_intensity: bool

    def __len__(self) -> int:
        return len(self.keys)


def _check_covering(parts: list[Any], what: str) -> list[Any]:
    """Return `parts` by start; StreamingError unless they cover the file's points from 0
    without a gap or an overlap."""
    parts = sorted(parts, key=lambda part: part.start)
    expected = 0
    for part in parts:
        if part.start != expected:
            raise StreamingError(
                f"{what} do not cover the file: a part starts at point {part.start:,}, "
                f"the parts before it end at {expected:,}"
            )
        expected = part.start + part.points
    return parts


def _blocks(part: VoxelSums) -> list[tuple[int, tuple[np.ndarray, ...]]]:
    """Return the part's blocks by chunk index: (index, (keys, sums, counts)) for a chunk it
    holds whole, (index, (codes, offsets)) for one it holds a piece of."""
    blocks: list[tuple[int, tuple[np.ndarray, ...]]] = []
    for j, index in enumerate(part.chunks.tolist()):
        rows = slice(part.bounds[j], part.bounds[j + 1])
        blocks.append((index, (part.keys[rows], part.sums[rows], part.counts[rows])))
    for j, index in enumerate(part.piece_chunks.tolist()):
        rows = slice(part.piece_bounds[j], part.piece_bounds[j + 1])
        blocks.append((index, (part.piece_codes[rows], part.piece_offsets[rows])))
    return sorted(blocks, key=lambda block: block[0])


class _Fold:
    """The running per-voxel tables of pass 1, folded chunk by chunk in file order."""

    def __init__(self) -> None:
        self.keys = np.empty(0, dtype=np.int64)
        self.sums = np.empty((0, 3), dtype=np.float64)
        self.counts = np.empty(0, dtype=np.int64)

    def add(self, block: tuple[np.ndarray, ...]) -> None:
        """Fold one chunk's table in: (keys, sums, counts) or its raw (codes, offsets)."""
        unique, chunk_sums, chunk_counts = block if len(block) == 3 else _voxel_sums(*block)
        self.keys, (self.sums, self.counts) = _merge_sorted(
            self.keys, [self.sums, self.counts], unique, [chunk_sums, chunk_counts]
        )

    def add_pieces(self, pieces: list[tuple[np.ndarray, ...]]) -> None:
        """Fold in a chunk cut between parts: its pieces' points joined, then summed."""
        self.add(tuple(np.concatenate(column) for column in zip(*pieces, strict=True)))


def merge_voxel_sums(
    parts: Iterable[VoxelSums],
    voxel_size: float,
    origin: np.ndarray,
    source: PathLike = "the file",
) -> VoxelCentroids:
    """Return the file's voxel centroids from the pass-1 `parts` of consecutive ranges that
    cover it, given in file order (a generator loading one part at a time holds only that
    part and the running tables): the chunks' tables folded in file order, as
    `stream_working_set` folds them. StreamingError when a part is out of order or leaves
    a gap, or when no point is finite."""
    fold = _Fold()
    pending: dict[int, list[tuple[np.ndarray, ...]]] = {}  # pieces of chunks cut so far
    total = invalid = 0
    low, high = np.full(3, np.inf), np.full(3, -np.inf)
    has_rgb = has_intensity = False
    for part in parts:
        if part.start != total:
            raise StreamingError(
                f"the pass-1 parts do not cover {source} in order: a part starts at point "
                f"{part.start:,}, the parts before it end at {total:,}"
            )
        total += part.points
        invalid += part.invalid_points
        low, high = np.minimum(low, part.low), np.maximum(high, part.high)
        has_rgb, has_intensity = has_rgb or part.has_rgb, has_intensity or part.has_intensity
        for index, block in _blocks(part):
            for done in sorted(c for c in pending if c < index):  # no later part holds it
                fold.add_pieces(pending.pop(done))
            if len(block) == 3:
                fold.add(block)
            else:
                pending.setdefault(index, []).append(block)
    for done in sorted(pending):
        fold.add_pieces(pending.pop(done))
    if not len(fold.keys):
        raise StreamingError(f"{source}: none of its {total:,} points has finite coordinates")
    return VoxelCentroids(
        voxel_size=float(voxel_size),
        origin=np.asarray(origin),
        keys=fold.keys,
        centroid=fold.sums / fold.counts[:, None].astype(np.float64),
        counts=fold.counts,
        points=total,
        invalid_points=invalid,
        low=low,
        high=high,
        has_rgb=has_rgb,
        has_intensity=has_intensity,
    )


@dataclass
class VoxelPicks(_SavedArrays):
    """Pass 2 of the working set over the points [start, start + points) of a file: for
    each voxel the range touches (`voxel`, indices into the file's sorted keys), its point
    nearest the centroid: squared distance, coordinates, colour, intensity, file index."""

    start: int
    points: int
    voxel: np.ndarray
    dist: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray
    intensity: np.ndarray
    index: np.ndarray


def nearest_of_range(
    path: PathLike,
    grid: VoxelCentroids,
    start: int,
    stop: int | None,
    chunk_points: int = DEFAULT_CHUNK_POINTS,
    format: str | None = None,
    progress: ChunkProgress | None = None,
) -> VoxelPicks:
    """Return pass 2 of the working set over the file's points [start, stop) (stop None: to
    the end): per voxel of `grid` the range touches, its point nearest the voxel centroid
    (the earliest among equals). `rgb`/`intensity` are empty (0 rows) when `grid` has none.
    `progress` hears (points done, points in the range or None) after each chunk."""
    picks = _Picks.empty(len(grid), grid.has_rgb, grid.has_intensity)
    corner = _key_corners(grid.keys, grid.origin, grid.voxel_size)
    done = 0
    for first, chunk, finite in _finite_chunks(path, chunk_points, format, start, stop):
        picks.add(
            chunk, first, finite, grid.keys, grid.origin, grid.voxel_size, corner, grid.centroid
        )
        done += len(chunk)
        if progress is not None:
            progress(done, None if stop is None else stop - start)
    voxel = np.flatnonzero(picks.index >= 0)
    return VoxelPicks(
        start=start,
        points=done,
        voxel=voxel,
        dist=picks.best[voxel],
        xyz=picks.xyz[voxel],
        rgb=np.empty((0, 3), np.uint8) if picks.rgb is None else picks.rgb[voxel],
        intensity=np.empty(0) if picks.intensity is None else picks.intensity[voxel],
        index=picks.index[voxel],
    )


def working_set_from_parts(
    grid: VoxelCentroids, parts: list[VoxelPicks], source: PathLike = "the file"
) -> WorkingSet:
    """Return the WorkingSet of the file from its merged pass 1 (`grid`) and the pass-2
    `parts` of consecutive ranges covering it: per voxel the nearest pick, the earliest in
    the file among equals. Equal field by field to `stream_working_set` of the whole file.
    StreamingError when the parts leave a gap, read another number of points than pass 1,
    or leave a voxel without a point."""
    parts = _check_covering(parts, "the pass-2 parts")
    done = sum(part.points for part in parts)
    if done != grid.points:
        raise StreamingError(
            f"{source}: the second read gave {done:,} points, the first {grid.points:,}"
        )
    voxel = np.concatenate([part.voxel for part in parts])
    dist = np.concatenate([part.dist for part in parts])
    index = np.concatenate([part.index for part in parts])
    order = np.lexsort((index, dist, voxel))
    first = np.ones(len(order), dtype=bool)
    first[1:] = voxel[order[1:]] != voxel[order[:-1]]
    pick = order[first]
    if not np.array_equal(voxel[pick], np.arange(len(grid))):
        raise StreamingError(f"{source}: the second read left voxels without a point")
    rgb = intensity = None
    if grid.has_rgb:
        rgb = np.concatenate([part.rgb for part in parts])[pick]
    if grid.has_intensity:
        intensity = np.concatenate([part.intensity for part in parts])[pick]
    return WorkingSet(
        voxel_size=grid.voxel_size,
        origin=grid.origin,
        keys=grid.keys,
        xyz=np.concatenate([part.xyz for part in parts])[pick],
        rgb=rgb,
        counts=grid.counts,
        source_index=index[pick],
        points=grid.points,
        invalid_points=grid.invalid_points,
        low=grid.low,
        high=grid.high,
        intensity=intensity,
    )


def _checked_codes(
    path: PathLike, point_keys: np.ndarray, origin: np.ndarray, voxel_size: float
) -> np.ndarray:
    """Return packed codes; StreamingError when a key falls outside the packable range."""
    codes = pack(point_keys, origin)
    if (codes < 0).any():
        raise StreamingError(
            f"{path}: the cloud spans more than {AXIS_SPAN // 2:,} voxels of {voxel_size:g} m "
            "from its first points along an axis; use a larger voxel size"
        )
    return codes


def _key_corners(keys: np.ndarray, origin: np.ndarray, voxel_size: float) -> np.ndarray:
    """Return the (M, 3) voxel corners keys * voxel_size, as voxelize computes them."""
    mask = AXIS_SPAN - 1
    rel = np.stack([keys >> (2 * AXIS_BITS), (keys >> AXIS_BITS) & mask, keys & mask], axis=1)
    return (rel + origin) * voxel_size


# ----------------------------------------------------------------------------- writing


class _LabelWriter:
    """Writes one output file chunk by chunk (labels alone, or the labelled cloud)."""

    def __init__(self, path: PathLike, fmt: str, n_points: int, working: WorkingSet) -> None:
        self.path = Path(path)
        self.fmt = fmt
        self.n = n_points
        self.working = working
        self.written = 0
        self._file: Any = None
        self._memmap: np.ndarray | None = None
        self._dtype: np.dtype | None = None
        self._las: Any = None
        self._separate = False  # json: a value was written, the next block needs a comma
        if fmt == "npy":
            self._memmap = np.lib.format.open_memmap(
                self.path, mode="w+", dtype=np.int32, shape=(n_points,)
            )
        elif fmt in ("csv", "txt", "ply"):
            self._file = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        elif fmt == "json":
            self._file = open(self.path, "wb")  # noqa: SIM115
            self._file.write(b'{"labels": [')
        elif fmt not in ("las", "laz"):
            raise StreamingError(
                f"{self.path}: format {fmt!r} cannot be written chunk by chunk; use one of "
                f"{', '.join((*CLOUD_FORMATS, *LABEL_FORMATS))}"
            )

    def write(self, chunk: PointCloud, labels: np.ndarray) -> None:
        """Append the labels (int32, -1 = none) of the next `len(chunk)` points."""
        from model.io import ply
        from model.io.textfmt import format_rows

        if self.fmt == "npy":
            self._memmap[self.written : self.written + len(labels)] = labels
        elif self.fmt in ("csv", "txt"):
            for block in format_rows([labels.astype(np.int64)], [None]):
                self._file.write(block)
        elif self.fmt == "json":
            for block in format_rows([labels.astype(np.int64)], [None]):
                if self._separate:
                    self._file.write(b",")
                self._file.write(block[:-1].replace(b"\n", b","))
                self._separate = True
        elif self.fmt == "ply":
            columns = ply.vertex_columns(chunk, labels)
            if self._dtype is None:
                self._dtype = ply.vertex_dtype(columns)
                self._file.write(ply.header_bytes(self._dtype, self.n))
            ply.vertex_rows(columns, self._dtype).tofile(self._file)
        else:
            self._write_las(chunk, labels)
        self.written += len(labels)

    def _write_las(self, chunk: PointCloud, labels: np.ndarray) -> None:
        import laspy

        from model.io import las

        if self._las is None:
            scales, offsets = las.scale_and_offset_for(self.working.low, self.working.high)
            header = las.make_header(chunk, labels, scales, offsets)
            self._header = header
            self._las = laspy.open(str(self.path), mode="w", header=header)
        self._las.write_points(las.point_record(self._header, chunk, labels).points)

    def close(self) -> None:
        """Finish the file (closing brackets, flushing the memory map, the LAS header)."""
        if self._memmap is not None:
            self._memmap.flush()
            self._memmap = None
        if self._file is not None:
            if self.fmt == "json":
                self._file.write(b"]}")
            self._file.close()
            self._file = None
        if self._las is not None:
            self._las.close()
            self._las = None


@dataclass
class StreamedLabels:
    """What `stream_labels` wrote: point counts, instance sizes and any collected field."""

    points: int
    invalid_points: int
    instance_sizes: np.ndarray
    field: np.ndarray | None = None
    invalid_index: np.ndarray | None = None

    @property
    def instances(self) -> int:
        """Return the number of instances with at least one point."""
        return int((self.instance_sizes > 0).sum())


def stream_labels(
    path: PathLike,
    working: WorkingSet,
    working_labels: np.ndarray,
    out: PathLike | None,
    out_format: str | None = None,
    chunk_points: int = DEFAULT_CHUNK_POINTS,
    format: str | None = None,
    also: Mapping[str, PathLike] | None = None,
    collect_field: str | None = None,
    progress: ChunkProgress | None = None,
    on_chunk: Callable[[PointCloud, np.ndarray], None] | None = None,
) -> StreamedLabels:
    """Label every point of the file at `path` by its voxel and write the outputs; returns counts.

    `working_labels` has one int label per working point (-1 = none); points with
    non-finite coordinates get -1. `out` is written in `out_format` (default: its
    extension; npy, csv, txt, json: labels only; ply, las, laz: the labelled cloud, as
    `model.io.write_point_cloud` writes it), and `also` maps more formats to paths written in
    the same pass. `collect_field` returns that per-point field of the input (e.g. ground
    truth) as int64, gathered chunk by chunk. The result also lists the indices of the
    non-finite points. `on_chunk(chunk, labels)` sees every chunk with its int32 labels
    (e.g. `model.results.display.ChunkSampler.add`). Never holds more than one chunk of points.
    """
    working_labels = np.asarray(working_labels)
    if working_labels.shape != (len(working),):
        raise StreamingError(
            f"{len(working_labels)} working labels for a working set of {len(working)} points"
        )
    outputs: dict[str, PathLike] = {}
    if out is not None:
        fmt = (out_format or Path(out).suffix.lstrip(".")).lower()
        outputs[fmt] = out
    outputs.update({k.lower(): v for k, v in (also or {}).items()})
    labels_table = working_labels.astype(np.int32)
    n_labels = int(labels_table.max()) + 1 if len(labels_table) else 0
    sizes = np.zeros(max(n_labels, 0), dtype=np.int64)
    field = np.empty(working.points, dtype=np.int64) if collect_field else None
    done = invalid = 0
    invalid_parts: list[np.ndarray] = []
    with ExitStack() as stack:
        writers = []
        for fmt, target in outputs.items():
            writer = _LabelWriter(target, fmt, working.points, working)
            stack.callback(writer.close)
            writers.append(writer)
        for start, chunk, finite in _finite_chunks(path, chunk_points, format):
            if start + len(chunk) > working.points:
                raise StreamingError(f"{path}: more points than when its working set was read")
            voxel = np.full(len(chunk), -1, dtype=np.int64)
            voxel[finite] = working.voxel_of(chunk.xyz[finite])
            labels = np.where(voxel >= 0, labels_table[np.maximum(voxel, 0)], -1).astype(np.int32)
            invalid += int(len(chunk) - finite.sum())
            if invalid_parts or not finite.all():
                invalid_parts.append(start + np.flatnonzero(~finite))
            if n_labels:
                sizes += np.bincount(labels[labels >= 0], minlength=n_labels)
            if field is not None:
                if collect_field not in chunk.fields:
                    have = ", ".join(sorted(chunk.fields)) or "none"
                    raise StreamingError(
                        f"{path} has no per-point field {collect_field!r} (it has: {have})"
                    )
                field[start : start + len(chunk)] = _integer_field(chunk, collect_field)
            for writer in writers:
                writer.write(chunk, labels)
            if on_chunk is not None:
                on_chunk(chunk, labels)
            done += len(chunk)
            if progress is not None:
                progress(done, working.points)
    if done != working.points:
        raise StreamingError(
            f"{path}: read {done:,} points, its working set saw {working.points:,}"
        )
    invalid_index = np.concatenate(invalid_parts) if invalid_parts else np.empty(0, np.int64)
    return StreamedLabels(done, invalid, sizes, field, invalid_index)


def stream_point_labels(
    path: PathLike,
    working: WorkingSet,
    point_labels: np.ndarray,
    outputs: Mapping[str, PathLike],
    chunk_points: int = DEFAULT_CHUNK_POINTS,
    format: str | None = None,
    progress: ChunkProgress | None = None,
) -> int:
    """Write `outputs` (format -> path, as `stream_labels`' `also`) of the file at `path`
    labelled by `point_labels`, one label per input point (e.g. a memory map of the .npy
    `stream_labels` wrote); returns the points written.

    The same writers as `stream_labels`, so the same labels give the same bytes, without its
    per-point voxel look-up: how a labelled cloud is written again, or in a process of its
    own, once the labels are known. `working` gives the point count and the LAS bounds.
    StreamingError when the file and `point_labels` disagree on the point count.
    """
    if len(point_labels) != working.points:
        raise StreamingError(
            f"{len(point_labels):,} labels for a file whose working set saw {working.points:,}"
        )
    done = 0
    with ExitStack() as stack:
        writers = []
        for fmt, target in outputs.items():
            writer = _LabelWriter(target, fmt.lower(), working.points, working)
            stack.callback(writer.close)
            writers.append(writer)
        for chunk in iter_point_chunks(path, chunk_points, format):
            if done + len(chunk) > working.points:
                raise StreamingError(f"{path}: more points than when its working set was read")
            labels = np.asarray(point_labels[done : done + len(chunk)], dtype=np.int32)
            for writer in writers:
                writer.write(chunk, labels)
            done += len(chunk)
            if progress is not None:
                progress(done, working.points)
    if done != working.points:
        raise StreamingError(
            f"{path}: read {done:,} points, its working set saw {working.points:,}"
        )
    return done


def _integer_field(chunk: PointCloud, name: str) -> np.ndarray:
    values = np.asarray(chunk.fields[name])
    if values.dtype.kind == "f" and (
        not np.isfinite(values).all() or (values != np.round(values)).any()
    ):
        raise StreamingError(f"field {name!r} does not hold integer ids")
    return values.astype(np.int64)


def working_set_summary(working: WorkingSet) -> dict[str, Any]:
    """Return JSON-ready facts about a working set (for logs and job statistics)."""
    return {
        "points": int(working.points),
        "invalid_points": int(working.invalid_points),
        "working_points": len(working),
        "voxel_size": float(working.voxel_size),
    }


# ----------------------------------------------------------------------------- whole path

READ_SHARE = 0.1
SEGMENT_SHARE = 0.8


def resolve_voxel_size(
    path: PathLike,
    method: str,
    voxel_size: float | str | None,
    chunk_points: int = DEFAULT_CHUNK_POINTS,
    format: str | None = None,
) -> float:
    """Return the voxel size a streamed run of `method` uses (None: the method's default).

    "auto" is the method's `auto_voxel_rule` applied to a strided sample of the file
    (`estimate_voxel_size`).
    """
    from model.methods import auto_voxel_rule, method_defaults

    if voxel_size is None:
        voxel_size = method_defaults(method).get("voxel_size")
    if voxel_size is None or voxel_size == "auto":
        return estimate_voxel_size(path, chunk_points, format, auto_voxel_rule(method))
    return _check_voxel_size(voxel_size)


def streamed_carry(
    path: PathLike,
    method: str,
    voxel_size: float,
    options: Mapping[str, Any],
    format: str | None,
    intensity: str | None,
) -> float:
    """Return the voxel size (metres) at which a streamed, tiled run of `method` at
    `voxel_size` under `options` carries the file at `path` (`carried_voxel_size`), with
    colour as its header says: rgb, or with `intensity` "grey" an intensity field (what
    `working_rgb` turns into grey)."""
    from model.io import inspect_point_cloud
    from model.large.tiling import carried_voxel_size
    from model.methods import tile_method

    info = inspect_point_cloud(path, format)
    colour = info.has_rgb or (intensity == "grey" and "intensity" in info.fields)
    return carried_voxel_size(tile_method(method), voxel_size, dict(options), colour)


def working_rgb(working: WorkingSet, intensity: str | None) -> np.ndarray | None:
    """Return the rgb the method gets for `working`: its colours, or with `intensity` "grey"
    and no colours the grey of the representatives' intensity (`model.io.intensity`)."""
    fields = {} if working.intensity is None else {"intensity": working.intensity}
    return grey_from_intensity(working.rgb, fields, intensity)


def _streamed_input(
    path: PathLike,
    method: str,
    options: dict[str, Any],
    chunk_points: int,
    format: str | None,
    intensity: str | None,
    report: Callable[[float, dict], None],
) -> tuple[Any, float, WorkingSet, np.ndarray | None]:
    """Return (the file's coordinate units, the voxel size in metres, its streamed working
    set at the voxel the tiles carry (`carried_voxel_size`), the working set's rgb or
    intensity grey) for `segment_file`; takes `coordinate_units` and `voxel_size` out of
    `options`."""
    intensity = check_intensity_mode(intensity)
    units, voxel_size = streamed_units_and_voxel(
        path,
        method,
        options.pop("coordinate_units", DEFAULT_UNITS),
        options.pop("voxel_size", None),
        chunk_points,
        format,
    )
    carried = streamed_carry(path, method, voxel_size, options, format, intensity)
    working = stream_working_set(
        path,
        carried / units.factor,  # the working set's grid is in the file's units
        chunk_points,
        format,
        progress=lambda done, total: report(
            READ_SHARE * done / (2 * max(total or done, 1)), {"stage": "reading"}
        ),
        keep_intensity=intensity == "grey",
    )
    rgb = working_rgb(working, intensity)
    return units, voxel_size, working, rgb


def segment_file(
    path: PathLike,
    method: str,
    out: PathLike | None,
    out_format: str | None = None,
    *,
    tile_size: float,
    overlap: float,
    workers: int = 1,
    also: Mapping[str, PathLike] | None = None,
    collect_field: str | None = None,
    progress: Callable[[float, dict], bool | None] | None = None,
    chunk_points: int = DEFAULT_CHUNK_POINTS,
    format: str | None = None,
    on_chunk: Callable[[PointCloud, np.ndarray], None] | None = None,
    intensity: str | None = None,
    **options: Any,
) -> tuple[dict[str, Any], StreamedLabels]:
    """Segment a file too large to load: stream its working set, tile it, stream labels out.

    Returns (stats, what stream_labels wrote). `progress` receives the fraction of the
    whole run (reading 0-10 %, tiles 10-90 %, writing 90-100 %); True from it cancels
    (SegmentationCancelled). `on_chunk` goes to stream_labels. `options` go to the method
    (voxel_size resolved once here); the working set runs through the tiling engine
    (`model.large.tiling.segment_tiled`, `workers` local processes), so a method that tiles by
    itself gets tiles of at most its own extent, not tiled again. `intensity` as in
    `segment_cloud`, with the percentiles taken over the working set's representatives.
    """
    import time

    from model.large.tiling import segment_tiled
    from model.methods import SegmentationCancelled, tile_method

    started = time.perf_counter()

    def report(fraction: float, info: dict) -> None:
        if progress is not None and progress(fraction, info):
            raise SegmentationCancelled("cancelled")

    units, voxel_size, working, rgb = _streamed_input(
        path, method, options, chunk_points, format, intensity, report
    )

    def tile_progress(fraction: float, info: dict) -> bool | None:
        if progress is None:
            return None
        return progress(READ_SHARE + SEGMENT_SHARE * fraction, info)

    result = segment_tiled(
        in_metres(working.xyz, units),
        rgb,
        tile_method(method),
        tile_size=tile_size,
        overlap=overlap,
        workers=workers,
        progress=tile_progress,
        voxel_size=voxel_size,
        **options,
    )
    written = stream_labels(
        path,
        working,
        result.labels,
        out,
        out_format,
        chunk_points,
        format,
        also=also,
        collect_field=collect_field,
        on_chunk=on_chunk,
        progress=lambda done, total: report(
            READ_SHARE
            + SEGMENT_SHARE
            + (1 - READ_SHARE - SEGMENT_SHARE) * done / max(total or 1, 1),
            {"stage": "writing"},
        ),
    )
    stats = {
        **{k: v for k, v in result.stats.items() if k != "per_tile"},
        **working_set_summary(working),
        "voxel_size": voxel_size,  # metres (the working set's grid is in the file's units)
        "carried_voxel_size": working.voxel_size * units.factor,
        **units.stats(),
        "instances": written.instances,
        "streamed": True,
        **({"intensity_as_grey": True} if rgb is not working.rgb else {}),
        "seconds": time.perf_counter() - started,
    }
    return stats, written
