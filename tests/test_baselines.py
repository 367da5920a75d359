"""Classic baselines on generated scenes with known answers, on real scans, and their plumbing."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from model.baselines.classic import BaselineOptionError, grow_regions
from model.data.datasets import load_scene
from model.eval.metrics import evaluate
from model.geometry.postprocess import merge_small_segments, relabel_consecutive
from model.methods import (
    SegmentationCancelled,
    get_method,
    method_defaults,
    segment_cloud,
)

BASELINES = ("region-growing", "smoothness", "fpfh", "dbscan")


def _rect(rng, origin, u, v, n: int) -> np.ndarray:
    a = rng.uniform(0, 1, size=(n, 2))
    return np.asarray(origin) + a[:, :1] * np.asarray(u) + a[:, 1:] * np.asarray(v)


def _sphere(rng, centre, radius: float, n: int) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    return np.asarray(centre) + radius * d / np.linalg.norm(d, axis=1, keepdims=True)


def _scene(parts: list[np.ndarray], rng, noise: float = 0.002) -> tuple[np.ndarray, np.ndarray]:
    xyz = np.vstack(parts)
    xyz += rng.normal(scale=noise, size=xyz.shape)
    return xyz, np.repeat(np.arange(1, len(parts) + 1), [len(p) for p in parts])


@pytest.fixture(scope="module")
def planes() -> tuple[np.ndarray, np.ndarray]:
    """Floor, two walls, a ramp and a raised platform top: planes of different orientation."""
    rng = np.random.default_rng(0)
    return _scene(
        [
            _rect(rng, (0, 0, 0), (4, 0, 0), (0, 4, 0), 24_000),
            _rect(rng, (0, 4.6, 0), (4, 0, 0), (0, 0, 2), 12_000),
            _rect(rng, (4.6, 0, 0), (0, 4, 0), (0, 0, 2), 12_000),
            _rect(rng, (0.5, -2.5, 0), (3, 0, 0), (0, 1.5, 1.0), 8_000),
            _rect(rng, (6, 6, 1.0), (1.5, 0, 0), (0, 1.5, 0), 6_000),
        ],
        rng,
    )


@pytest.fixture(scope="module")
def separated_objects() -> tuple[np.ndarray, np.ndarray]:
    """A floor patch, a wall patch and two spheres, each at least 0.4 m from the others."""
    rng = np.random.default_rng(1)
    return _scene(
        [
            _rect(rng, (0, 0, 0), (4, 0, 0), (0, 4, 0), 24_000),
            _rect(rng, (0, 5, 0), (4, 0, 0), (0, 0, 2), 12_000),
            _sphere(rng, (2, 2, 1.5), 0.5, 9_000),
            _sphere(rng, (6, 2, 1.0), 0.4, 6_000),
        ],
        rng,
    )


@pytest.mark.parametrize(
    "options",
    [
        {"graph": "voxel", "normal_threshold": 0.99, "curvature_threshold": None},
        {"graph": "knn", "curvature_threshold": "none"},
        {},
    ],
    ids=["lrgnet-voxel26", "knn", "default-pcl-curvature"],
)
def test_region_growing_separates_planes(planes, options) -> None:
    xyz, gt = planes
    result = get_method("region-growing")(xyz, None, **options)
    assert result.labels.shape == (len(xyz),) and result.labels.dtype == np.int32
    assert evaluate(result.labels, gt)["ari"] > 0.95


def test_region_growing_colour_threshold_splits_a_coplanar_patch_of_another_colour() -> None:
    # A grey floor and a red rug flush with its edge: one plane, two instances.
    rng = np.random.default_rng(4)
    xyz, gt = _scene(
        [_rect(rng, (0, 0, 0), (4, 0, 0), (0, 4, 0), 20_000),
         _rect(rng, (4, 0, 0), (2, 0, 0), (0, 4, 0), 10_000)],
        rng,
    )  # fmt: skip
    rgb = np.where((gt == 1)[:, None], [120, 120, 120], [200, 30, 30]).astype(np.uint8)
    method = get_method("region-growing")
    assert len(np.unique(method(xyz, rgb).labels)) == 1  # normals alone: one segment
    split = method(xyz, rgb, color_threshold="0.1").labels
    assert evaluate(split, gt)["ari"] > 0.95
    # Without colour the test is skipped, not failed.
    assert len(np.unique(method(xyz, None, color_threshold=0.1).labels)) == 1
    for bad in (0, -0.2):
        with pytest.raises(BaselineOptionError, match="color_threshold"):
            method(xyz, rgb, color_threshold=bad)
    with pytest.raises(BaselineOptionError, match="color_threshold"):
        method(xyz, rgb, color_threshold="red")


def test_smoothness_separates_planes(planes) -> None:
    xyz, gt = planes
    assert evaluate(get_method("smoothness")(xyz, None).labels, gt)["ari"] > 0.95


@pytest.mark.parametrize("method", ["fpfh", "region-growing"])
def test_separated_objects(separated_objects, method: str) -> None:
    xyz, gt = separated_objects
    assert evaluate(get_method(method)(xyz, None).labels, gt)["ari"] > 0.95


def test_dbscan_separates_objects(separated_objects) -> None:
    xyz, gt = separated_objects
    # min_points=1 is plain Euclidean clustering (PCL's): exact on separated objects.
    m = evaluate(get_method("dbscan")(xyz, None, min_points=1).labels, gt)
    assert m["ari"] == pytest.approx(1.0) and m["instances_pred"] == 4
    # The tuned default (min_points=8) trades fragmentation for fewer bridges: no segment
    # spans two objects (how many fragments it leaves depends on where the voxel grid falls
    # on these thin sheets: ARI 0.33-0.90 over grid shifts of 0-5 cm).
    labels = get_method("dbscan")(xyz, None).labels
    assert len(np.unique(np.stack([labels, gt], axis=1), axis=0)) == len(np.unique(labels))


def _reference_growth(n, i, j, eligible, priority) -> np.ndarray:
    """The classic loop: seeds in priority order, breadth-first, only eligible points grow."""
    neighbours: list[list[int]] = [[] for _ in range(n)]
    for a, b in zip(i.tolist(), j.tolist(), strict=True):
        neighbours[a].append(b)
        neighbours[b].append(a)
    labels = np.full(n, -1)
    region = 0
    for seed in np.argsort(priority, kind="stable"):
        if labels[seed] >= 0 or not eligible[seed]:
            continue
        labels[seed] = region
        queue = deque([seed])
        while queue:
            p = queue.popleft()
            for q in neighbours[p]:
                if labels[q] < 0:
                    labels[q] = region
                    if eligible[q]:
                        queue.append(q)
        region += 1
    left = np.flatnonzero(labels < 0)
    labels[left] = region + np.arange(len(left))
    return labels


@pytest.mark.parametrize("seed", range(5))
def test_grow_regions_equals_the_sequential_loop(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 300
    i = rng.integers(0, n, size=500)
    j = rng.integers(0, n, size=500)
    keep = i != j
    i, j = i[keep], j[keep]
    eligible = rng.random(n) < 0.6
    priority = rng.random(n)
    got = grow_regions(n, i, j, eligible, priority)
    want = _reference_growth(n, i, j, eligible, priority)
    np.testing.assert_array_equal(relabel_first_seen(got), relabel_first_seen(want))


def relabel_first_seen(labels: np.ndarray) -> np.ndarray:
    """Labels renamed by order of first appearance, so equal partitions compare equal."""
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    rank = np.argsort(np.argsort(first))
    return rank[inverse]


def test_merge_small_segments_gives_small_pieces_to_the_nearest_kept_segment() -> None:
    points = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [5, 0, 0], [5.1, 0, 0], [0.3, 0, 0]])
    labels = np.array([7, 7, 7, 3, 3, 9])
    merged = merge_small_segments(points, labels, min_points=3)
    np.testing.assert_array_equal(merged, [0, 0, 0, 0, 0, 0])
    labels = np.array([7, 7, 7, 3, 3, -1])
    np.testing.assert_array_equal(merge_small_segments(points, labels, 2), [1, 1, 1, 0, 0, 1])
    # No segment large enough: the largest one is kept.
    np.testing.assert_array_equal(merge_small_segments(points, np.arange(6), 10), np.zeros(6))
    np.testing.assert_array_equal(relabel_consecutive([5, -1, 2, 5]), [1, -1, 0, 1])


def test_min_region_points_is_honoured(planes) -> None:
    xyz, _ = planes
    result = get_method("dbscan")(xyz, None, min_region_points=500)
    working = result.stats["working_points"]
    assert working < len(xyz)
    _, counts = np.unique(result.labels, return_counts=True)
    assert len(counts) == result.stats["regions"]


@pytest.mark.parametrize("method", BASELINES)
def test_options_are_checked(method: str) -> None:
    xyz = np.random.default_rng(2).uniform(size=(500, 3))
    with pytest.raises(BaselineOptionError, match="unknown option"):
        get_method(method)(xyz, None, no_such_option=1)
    with pytest.raises(BaselineOptionError, match="voxel size"):
        get_method(method)(xyz, None, voxel_size=-0.1)
    defaults = method_defaults(method)
    assert defaults["voxel_size"] == "auto"
    # String values (from the CLI or the HTTP API) are coerced to the default's type.
    key = next(k for k, v in defaults.items() if isinstance(v, float))
    with pytest.raises(BaselineOptionError, match=key):
        get_method(method)(xyz, None, **{key: "not-a-number"})
    get_method(method)(xyz, None, voxel_size="0.2", **{key: str(defaults[key])})


@pytest.mark.parametrize("method", BASELINES)
def test_progress_and_cancel(method: str) -> None:
    xyz = np.random.default_rng(3).uniform(size=(2_000, 3))
    seen: list[float] = []
    get_method(method)(xyz, None, progress=lambda f, info: seen.append(f))
    assert seen and seen[-1] == 1.0
    with pytest.raises(SegmentationCancelled):
        get_method(method)(xyz, None, progress=lambda f, info: True)


def test_segment_cloud_gives_non_finite_points_minus_one(planes) -> None:
    from model.io import PointCloud

    xyz, _ = planes
    xyz = xyz.copy()
    xyz[::100] = np.nan
    result = segment_cloud(PointCloud(xyz=xyz), "region-growing")
    assert np.all(result.labels[::100] == -1)
    assert np.all(result.labels[1::100] >= 0)
    assert result.stats["invalid_points"] == len(xyz[::100])


@pytest.mark.parametrize("method", BASELINES)
def test_real_scannet_scan(scannet_dir, method: str) -> None:
    scene = load_scene("scannet", scannet_dir, "scene0005_00")
    result = get_method(method)(scene.xyz, scene.rgb)
    m = evaluate(result.labels, scene.instances)
    assert result.labels.shape == (len(scene),)
    assert result.labels.min() == 0 and result.labels.max() == result.stats["regions"] - 1
    # Normal-based methods find the room's large planes; DBSCAN at least gives several pieces.
    floor = {"region-growing": 0.5, "smoothness": 0.6, "fpfh": 0.3, "dbscan": -0.1}[method]
    assert m["ari"] > floor


def test_real_mosd_scan(mosd_dir) -> None:
    scene = load_scene("mosd", mosd_dir, "test51")
    result = get_method("region-growing")(scene.xyz, scene.rgb)
    m = evaluate(result.labels, scene.instances)
    assert 0.005 <= result.stats["voxel_size"] <= 0.02  # auto: ~1 cm for a tabletop scene
    assert m["ari"] > 0.8 and m["recall"] > 0.5
