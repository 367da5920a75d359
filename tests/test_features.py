"""Tests of the working set and the 13-D features against brute-force references."""

from __future__ import annotations

import numpy as np
import pytest

from model.geometry.features import (
    FEATURE_NAMES,
    FeatureError,
    Voxelization,
    compute_features,
    normalize_region,
    normals_and_curvature,
    voxel_neighbour_pairs,
    voxelize,
)


def _brute_force_pca(xyz: np.ndarray, vox: Voxelization) -> tuple[np.ndarray, np.ndarray]:
    """Per-voxel raw curvature and |normal| by an explicit loop over voxels (reference)."""
    point_keys = np.floor(xyz / vox.voxel_size).astype(np.int64)
    curvature, normals = [], []
    for key in vox.keys:
        block = xyz[np.all(np.abs(point_keys - key) <= 1, axis=1)]
        values, vectors = np.linalg.eigh(np.cov(block.T, bias=True))
        curvature.append(values[0] / values.sum() if len(block) >= 3 else 1 / 3)
        normals.append(np.abs(vectors[:, 0]) if len(block) >= 3 else (0.0, 0.0, 1.0))
    curvature = np.array(curvature)
    return np.array(normals), curvature / curvature.max()


def test_voxelize_maps_every_point_to_its_voxel_and_a_nearest_representative() -> None:
    rng = np.random.default_rng(1)
    xyz = rng.uniform(-2, 3, size=(20_000, 3))
    vox = voxelize(xyz, 0.25)
    np.testing.assert_array_equal(vox.keys[vox.inverse], np.floor(xyz / 0.25).astype(np.int64))
    assert len(np.unique(vox.keys, axis=0)) == len(vox.keys)
    np.testing.assert_array_equal(vox.inverse[vox.representative], np.arange(len(vox.keys)))
    assert vox.counts().sum() == len(xyz)
    # The representative is the point nearest to its voxel's centroid.
    for v in rng.choice(len(vox.keys), 25, replace=False):
        members = np.flatnonzero(vox.inverse == v)
        centroid = xyz[members].mean(axis=0)
        best = members[np.argmin(np.linalg.norm(xyz[members] - centroid, axis=1))]
        assert vox.representative[v] == best


def test_voxelize_is_deterministic_and_propagates_labels() -> None:
    rng = np.random.default_rng(2)
    xyz = rng.normal(size=(5_000, 3))
    a, b = voxelize(xyz, 0.3), voxelize(xyz.copy(), 0.3)
    np.testing.assert_array_equal(a.representative, b.representative)
    working_labels = np.arange(len(a.keys))
    propagated = working_labels[a.inverse]
    assert propagated.shape == (len(xyz),)
    assert np.all(propagated[a.representative] == working_labels)


def test_representative_ties_go_to_the_earliest_point() -> None:
    # Two copies of the same two points: both copies tie, the first in input order wins.
    xyz = np.array([[0.02, 0.02, 0.02], [0.08, 0.08, 0.08], [0.05, 0.05, 0.05]] * 2)
    xyz = np.vstack([xyz[[3, 4]], xyz[[0, 1, 2, 5]]])  # order: a b a' b' c c'
    vox = voxelize(xyz, 0.1)
    assert len(vox.keys) == 1 and vox.representative[0] == 4  # c: at the centroid, first


def test_normals_and_curvature_match_brute_force_pca() -> None:
    rng = np.random.default_rng(3)
    xyz = rng.normal(size=(3_000, 3))
    vox = voxelize(xyz, 0.5)
    normals, curvature = normals_and_curvature(xyz, vox)
    ref_normals, ref_curvature = _brute_force_pca(xyz, vox)
    np.testing.assert_allclose(curvature, ref_curvature, atol=1e-9)
    # Eigenvectors are defined up to sign (abs taken); compare where the gap is clear.
    assert np.max(np.abs(normals - ref_normals)) < 1e-6


def test_normals_of_a_tilted_plane_far_from_the_origin() -> None:
    rng = np.random.default_rng(4)
    xy = rng.uniform(0, 4, size=(100_000, 2))
    xyz = np.c_[xy, 0.5 * xy[:, 0]] + (6.0e5, 4.2e6, 300.0)  # UTM-like coordinates
    _, vox = compute_features(xyz, None, 0.1)
    normals, curvature = normals_and_curvature(xyz, vox)
    expected = np.abs(np.array([0.5, 0.0, -1.0])) / np.linalg.norm([0.5, 0.0, -1.0])
    assert np.max(np.abs(normals - expected)) < 1e-5
    assert curvature.min() >= 0 and curvature.max() == pytest.approx(1.0)


def test_curvature_is_low_on_faces_and_high_on_box_edges() -> None:
    rng = np.random.default_rng(5)
    # Surface of a 2 m cube: points on its six faces.
    u = rng.uniform(-1, 1, size=(120_000, 3))
    axis = rng.integers(0, 3, size=len(u))
    u[np.arange(len(u)), axis] = np.sign(rng.uniform(-1, 1, size=len(u)))
    features, vox = compute_features(u, None, 0.1)
    work = u[vox.representative]
    near_edge = (np.sort(np.abs(work), axis=1)[:, 1] > 0.95).astype(bool)
    curvature = features[:, FEATURE_NAMES.index("curvature")]
    assert np.median(curvature[~near_edge]) < 0.01
    assert np.median(curvature[near_edge]) > 10 * max(np.median(curvature[~near_edge]), 1e-4)


def test_compute_features_columns_dtype_and_colour() -> None:
    rng = np.random.default_rng(6)
    xyz = rng.uniform(0, [4, 3, 2], size=(10_000, 3))
    rgb = rng.integers(0, 256, size=(10_000, 3), dtype=np.uint8)
    features, vox = compute_features(xyz, rgb, 0.2)
    assert features.dtype == np.float32 and features.shape == (len(vox.keys), 13)
    assert len(FEATURE_NAMES) == 13
    work = xyz[vox.representative]
    # Coordinates relative to the working set's minimum: z is a height, not an elevation.
    np.testing.assert_allclose(features[:, 0:3], work - work.min(0), atol=1e-6)
    room = features[:, 3:6]
    assert room.min() == 0.0 and room.max() == pytest.approx(1.0)
    np.testing.assert_allclose(features[:, 6:9], rgb[vox.representative] / 255.0 - 0.5, atol=1e-6)
    assert np.all((features[:, 9:12] >= 0) & (features[:, 9:12] <= 1))
    no_colour, _ = compute_features(xyz, None, 0.2)
    assert np.all(no_colour[:, 6:9] == 0)
    np.testing.assert_array_equal(no_colour[:, 9:], features[:, 9:])


def test_normalize_region_subtracts_the_inlier_median() -> None:
    rng = np.random.default_rng(7)
    inliers = rng.normal(size=(9, 13)).astype(np.float32)
    neighbours = rng.normal(size=(5, 13)).astype(np.float32)
    out_in, out_nb = normalize_region(inliers, neighbours)
    median = np.median(inliers, axis=0)
    for column in (0, 1, *range(6, 13)):
        assert np.median(out_in[:, column]) == pytest.approx(0.0, abs=1e-6)
        np.testing.assert_allclose(out_nb[:, column], neighbours[:, column] - median[column])
    np.testing.assert_array_equal(out_in[:, 2:6], inliers[:, 2:6])
    np.testing.assert_array_equal(out_nb[:, 2:6], neighbours[:, 2:6])
    assert out_in.dtype == np.float32
    # Batched input gives the same as one region at a time.
    batch_in, batch_nb = normalize_region(inliers[None].repeat(3, 0), neighbours[None].repeat(3, 0))
    np.testing.assert_allclose(batch_in[1], out_in)
    np.testing.assert_allclose(batch_nb[2], out_nb)


@pytest.mark.parametrize(
    ("xyz", "voxel", "message"),
    [
        (np.zeros((0, 3)), 0.1, "empty"),
        (np.array([[0.0, np.nan, 1.0]]), 0.1, "non-finite"),
        (np.zeros((4, 2)), 0.1, "shape"),
        (np.zeros((4, 3)), 0.0, "positive"),
        (np.array([[0.0, 0, 0], [1e9, 1e9, 1e9]]), 1e-12, "too small"),
    ],
)
def test_bad_input_gives_a_clear_error(xyz: np.ndarray, voxel: float, message: str) -> None:
    with pytest.raises(FeatureError, match=message):
        compute_features(xyz, None, voxel)


def test_voxel_keys_work_at_any_extent() -> None:
    far = 4 * 10**15  # a cloud spanning +-2e9 m at 1 um voxels: codes would overflow int64
    keys = np.array([[0, 0, 0], [1, 1, 1], [3, 0, 0], [far, -far, far], [far + 1, -far, far - 1]])
    i, j = voxel_neighbour_pairs(keys)
    assert {tuple(sorted(p)) for p in zip(i.tolist(), j.tolist(), strict=True)} == {(0, 1), (3, 4)}
    xyz = np.random.default_rng(0).uniform(-2e9, 2e9, (500, 3))
    vox = voxelize(xyz, 1e-6)
    assert len(vox) == 500
    order = np.lexsort(vox.keys.T[::-1])
    np.testing.assert_array_equal(order, np.arange(500))  # keys still sorted like x, y, z
    features, _ = compute_features(xyz, None, 1e-6)
    assert np.isfinite(features).all()


def test_real_scan_features(scannet_dir) -> None:
    vert = np.load(scannet_dir / "scene0005_00_vert.npy")
    xyz, rgb = vert[:, :3].astype(np.float64), vert[:, 3:6].astype(np.uint8)
    features, vox = compute_features(xyz, rgb, 0.1)
    assert 2_000 < len(vox.keys) < len(xyz)
    assert np.isfinite(features).all()
    # Floors are horizontal: working points near the lowest z have normals close to +z.
    low = features[:, 2] < np.percentile(features[:, 2], 5)
    assert np.median(features[low, 11]) > 0.9


def test_features_keep_precision_in_georeferenced_coordinates() -> None:
    rng = np.random.default_rng(7)
    offset = np.array([512_345.678, 5_401_234.567, 0.0])  # UTM-like easting/northing
    xyz = rng.random((20_000, 3)) * [8.0, 6.0, 3.0] + offset
    features, vox = compute_features(xyz, None, 0.1)
    work = xyz[vox.representative]
    # float32 of 5.4e6 m alone is 0.5 m coarse; relative to the scene it keeps micrometres
    np.testing.assert_allclose(features[:, 0:2], work[:, 0:2] - work[:, 0:2].min(0), atol=1e-5)
    assert features[:, 0:2].min() == 0.0
