"""The learned merge pass over touching grown regions (model/regionmerge.py)."""

from __future__ import annotations

import numpy as np
import pytest

from model.features import compute_features
from model.grow import segment_with_network
from model.onpolicy import row_majority, voxel_majority
from model.regionmerge import MergeConfig, merge_touching_regions, touching_pairs
from model.synthetic import generate_scene


def _grid(nx: int, ny: int, nz: int, x0: int = 0) -> np.ndarray:
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1)
    keys = g.reshape(-1, 3)
    keys[:, 0] += x0
    return keys


def test_touching_pairs_counts_26_neighbour_contacts() -> None:
    a, b, c = _grid(2, 2, 1), _grid(2, 2, 1, x0=2), _grid(2, 2, 1, x0=6)  # c is 2 voxels away
    keys = np.concatenate([a, b, c])
    labels = np.repeat([0, 1, 2], 4)
    pairs, contacts = touching_pairs(keys, labels)
    assert pairs.tolist() == [[0, 1]]
    # x=1 and x=2 columns touch face to face (2) and across the diagonals in y (2).
    assert contacts.tolist() == [4]
    labels[4:8] = -1  # points left free are no region
    pairs, _ = touching_pairs(keys, labels)
    assert len(pairs) == 0


def _vote(value: float):
    def policy(inliers, neighbours, inlier_index, neighbour_index):
        return (
            np.zeros(inlier_index.shape, np.float32),
            np.full(neighbour_index.shape, value, np.float32),
        )

    return policy


def test_merge_follows_the_votes_and_renumbers() -> None:
    keys = np.concatenate([_grid(3, 3, 1), _grid(3, 3, 1, x0=3), _grid(3, 3, 1, x0=9)])
    features = np.zeros((len(keys), 13), np.float32)
    features[:, :3] = keys * 0.1
    labels = np.repeat([2, 0, 1], 9)
    cfg = MergeConfig(inlier_points=8, neighbour_points=8, batch=4, min_points=8, min_contact=2)
    rng = np.random.default_rng(0)
    merged, stats = merge_touching_regions(features, keys, labels, _vote(0.9), cfg, rng)
    assert stats == {"merge_pairs": 1, "merge_accepted": 1, "merge_calls": 1}
    assert len(np.unique(merged[:18])) == 1 and merged[18] != merged[0]
    assert sorted(np.unique(merged).tolist()) == [0, 1]
    kept, stats = merge_touching_regions(features, keys, labels, _vote(0.1), cfg, rng)
    assert stats["merge_accepted"] == 0 and np.array_equal(kept, labels)
    # Regions under min_points are not asked.
    small = MergeConfig(inlier_points=8, neighbour_points=8, min_points=10)
    _, stats = merge_touching_regions(features, keys, labels, _vote(0.9), small, rng)
    assert stats["merge_pairs"] == 0


def test_ground_truth_votes_merge_a_split_instance_and_nothing_else() -> None:
    scene = generate_scene("room", 20000, seed=5)
    features, vox = compute_features(scene.xyz, scene.rgb, 0.1)
    truth = voxel_majority(vox.inverse, scene.instances, len(features))
    # Perfect regions, except that the largest instance is cut in two halves along x.
    labels = truth.copy()
    big = np.bincount(truth).argmax()
    part = (truth == big) & (vox.keys[:, 0] > np.median(vox.keys[truth == big, 0]))
    labels[part] = truth.max() + 1
    _, labels = np.unique(labels, return_inverse=True)

    def oracle(inliers, neighbours, inlier_index, neighbour_index):
        target = row_majority(truth[inlier_index])
        add = truth[neighbour_index] == target[:, None]
        return np.zeros(inlier_index.shape, np.float32), add.astype(np.float32)

    merged, stats = merge_touching_regions(
        features, vox.keys, labels, oracle, MergeConfig(min_points=8), np.random.default_rng(0)
    )
    assert stats["merge_accepted"] == 1 and stats["merge_pairs"] > 3
    # The halves are one region again and every other region is untouched.
    assert len(np.unique(merged[truth == big])) == 1
    assert len(np.unique(merged)) == len(np.unique(truth))


def test_bad_merge_threshold_is_a_clear_error() -> None:
    scene = generate_scene("room", 3000, seed=2)
    with pytest.raises(ValueError, match="merge threshold"):
        segment_with_network(
            "region-transformer", scene.xyz, scene.rgb, device="cpu", merge=True,
            merge_threshold=1.5,
        )  # fmt: skip


def test_merge_option_reaches_the_learned_method() -> None:
    scene = generate_scene("room", 8000, seed=2)
    off = segment_with_network("region-transformer", scene.xyz, scene.rgb, device="cpu")
    on = segment_with_network("region-transformer", scene.xyz, scene.rgb, device="cpu", merge=True)
    assert "merge_pairs" not in off.stats
    assert on.stats["merge_pairs"] >= on.stats["merge_accepted"] >= 0
    assert on.stats["instances"] <= off.stats["instances"]
    assert len(on.labels) == len(scene.xyz)
