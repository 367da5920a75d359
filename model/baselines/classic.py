"""Classic segmentation baselines: normal region growing, smoothness constraint, FPFH, DBSCAN.

All four run on the voxel-equalized working set of model.geometry.features (normals and curvature
from the PCA of each voxel's 3x3x3 block), build a neighbourhood graph, and grow regions
in one vectorized pass (see `grow_regions`). Segments under `min_region_points` working
points take the label of their nearest kept neighbour; labels are then propagated to
every input point through the voxel map.

Every method's options (type, default, range) are in its options model (`model.growth.options`);
the `*_DEFAULTS` dicts here are registered with the methods so the service and the CLI show
them. The defaults were tuned on the ScanNet and mOSD validation scans (docs/accuracy.md).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from model.geometry.features import (
    LocalShape,
    Voxelization,
    auto_voxel_size,
    local_shape,
    raw_curvature,
    voxel_neighbour_pairs,
    voxelize,
)
from model.geometry.postprocess import merge_small_segments
from model.growth.options import OptionError, method_options, parse_options
from model.methods import ProgressFn, SegmentationCancelled, SegmentResult, own_frame, register

REGION_GROWING_DEFAULTS: dict[str, Any] = method_options("region-growing").registry_defaults()
SMOOTHNESS_DEFAULTS: dict[str, Any] = method_options("smoothness").registry_defaults()
FPFH_DEFAULTS: dict[str, Any] = method_options("fpfh").registry_defaults()
DBSCAN_DEFAULTS: dict[str, Any] = method_options("dbscan").registry_defaults()
# The share of working voxels `GrownSurfaces.flatness` speaks for: the flattest quarter.
FLATNESS_QUANTILE = 0.25

_GRAPHS = ("voxel", "knn")


class BaselineOptionError(ValueError):
    """Raised for an unknown or invalid method option; str(e) is a user message."""


def _resolve_options(
    method: str,
    defaults: Mapping[str, Any],
    voxel_size: float | str | None,
    options: Mapping[str, Any],
    xyz: np.ndarray,
) -> dict[str, Any]:
    """Return the method's options resolved from `options` (model.growth.options) with the working
    voxel in metres.

    voxel_size None means the method default; "auto" means `auto_voxel_size(xyz)`.
    """
    options = dict(options)
    given_voxel = options.pop("voxel_size", None)
    try:
        resolved: dict[str, Any] = {
            "voxel_size": defaults["voxel_size"],
            **parse_options(method, options),
        }
    except OptionError as e:
        raise BaselineOptionError(str(e)) from None
    if voxel_size is not None or given_voxel is not None:
        resolved["voxel_size"] = voxel_size if voxel_size is not None else given_voxel
    size = resolved["voxel_size"]
    if isinstance(size, str) and size.lower() == "auto":
        size = auto_voxel_size(xyz)
    try:
        size = float(size)
    except (TypeError, ValueError):
        raise BaselineOptionError(f"voxel size must be a number of metres, got {size!r}") from None
    if not np.isfinite(size) or size <= 0:
        raise BaselineOptionError(f"voxel size must be a positive number of metres, got {size}")
    resolved["voxel_size"] = size
    return resolved


def _positive(method: str, options: Mapping[str, Any], *keys: str) -> None:
    for key in keys:
        value = options[key]
        if value is None or not np.isfinite(value) or value <= 0:
            raise BaselineOptionError(f"option {key!r} of method {method!r} must be > 0")


def _report(progress: ProgressFn | None, fraction: float, info: dict[str, Any]) -> None:
    if progress is not None and progress(fraction, info):
        raise SegmentationCancelled("segmentation cancelled")


def grow_regions(
    n: int, i: np.ndarray, j: np.ndarray, eligible: np.ndarray, priority: np.ndarray
) -> np.ndarray:
    """Return region ids (n,) int64 of sequential seed-order region growing, in one pass.

    Edges (i, j) are the neighbour pairs that pass the method's similarity test. Points in
    `eligible` keep growing a region; the others can join a region but do not extend it.
    This equals the classic loop (seed = lowest `priority` unassigned point, breadth-first
    growth): eligible points form the connected components of the eligible subgraph, a
    non-eligible point joins the adjacent component whose seed comes first (lowest minimum
    priority), and points reached by no component become singletons, which the small
    segment merge then gives to their nearest region.
    """
    i = np.asarray(i, dtype=np.int64)
    j = np.asarray(j, dtype=np.int64)
    both = eligible[i] & eligible[j]
    graph = coo_matrix((np.ones(int(both.sum()), dtype=np.int8), (i[both], j[both])), (n, n))
    n_components, component = connected_components(graph, directed=False)
    labels = np.where(eligible, component, -1).astype(np.int64)

    seed_priority = np.full(n_components, np.inf)
    np.minimum.at(seed_priority, component[eligible], priority[eligible])
    source = np.concatenate([i, j])
    target = np.concatenate([j, i])
    joins = ~eligible[source] & eligible[target]
    joiner, region = source[joins], component[target[joins]]
    if len(joiner):
        order = np.lexsort((seed_priority[region], joiner))
        first = np.ones(len(order), dtype=bool)
        first[1:] = joiner[order[1:]] != joiner[order[:-1]]
        labels[joiner[order[first]]] = region[order[first]]
    left = np.flatnonzero(labels < 0)
    labels[left] = n_components + np.arange(len(left))
    return labels


def _knn_pairs(points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Return (i, j) pairs from every point to its k nearest other points."""
    k = min(int(k), len(points) - 1)
    if k < 1:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    _, neighbours = cKDTree(points).query(points, k=k + 1, workers=-1)
    i = np.repeat(np.arange(len(points)), k)
    return i, neighbours[:, 1:].reshape(-1).astype(np.int64)


class _WorkingSet:
    """Voxel working set of one cloud with its block PCA."""

    def __init__(self, xyz: np.ndarray, voxel_size: float) -> None:
        self.vox: Voxelization = voxelize(xyz, voxel_size)
        self.points = xyz[self.vox.representative]
        self.shape: LocalShape = local_shape(xyz, self.vox)
        self.curvature = raw_curvature(self.shape)

    def __len__(self) -> int:
        return len(self.points)

    def pairs(self, graph: str, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Return neighbour pairs of the working set for graph "voxel" or "knn"."""
        if graph == "voxel":
            return voxel_neighbour_pairs(self.vox.keys)
        return _knn_pairs(self.points, k)

    def finish(
        self,
        labels: np.ndarray,
        min_region_points: int,
        started: float,
        voxel_size: float,
        progress: ProgressFn | None,
    ) -> SegmentResult:
        """Merge small segments, propagate to every input point, return the SegmentResult."""
        merged = merge_small_segments(self.points, labels, min_region_points)
        regions = int(merged.max()) + 1 if len(merged) else 0
        _report(progress, 1.0, {"regions": regions})
        return SegmentResult(
            labels=merged[self.vox.inverse].astype(np.int32),
            stats={
                "working_points": len(self),
                "regions": regions,
                "voxel_size": voxel_size,
                "seconds": time.perf_counter() - started,
            },
        )


def voxel_mean_colour(rgb: np.ndarray, vox: Voxelization) -> np.ndarray:
    """Return the (V,3) float64 mean colour of each working voxel, 8-bit RGB scaled to 0..1."""
    rgb = np.asarray(rgb, dtype=np.float64)
    if rgb.size and rgb.max() > 1.0:
        rgb = rgb / 255.0
    sums = np.stack(
        [np.bincount(vox.inverse, weights=rgb[:, c], minlength=len(vox.keys)) for c in range(3)],
        axis=1,
    )
    return sums / vox.counts()[:, None]  # every voxel holds at least one point


def _unsigned_cosine(normal: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    return np.abs(np.einsum("ij,ij->i", normal[i], normal[j]))


def _region_growing_graph(
    xyz: np.ndarray, rgb: np.ndarray | None, voxel_size: float | str | None, options: dict
) -> tuple[dict[str, Any], _WorkingSet, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Return (options, working set, i, j, normal test, colour test or None) of one
    region-growing run: the neighbour pairs (i, j) and which of them pass each test."""
    opts = _resolve_options("region-growing", REGION_GROWING_DEFAULTS, voxel_size, options, xyz)
    if opts["graph"] not in _GRAPHS:
        raise BaselineOptionError(f"option 'graph' must be one of {_GRAPHS}, got {opts['graph']!r}")
    _positive("region-growing", opts, "k", "normal_threshold")
    if opts["color_threshold"] is not None:
        _positive("region-growing", opts, "color_threshold")  # also for clouds without colour
    work = _WorkingSet(xyz, opts["voxel_size"])
    i, j = work.pairs(opts["graph"], opts["k"])
    normal_ok = _unsigned_cosine(work.shape.normal, i, j) > opts["normal_threshold"]
    colour_ok = None
    if opts["color_threshold"] is not None and rgb is not None:
        colour = voxel_mean_colour(rgb, work.vox)
        colour_ok = np.linalg.norm(colour[i] - colour[j], axis=1) < opts["color_threshold"]
    return opts, work, i, j, normal_ok, colour_ok


def _grown(
    work: _WorkingSet, opts: dict, i: np.ndarray, j: np.ndarray, ok: np.ndarray
) -> np.ndarray:
    """Return the working-set region ids of growing over the pairs that pass `ok`."""
    if opts["curvature_threshold"] is None:
        eligible = np.ones(len(work), dtype=bool)
    else:
        eligible = work.curvature < opts["curvature_threshold"]
    return grow_regions(len(work), i[ok], j[ok], eligible, work.curvature)


@register("region-growing", defaults=REGION_GROWING_DEFAULTS)
def region_growing(
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    *,
    voxel_size: float | str | None = None,
    min_region_points: int = 8,
    device: str = "auto",
    progress: ProgressFn | None = None,
    seed: int = 0,
    **options: Any,
) -> SegmentResult:
    """Return normal-angle region growing labels for every point of `xyz`.

    Neighbours join a region when |n_i . n_j| > normal_threshold; the neighbours are the k
    nearest working points (graph="knn") or the 26 touching voxels (graph="voxel"). With
    curvature_threshold set only points of lower curvature keep growing (PCL's
    RegionGrowing, the tuned default); LRGNet's baseline is graph="voxel",
    normal_threshold=0.99, curvature_threshold=None.
    """
    started = time.perf_counter()
    opts, work, i, j, normal_ok, colour_ok = _region_growing_graph(xyz, rgb, voxel_size, options)
    _report(progress, 0.3, {"working_points": len(work)})
    ok = normal_ok if colour_ok is None else normal_ok & colour_ok
    labels = _grown(work, opts, i, j, ok)
    return work.finish(labels, min_region_points, started, opts["voxel_size"], progress)


class GrownSurfaces(NamedTuple):
    """`region_growing_with_surfaces`' output: labels of every point, and how flat the cloud is."""

    segments: np.ndarray  # int64, region growing with its colour test
    surfaces: np.ndarray  # int64, the same growth without the colour test
    flatness: float  # FLATNESS_QUANTILE of the working voxels' raw curvature (0 flat .. 1/3)


def region_growing_with_surfaces(
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    *,
    voxel_size: float | str | None = None,
    min_region_points: int = 8,
    **options: Any,
) -> GrownSurfaces:
    """Return GrownSurfaces of `xyz`: int64 labels for every point of region growing with
    `options` and of the same growth without its colour test, from one working set and
    neighbour graph, and the `flatness` of that working set.

    The second labelling is the smooth surfaces that the colour test cuts into segments;
    when no colour test applies (no colour_threshold, or no colours) both are one array.
    `flatness` is the FLATNESS_QUANTILE-th quantile of the voxels' raw curvature
    (l_min / (l0 + l1 + l2) of their 3x3x3 blocks, over the blocks with enough points for a
    plane; 0 when none has): near 0 where most of the cloud lies on surfaces at this voxel
    size, near 1/3 where noise is as large as the voxels.
    Like the registered methods, it works in the cloud's own frame (`methods.own_frame`), so
    its first labelling is the `region-growing` method's.
    """
    xyz = own_frame(xyz)
    opts, work, i, j, normal_ok, colour_ok = _region_growing_graph(xyz, rgb, voxel_size, options)
    measured = work.curvature[~work.shape.degenerate]  # blocks of too few points say nothing
    flatness = float(np.quantile(measured, FLATNESS_QUANTILE)) if len(measured) else 0.0

    def per_point(ok: np.ndarray) -> np.ndarray:
        merged = merge_small_segments(work.points, _grown(work, opts, i, j, ok), min_region_points)
        return merged[work.vox.inverse].astype(np.int64)

    smooth = per_point(normal_ok)
    if colour_ok is None:
        return GrownSurfaces(smooth, smooth, flatness)
    return GrownSurfaces(per_point(normal_ok & colour_ok), smooth, flatness)


@register("smoothness", defaults=SMOOTHNESS_DEFAULTS)
def smoothness(
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    *,
    voxel_size: float | str | None = None,
    min_region_points: int = 8,
    device: str = "auto",
    progress: ProgressFn | None = None,
    seed: int = 0,
    **options: Any,
) -> SegmentResult:
    """Return Rabbani et al. smoothness-constraint segmentation labels for every point.

    Seeds in order of increasing residual; a k-NN neighbour joins the region when the angle
    between its normal and the current point's is below angle_threshold; only points whose
    plane-fit residual is below the residual_percentile-th percentile become new seeds.
    """
    started = time.perf_counter()
    opts = _resolve_options("smoothness", SMOOTHNESS_DEFAULTS, voxel_size, options, xyz)
    _positive("smoothness", opts, "k", "angle_threshold", "residual_percentile")
    work = _WorkingSet(xyz, opts["voxel_size"])
    _report(progress, 0.3, {"working_points": len(work)})
    i, j = work.pairs("knn", opts["k"])
    similar = _unsigned_cosine(work.shape.normal, i, j) > np.cos(
        np.radians(opts["angle_threshold"])
    )
    # Residual: RMS distance of the block's points to their fitted plane, in metres.
    residual = np.sqrt(work.shape.eigenvalues[:, 0])
    residual[work.shape.degenerate] = np.inf
    finite = residual[np.isfinite(residual)]
    limit = np.percentile(finite, min(opts["residual_percentile"], 100.0)) if len(finite) else 0
    eligible = residual <= limit
    labels = grow_regions(len(work), i[similar], j[similar], eligible, residual)
    return work.finish(labels, min_region_points, started, opts["voxel_size"], progress)


def _oriented_normals(work: _WorkingSet) -> np.ndarray:
    """Return the block normals flipped to face the centre of the working set's box."""
    centre = 0.5 * (work.points.min(axis=0) + work.points.max(axis=0))
    normal = work.shape.normal.copy()
    away = np.einsum("ij,ij->i", normal, centre - work.points) < 0
    normal[away] *= -1
    return normal


@register("fpfh", defaults=FPFH_DEFAULTS)
def fpfh(
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    *,
    voxel_size: float | str | None = None,
    min_region_points: int = 8,
    device: str = "auto",
    progress: ProgressFn | None = None,
    seed: int = 0,
    **options: Any,
) -> SegmentResult:
    """Return labels from grouping neighbouring voxels with similar FPFH descriptors.

    open3d computes the 33-bin FPFH of every working point (support radius = radius voxel
    sizes); touching voxels (26-neighbourhood) join when the L1 distance of their
    normalized histograms is below distance_threshold.
    """
    import open3d as o3d  # heavy; only this method needs it

    started = time.perf_counter()
    opts = _resolve_options("fpfh", FPFH_DEFAULTS, voxel_size, options, xyz)
    _positive("fpfh", opts, "radius", "max_nn", "distance_threshold")
    work = _WorkingSet(xyz, opts["voxel_size"])
    _report(progress, 0.2, {"working_points": len(work)})
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(work.points))
    cloud.normals = o3d.utility.Vector3dVector(_oriented_normals(work))
    search = o3d.geometry.KDTreeSearchParamHybrid(
        radius=opts["radius"] * opts["voxel_size"], max_nn=opts["max_nn"]
    )
    descriptor = np.asarray(o3d.pipelines.registration.compute_fpfh_feature(cloud, search).data).T
    total = descriptor.sum(axis=1, keepdims=True)
    descriptor = descriptor / np.where(total > 0, total, 1.0)
    _report(progress, 0.7, {"working_points": len(work)})
    i, j = work.pairs("voxel", 0)
    distance = np.abs(descriptor[i] - descriptor[j]).sum(axis=1)
    similar = distance < opts["distance_threshold"]
    eligible = np.ones(len(work), dtype=bool)
    labels = grow_regions(len(work), i[similar], j[similar], eligible, work.curvature)
    return work.finish(labels, min_region_points, started, opts["voxel_size"], progress)


@register("dbscan", defaults=DBSCAN_DEFAULTS)
def dbscan(
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    *,
    voxel_size: float | str | None = None,
    min_region_points: int = 8,
    device: str = "auto",
    progress: ProgressFn | None = None,
    seed: int = 0,
    **options: Any,
) -> SegmentResult:
    """Return DBSCAN (Euclidean clustering) labels for every point of `xyz`.

    On the working set: core points have at least min_points working points within eps
    voxel sizes; clusters are the connected core points plus the border points within eps
    of them. Noise points take the label of their nearest cluster.
    """
    started = time.perf_counter()
    opts = _resolve_options("dbscan", DBSCAN_DEFAULTS, voxel_size, options, xyz)
    _positive("dbscan", opts, "eps", "min_points")
    vox = voxelize(xyz, opts["voxel_size"])
    points = xyz[vox.representative]
    _report(progress, 0.3, {"working_points": len(points)})
    pairs = cKDTree(points).query_pairs(opts["eps"] * opts["voxel_size"], output_type="ndarray")
    i, j = pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64)
    degree = np.bincount(np.concatenate([i, j]), minlength=len(points)) + 1
    core = degree >= opts["min_points"]
    labels = grow_regions(len(points), i, j, core, -degree.astype(np.float64))
    merged = merge_small_segments(points, labels, min_region_points)
    regions = int(merged.max()) + 1
    _report(progress, 1.0, {"regions": regions})
    return SegmentResult(
        labels=merged[vox.inverse].astype(np.int32),
        stats={
            "working_points": len(points),
            "regions": regions,
            "voxel_size": opts["voxel_size"],
            "seconds": time.perf_counter() - started,
        },
    )
