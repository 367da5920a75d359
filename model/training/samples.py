"""Training samples shared by both recorders: the shard layout and the scene augmentation.

`model.training.simulate` (noisy ground-truth growth) and `model.training.onpolicy`
(growth driven by a trained network) both augment a scene with `augment_xyz` and both yield
samples in the layout `empty_samples` spells out, so `model.training.simulate.ShardWriter`
writes either.
"""

from __future__ import annotations

import numpy as np

FEATURES = 13  # feature columns of every inlier and neighbour point (model.geometry.features)


def augment_xyz(xyz: np.ndarray, code: int, angle: float) -> np.ndarray:
    """Return `xyz` flipped/swapped by `code` (bit 0: flip x, 1: flip y, 2: swap x and y)
    about its xy centre, then rotated by `angle` radians about the vertical axis."""
    centre = np.array([*((xyz[:, :2].min(axis=0) + xyz[:, :2].max(axis=0)) / 2), 0.0])
    out = xyz - centre
    if code & 1:
        out[:, 0] = -out[:, 0]
    if code & 2:
        out[:, 1] = -out[:, 1]
    if code & 4:
        out = out[:, [1, 0, 2]]
    c, s = np.cos(angle), np.sin(angle)
    x, y = out[:, 0].copy(), out[:, 1].copy()
    out[:, 0] = c * x - s * y
    out[:, 1] = s * x + c * y
    return out + centre


def empty_samples(
    inlier_points: int, neighbour_points: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return (inliers, neighbours, remove, add) arrays of zero samples in the shard layout."""
    return (
        np.empty((0, inlier_points, FEATURES), np.float32),
        np.empty((0, neighbour_points, FEATURES), np.float32),
        np.empty((0, inlier_points), np.uint8),
        np.empty((0, neighbour_points), np.uint8),
    )
