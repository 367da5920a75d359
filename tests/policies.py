"""Growth policies for tests: answers from ground truth instead of a trained network."""

from __future__ import annotations

import numpy as np


class Oracle:
    """Policy answering from ground truth: the region's target is its inliers' majority.

    Counts its calls and the batch size of each, so tests can check how growth batched."""

    def __init__(self, gt: np.ndarray) -> None:
        self.gt = gt
        self.calls = 0
        self.batch_sizes: list[int] = []

    def __call__(self, inl, nb, inlier_index, neighbour_index):
        """Return (p_remove, p_add): 1 for inliers off the target / neighbours on it."""
        self.calls += 1
        self.batch_sizes.append(len(inl))
        g_in, g_nb = self.gt[inlier_index], self.gt[neighbour_index]
        target = np.array([np.bincount(row).argmax() for row in g_in])
        remove = (g_in != target[:, None]).astype(np.float32)
        add = (g_nb == target[:, None]).astype(np.float32)
        return remove, add


class ColourOracle:
    """Policy for scenes where every instance has its own colour: a point belongs to the
    region when its colour equals the colour of most of the region's inliers.

    It reads only the features (region-normalized colours, columns 6..8), not indices into
    one working set, so it answers alike in every tile of a tiled run."""

    def __call__(self, inl, nb, inlier_index, neighbour_index):
        """Return (p_remove, p_add) from colour distances to the inliers' median colour."""
        same_in = np.abs(inl[..., 6:9]).max(axis=-1) < 0.01
        same_nb = np.abs(nb[..., 6:9]).max(axis=-1) < 0.01
        return (~same_in).astype(np.float32), same_nb.astype(np.float32)


def framed(scene):
    """Return `scene` moved into its own frame (`model.methods.own_frame`: minimum at 0), the
    frame every method works in, so that what a test builds by hand from the scene's points
    (oracles over the working set, units, tiles on the origin-anchored grid) matches it."""
    from model.data.scene import Scene
    from model.methods import own_frame

    return Scene(scene.name, own_frame(scene.xyz), scene.rgb, scene.instances)
