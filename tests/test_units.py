"""Surface units: majority helpers, unit votes, snapping, and their use by learned growth."""

from __future__ import annotations

import numpy as np
import pytest
from policies import Oracle

from model.features import compute_features, voxelize
from model.grow import GrowthError, segment_with_network
from model.metrics import evaluate
from model.synthetic import generate_scene
from model.units import (
    UnitError,
    majority_per_group,
    snap_to_units,
    surface_units,
    unit_vote,
)


class ConstantAdd:
    """Adds every neighbour with probability `p` and never removes."""

    def __init__(self, p: float) -> None:
        self.p = p

    def __call__(self, inl, nb, inlier_index, neighbour_index):
        return np.zeros(inl.shape[:2], np.float32), np.full(nb.shape[:2], self.p, np.float32)


@pytest.fixture(scope="module")
def room():
    return generate_scene("room", 30_000, seed=3)


def test_majority_per_group_breaks_ties_by_the_smallest_value() -> None:
    groups = np.array([0, 0, 0, 2, 2, 3, 3])
    values = np.array([5, 5, 1, 4, 2, 7, 7])
    np.testing.assert_array_equal(majority_per_group(groups, values, 5), [5, -1, 2, 7, -1])


def test_unit_vote_averages_within_each_unit_only() -> None:
    units = np.array([3, 3, 9, 9, 9, 1])
    probs = np.array([0.2, 0.6, 1.0, 0.0, 0.5, 0.9])
    np.testing.assert_allclose(unit_vote(units, probs), [0.4, 0.4, 0.5, 0.5, 0.5, 0.9])


def test_snap_gives_every_unit_one_label_and_renumbers() -> None:
    units = np.array([0, 0, 0, 1, 1, 2])
    labels = np.array([4, 4, 7, 7, 9, 9])
    snapped = snap_to_units(units, labels)
    np.testing.assert_array_equal(snapped, [0, 0, 0, 1, 1, 2])
    # A unit whose majority is another unit's label joins it.
    np.testing.assert_array_equal(snap_to_units(units, np.array([4, 4, 7, 4, 4, 9])), [0] * 5 + [1])


def test_surface_units_cover_the_cloud_and_rarely_cross_instances(room) -> None:
    _, vox = compute_features(room.xyz, room.rgb, 0.1)
    units = surface_units(room.xyz, room.rgb, vox, "region-growing")
    assert units.points.shape == (len(room.xyz),) and units.working.shape == (len(vox.keys),)
    assert units.points.min() == 0 and (units.working >= 0).all()
    # Purity: the share of points whose unit's majority instance is their own instance.
    n_units = int(units.points.max()) + 1
    owner = majority_per_group(units.points, room.instances, n_units)
    assert (owner[units.points] == room.instances).mean() > 0.9
    with pytest.raises(UnitError, match="units must be one of"):
        surface_units(room.xyz, room.rgb, vox, "dbscan")


def test_snapped_labels_are_constant_on_every_unit(room) -> None:
    oracle = Oracle(room.instances[voxelize(room.xyz, 0.1).representative])
    result = segment_with_network(
        "region-transformer", room.xyz, room.rgb, voxel_size=0.1, policy=oracle
    )
    assert result.stats["units"] > 0 and result.stats["unit_seconds"] >= 0
    _, vox = compute_features(room.xyz, room.rgb, 0.1)
    units = surface_units(room.xyz, room.rgb, vox, "region-growing").points
    per_unit = np.unique(np.stack([units, result.labels], axis=1), axis=0)
    assert len(per_unit) == int(units.max()) + 1  # one label per unit
    assert result.labels.min() == 0 and result.stats["instances"] == result.labels.max() + 1
    assert evaluate(result.labels, room.instances)["ari"] > 0.8


def test_unit_votes_decide_each_unit_as_a_whole(room) -> None:
    # With p_add = 0.5 + epsilon everywhere, point decisions add every neighbour; votes
    # change nothing. The test is that votes and snapping can be switched off one by one,
    # and that the reference loop does not use units unless asked to.
    kw = {"voxel_size": 0.1, "policy": ConstantAdd(0.6)}
    on = segment_with_network("region-transformer", room.xyz, room.rgb, **kw)
    off = segment_with_network("region-transformer", room.xyz, room.rgb, units="none", **kw)
    assert on.stats["units"] > 0 and off.stats["units"] == 0
    ref = segment_with_network("region-transformer", room.xyz, room.rgb, reference=True, **kw)
    assert ref.stats["units"] == 0
    ref_units = segment_with_network(
        "region-transformer", room.xyz, room.rgb, reference=True, units="smoothness", **kw
    )
    assert ref_units.stats["units"] > 0


def test_unit_votes_overrule_a_minority_of_point_decisions() -> None:
    from model.grow import GrowthConfig, grow
    from model.region import StepRule

    # Two flat slabs side by side, one unit each, and a margin that puts every point in the
    # first neighbour set. The policy adds all of slab A and the three lowest rows of slab B:
    # point decisions take those rows, the unit vote (0.34 for slab B) takes none of them.
    x, y = np.meshgrid(np.arange(20) * 0.1, np.arange(10) * 0.1, indexing="ij")
    xyz = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    feats, vox = compute_features(xyz, None, 0.1)
    local = vox.keys - vox.keys.min(axis=0)
    units = (local[:, 0] >= 10).astype(np.int64)
    wanted = (units == 0) | (local[:, 1] < 3)

    def policy(inl, nb, inlier_index, neighbour_index):
        add = np.where(wanted[neighbour_index], 0.9, 0.1).astype(np.float32)
        return np.zeros(inl.shape[:2], np.float32), add

    cfg = GrowthConfig(
        batch_regions=1, inlier_points=256, neighbour_points=256, rule=StepRule(margin=100)
    )
    seed_label = lambda labels: labels[np.argmin(local.sum(axis=1))]  # noqa: E731
    plain = grow(feats, vox.keys, policy, cfg).labels
    voted = grow(feats, vox.keys, policy, cfg, units=units).labels
    assert (plain[units == 1] == seed_label(plain)).sum() == 30
    assert (voted[units == 0] == seed_label(voted)).all()
    assert not (voted[units == 1] == seed_label(voted)).any()


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"units": "dbscan"}, "units must be auto, none or one of"),
        ({"unit_snap": "maybe"}, "unit_snap must be true or false"),
    ],
)
def test_bad_unit_options_are_clear_errors(room, options: dict, message: str) -> None:
    with pytest.raises(GrowthError, match=message):
        segment_with_network(
            "region-transformer",
            room.xyz,
            room.rgb,
            voxel_size=0.1,
            policy=ConstantAdd(0.6),
            **options,
        )
