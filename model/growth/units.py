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
a region took across an edge goes to the region holding most of that surface, or, when no
region is built on the surface, to the smallest region holding a share of it
(`follow_surfaces`); and a piece of another surface that does not touch the rest of its
region, or is small against it, goes to the smaller region it touches
(`join_detached_pieces`). Measured in docs/accuracy.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.geometry.features import Voxelization, symmetric_eig3, voxel_neighbour_pairs, voxelize
from model.growth.options import UNIT_METHODS, UNIT_OPTION_PREFIX

# Methods whose segments may serve as units (classic, fast, torch-free).
# Options the units start from, before "unit.NAME" options: region-growing units also need
# similar colours, so a door or a board flush with its wall is a unit of its own. With them
# the best possible labelling of the units (every unit its ground-truth majority) rises from
# ARI 0.820 to 0.892 on the ScanNet validation scans, 0.739 to 0.775 on the ScanNet training
# scans and 0.966 to 0.985 on the mOSD training scans (docs/accuracy.md).
UNIT_DEFAULTS: dict[str, dict[str, object]] = {"region-growing": {"color_threshold": 0.1}}
# A detached piece whose points lie this close (median, in contact voxels) to the plane of
# its region's main surface is that surface seen around an occluder, and stays. Between 2.5
# and 5 voxels the validation scans give the same ARI to three places (docs/accuracy.md).
DETACHED_PLANE_VOXELS = 3.0
# A guest piece whose region is at least this many times its size joins the smaller region
# it touches most even when it is attached. From 10 to 50 the four real sets move by under
# 0.001 (docs/accuracy.md).
SMALL_GUEST_RATIO = 30.0
# A surface that no region is built on goes to the smallest region holding at least this
# share of it. From 0.1 to 0.4 the four real sets move by under 0.003 (docs/accuracy.md); 0
# lets a few stray points decide, which costs ScanNet train 0.014.
GUEST_SHARE = 0.25
# Region-growing units of a cloud whose flattest quarter of region-growing voxels is at least
# this curved (raw curvature; 1/3 is isotropic noise) cross object boundaries, because noise
# as large as the voxels leaves no normals to grow on. Such a cloud takes `noisy_units`. Over
# the suite's scans the clean variants stay at or under 0.027 and mOSD with 5 mm noise is
# 0.093-0.119; 0.05 lies between them (docs/accuracy.md, "Units for noisy clouds").
NOISY_FLATNESS = 0.05


class UnitError(ValueError):
    """Raised for a unit source that cannot be used; str(e) is a user message."""


@dataclass(frozen=True)
class SurfaceUnits:
    """Unit ids of every input point (`points`, (N,)) and of every working point (`working`,
    (M,): the unit most of the voxel's points belong to), both int64 0..U-1.

    `surfaces` (M,), when asked for: per working point the smooth surface (region-growing
    segment without the colour test) that holds it, int64; None otherwise.
    `point_surfaces` (N,): the same for every input point, given with `surfaces`.
    `method`: the unit method that made them; `flatness`: region growing's
    `GrownSurfaces.flatness` of the cloud where it was measured, else None.
    """

    points: np.ndarray
    working: np.ndarray
    surfaces: np.ndarray | None = None
    point_surfaces: np.ndarray | None = None
    method: str = "region-growing"
    flatness: float | None = None


def majority_per_group(groups: np.ndarray, values: np.ndarray, n_groups: int) -> np.ndarray:
    """Return (n_groups,) int64: the most frequent of `values` among each group's members
    (ties: the smallest value); groups without members get -1. Both inputs are ints >= 0."""
    groups = np.asarray(groups, dtype=np.int64)
    values = np.asarray(values, dtype=np.int64)
    out = np.full(n_groups, -1, dtype=np.int64)
    if not len(groups):
        return out
    width = int(values.max()) + 1
    pair, count = np.unique(groups * width + values, return_counts=True)
    group, value = pair // width, pair % width
    # Per group: highest count first, then the smallest value (np.unique sorted by value).
    order = np.lexsort((value, -count, group))
    first = np.r_[True, group[order][1:] != group[order][:-1]]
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
    noisy_units: str | None = None,
) -> SurfaceUnits:
    """Return the units of `method` (one of UNIT_METHODS, run on the full cloud with its own
    defaults, then UNIT_DEFAULTS, then `options`) for every input point and every working
    voxel of `vox`.

    With `surfaces`, region-growing units also come with their smooth surfaces (the same
    growth without its colour test, from the same neighbour graph); other unit methods have
    no colour test, so their surfaces are the units themselves. With `noisy_units` (another
    unit method), region-growing units of a cloud whose flatness is at least NOISY_FLATNESS
    are replaced by that method's units, run with its own defaults.
    """
    for name in (method, noisy_units or method):
        if name not in UNIT_METHODS:
            raise UnitError(f"units must be one of {', '.join(UNIT_METHODS)} or none, got {name!r}")
    from model.baselines.classic import region_growing_with_surfaces

    settings = {**UNIT_DEFAULTS.get(method, {}), **(options or {})}
    smooth = None
    flatness = None
    try:
        if method == "region-growing" and (surfaces or noisy_units):
            points, smooth, flatness = region_growing_with_surfaces(xyz, rgb, **settings)
            if noisy_units and flatness >= NOISY_FLATNESS:
                method, smooth, settings = noisy_units, None, UNIT_DEFAULTS.get(noisy_units, {})
                points = _unit_labels(method, xyz, rgb, settings)
        else:
            points = _unit_labels(method, xyz, rgb, settings)
    except ValueError as e:
        if not options:
            raise
        raise UnitError(f"surface units ({method}, options {UNIT_OPTION_PREFIX}NAME): {e}") from e
    working = majority_per_group(vox.inverse, points, len(vox.keys))
    found = {"method": method, "flatness": flatness}
    if not surfaces:
        return SurfaceUnits(points=points, working=working, **found)
    if smooth is None or smooth is points:  # no colour test: the surfaces are the units
        return SurfaceUnits(points, working, surfaces=working, point_surfaces=points, **found)
    smooth_working = majority_per_group(vox.inverse, smooth, len(vox.keys))
    return SurfaceUnits(points, working, smooth_working, smooth, **found)


def _unit_labels(
    method: str, xyz: np.ndarray, rgb: np.ndarray | None, settings: dict
) -> np.ndarray:
    """Return int64 labels of unit method `method` for every point of `xyz` (in metres)."""
    from model.methods import get_method

    # The learned method's cloud is in metres already: no second unit decision.
    run = get_method(method)
    return run(xyz, rgb, coordinate_units="m", **settings).labels.astype(np.int64)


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


@dataclass(frozen=True)
class _Pieces:
    """The pieces of a labelling: the points of one smooth surface in one region."""

    of_point: np.ndarray  # (N,) the piece of every point
    region: np.ndarray  # (P,) the region of each piece
    surface: np.ndarray  # (P,) the surface of each piece
    size: np.ndarray  # (P,) points per piece
    main: np.ndarray  # (R,) each region's main surface (the one most of its points lie on)

    @property
    def guest(self) -> np.ndarray:
        """Return (P,) bool: whether each piece lies on another surface than its region's
        main one."""
        return self.main[self.region] != self.surface


def _pieces(labels: np.ndarray, surfaces: np.ndarray) -> _Pieces:
    """Return the pieces of `labels` (int64 regions, one per point, not empty) over
    `surfaces` (int64, one per point)."""
    n_regions, n_surfaces = int(labels.max()) + 1, int(surfaces.max()) + 1
    codes, of_point, size = np.unique(
        labels * n_surfaces + surfaces, return_inverse=True, return_counts=True
    )
    main = majority_per_group(labels, surfaces, n_regions)
    return _Pieces(of_point.ravel(), codes // n_surfaces, codes % n_surfaces, size, main)


def follow_surfaces(
    labels: np.ndarray, surfaces: np.ndarray, *, guests_to_smallest: bool = True
) -> np.ndarray:
    """Return labels (int64, the same label values) where every stray piece of a smooth
    surface joins the region the surface belongs to.

    A piece is the points of one surface in one region (both int arrays >= 0, one entry per
    point). It is stray when its region's main surface (the one most of its points lie on)
    is another one and its region is not the surface's owner. The owner is the region
    holding most of the surface. With `guests_to_smallest`, the owner of a surface that no
    region is built on (is the main surface of no region: the bottom rim of an object,
    split between the object and the table it stands on) is instead the smallest region
    holding at least GUEST_SHARE of it: a support (floor, wall, table) is larger than the
    objects on it, and a wrong join into a large region costs the most. A region built on
    the surface keeps its piece, so a door or a flat object that shares its wall's or
    table's surface stays apart from it, and no region is left empty.
    """
    labels = np.asarray(labels, dtype=np.int64)
    surfaces = np.asarray(surfaces, dtype=np.int64)
    if not len(labels):
        return labels.copy()
    pieces = _pieces(labels, surfaces)
    owner = majority_per_group(surfaces, labels, int(surfaces.max()) + 1)
    if guests_to_smallest:
        owner = _smallest_guest_hosts(pieces, owner, np.bincount(labels))
    stray = (owner[surfaces] != labels) & (pieces.main[labels] != surfaces)
    return np.where(stray, owner[surfaces], labels)


def _smallest_guest_hosts(
    pieces: _Pieces, owner: np.ndarray, region_size: np.ndarray
) -> np.ndarray:
    """Return `owner` (per surface, int64) where, for every surface that is no region's main
    surface, the owner is the smallest region (fewest points, `region_size`; ties: the lowest
    label) holding at least GUEST_SHARE of it."""
    n_surfaces = len(owner)
    surface_size = np.bincount(pieces.surface, weights=pieces.size, minlength=n_surfaces)
    host = pieces.guest & (pieces.size >= GUEST_SHARE * surface_size[pieces.surface])
    surface, region = pieces.surface[host], pieces.region[host]
    order = np.lexsort((region, region_size[region], surface))
    surface, region = surface[order], region[order]
    first = np.ones(len(surface), dtype=bool)  # the first (smallest) host of each surface
    first[1:] = surface[1:] != surface[:-1]
    smallest = np.full(n_surfaces, -1, dtype=np.int64)
    smallest[surface[first]] = region[first]
    built_on = np.zeros(n_surfaces, dtype=bool)
    built_on[pieces.main[pieces.main >= 0]] = True
    return np.where(~built_on & (smallest >= 0), smallest, owner)


def join_detached_pieces(
    labels: np.ndarray,
    surfaces: np.ndarray,
    xyz: np.ndarray,
    voxel: float,
    *,
    small_guest_ratio: float | None = SMALL_GUEST_RATIO,
) -> np.ndarray:
    """Return labels (int64, the same label values) where every detached guest piece, and
    every guest piece whose region is at least `small_guest_ratio` times its size (None:
    none), joins the region it touches most, when that region is not the larger of the two.

    A guest piece is the points of one smooth surface (`surfaces`) in a region (`labels`)
    whose main surface is another one. It is detached when no other point of its region lies
    in its voxels or the 26 voxels around them (a grid of `voxel` metres over `xyz`): growth
    took it through the coarser working voxels, or across a gap. It then goes to the region
    it shares the most touching voxel pairs with, unless that region is larger than its own
    (floors, walls and tables touch everything standing on them, so touching them says
    little) or the piece lies in the plane of its region's main surface (median distance
    under DETACHED_PLANE_VOXELS voxels: the same surface seen around an occluder). A small
    guest of a much larger region is most often a part of an object standing on a floor or
    a table that the support's region took, so it goes the same way, attached or not. Main
    pieces never move, so no region empties.
    """
    labels = np.asarray(labels, dtype=np.int64)
    surfaces = np.asarray(surfaces, dtype=np.int64)
    xyz = np.asarray(xyz, dtype=np.float64)
    if not len(labels):
        return labels.copy()
    pieces = _pieces(labels, surfaces)
    piece, region, guest = pieces.of_point, pieces.region, pieces.guest
    if not guest.any():
        return labels.copy()
    first, second = _touching_pieces(xyz, piece, voxel)
    same = region[first] == region[second]
    detached = guest & (np.bincount(first[same], minlength=len(region)) == 0)
    # -1 for a piece that touches no other region
    target = majority_per_group(first[~same], region[second[~same]], len(region))
    sizes = np.bincount(labels)
    loose = detached
    if small_guest_ratio is not None:
        loose = loose | (guest & (sizes[region] >= small_guest_ratio * pieces.size))
    move = loose & (target >= 0)
    move &= sizes[np.maximum(target, 0)] <= sizes[region]
    if move.any():
        move &= ~_in_main_plane(labels, surfaces, pieces.main, xyz, piece, region, move, voxel)
    return np.where(move, target, region)[piece]


def _touching_pieces(
    xyz: np.ndarray, piece: np.ndarray, voxel: float
) -> tuple[np.ndarray, np.ndarray]:
    """Return (a, b) int64 piece pairs, both directions, one per pair of touching voxels
    (the same voxel or one of its 26 neighbours) that holds points of two different pieces."""
    vox = voxelize(xyz, voxel)
    n_pieces = int(piece.max()) + 1
    nodes = np.unique(vox.inverse * n_pieces + piece)  # (voxel, piece), sorted by voxel
    node_voxel, node_piece = nodes // n_pieces, nodes % n_pieces
    start = np.searchsorted(node_voxel, np.arange(len(vox.keys)))
    count = np.bincount(node_voxel, minlength=len(vox.keys))
    a, b = voxel_neighbour_pairs(vox.keys)
    a = np.concatenate([a, np.arange(len(vox.keys))])
    b = np.concatenate([b, np.arange(len(vox.keys))])
    pairs = count[a] * count[b]  # every node of voxel a with every node of voxel b
    which = np.repeat(np.arange(len(a)), pairs)
    rank = np.arange(int(pairs.sum())) - np.repeat(np.cumsum(pairs) - pairs, pairs)
    x = node_piece[start[a[which]] + rank // count[b[which]]]
    y = node_piece[start[b[which]] + rank % count[b[which]]]
    keep = x != y
    x, y = x[keep], y[keep]
    return np.concatenate([x, y]), np.concatenate([y, x])


def _in_main_plane(
    labels: np.ndarray,
    surfaces: np.ndarray,
    main: np.ndarray,
    xyz: np.ndarray,
    piece: np.ndarray,
    region: np.ndarray,
    asked: np.ndarray,
    voxel: float,
) -> np.ndarray:
    """Return (P,) bool: for each piece in `asked`, whether its points (`xyz`, float64)
    lie (median distance under DETACHED_PLANE_VOXELS * `voxel`) on the least-squares plane of
    its region's main surface; False for the other pieces."""
    hosts = np.unique(region[asked])
    on_main = (surfaces == main[labels]) & np.isin(labels, hosts)
    pts = xyz[on_main]
    owner = labels[on_main]
    n_regions = len(main)
    count = np.maximum(np.bincount(owner, minlength=n_regions), 1)
    centre = (
        np.stack(
            [np.bincount(owner, weights=pts[:, d], minlength=n_regions) for d in range(3)], axis=1
        )
        / count[:, None]
    )
    local = pts - centre[owner]
    cov = np.zeros((n_regions, 3, 3))
    for r in range(3):
        for c in range(r, 3):
            cov[:, r, c] = cov[:, c, r] = np.bincount(
                owner, weights=local[:, r] * local[:, c], minlength=n_regions
            )
    normal = symmetric_eig3(cov[hosts])[1]  # the smallest eigenvalue's eigenvector
    plane_normal = np.zeros((n_regions, 3))
    plane_normal[hosts] = normal
    ask_points = np.flatnonzero(asked[piece])
    host = region[piece[ask_points]]
    offset = xyz[ask_points] - centre[host]
    distance = np.abs(np.einsum("ij,ij->i", offset, plane_normal[host]))
    median = _median_per_group(piece[ask_points], distance, len(region))
    return asked & (median < DETACHED_PLANE_VOXELS * voxel)


def _median_per_group(groups: np.ndarray, values: np.ndarray, n_groups: int) -> np.ndarray:
    """Return (n_groups,) float64: the median (lower middle) of `values` in each group,
    +inf for a group without members."""
    order = np.lexsort((values, groups))
    groups, values = groups[order], values[order]
    start = np.searchsorted(groups, np.arange(n_groups))
    count = np.bincount(groups, minlength=n_groups)
    out = np.full(n_groups, np.inf)
    has = count > 0
    out[has] = values[start[has] + (count[has] - 1) // 2]
    return out


def snap_to_units(units: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Return labels (int64, renumbered 0..K-1 in order of first label) where every unit's
    points take the unit's majority label; `labels` are ints >= 0, one per point."""
    n_units = int(units.max()) + 1 if len(units) else 0
    snapped = majority_per_group(units, labels, n_units)[units]
    _, renumbered = np.unique(snapped, return_inverse=True)
    return renumbered.astype(np.int64)
