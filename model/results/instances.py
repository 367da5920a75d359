"""Instances as objects: per-instance geometry of a labelled cloud (numpy only, no torch).

`instance_table(xyz, labels, rgb)` turns per-point labels into one record per instance:
point count, centroid, axis-aligned box, oriented box (PCA axes and extents), xy footprint
rectangle, dominant normal, linearity and planarity with a shape class (planar, linear,
compact), mean colour, height above the scan's floor level and the fraction of points near
each face of the oriented box. Unprocessed points (label -1) and non-finite points are not
part of any instance.

Everything is computed for all instances at once, in three passes over the points, each a
few scatters into label-indexed arrays (`np.bincount` with weights, `np.minimum.at`), with a
batched `np.linalg.eigh` on the (K,3,3) covariances between passes 1 and 2: moments and
boxes, then projections on the axes (oriented extents, footprint, floor histogram), then
face counts. No pass sorts or gathers the points. The passes take the points in chunks, so
a file can be read chunk by chunk (`instance_table_from_file`) with memory bounded by one
chunk plus a few arrays per instance.

Coordinates stay in the input's frame and units, float64. Sums are taken relative to each
instance's first point, so georeferenced (UTM) inputs keep their precision; boxes are
minima and maxima of the input coordinates themselves.

Shape features use the standard deviations s1 >= s2 >= s3 along the PCA axes:
linearity = 1 - s2/s1 (1 for a line), planarity = 1 - s3/s2 (1 for a flat object, whatever its
aspect ratio). An instance is `linear` when linearity >= LINEAR_THRESHOLD, else `planar` when
planarity >= PLANAR_THRESHOLD, else `compact`.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

SHAPES = ("planar", "linear", "compact")
FACES = ("-axis0", "+axis0", "-axis1", "+axis1", "-axis2", "+axis2")
SORT_KEYS = ("points", "volume", "height")
FILE_FORMATS = ("json", "geojson", "csv")
LINEAR_THRESHOLD = 0.7
PLANAR_THRESHOLD = 0.7
# A point is near a face of its oriented box when it lies within this fraction of the box's
# largest extent from the face.
FACE_TOLERANCE = 0.05
# The floor level: this percentile of the z of the instances' points (a histogram of
# FLOOR_BINS bins between the lowest and highest z, interpolated inside the bin).
FLOOR_PERCENTILE = 1.0
FLOOR_BINS = 1 << 16
DEFAULT_CHUNK_POINTS = 1_000_000
LARGEST_IN_SUMMARY = 5

Chunk = tuple[np.ndarray, np.ndarray, np.ndarray | None]  # xyz (n,3), labels (n,), rgb | None
ChunkSource = Callable[[], Iterable[Chunk]]  # called once per pass; yields the same chunks

_I = np.array([0, 0, 0, 1, 1, 2])  # upper triangle of a 3x3 matrix, row-major
_J = np.array([0, 1, 2, 1, 2, 2])


class InstanceError(ValueError):
    """Labels or points that cannot be turned into instances (str(e) is for a user)."""


@dataclass
class InstanceTable:
    """Per-instance geometry, one row per instance, ids ascending (all float64 unless noted)."""

    ids: np.ndarray  # (K,) int64 instance label
    points: np.ndarray  # (K,) int64 point count
    centroid: np.ndarray  # (K,3)
    aabb_min: np.ndarray  # (K,3)
    aabb_max: np.ndarray  # (K,3)
    obb_center: np.ndarray  # (K,3)
    obb_axes: np.ndarray  # (K,3,3) rows: unit axes, largest spread first, right-handed
    obb_extents: np.ndarray  # (K,3) full lengths along the axes
    footprint: np.ndarray  # (K,4,2) xy corners of the oriented footprint rectangle
    normal: np.ndarray  # (K,3) unit normal (least-spread axis), largest component positive
    linearity: np.ndarray  # (K,)
    planarity: np.ndarray  # (K,)
    shape: np.ndarray  # (K,) int8 index into SHAPES
    color: np.ndarray | None  # (K,3) mean rgb 0..255, None when the input has no colour
    height_above_floor: np.ndarray  # (K,) lowest z minus floor_z
    face_fractions: np.ndarray  # (K,6) in FACES order
    floor_z: float  # the scan's floor level (nan when no finite point)

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @property
    def volume(self) -> np.ndarray:
        """Return the (K,) volumes of the oriented boxes."""
        return np.prod(self.obb_extents, axis=1)

    def order(self, sort: str = "points") -> np.ndarray:
        """Return row indices sorted by `sort` (points, volume, height), largest first.

        Ties keep ids ascending.
        """
        keys = {"points": self.points, "volume": self.volume, "height": self.height_above_floor}
        if sort not in keys:
            raise InstanceError(f"sort must be one of {', '.join(SORT_KEYS)}, not {sort!r}")
        return np.lexsort((self.ids, -keys[sort].astype(np.float64)))

    def records(self, rows: np.ndarray | None = None) -> list[dict[str, Any]]:
        """Return JSON-ready dicts of the rows `rows` (default all, in id order)."""
        rows = np.arange(len(self)) if rows is None else np.asarray(rows, dtype=np.int64)
        volume = self.volume
        columns = {
            "id": self.ids[rows].tolist(),
            "points": self.points[rows].tolist(),
            "shape": [SHAPES[s] for s in self.shape[rows]],
            "centroid": self.centroid[rows].tolist(),
            "aabb_min": self.aabb_min[rows].tolist(),
            "aabb_max": self.aabb_max[rows].tolist(),
            "obb_center": self.obb_center[rows].tolist(),
            "obb_axes": self.obb_axes[rows].tolist(),
            "obb_extents": self.obb_extents[rows].tolist(),
            "volume": volume[rows].tolist(),
            "footprint": self.footprint[rows].tolist(),
            "normal": self.normal[rows].tolist(),
            "linearity": self.linearity[rows].tolist(),
            "planarity": self.planarity[rows].tolist(),
            "color": None if self.color is None else self.color[rows].tolist(),
            "height_above_floor": self.height_above_floor[rows].tolist(),
            "face_fractions": self.face_fractions[rows].tolist(),
        }
        out = []
        for i in range(rows.shape[0]):
            out.append(
                {
                    "id": columns["id"][i],
                    "points": columns["points"][i],
                    "shape": columns["shape"][i],
                    "centroid": columns["centroid"][i],
                    "aabb": {"min": columns["aabb_min"][i], "max": columns["aabb_max"][i]},
                    "obb": {
                        "center": columns["obb_center"][i],
                        "axes": columns["obb_axes"][i],
                        "extents": columns["obb_extents"][i],
                    },
                    "volume": columns["volume"][i],
                    "footprint": columns["footprint"][i],
                    "normal": columns["normal"][i],
                    "linearity": columns["linearity"][i],
                    "planarity": columns["planarity"][i],
                    "color": None if columns["color"] is None else columns["color"][i],
                    "height_above_floor": columns["height_above_floor"][i],
                    "face_fractions": columns["face_fractions"][i],
                }
            )
        return out

    def summary(self, largest: int = LARGEST_IN_SUMMARY) -> dict[str, Any]:
        """Return the short summary a job carries: count, floor, shape counts, largest ones."""
        counts = np.bincount(self.shape.astype(np.int64), minlength=len(SHAPES))
        top = self.order("points")[:largest]
        return {
            "count": len(self),
            "floor_z": _finite_or_none(self.floor_z),
            "shapes": {name: int(counts[i]) for i, name in enumerate(SHAPES)},
            "largest": [
                {
                    "id": int(self.ids[r]),
                    "points": int(self.points[r]),
                    "shape": SHAPES[int(self.shape[r])],
                    "centroid": self.centroid[r].tolist(),
                    "obb_extents": self.obb_extents[r].tolist(),
                }
                for r in top
            ],
        }


def _finite_or_none(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


# ----------------------------------------------------------------------------- computing


def instance_table(
    xyz: np.ndarray,
    labels: np.ndarray,
    rgb: np.ndarray | None = None,
    chunk_points: int = DEFAULT_CHUNK_POINTS,
) -> InstanceTable:
    """Return the InstanceTable of in-memory points `xyz` (N,3) with `labels` (N,) (-1: none).

    `rgb` (N,3) uint8 gives mean colours. Work is done `chunk_points` points at a time.
    """
    xyz = np.asarray(xyz)
    labels = np.asarray(labels).reshape(-1)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InstanceError(f"xyz must be (N, 3), got {xyz.shape}")
    if labels.shape[0] != xyz.shape[0]:
        raise InstanceError(f"{labels.shape[0]} labels for {xyz.shape[0]} points")
    if rgb is not None and np.asarray(rgb).shape != xyz.shape:
        raise InstanceError(f"rgb must be (N, 3) like xyz, got {np.asarray(rgb).shape}")
    if chunk_points < 1:
        raise InstanceError("chunk_points must be at least 1")

    def chunks() -> Iterator[Chunk]:
        for start in range(0, max(xyz.shape[0], 1), chunk_points):
            stop = start + chunk_points
            yield xyz[start:stop], labels[start:stop], None if rgb is None else rgb[start:stop]

    return instance_table_from_chunks(chunks)


def instance_table_from_file(
    path: str | Path,
    labels: np.ndarray,
    chunk_points: int = DEFAULT_CHUNK_POINTS,
    format: str | None = None,
) -> InstanceTable:
    """Return the InstanceTable of the cloud file `path` with per-point `labels` (may be a
    memmap), reading the file chunk by chunk once per pass (three passes)."""
    from model.io import iter_point_chunks

    labels = labels if isinstance(labels, np.memmap) else np.asarray(labels).reshape(-1)

    def chunks() -> Iterator[Chunk]:
        start = 0
        for cloud in iter_point_chunks(path, chunk_points, format=format):
            stop = start + len(cloud)
            if stop > labels.shape[0]:
                raise InstanceError(f"{path} has more points than the {labels.shape[0]} labels")
            yield cloud.xyz, np.asarray(labels[start:stop]), cloud.rgb
            start = stop
        if start != labels.shape[0]:
            raise InstanceError(f"{path} has {start} points for {labels.shape[0]} labels")

    return instance_table_from_chunks(chunks)


def _clean(
    xyz: np.ndarray, labels: np.ndarray, rgb: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Return the chunk's finite, labelled points: xyz (n,3) f64, labels (n,) intp, rgb."""
    xyz = np.asarray(xyz, dtype=np.float64)
    labels = np.asarray(labels).reshape(-1)
    if labels.dtype.kind not in "iu":
        raise InstanceError(f"labels must be integers, got {labels.dtype}")
    keep = np.isfinite(xyz[:, 0]) & np.isfinite(xyz[:, 1]) & np.isfinite(xyz[:, 2]) & (labels >= 0)
    if not keep.all():
        xyz, labels = xyz[keep], labels[keep]
        rgb = None if rgb is None else np.asarray(rgb)[keep]
    if labels.size and labels.max() > np.iinfo(np.int32).max:
        raise InstanceError("labels must fit int32")
    return xyz, labels.astype(np.intp, copy=False), rgb


def _grow(arrays: dict[str, np.ndarray], size: int) -> None:
    """Grow the label-indexed arrays of `arrays` (labels on the last axis) to >= `size`."""
    current = arrays["count"].shape[-1]
    if size <= current:
        return
    size = max(size, 2 * current, 1024)
    fills = {"min": np.inf, "max": -np.inf}
    for name, values in arrays.items():
        grown = np.full((*values.shape[:-1], size), fills.get(name, 0), dtype=values.dtype)
        grown[..., :current] = values
        arrays[name] = grown


def _sums(labels: np.ndarray, values: np.ndarray, size: int) -> np.ndarray:
    """Return the (size,) per-label sums of `values` (one np.bincount)."""
    return np.bincount(labels, weights=values, minlength=size)


@dataclass
class _Moments:
    """Pass 1 of an instance table: label-indexed accumulators (on the last axis: `count`,
    `shift` (each instance's first point), `s1`/`s2` (first and second moments relative to
    it), `min`/`max`, `rgb` sums), whether every chunk had colours, and the points' z range."""

    acc: dict[str, np.ndarray]
    has_rgb: bool
    z_low: float
    z_high: float
    total: int

    @property
    def size(self) -> int:
        """Return the length of the label-indexed arrays (largest label + 1, or more)."""
        return self.acc["count"].shape[0]


@dataclass
class _Principal:
    """Per-instance PCA of the moments: rows are the present labels, ascending."""

    present: np.ndarray  # (K,) labels with points
    n: np.ndarray  # (K,) float64 point counts
    mean: np.ndarray  # (K,3) centroid relative to the instance's first point
    axes: np.ndarray  # (K,3,3) oriented axes as rows, largest spread first
    linearity: np.ndarray
    planarity: np.ndarray
    shape: np.ndarray  # (K,) int8 into SHAPES
    xy_axes: np.ndarray  # (K,2,2) footprint axes as rows
    frame: np.ndarray  # (3,3,size) label-indexed `axes`: [axis][component]
    frame2: np.ndarray  # (2,2,size) label-indexed `xy_axes`


@dataclass
class _Extents:
    """Pass 2 of an instance table: label-indexed extents along the oriented axes
    (`lo`, `hi` (3,size)) and the footprint axes (`lo2`, `hi2` (2,size)), and the floor."""

    lo: np.ndarray
    hi: np.ndarray
    lo2: np.ndarray
    hi2: np.ndarray
    floor_z: float


def _moments_pass(chunks: ChunkSource) -> _Moments:
    """Return pass 1: counts, sums relative to each instance's first point, boxes, colours,
    the z range."""
    acc: dict[str, np.ndarray] = {
        "count": np.zeros(0, np.int64),
        "shift": np.zeros((3, 0)),
        "s1": np.zeros((3, 0)),
        "s2": np.zeros((6, 0)),
        "min": np.zeros((3, 0)),
        "max": np.zeros((3, 0)),
        "rgb": np.zeros((3, 0)),
    }
    has_rgb = True
    z_low, z_high, total = np.inf, -np.inf, 0
    for raw_xyz, raw_labels, raw_rgb in chunks():
        has_rgb = has_rgb and raw_rgb is not None
        xyz, lab, rgb = _clean(raw_xyz, raw_labels, raw_rgb)
        if not lab.size:
            continue
        _grow(acc, int(lab.max()) + 1)
        size = acc["count"].shape[0]
        counts = np.bincount(lab, minlength=size)
        new = np.flatnonzero((counts > 0) & (acc["count"] == 0))
        if new.size:  # each instance's first point: the origin of its sums
            first = np.full(size, lab.size, dtype=np.intp)
            np.minimum.at(first, lab, np.arange(lab.size))
            acc["shift"][:, new] = xyz[first[new]].T
        acc["count"] += counts
        d = [xyz[:, i] - acc["shift"][i][lab] for i in range(3)]
        for i in range(3):
            acc["s1"][i] += _sums(lab, d[i], size)
            np.minimum.at(acc["min"][i], lab, xyz[:, i])
            np.maximum.at(acc["max"][i], lab, xyz[:, i])
            if rgb is not None:
                acc["rgb"][i] += _sums(lab, rgb[:, i].astype(np.float64), size)
        for c, (i, j) in enumerate(zip(_I, _J, strict=True)):
            acc["s2"][c] += _sums(lab, d[i] * d[j], size)
        total += lab.size
        z_low = min(z_low, float(xyz[:, 2].min()))
        z_high = max(z_high, float(xyz[:, 2].max()))
    return _Moments(acc, has_rgb, z_low, z_high, total)


def _principal_axes(moments: _Moments) -> _Principal:
    """Return the instances' PCA axes, shape features and label-indexed axis tables (one
    batched eigh of the (K,3,3) covariances)."""
    acc, size = moments.acc, moments.size
    present = np.flatnonzero(acc["count"] > 0)
    k = present.size
    n = acc["count"][present].astype(np.float64)
    mean = acc["s1"][:, present].T / n[:, None]
    second = acc["s2"][:, present].T / n[:, None]
    cov = np.empty((k, 3, 3))
    cov[:, _I, _J] = second - mean[:, _I] * mean[:, _J]
    cov[:, _J, _I] = cov[:, _I, _J]
    values, vectors = np.linalg.eigh(cov)  # ascending; columns are eigenvectors
    axes = _oriented_axes(vectors[:, :, ::-1].transpose(0, 2, 1))
    sigma = np.sqrt(np.clip(values[:, ::-1], 0.0, None))  # s1 >= s2 >= s3
    linearity = _one_minus_ratio(sigma[:, 1], sigma[:, 0])
    planarity = _one_minus_ratio(sigma[:, 2], sigma[:, 1])
    shape = np.full(k, SHAPES.index("compact"), dtype=np.int8)
    shape[planarity >= PLANAR_THRESHOLD] = SHAPES.index("planar")
    shape[linearity >= LINEAR_THRESHOLD] = SHAPES.index("linear")
    xy_axes = _footprint_axes(cov[:, :2, :2])
    # Label-indexed lookup tables for the per-point passes: [axis][component] -> (size,).
    frame = _by_label(axes.reshape(k, 9), present, size).reshape(3, 3, size)
    frame2 = _by_label(xy_axes.reshape(k, 4), present, size).reshape(2, 2, size)
    return _Principal(present, n, mean, axes, linearity, planarity, shape, xy_axes, frame, frame2)


def _extents_pass(chunks: ChunkSource, moments: _Moments, pca: _Principal) -> _Extents:
    """Return pass 2: extents along the oriented and footprint axes, the floor level from
    the z histogram."""
    size, origin = moments.size, moments.acc["shift"]
    lo = np.full((3, size), np.inf)
    hi = np.full((3, size), -np.inf)
    lo2 = np.full((2, size), np.inf)
    hi2 = np.full((2, size), -np.inf)
    histogram = np.zeros(FLOOR_BINS, dtype=np.int64)
    width = (moments.z_high - moments.z_low) / FLOOR_BINS if moments.total else 0.0
    for raw_xyz, raw_labels, _ in chunks():
        xyz, lab, _ = _clean(raw_xyz, raw_labels, None)
        if not lab.size:
            continue
        if width > 0:
            bins = np.minimum(((xyz[:, 2] - moments.z_low) / width).astype(np.intp), FLOOR_BINS - 1)
            histogram += np.bincount(bins, minlength=FLOOR_BINS)
        d = [xyz[:, i] - origin[i][lab] for i in range(3)]
        for a, proj in enumerate(_project(d, pca.frame, lab)):
            np.minimum.at(lo[a], lab, proj)
            np.maximum.at(hi[a], lab, proj)
        for a, proj in enumerate(_project(d[:2], pca.frame2, lab)):
            np.minimum.at(lo2[a], lab, proj)
            np.maximum.at(hi2[a], lab, proj)
    floor_z = _floor_level(histogram, moments.z_low, width, moments.total)
    return _Extents(lo, hi, lo2, hi2, floor_z)


def _face_pass(
    chunks: ChunkSource, moments: _Moments, pca: _Principal, extents: _Extents
) -> np.ndarray:
    """Return pass 3: (6,size) label-indexed counts of the points near each face of the
    oriented box (within FACE_TOLERANCE x the box's largest extent)."""
    size, origin = moments.size, moments.acc["shift"]
    lo, hi = extents.lo, extents.hi
    extents_by_label = np.where(moments.acc["count"] > 0, hi - lo, 0.0)
    tolerance = FACE_TOLERANCE * extents_by_label.max(axis=0, initial=0.0)
    near = np.zeros((6, size))
    for raw_xyz, raw_labels, _ in chunks():
        xyz, lab, _ = _clean(raw_xyz, raw_labels, None)
        if not lab.size:
            continue
        d = [xyz[:, i] - origin[i][lab] for i in range(3)]
        tol = tolerance[lab]
        for a, proj in enumerate(_project(d, pca.frame, lab)):
            near[2 * a] += _sums(lab, (proj - lo[a][lab] <= tol).astype(np.float64), size)
            near[2 * a + 1] += _sums(lab, (hi[a][lab] - proj <= tol).astype(np.float64), size)
    return near


def instance_table_from_chunks(chunks: ChunkSource) -> InstanceTable:
    """Return the InstanceTable of the points `chunks()` yields (called three times, once per
    pass; it must yield the same points each time).

    Per-instance reductions are scatters into label-indexed arrays (np.bincount with
    weights, np.minimum.at / np.maximum.at), so no pass sorts or gathers the points; the
    per-point lookups read small per-instance tables.
    """
    moments = _moments_pass(chunks)
    pca = _principal_axes(moments)
    extents = _extents_pass(chunks, moments, pca)
    near = _face_pass(chunks, moments, pca, extents)

    acc, present, n, axes = moments.acc, pca.present, pca.n, pca.axes
    shift = acc["shift"][:, present].T
    lo, hi = extents.lo[:, present].T, extents.hi[:, present].T
    lo2, hi2 = extents.lo2[:, present].T, extents.hi2[:, present].T
    corners = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)
    span2 = lo2[:, None, :] + corners[None] * (hi2 - lo2)[:, None, :]  # (K,4,2) in xy axes
    aabb_min = acc["min"][:, present].T
    return InstanceTable(
        ids=present.astype(np.int64),
        points=acc["count"][present].astype(np.int64),
        centroid=shift + pca.mean,
        aabb_min=aabb_min,
        aabb_max=acc["max"][:, present].T,
        obb_center=shift + np.einsum("ka,kai->ki", (lo + hi) / 2.0, axes),
        obb_axes=axes,
        obb_extents=hi - lo,
        footprint=shift[:, None, :2] + np.einsum("kca,kai->kci", span2, pca.xy_axes),
        normal=_positive_largest(axes[:, 2]),
        linearity=pca.linearity,
        planarity=pca.planarity,
        shape=pca.shape,
        color=acc["rgb"][:, present].T / n[:, None] if moments.has_rgb else None,
        height_above_floor=aabb_min[:, 2] - extents.floor_z,
        face_fractions=near[:, present].T / np.maximum(n, 1.0)[:, None],
        floor_z=extents.floor_z,
    )


def _by_label(rows: np.ndarray, present: np.ndarray, size: int) -> np.ndarray:
    """Return the (c, size) label-indexed table of per-instance `rows` (k, c) (0 elsewhere)."""
    table = np.zeros((rows.shape[1], size))
    table[:, present] = rows.T
    return table


def _project(d: list[np.ndarray], frame: np.ndarray, labels: np.ndarray) -> list[np.ndarray]:
    """Return each point's coordinates along its instance's axes: frame[a][i] is component i
    of axis a by label, d[i] the points' offsets on input axis i."""
    return [sum(d[i] * frame[a, i][labels] for i in range(len(d))) for a in range(frame.shape[0])]


def _one_minus_ratio(small: np.ndarray, large: np.ndarray) -> np.ndarray:
    """Return 1 - small/large, 0 where large is 0 (a degenerate spread)."""
    out = np.zeros_like(large)
    ok = large > 0
    out[ok] = 1.0 - small[ok] / large[ok]
    return np.clip(out, 0.0, 1.0)


def _positive_largest(vectors: np.ndarray) -> np.ndarray:
    """Return `vectors` (..., d) each flipped so its largest-magnitude component is positive."""
    index = np.argmax(np.abs(vectors), axis=-1)
    sign = np.sign(np.take_along_axis(vectors, index[..., None], axis=-1))
    return vectors * np.where(sign == 0, 1.0, sign)


def _oriented_axes(rows: np.ndarray) -> np.ndarray:
    """Return (K,3,3) right-handed frames: axes 0 and 1 with their largest component positive,
    axis 2 their cross product."""
    out = np.empty_like(rows)
    out[:, 0] = _positive_largest(rows[:, 0])
    out[:, 1] = _positive_largest(rows[:, 1])
    out[:, 2] = np.cross(out[:, 0], out[:, 1])
    return out


def _footprint_axes(cov2: np.ndarray) -> np.ndarray:
    """Return (K,2,2) unit xy axes (rows, largest spread first) of the xy covariances."""
    if not cov2.shape[0]:
        return np.zeros((0, 2, 2))
    _, vectors = np.linalg.eigh(cov2)
    major = _positive_largest(vectors[:, :, 1])
    minor = np.stack([-major[:, 1], major[:, 0]], axis=1)  # major rotated +90 degrees
    return np.stack([major, minor], axis=1)


def _floor_level(histogram: np.ndarray, low: float, width: float, total: int) -> float:
    """Return the FLOOR_PERCENTILE z of the histogrammed points (nan when there are none)."""
    if total == 0:
        return float("nan")
    if width <= 0:
        return float(low)
    target = FLOOR_PERCENTILE / 100.0 * total
    cumulative = np.cumsum(histogram)
    index = int(np.searchsorted(cumulative, target))
    before = float(cumulative[index - 1]) if index else 0.0
    inside = max(float(histogram[index]), 1.0)
    return float(low + width * (index + (target - before) / inside))


# ----------------------------------------------------------------------------- files


def instance_file_format(path: str | Path, format: str | None = None) -> str:
    """Return the instance file format of `path`: `format`, else .json/.geojson/.csv."""
    if format is not None:
        if format not in FILE_FORMATS:
            raise InstanceError(f"instance format must be one of {', '.join(FILE_FORMATS)}")
        return format
    suffix = Path(path).suffix.lower().lstrip(".")
    if suffix in FILE_FORMATS:
        return suffix
    raise InstanceError(
        f"cannot tell the instance file format of {str(path)!r}; use .json, .geojson or .csv"
    )


def instances_json(table: InstanceTable) -> dict[str, Any]:
    """Return the instances document: floor_z, count, faces order, summary and all records."""
    return {
        "count": len(table),
        "floor_z": _finite_or_none(table.floor_z),
        "faces": list(FACES),
        "summary": table.summary(),
        "instances": table.records(),
    }


def instances_geojson(table: InstanceTable) -> dict[str, Any]:
    """Return a GeoJSON-like FeatureCollection: one Polygon footprint per instance (xy of the
    input frame, not WGS84) with the instance's scalars and z range as properties."""
    features = []
    for record in table.records():
        ring = [*record["footprint"], record["footprint"][0]]
        features.append(
            {
                "type": "Feature",
                "id": record["id"],
                "geometry": {"type": "Polygon", "coordinates": [ring]},
                "properties": {
                    "id": record["id"],
                    "points": record["points"],
                    "shape": record["shape"],
                    "z_min": record["aabb"]["min"][2],
                    "z_max": record["aabb"]["max"][2],
                    "height_above_floor": record["height_above_floor"],
                    "volume": record["volume"],
                    "linearity": record["linearity"],
                    "planarity": record["planarity"],
                    "centroid": record["centroid"],
                },
            }
        )
    return {
        "type": "FeatureCollection",
        "regiontx": {"frame": "input", "floor_z": _finite_or_none(table.floor_z)},
        "features": features,
    }


CSV_COLUMNS = (
    "id",
    "points",
    "shape",
    "centroid_x",
    "centroid_y",
    "centroid_z",
    "aabb_min_x",
    "aabb_min_y",
    "aabb_min_z",
    "aabb_max_x",
    "aabb_max_y",
    "aabb_max_z",
    "obb_center_x",
    "obb_center_y",
    "obb_center_z",
    "axis0_x",
    "axis0_y",
    "axis0_z",
    "axis1_x",
    "axis1_y",
    "axis1_z",
    "axis2_x",
    "axis2_y",
    "axis2_z",
    "extent0",
    "extent1",
    "extent2",
    "volume",
    "normal_x",
    "normal_y",
    "normal_z",
    "linearity",
    "planarity",
    "color_r",
    "color_g",
    "color_b",
    "height_above_floor",
    "face_min_axis0",
    "face_max_axis0",
    "face_min_axis1",
    "face_max_axis1",
    "face_min_axis2",
    "face_max_axis2",
)


def instances_csv(table: InstanceTable) -> str:
    """Return the instances as a CSV table (CSV_COLUMNS; floats in shortest exact form)."""
    k = len(table)
    colour = table.color if table.color is not None else np.full((k, 3), np.nan)
    numbers = np.concatenate(
        [
            table.centroid,
            table.aabb_min,
            table.aabb_max,
            table.obb_center,
            table.obb_axes.reshape(k, 9),
            table.obb_extents,
            table.volume[:, None],
            table.normal,
            table.linearity[:, None],
            table.planarity[:, None],
            colour,
            table.height_above_floor[:, None],
            table.face_fractions,
        ],
        axis=1,
    ).tolist()
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for i, (ident, count, shape) in enumerate(
        zip(table.ids.tolist(), table.points.tolist(), table.shape.tolist(), strict=True)
    ):
        values = ["" if v != v else repr(v) for v in numbers[i]]  # nan (no colour) -> empty
        writer.writerow([ident, count, SHAPES[shape], *values])
    return buffer.getvalue()


def write_instances(path: str | Path, table: InstanceTable, format: str | None = None) -> str:
    """Write `table` to `path` as json, geojson or csv (by `format` or extension); returns
    the format written."""
    fmt = instance_file_format(path, format)
    if fmt == "csv":
        text = instances_csv(table)
    else:
        document = instances_json(table) if fmt == "json" else instances_geojson(table)
        text = json.dumps(document, allow_nan=False)
    Path(path).write_text(text)
    return fmt
