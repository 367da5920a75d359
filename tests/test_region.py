"""Growth-step geometry: box queries, neighbour sets, sampling, decision spreading."""

from __future__ import annotations

import numpy as np
import pytest

from model.geometry import region
from model.geometry.features import normalize_region
from model.geometry.region import (
    FAST_RULE,
    FREE,
    REFERENCE_RULE,
    RegionError,
    StepRule,
    VoxelGrid,
    apply_step,
    neighbour_set,
    normalized_batch,
    sample_fixed,
    spread_decisions,
)


def _random_keys(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    keys = rng.integers(-20, 20, size=(n * 2, 3))
    return np.unique(keys, axis=0)[:n]


def test_step_rule_margins() -> None:
    assert REFERENCE_RULE.margin_for(1) == 1
    assert REFERENCE_RULE.margin_for(50) == 1
    assert FAST_RULE.margin_for(1) == 2
    assert FAST_RULE.margin_for(9) == 5
    assert FAST_RULE.margin_for(100) == 8
    np.testing.assert_array_equal(FAST_RULE.margin_for(np.array([1, 6, 40])), [2, 3, 8])
    with pytest.raises(RegionError):
        StepRule(margin=0)


@pytest.mark.parametrize("dense", [True, False])
def test_box_query_matches_brute_force(dense: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    if not dense:
        monkeypatch.setattr(region, "_MAX_DENSE_CELLS", 10)
    keys = _random_keys(3000)
    grid = VoxelGrid(keys)
    assert (grid.dense is not None) == dense
    rng = np.random.default_rng(1)
    for _ in range(20):
        lo = rng.integers(-25, 10, size=3)
        hi = lo + rng.integers(0, 15, size=3)
        expected = np.flatnonzero(np.all((keys >= lo) & (keys <= hi), axis=1))
        np.testing.assert_array_equal(grid.in_box(lo, hi), expected)
    assert len(grid.in_box(np.array([100, 100, 100]), np.array([101, 101, 101]))) == 0


def test_neighbour_set_is_free_points_of_the_expanded_box() -> None:
    # A line of voxels along x: region = voxels 5..6, margin 1 -> voxels 4 and 7.
    keys = np.stack([np.arange(20), np.zeros(20, int), np.zeros(20, int)], axis=1)
    grid = VoxelGrid(keys)
    owner = np.full(20, FREE)
    reg = np.array([5, 6])
    owner[reg] = -2
    np.testing.assert_array_equal(neighbour_set(grid, owner, reg, REFERENCE_RULE), [4, 7])
    owner[7] = 0  # a finished region's point is never a neighbour
    np.testing.assert_array_equal(neighbour_set(grid, owner, reg, REFERENCE_RULE), [4])
    wide = StepRule(margin=3)
    np.testing.assert_array_equal(neighbour_set(grid, owner, reg, wide), [2, 3, 4, 8, 9])


def test_sample_fixed_pads_small_sets_and_subsamples_large_ones() -> None:
    rng = np.random.default_rng(0)
    small = sample_fixed(5, 16, rng)
    assert small.shape == (16,)
    np.testing.assert_array_equal(small[:5], np.arange(5))
    assert small.max() < 5
    large = sample_fixed(1000, 128, rng)
    assert len(np.unique(large)) == 128 and large.max() < 1000
    again = sample_fixed(1000, 128, np.random.default_rng(3))
    np.testing.assert_array_equal(again, sample_fixed(1000, 128, np.random.default_rng(3)))
    with pytest.raises(RegionError):
        sample_fixed(0, 8, rng)


def test_spread_decisions_takes_the_nearest_sampled_decision() -> None:
    xyz = np.stack([np.arange(10.0), np.zeros(10), np.zeros(10)], axis=1)
    positions = np.array([1, 8])
    decisions = np.array([True, False])
    spread = spread_decisions(xyz, positions, decisions)
    np.testing.assert_array_equal(spread, [True] * 5 + [False] * 5)
    # Every point sampled: each keeps its own decision.
    own = np.array([True, False, True, True, False, False])
    np.testing.assert_array_equal(
        spread_decisions(xyz[:4], np.array([0, 1, 2, 3, 0, 1]), own), own[:4]
    )


def test_normalized_batch_equals_normalize_region() -> None:
    rng = np.random.default_rng(0)
    feats = rng.normal(size=(200, 13)).astype(np.float32)
    inl = rng.integers(0, 200, size=(4, 16))
    nb = rng.integers(0, 200, size=(4, 24))
    bi, bn = normalized_batch(feats, inl, nb)
    for b in range(4):
        ei, en = normalize_region(feats[inl[b]], feats[nb[b]])
        np.testing.assert_array_equal(bi[b], ei)
        np.testing.assert_array_equal(bn[b], en)


def test_apply_step_adds_removes_and_never_empties() -> None:
    reg = np.array([3, 5, 9])
    nb = np.array([1, 4, 10])
    out = apply_step(reg, nb, np.array([False, True, False]), np.array([True, False, True]))
    np.testing.assert_array_equal(out, [1, 3, 9, 10])
    kept = apply_step(reg, nb, np.ones(3, bool), np.zeros(3, bool))
    np.testing.assert_array_equal(kept, reg)
