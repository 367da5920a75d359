"""Surface units: a classic over-segmentation that the learned growth decides on as wholes.

The growth network decides per sampled point and those decisions are spread to the other
points of a step's sets, so a region's edge follows the sample rather than the surface: a
table region takes the lower half of a box standing on it, a wall region the back of a
chair. Surface units are the segments of a classic method (normal-angle region growing by
default) computed on the full-resolution cloud; they rarely cross an object boundary.
Growth then averages the network's add and remove probabilities over each unit of the set
(`unit_vote`) and, after growth, every unit takes the majority label of its points
(`snap_to_units`), so instance boundaries fall on unit boundaries. Units never join two
regions by themselves: only the network's votes do. Last, a piece of a smooth surface that
a region took across an edge goes to the region holding most of that surface
(`follow_surfaces`). Measured in docs/accuracy.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.features import Voxelization

# Methods whose segments may serve as units (classic, fast, torch-free).
UNIT_METHODS = ("region-growing", "smoothness", "fpfh")
# Learned-method options named "unit.NAME" go to the unit method as its option NAME.
UNIT_OPTION_PREFIX = "unit."
# Options the units start from, before "unit.NAME" options: region-growing units also need
# similar colours, so a door or a board flush with its wall is a unit of its own. With them
# the best possible labelling of the units (every unit its ground-truth majority) rises from
# ARI 0.820 to 0.892 on the ScanNet validation scans, 0.739 to 0.775 on the ScanNet training
# scans and 0.966 to 0.985 on the mOSD training scans (docs/accuracy.md).
UNIT_DEFAULTS: dict[str, dict[str, object]] = {"region-growing": {"color_threshold": 0.1}}


class UnitError(ValueError):
    """Raised for a unit source that cannot be used; str(e) is a user message."""


@dataclass(frozen=True)
class SurfaceUnits:
    """Unit ids of every input point (`points`, (N,)) and of every working point (`working`,
    (M,): the unit most of the voxel's points belong to), both int64 0..U-1.

    `surfaces` (M,), when asked for: per working point the smooth surface (region-growing
    segment without the colour test) that holds it, int64; None otherwise.
    `point_surfaces` (N,): the same for every input point, given with `surfaces`.
    """

    points: np.ndarray
    working: np.ndarray
    surfaces: np.ndarray | None = None
    point_surfaces: np.ndarray | None = None


def majority_per_group(groups: np.ndarray, values: np.ndarray, n_groups: int) -> np.ndarray:
    """Return (n_groups,) int64: the most frequent of `values` among each group's members
    (ties: the smallest value); groups without members get -1. Both inputs are ints >= 0."""
    groups = np.asarray(groups, dtype=np.int64)
    values = np.asarray(values, dtype=np.int64)
    width = int(values.max()) + 1 if len(values) else 1
    pair, count = np.unique(groups * width + values, return_counts=True)
    group, value = pair // width, pair % width
    # Per group: highest count first, then the smallest value (np.unique sorted by value).
    order = np.lexsort((value, -count, group))
    first = np.r_[True, group[order][1:] != group[order][:-1]]
    out = np.full(n_groups, -1, dtype=np.int64)
    out[group[order][first]] = value[order][first]
    return out


def surface_units(
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    vox: Voxelization,
    method: str,
    options: dict | None = None,
    *,
    surfaces: bool = False,
) -> SurfaceUnits:
    """Return the units of `method` (one of UNIT_METHODS, run on the full cloud with its own
    defaults, then UNIT_DEFAULTS, then `options`) for every input point and every working
    voxel of `vox`.

    With `surfaces`, region-growing units also come with their smooth surfaces (the same
    growth without its colour test, from the same neighbour graph); other unit methods have
    no colour test, so their surfaces are the units themselves.
    """
    if method not in UNIT_METHODS:
        raise UnitError(f"units must be one of {', '.join(UNIT_METHODS)} or none, got {method!r}")
    from model.baselines import region_growing_with_surfaces
    from model.methods import get_method

    settings = {**UNIT_DEFAULTS.get(method, {}), **(options or {})}
    smooth = None
    try:
        if surfaces and method == "region-growing":
            points, smooth = region_growing_with_surfaces(xyz, rgb, **settings)
        else:
            points = get_method(method)(xyz, rgb, **settings).labels.astype(np.int64)
    except ValueError as e:
        if not options:
            raise
        raise UnitError(f"surface units ({method}, options {UNIT_OPTION_PREFIX}NAME): {e}") from e
    working = majority_per_group(vox.inverse, points, len(vox.keys))
    if not surfaces:
        return SurfaceUnits(points=points, working=working)
    if smooth is None or smooth is points:  # no colour test: the surfaces are the units
        return SurfaceUnits(points, working, surfaces=working, point_surfaces=points)
    smooth_working = majority_per_group(vox.inverse, smooth, len(vox.keys))
    return SurfaceUnits(points, working, surfaces=smooth_working, point_surfaces=smooth)


def unit_method_options(options: dict) -> dict:
    """Return the options meant for the unit method: those named `unit.NAME`, as NAME."""
    return {
        key[len(UNIT_OPTION_PREFIX) :]: value
        for key, value in options.items()
        if key.startswith(UNIT_OPTION_PREFIX)
    }


def unit_vote(units: np.ndarray, probs: np.ndarray) -> np.ndarray:
    """Return `probs` (float64, same shape) replaced by their mean over each unit: `units`
    holds the unit id of every point of one set, `probs` the point's probability."""
    _, inverse = np.unique(units, return_inverse=True)
    total = np.bincount(inverse, weights=probs)
    return (total / np.bincount(inverse))[inverse]


def follow_surfaces(labels: np.ndarray, surfaces: np.ndarray) -> np.ndarray:
    """Return labels (int64, the same label values) where every stray piece of a smooth
    surface joins the region that holds most of that surface.

    A piece is the points of one surface in one region (both int arrays >= 0, one entry per
    point). It is stray when its region is not the one holding most of the surface and the
    region's main surface (the one most of its points lie on) is another one: a face of an
    object that a neighbouring region took across an edge. A region built on the surface
    keeps its piece, so a door or a flat object that shares its wall's or table's surface
    stays apart from it, and no region is left empty.
    """
    labels = np.asarray(labels, dtype=np.int64)
    surfaces = np.asarray(surfaces, dtype=np.int64)
    if not len(labels):
        return labels.copy()
    holder = majority_per_group(surfaces, labels, int(surfaces.max()) + 1)
    main = majority_per_group(labels, surfaces, int(labels.max()) + 1)
    stray = (holder[surfaces] != labels) & (main[labels] != surfaces)
    return np.where(stray, holder[surfaces], labels)


def snap_to_units(units: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Return labels (int64, renumbered 0..K-1 in order of first label) where every unit's
    points take the unit's majority label; `labels` are ints >= 0, one per point."""
    n_units = int(units.max()) + 1 if len(units) else 0
    snapped = majority_per_group(units, labels, n_units)[units]
    _, renumbered = np.unique(snapped, return_inverse=True)
    return renumbered.astype(np.int64)
