"""Learned merge pass: ask the growth network whether touching grown regions are one instance.

Growth ends a region when the network adds nothing more, and a finished region is never
revisited, so a large surface grown from several seeds (a floor, a wall behind furniture)
stays cut into pure pieces. After growth, every pair of regions whose voxels touch is put to
the network as one more growth step: region A's points as the inliers and B's points inside
A's neighbour box as the neighbours. The network's mean add probability over B's sampled
points is its vote that B is part of A's instance; the pair merges when the votes of both
directions average above `threshold`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from model.region import FAST_RULE, StepRule, normalized_batch, sample_fixed

# The 13 voxel offsets that, with their opposites, make the 26-neighbourhood.
_HALF_OFFSETS = np.array(
    [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
     if (dx, dy, dz) > (0, 0, 0)],
    dtype=np.int64,
)  # fmt: skip


@dataclass(frozen=True)
class MergeConfig:
    """Which touching pairs are asked and how they are decided."""

    inlier_points: int = 128
    neighbour_points: int = 128
    rule: StepRule = FAST_RULE
    # Chosen on ScanNet/mOSD training scans (docs/accuracy.md, "Tried and not kept"): the votes
    # are only reliable for regions of some size and high votes.
    threshold: float = 0.7
    min_points: int = 20  # smaller regions are left to growth and merge_small_regions
    min_contact: int = 3  # touching voxel pairs a pair needs to be asked
    batch: int = 16

    def __post_init__(self) -> None:
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"merge threshold must be in [0, 1], got {self.threshold}")
        if self.batch < 1 or self.min_contact < 1:
            raise ValueError("merge batch and min_contact must be at least 1")


def touching_pairs(keys: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (pairs (P,2) int64 with a < b, contacts (P,)): region pairs whose working voxels
    are 26-neighbours, and how many such voxel pairs each has (labels < 0 are ignored)."""
    keys = np.asarray(keys, dtype=np.int64)
    lo = keys.min(axis=0) - 1
    dims = keys.max(axis=0) - lo + 2
    shifted = keys - lo
    code = (shifted[:, 0] * dims[1] + shifted[:, 1]) * dims[2] + shifted[:, 2]
    order = np.argsort(code)
    sorted_code = code[order]
    a_all, b_all = [], []
    for off in _HALF_OFFSETS:
        target = code + (off[0] * dims[1] + off[1]) * dims[2] + off[2]
        pos = np.minimum(np.searchsorted(sorted_code, target), len(code) - 1)
        hit = sorted_code[pos] == target
        a_all.append(labels[hit])
        b_all.append(labels[order[pos[hit]]])
    a = np.concatenate(a_all)
    b = np.concatenate(b_all)
    keep = (a != b) & (a >= 0) & (b >= 0)
    pairs = np.stack([np.minimum(a[keep], b[keep]), np.maximum(a[keep], b[keep])], axis=1)
    if len(pairs) == 0:
        return np.empty((0, 2), np.int64), np.empty(0, np.int64)
    pairs, contacts = np.unique(pairs, axis=0, return_counts=True)
    return pairs.astype(np.int64), contacts.astype(np.int64)


def _members(labels: np.ndarray, count: int) -> list[np.ndarray]:
    """Return the working-point indices of each region 0..count-1."""
    valid = np.flatnonzero(labels >= 0)
    order = valid[np.argsort(labels[valid], kind="stable")]
    bounds = np.searchsorted(labels[order], np.arange(count + 1))
    return [order[bounds[i] : bounds[i + 1]] for i in range(count)]


def _neighbours_in_box(
    keys: np.ndarray, inliers: np.ndarray, other: np.ndarray, rule: StepRule
) -> np.ndarray:
    """Return the points of `other` inside the neighbour box of the region `inliers`."""
    lo, hi = keys[inliers].min(axis=0), keys[inliers].max(axis=0)
    margin = int(rule.margin_for(int((hi - lo + 1).max())))
    k = keys[other]
    inside = np.all((k >= lo - margin) & (k <= hi + margin), axis=1)
    return other[inside]


def merge_touching_regions(
    features: np.ndarray,
    keys: np.ndarray,
    labels: np.ndarray,
    policy,
    config: MergeConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, dict]:
    """Return (labels with accepted pairs merged and renumbered 0..R'-1, stats).

    `policy` is a growth policy (model.grow.Policy); stats count the pairs asked, the pairs
    merged and the policy calls.
    """
    labels = np.asarray(labels, dtype=np.int64)
    count = int(labels.max()) + 1 if (labels >= 0).any() else 0
    stats = {"merge_pairs": 0, "merge_accepted": 0, "merge_calls": 0}
    if count < 2:
        return labels.copy(), stats
    pairs, contacts = touching_pairs(keys, labels)
    sizes = np.bincount(labels[labels >= 0], minlength=count)
    ok = (contacts >= config.min_contact) & (sizes[pairs].min(axis=1) >= config.min_points)
    pairs = pairs[ok]
    stats["merge_pairs"] = len(pairs)
    if len(pairs) == 0:
        return labels.copy(), stats
    members = _members(labels, count)
    # One asked step per direction: (inlier region, neighbour points).
    asks: list[tuple[np.ndarray, np.ndarray]] = []
    for a, b in pairs.tolist():
        for x, y in ((a, b), (b, a)):
            nb = _neighbours_in_box(keys, members[x], members[y], config.rule)
            asks.append((members[x], nb if len(nb) else members[y]))
    votes = np.empty(len(asks), dtype=np.float64)
    for start in range(0, len(asks), config.batch):
        chunk = asks[start : start + config.batch]
        inl_index = np.stack([r[sample_fixed(len(r), config.inlier_points, rng)] for r, _ in chunk])
        nb_index = np.stack(
            [n[sample_fixed(len(n), config.neighbour_points, rng)] for _, n in chunk]
        )
        inl, nb = normalized_batch(features, inl_index, nb_index)
        _p_remove, p_add = policy(inl, nb, inl_index, nb_index)
        votes[start : start + len(chunk)] = np.asarray(p_add, dtype=np.float64).mean(axis=1)
        stats["merge_calls"] += 1
    score = votes.reshape(-1, 2).mean(axis=1)
    accepted = pairs[score > config.threshold]
    stats["merge_accepted"] = len(accepted)
    graph = coo_matrix(
        (np.ones(len(accepted)), (accepted[:, 0], accepted[:, 1])), shape=(count, count)
    )
    # Components are numbered in order of their lowest region, so unmerged labels keep order.
    _, renumber = connected_components(graph, directed=False)
    out = labels.copy()
    out[labels >= 0] = renumber[labels[labels >= 0]]
    return out, stats
