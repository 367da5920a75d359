"""Growth-step geometry shared by training-data simulation and growth inference.

One growth step of a region (docs/ARCHITECTURE.md) needs the same four things in
both places, so that the network sees at inference what it saw in training:

- the neighbour set: free working points inside the region's voxel bounding box, expanded
  by a margin (`StepRule`: one voxel in LRGNet; wider and size-aware for fast growth);
- fixed-size sampling of the inlier and neighbour sets, padding by repetition (`sample_fixed`);
- region normalization of the sampled features (`features.normalize_region`, batched);
- spreading the decisions made on the sampled points to every point of the set: each point
  takes the decision of its nearest sampled point (`spread_decisions`), so a step can act on
  sets larger than the network's input.

The working set is one point per voxel, so voxel keys identify working points and a dense
index grid answers box queries in time proportional to the box volume (`VoxelGrid`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from model.geometry.features import normalize_region

# Owner codes of working points (owner >= 0: the id of a finished region).
FREE = -1

# A dense index grid larger than this many cells falls back to a sorted-key index.
_MAX_DENSE_CELLS = 96_000_000


class RegionError(ValueError):
    """Raised for inputs the growth geometry cannot use; str(e) is a user message."""


@dataclass(frozen=True)
class StepRule:
    """How far beyond a region's voxel bounding box the neighbour set reaches.

    The margin in voxels is `max(margin, min(max_margin, ceil(margin_ratio * extent)))`,
    where `extent` is the largest side of the region's box in voxels. `StepRule()` is
    LRGNet's rule (one voxel on each side).
    """

    margin: int = 1
    margin_ratio: float = 0.0
    max_margin: int = 1_000_000

    def __post_init__(self) -> None:
        if self.margin < 1 or self.max_margin < 1 or self.margin_ratio < 0:
            raise RegionError(f"invalid step rule {self}: margins must be >= 1 voxel, ratio >= 0")

    def margin_for(self, extent: np.ndarray | int) -> np.ndarray:
        """Return the margin in voxels (int64, same shape as `extent`) for boxes of `extent`."""
        extent = np.asarray(extent, dtype=np.float64)
        grown = np.minimum(self.max_margin, np.ceil(self.margin_ratio * extent))
        return np.maximum(self.margin, grown).astype(np.int64)

    def describe(self) -> dict:
        """Return the rule as a JSON-friendly dict (for shard and weights metadata)."""
        return {
            "margin": self.margin,
            "margin_ratio": self.margin_ratio,
            "max_margin": self.max_margin,
        }


REFERENCE_RULE = StepRule()
# The fast inference rule: at least 2 voxels, half the region's size, at most 8 voxels.
FAST_RULE = StepRule(margin=2, margin_ratio=0.5, max_margin=8)


class VoxelGrid:
    """Index of working points by integer voxel key, answering axis-aligned box queries."""

    def __init__(self, keys: np.ndarray) -> None:
        keys = np.asarray(keys, dtype=np.int64)
        if keys.ndim != 2 or keys.shape[1] != 3 or len(keys) == 0:
            raise RegionError(f"expected voxel keys of shape (M, 3) with M > 0, got {keys.shape}")
        self.keys = keys
        self.origin = keys.min(axis=0)
        local = keys - self.origin
        self.shape = local.max(axis=0) + 1
        cells = float(np.prod(self.shape.astype(np.float64)))
        self.dense: np.ndarray | None = None
        if cells <= _MAX_DENSE_CELLS:
            self.dense = np.full(tuple(int(s) for s in self.shape), -1, dtype=np.int32)
            self.dense[local[:, 0], local[:, 1], local[:, 2]] = np.arange(len(keys), dtype=np.int32)
        else:
            # Sorted by x key: a box query scans only the slab of its x range.
            self._order = np.argsort(local[:, 0], kind="stable")
            self._sorted_x = local[self._order, 0]
            self._local = local

    def __len__(self) -> int:
        return len(self.keys)

    def in_box(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Return the indices (int64, ascending) of working points with lo <= key <= hi."""
        lo = np.maximum(np.asarray(lo, dtype=np.int64) - self.origin, 0)
        hi = np.minimum(np.asarray(hi, dtype=np.int64) - self.origin, self.shape - 1)
        if np.any(hi < lo):
            return np.empty(0, dtype=np.int64)
        if self.dense is not None:
            block = self.dense[lo[0] : hi[0] + 1, lo[1] : hi[1] + 1, lo[2] : hi[2] + 1]
            found = block[block >= 0].astype(np.int64)
            found.sort()
            return found
        start, stop = np.searchsorted(self._sorted_x, [lo[0], hi[0] + 1])
        cand = self._order[start:stop]
        k = self._local[cand]
        inside = np.all((k[:, 1:] >= lo[1:]) & (k[:, 1:] <= hi[1:]), axis=1)
        found = cand[inside].astype(np.int64)
        found.sort()
        return found


def region_box(keys: np.ndarray, region: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the (lo, hi) int64 voxel-key corners of the bounding box of `region` points."""
    k = keys[region]
    return k.min(axis=0), k.max(axis=0)


def neighbour_set(
    grid: VoxelGrid,
    owner: np.ndarray,
    region: np.ndarray,
    rule: StepRule,
    self_code: int | None = None,
) -> np.ndarray:
    """Return the free working points (int64) in the region's box expanded by the rule's margin.

    Points of the region itself and of finished regions (owner >= 0) never appear. Points of
    other growing regions (owner codes <= -2) appear only when `self_code`, the region's own
    code, is given: batched growth lets a region claim another growing region's points.
    """
    lo, hi = region_box(grid.keys, region)
    margin = rule.margin_for((hi - lo + 1).max())
    cand = grid.in_box(lo - margin, hi + margin)
    own = owner[cand]
    if self_code is None:
        return cand[own == FREE]
    return cand[(own == FREE) | ((own <= -2) & (own != self_code))]


def sample_fixed(n_available: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """Return `size` positions into a set of `n_available` points (int64).

    Sets at least `size` large are sampled without replacement; smaller sets keep every
    point once, in order (positions 0..n-1 first), and are padded with random repeats.
    """
    if n_available <= 0:
        raise RegionError("cannot sample from an empty point set")
    if size <= 0:
        raise RegionError(f"sample size must be positive, got {size}")
    if n_available >= size:
        return np.sort(rng.choice(n_available, size=size, replace=False)).astype(np.int64)
    pad = rng.integers(0, n_available, size=size - n_available)
    return np.concatenate([np.arange(n_available, dtype=np.int64), pad.astype(np.int64)])


def spread_decisions(
    set_xyz: np.ndarray, positions: np.ndarray, decisions: np.ndarray
) -> np.ndarray:
    """Return a decision for every point of a set from the decisions on its sampled points.

    `positions` are the sampled positions (from `sample_fixed`) and `decisions` their values
    (bool or float). When every point was sampled, each takes its own (first) decision;
    otherwise every point takes the decision of its nearest sampled point.
    """
    n = len(set_xyz)
    if n <= len(positions) and np.array_equal(positions[:n], np.arange(n)):
        return decisions[:n].copy()
    unique_pos, first = np.unique(positions, return_index=True)
    tree = cKDTree(set_xyz[unique_pos])
    _, nearest = tree.query(set_xyz, k=1, workers=1)
    return decisions[first][nearest]


def normalized_batch(
    features: np.ndarray, inlier_index: np.ndarray, neighbour_index: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Return region-normalized float32 inlier (B,Ni,13) and neighbour (B,Nn,13) features.

    `inlier_index` (B,Ni) and `neighbour_index` (B,Nn) index working points; the result is
    exactly `features.normalize_region` applied to every sample of the batch.
    """
    inl = features[inlier_index]
    nb = features[neighbour_index]
    return normalize_region(inl, nb)


def apply_step(
    region: np.ndarray,
    neighbours: np.ndarray,
    remove_all: np.ndarray,
    add_all: np.ndarray,
) -> np.ndarray:
    """Return the region (int64 indices, ascending) after one step's decisions.

    `remove_all` (per region point) and `add_all` (per neighbour) are booleans; a step that
    would remove every point of the region removes none.
    """
    keep = ~remove_all
    if not keep.any():
        keep = np.ones(len(region), dtype=bool)
    grown = np.concatenate([region[keep], neighbours[add_all]])
    grown.sort()
    return grown
