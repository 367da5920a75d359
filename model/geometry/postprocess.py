"""Label clean-up shared by every method: small segments, consecutive ids."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def relabel_consecutive(labels: np.ndarray) -> np.ndarray:
    """Return int32 labels renumbered 0..K-1 in order of the old ids; negatives stay -1."""
    labels = np.asarray(labels).reshape(-1)
    out = np.full(len(labels), -1, dtype=np.int32)
    valid = labels >= 0
    if valid.any():
        _, inverse = np.unique(labels[valid], return_inverse=True)
        out[valid] = inverse.reshape(-1)
    return out


def merge_small_segments(points: np.ndarray, labels: np.ndarray, min_points: int = 8) -> np.ndarray:
    """Return int32 labels 0..K-1 where segments under `min_points` points are merged away.

    Points of a segment smaller than `min_points` (and points with a negative label) take
    the label of the nearest point of a kept segment, as in the paper's inference. When no
    segment reaches `min_points`, the largest one is kept so that every point gets a label.
    """
    points = np.asarray(points, dtype=np.float64)
    labels = np.asarray(labels).reshape(-1)
    if len(points) != len(labels):
        raise ValueError(f"{len(labels)} labels for {len(points)} points")
    if len(labels) == 0:
        return np.zeros(0, dtype=np.int32)
    dense = relabel_consecutive(labels)
    valid = dense >= 0
    if not valid.any():
        return np.zeros(len(labels), dtype=np.int32)
    sizes = np.bincount(dense[valid])
    keep_segment = sizes >= max(int(min_points), 1)
    if not keep_segment.any():
        keep_segment[np.argmax(sizes)] = True
    kept = valid.copy()
    kept[valid] = keep_segment[dense[valid]]
    if not kept.all():
        tree = cKDTree(points[kept])
        _, nearest = tree.query(points[~kept], k=1, workers=-1)
        dense[~kept] = dense[kept][nearest]
    return relabel_consecutive(dense)
