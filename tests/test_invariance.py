"""Translation invariance by construction: every method labels a scan moved by a UTM or an
ECEF offset exactly as it labels the scan where it is (model.methods.own_frame)."""

from __future__ import annotations

import numpy as np
import pytest

from model.data.datasets import load_scene
from model.data.synthetic import generate_scene
from model.eval.robust import ECEF_OFFSET, UTM_OFFSET
from model.geometry.features import compute_features
from model.io import PointCloud
from model.methods import get_method, own_frame, segment_cloud

OFFSETS = {"utm": UTM_OFFSET, "ecef": ECEF_OFFSET}
LEARNED = ("region-transformer", "lrgnet")
CLASSIC = ("region-growing", "smoothness", "dbscan")


def _labels(method: str, xyz: np.ndarray, rgb: np.ndarray | None, **options) -> np.ndarray:
    if method in LEARNED:
        options.setdefault("threads", 1)
    return get_method(method)(xyz, rgb, **options).labels


@pytest.fixture(scope="module")
def scan(request) -> object:
    from tests.conftest import SCANNET_DIR

    if not SCANNET_DIR.exists():
        pytest.skip(f"real scans not available: {SCANNET_DIR} is absent")
    return load_scene("scannet", SCANNET_DIR, "scene0005_00")


@pytest.mark.parametrize("method", LEARNED + CLASSIC)
def test_a_real_scan_moved_by_utm_and_ecef_offsets_gets_identical_labels(scan, method):
    here = _labels(method, scan.xyz, scan.rgb)
    assert here.max() > 5  # a real segmentation, not one label for everything
    for name, offset in OFFSETS.items():
        moved = _labels(method, scan.xyz + offset, scan.rgb)
        assert np.array_equal(moved, here), f"{method}: labels differ under the {name} offset"


def test_tiled_learned_growth_is_translation_invariant():
    # A 24 x 24 m generated hall grown in 6 m tiles: every tile sees the same numbers. The
    # coordinates are float32 values of 1..25 m, as a stored scan's are, so the offsets are
    # carried exactly (see test_an_inexact_offset_is_within_rounding_of_the_frame).
    scene = generate_scene("industrial", 60_000, seed=11)
    xyz = scene.xyz - scene.xyz.min(axis=0)
    xyz[:, :2] *= 24.0 / xyz[:, :2].max()
    xyz = (xyz + 1.0).astype(np.float32).astype(np.float64)
    method = get_method("region-transformer")
    here = method(xyz, scene.rgb, threads=1, tile_extent=6.0)
    assert here.stats["tiles"] > 4
    moved = method(xyz + UTM_OFFSET, scene.rgb, threads=1, tile_extent=6.0)
    assert np.array_equal(moved.labels, here.labels)


def test_an_inexact_offset_is_within_rounding_of_the_frame():
    # float64 cannot hold 5,200,000 + 0.001 exactly: the frame then differs in the last bits
    # (about 1e-9 m), which is all the invariance a float64 input allows.
    xyz = np.random.default_rng(0).uniform(0.0, 0.01, size=(1000, 3))
    difference = own_frame(xyz + UTM_OFFSET) - own_frame(xyz)
    assert 0 < np.abs(difference).max() < 1e-8


@pytest.mark.parametrize("source", ["generated-room", "generated-hall"])
def test_the_suites_generated_scenes_are_moved_exactly_by_both_offsets(source):
    # The translated variants must be the same cloud, bit for bit, once framed; a generated
    # hall stored as plain float32 was not (thousands of points within 1.6 cm of zero). The
    # laser-like halls load through the same code (their simulation takes a minute here).
    from model.eval.robust import SOURCES

    scans = SOURCES[source].scans()
    xyz = SOURCES[source].load(scans[0]).xyz
    assert np.array_equal(xyz.astype(np.float32).astype(np.float64), xyz)
    for name, offset in OFFSETS.items():
        assert np.array_equal(own_frame(xyz + offset), own_frame(xyz)), name
    raw = generate_scene("industrial", 20_000, seed=9001).xyz.astype(np.float32).astype(float)
    assert not np.array_equal(own_frame(raw + ECEF_OFFSET), own_frame(raw))


def test_segment_cloud_keeps_non_finite_points_out_and_stays_invariant():
    scene = generate_scene("room", 20_000, seed=5)
    xyz = (scene.xyz - scene.xyz.min(axis=0) + 1.0).astype(np.float32).astype(np.float64)
    xyz[::97] = np.nan
    here = segment_cloud(PointCloud(xyz=xyz, rgb=scene.rgb), "region-growing").labels
    moved = segment_cloud(PointCloud(xyz=xyz + ECEF_OFFSET, rgb=scene.rgb), "region-growing")
    assert np.array_equal(moved.labels, here)
    assert (here[::97] == -1).all()


def test_own_frame_is_float64_at_the_minimum_and_leaves_bad_input_alone():
    xyz = np.array([[500_000.25, 5_200_000.5, 301.0], [500_002.0, 5_200_001.0, 300.0]])
    framed = own_frame(xyz.astype(np.float32).astype(np.float64))
    assert framed.dtype == np.float64
    assert np.array_equal(framed.min(axis=0), np.zeros(3))
    assert np.array_equal(own_frame(xyz), np.array([[0.0, 0.0, 1.0], [1.75, 0.5, 0.0]]))
    for bad in (np.zeros((0, 3)), np.zeros((4, 2)), np.array([[np.nan, 0.0, 0.0]])):
        assert own_frame(bad) is bad  # the method refuses these with its own message
    with pytest.raises(ValueError):
        get_method("region-growing")(np.array([[np.inf, 0.0, 0.0]] * 10), None)


def test_features_hold_heights_above_the_lowest_point_not_elevations():
    scene = generate_scene("room", 5_000, seed=2)
    raised, vox = compute_features(scene.xyz + np.array([0.0, 0.0, 300.0]), scene.rgb, 0.1)
    work_z = scene.xyz[vox.representative, 2]
    assert raised[:, 2].min() == 0.0
    np.testing.assert_allclose(raised[:, 2], work_z - work_z.min(), atol=1e-4)
