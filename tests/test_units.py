"""Surface units: majority helpers, unit votes, snapping, and their use by learned growth."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from policies import ColourOracle, Oracle, framed

from model.data.synthetic import generate_scene
from model.eval.metrics import evaluate
from model.geometry.features import auto_voxel_size, compute_features, voxelize
from model.growth.grow import GrowthError, segment_with_network
from model.growth.units import (
    NOISY_FLATNESS,
    UnitError,
    follow_surfaces,
    join_detached_pieces,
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
    return framed(generate_scene("room", 30_000, seed=3))


@pytest.mark.parametrize("seed", ["0", -1, 1.5, True])
def test_a_seed_that_is_not_a_non_negative_integer_is_a_clear_error(room, seed) -> None:
    with pytest.raises(GrowthError, match="seed must be a non-negative integer"):
        segment_with_network(
            "region-transformer", room.xyz, room.rgb, voxel_size=0.1,
            policy=ConstantAdd(0.6), seed=seed,
        )  # fmt: skip


def test_majority_per_group_breaks_ties_by_the_smallest_value() -> None:
    groups = np.array([0, 0, 0, 2, 2, 3, 3])
    values = np.array([5, 5, 1, 4, 2, 7, 7])
    np.testing.assert_array_equal(majority_per_group(groups, values, 5), [5, -1, 2, 7, -1])
    empty = np.array([], np.int64)
    np.testing.assert_array_equal(majority_per_group(empty, empty, 3), [-1, -1, -1])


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
    # The surface snap and the detached step after it move pieces of smooth surfaces, which
    # need not be whole units, so both are off here.
    oracle = Oracle(room.instances[voxelize(room.xyz, 0.1).representative])
    result = segment_with_network(
        "region-transformer", room.xyz, room.rgb, voxel_size=0.1, policy=oracle,
        surface_snap=False, detached_snap=False,
    )  # fmt: skip
    assert result.stats["surface_units"] > 0 and result.stats["unit_seconds"] >= 0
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
    assert on.stats["surface_units"] > 0 and off.stats["surface_units"] == 0
    ref = segment_with_network("region-transformer", room.xyz, room.rgb, reference=True, **kw)
    assert ref.stats["surface_units"] == 0
    ref_units = segment_with_network(
        "region-transformer", room.xyz, room.rgb, reference=True, units="smoothness", **kw
    )
    assert ref_units.stats["surface_units"] > 0


def test_unit_votes_overrule_a_minority_of_point_decisions() -> None:
    from model.geometry.region import StepRule
    from model.growth.grow import GrowthConfig, grow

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
        ({"units": "dbscan"}, "units must be one of auto, none"),
        ({"unit_snap": "maybe"}, "unit_snap must be true or false"),
        ({"unit.foo": 1}, r"surface units \(region-growing.*unknown option.*foo"),
        ({"unit.normal_threshold": "abc"}, "normal_threshold must be a number"),
        ({"unit.k": 8, "units": "none"}, "unit.k given, but this run uses no surface units"),
        ({"unitk": 8}, "unknown option"),
    ],
)
def test_bad_unit_options_are_clear_errors(room, options: dict, message: str) -> None:
    with pytest.raises((GrowthError, UnitError), match=message):
        segment_with_network(
            "region-transformer",
            room.xyz,
            room.rgb,
            voxel_size=0.1,
            policy=ConstantAdd(0.6),
            **options,
        )


def _strip(columns: int, rows: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (features, keys, local keys) of a flat strip of points 0.1 m apart."""
    x, y = np.meshgrid(np.arange(columns) * 0.1, np.arange(rows) * 0.1, indexing="ij")
    xyz = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    feats, vox = compute_features(xyz, None, 0.1)
    return feats, vox.keys, vox.keys - vox.keys.min(axis=0)


class Counting(ConstantAdd):
    """ConstantAdd that counts the regions it was asked about."""

    def __init__(self, p: float) -> None:
        super().__init__(p)
        self.evaluations = 0

    def __call__(self, inl, nb, inlier_index, neighbour_index):
        self.evaluations += len(inl)
        return super().__call__(inl, nb, inlier_index, neighbour_index)


def test_a_unit_the_network_refuses_is_settled_after_one_evaluation() -> None:
    from model.geometry.region import StepRule
    from model.growth.grow import GrowthConfig, grow

    # The policy adds nothing, so every seed stays a region of one point. Without settling,
    # every point of the strip is a seed and costs an evaluation; with it, each unit costs
    # one and its other points end with the label of the unit's first region.
    feats, keys, local = _strip(40)
    units = (local[:, 0] >= 20).astype(np.int64)
    cfg = GrowthConfig(batch_regions=1, rule=StepRule(margin=2), unit_settle=False)
    plain_policy = Counting(0.1)
    plain = grow(feats, keys, plain_policy, cfg, units=units)
    # (the last seeds have no free neighbour left and finish without a call)
    assert plain_policy.evaluations > 0.9 * len(feats) and plain.regions == len(feats)

    settled_policy = Counting(0.1)
    settled = grow(feats, keys, settled_policy, replace(cfg, unit_settle=True), units=units)
    assert settled_policy.evaluations == settled.evaluations == 2
    assert settled.regions == 2 and (settled.labels >= 0).all()
    for unit in (0, 1):
        assert len(np.unique(settled.labels[units == unit])) == 1
    assert settled.labels[units == 0][0] != settled.labels[units == 1][0]


def test_a_unit_held_by_one_finished_region_is_seeded_no_more() -> None:
    from model.geometry.region import VoxelGrid
    from model.growth.grow import GrowthConfig, _Growth, _label_settled

    feats, keys, local = _strip(10, rows=1)
    units = np.where(local[:, 0] < 5, 0, 1).astype(np.int64)  # five points each
    g = _Growth(
        features=feats,
        grid=VoxelGrid(keys),
        xyz=feats[:, :3].astype(np.float64),
        policy=ConstantAdd(0.1),
        config=GrowthConfig(small_region=2),
        rng=np.random.default_rng(0),
        progress=None,
        units=units,
    )
    unit0 = np.flatnonzero(units == 0)
    g.finish(unit0[:2], steps=3)  # two of five points, not under small_region: not settled
    assert not g.settled[0]
    g.finish(unit0[2:3], steps=0)  # a crumb finished without a call settles nothing
    assert not g.settled[0]
    assert set(g.free_candidates(100)) == set(unit0[3:]) | set(np.flatnonzero(units == 1))
    g.finish(unit0[3:4], steps=2)  # one point the network refused: settled
    assert g.settled[0] and not g.settled[1]
    assert set(g.free_candidates(100)) == set(np.flatnonzero(units == 1))
    big = np.flatnonzero(units == 1)[:3]
    g.finish(big, steps=0)  # three of five points, held by one region: settled
    assert g.settled[1] and len(g.free_candidates(100)) == 0
    _label_settled(g)
    assert g.owner[unit0[4]] == 0  # unit 0's majority region (two points)
    assert (g.owner[np.flatnonzero(units == 1)[3:]] == 3).all()


def test_a_region_with_only_declined_units_in_reach_finishes_without_a_call() -> None:
    from model.geometry.region import StepRule
    from model.growth.grow import GrowthConfig, grow

    # Two slabs, one unit each, all in every neighbour box. A region takes its own slab in
    # its first step and declines the other; its next neighbour set holds only the declined
    # unit, so it finishes without asking again. The second slab then grows in one step.
    feats, keys, local = _strip(20, rows=10)
    units = (local[:, 0] >= 10).astype(np.int64)
    cfg = GrowthConfig(
        batch_regions=1, inlier_points=256, neighbour_points=256, rule=StepRule(margin=100)
    )
    asked = grow(feats, keys, Oracle(units), replace(cfg, skip_declined=False), units=units)
    skipped = grow(feats, keys, Oracle(units), cfg, units=units)
    assert asked.evaluations == 3 and skipped.evaluations == 2
    np.testing.assert_array_equal(asked.labels, skipped.labels)
    assert len(np.unique(skipped.labels)) == 2
    for unit in (0, 1):
        assert len(np.unique(skipped.labels[units == unit])) == 1


def test_default_units_are_colour_aware_region_growing(room) -> None:
    from model.methods import get_method

    _, vox = compute_features(room.xyz, room.rgb, 0.1)
    units = surface_units(room.xyz, room.rgb, vox, "region-growing").points
    colour = get_method("region-growing")(room.xyz, room.rgb, color_threshold=0.1).labels
    np.testing.assert_array_equal(units, colour)
    normals_only = surface_units(
        room.xyz, room.rgb, vox, "region-growing", {"color_threshold": "none"}
    ).points
    np.testing.assert_array_equal(
        normals_only, get_method("region-growing")(room.xyz, room.rgb).labels
    )
    assert not np.array_equal(normals_only, units)


def test_unit_options_reach_the_unit_method(room) -> None:
    from model.growth.units import unit_method_options

    assert unit_method_options({"unit.k": 8, "units": "auto", "k": 3}) == {"k": 8}
    _, vox = compute_features(room.xyz, room.rgb, 0.1)
    coarse = surface_units(room.xyz, room.rgb, vox, "region-growing")
    fine = surface_units(room.xyz, room.rgb, vox, "region-growing", {"normal_threshold": 0.995})
    assert not np.array_equal(fine.points, coarse.points)  # another angle test, other units
    kw = {"voxel_size": 0.1, "policy": ConstantAdd(0.6)}
    default = segment_with_network("region-transformer", room.xyz, room.rgb, **kw)
    strict = segment_with_network(
        "region-transformer", room.xyz, room.rgb, **{"unit.normal_threshold": 0.995}, **kw
    )
    assert default.stats["surface_units"] == coarse.points.max() + 1
    assert strict.stats["surface_units"] == fine.points.max() + 1


def test_unit_seeds_start_each_region_as_its_whole_unit() -> None:
    from model.geometry.region import StepRule
    from model.growth.grow import GrowthConfig, grow

    # Two 20-point units side by side on a long strip; the oracle adds its own unit only.
    # From one-point seeds the 1-voxel margin needs many steps to cross a unit; seeded as
    # whole units, each region has nothing left to add after its first evaluation.
    feats, keys, local = _strip(40, rows=1)
    units = (local[:, 0] >= 20).astype(np.int64)
    cfg = GrowthConfig(
        batch_regions=2, inlier_points=64, neighbour_points=64, rule=StepRule(margin=1)
    )
    by_points = grow(feats, keys, Oracle(units), cfg, units=units)
    by_units = grow(feats, keys, Oracle(units), replace(cfg, unit_seeds=True), units=units)
    for result in (by_points, by_units):
        assert result.regions == 2
        for unit in (0, 1):
            assert len(np.unique(result.labels[units == unit])) == 1
    assert by_units.evaluations <= 2 < by_points.evaluations
    # Without units the option changes nothing.
    plain = grow(feats, keys, Oracle(units), replace(cfg, unit_seeds=True))
    np.testing.assert_array_equal(plain.labels, grow(feats, keys, Oracle(units), cfg).labels)


def test_unit_seed_radius_keeps_the_seed_region_near_the_seed() -> None:
    from model.geometry.region import StepRule
    from model.growth.grow import GrowthConfig, GrowthError, grow

    feats, keys, local = _strip(40, rows=1)
    units = (local[:, 0] >= 20).astype(np.int64)
    first: list[np.ndarray] = []

    class FirstInliers(Oracle):
        def __call__(self, inl, nb, inlier_index, neighbour_index):
            if not first:
                first.append(np.unique(inlier_index[0]))
            return super().__call__(inl, nb, inlier_index, neighbour_index)

    cfg = GrowthConfig(
        batch_regions=1,
        inlier_points=64,
        neighbour_points=64,
        rule=StepRule(margin=1),
        unit_seeds=True,
        unit_seed_radius=3,
    )
    result = grow(feats, keys, FirstInliers(units), cfg, units=units)
    [seed_region] = first
    seed_x = local[seed_region, 0]
    # the seed and the unit's points up to 3 voxels either side of it: at most 7, contiguous
    assert 4 <= len(seed_region) <= 7 and np.ptp(seed_x) == len(seed_region) - 1
    assert len(np.unique(units[seed_region])) == 1
    for unit in (0, 1):
        assert len(np.unique(result.labels[units == unit])) == 1
    with pytest.raises(GrowthError, match="unit_seed_radius"):
        GrowthConfig(unit_seed_radius=-1)


class Seesaw:
    """Adds the lowest free neighbour on odd calls; on even calls adds it too but removes the
    two highest inliers. A region of four points then swings 4 -> 3 -> 4 -> 3 ..., growing
    at every other step, so the last-step rule never sees two steps without expansion."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, inl, nb, inlier_index, neighbour_index):
        self.calls += 1
        add = (neighbour_index == neighbour_index.min(axis=1, keepdims=True)).astype(np.float32)
        remove = np.zeros(inl.shape[:2], np.float32)
        if self.calls % 2 == 0:
            top_two = np.sort(np.unique(inlier_index))[-2:]
            remove = np.isin(inlier_index, top_two).astype(np.float32)
        return remove, add


def test_stall_on_best_ends_a_region_that_grows_and_shrinks_in_turn() -> None:
    from model.geometry.region import StepRule
    from model.growth.grow import GrowthConfig, grow

    feats, keys, _ = _strip(8, rows=1)
    cfg = GrowthConfig(
        batch_regions=1,
        inlier_points=16,
        neighbour_points=16,
        rule=StepRule(margin=100),
        step_cap=40,
        fragment_points=0,
        single_seed_inliers=False,
    )
    last_step = grow(feats, keys, Seesaw(), cfg)
    best = grow(feats, keys, Seesaw(), replace(cfg, stall_on_best=True))
    assert last_step.extra["region_steps"][0, 1] == 40  # the first region hit the step cap
    assert best.extra["region_steps"][0, 1] == 5  # 1 -> 2 -> 3 -> 4 -> 3 -> 4: two stalls


def test_unit_seed_options_reach_learned_growth() -> None:
    from model.growth.grow import growth_config, learned_options

    config = growth_config({}, None, learned_options("lrgnet", {"unit_seeds": "true"}), False, 8)
    assert config.unit_seeds and config.stall_on_best and config.join_shared_units
    assert config.unit_seed_radius == 8
    config = growth_config(
        {}, None, learned_options("lrgnet", {"unit_seeds": True, "stall_on_best": False}), False, 8
    )
    assert config.unit_seeds and not config.stall_on_best
    default = growth_config({}, None, learned_options("lrgnet", {}), False, 8)
    assert not default.unit_seeds and not default.stall_on_best  # off unless a network's
    assert learned_options("region-transformer", {})["unit_seeds"]  # defaults turn them on
    assert not learned_options("lrgnet", {})["unit_seeds"]
    # A room whose every instance has its own colour, grown with colour decisions.
    scene = generate_scene("room", 20_000, seed=4)
    palette = np.random.default_rng(4).permutation(256**3 - 1)[: scene.instances.max() + 1]
    codes = palette[scene.instances]
    rgb = np.stack([codes >> 16, (codes >> 8) & 255, codes & 255], axis=1).astype(np.uint8)
    kw = {"voxel_size": 0.1, "policy": ColourOracle()}
    points = segment_with_network("region-transformer", scene.xyz, rgb, unit_seeds=False, **kw)
    units = segment_with_network("region-transformer", scene.xyz, rgb, **kw)  # the default
    assert units.stats["evaluations"] < points.stats["evaluations"]
    for result in (points, units):
        assert evaluate(result.labels, scene.instances)["ari"] > 0.9
    for bad in ({"unit_seeds": "maybe"}, {"unit_seed_radius": 2.5}, {"unit_seed_radius": -1}):
        with pytest.raises(GrowthError):
            segment_with_network("region-transformer", scene.xyz, rgb, **bad, **kw)


def test_join_shared_units_merges_growing_regions_only_within_a_unit() -> None:
    from model.growth.grow import _merge_groups, _Slot

    # Region 0 (points 0, 1) adds all of region 1 (points 2, 3) in its neighbour set.
    live = [_Slot(region=np.array([0, 1]), code=-2), _Slot(region=np.array([2, 3]), code=-3)]
    owner = np.array([-2, -2, -3, -3])
    neighbours = [np.array([2, 3]), np.array([], dtype=np.int64)]
    adds = [np.array([True, True]), np.array([], dtype=bool)]
    assert _merge_groups(live, owner, neighbours, adds) == [0, 0]
    one_unit = np.array([5, 5, 5, 5])
    assert _merge_groups(live, owner, neighbours, adds, one_unit) == [0, 0]
    two_units = np.array([5, 5, 7, 7])  # a table and a box on it
    assert _merge_groups(live, owner, neighbours, adds, two_units) == [0, 1]
    straddling = np.array([5, 7, 7, 7])  # region 0 holds a point of region 1's unit
    assert _merge_groups(live, owner, neighbours, adds, straddling) == [0, 0]


def test_join_shared_units_follows_unit_seeds_unless_set() -> None:
    from model.growth.grow import growth_config, learned_options

    assert growth_config(
        {}, None, learned_options("lrgnet", {"unit_seeds": True}), False, 8
    ).join_shared_units
    assert not growth_config({}, None, learned_options("lrgnet", {}), False, 8).join_shared_units
    both = {"unit_seeds": False, "join_shared_units": "true"}
    assert growth_config({}, None, learned_options("lrgnet", both), False, 8).join_shared_units
    with pytest.raises(GrowthError, match="join_shared_units"):
        growth_config({}, None, learned_options("lrgnet", {"join_shared_units": "often"}), False, 8)


def test_region_growing_with_surfaces_equals_two_region_growing_runs(room) -> None:
    from model.baselines.classic import region_growing_with_surfaces
    from model.methods import get_method

    grow_rg = get_method("region-growing")
    units, surfaces, flatness = region_growing_with_surfaces(
        room.xyz, room.rgb, color_threshold=0.1
    )
    assert 0 <= flatness < NOISY_FLATNESS  # a clean cloud: most of it lies on surfaces
    np.testing.assert_array_equal(units, grow_rg(room.xyz, room.rgb, color_threshold=0.1).labels)
    np.testing.assert_array_equal(surfaces, grow_rg(room.xyz, room.rgb).labels)
    assert not np.array_equal(units, surfaces)  # the colour test cuts some surfaces
    # Without a colour test (or without colours) both labellings are plain region growing.
    for rgb, options in ((room.rgb, {}), (None, {"color_threshold": 0.1})):
        first, second, _ = region_growing_with_surfaces(room.xyz, rgb, **options)
        np.testing.assert_array_equal(first, grow_rg(room.xyz, None).labels)
        np.testing.assert_array_equal(second, first)


def test_surface_units_give_smooth_surfaces_only_when_asked(room) -> None:
    _, vox = compute_features(room.xyz, room.rgb, 0.1)
    plain = surface_units(room.xyz, room.rgb, vox, "region-growing")
    both = surface_units(room.xyz, room.rgb, vox, "region-growing", surfaces=True)
    assert plain.surfaces is None and plain.point_surfaces is None
    np.testing.assert_array_equal(both.points, plain.points)
    np.testing.assert_array_equal(both.working, plain.working)
    smooth = surface_units(room.xyz, room.rgb, vox, "region-growing", {"color_threshold": None})
    np.testing.assert_array_equal(both.surfaces, smooth.working)
    np.testing.assert_array_equal(both.point_surfaces, smooth.points)
    # Most working points of every unit lie on one surface (small segments are merged into
    # their neighbours separately in the two growths, so not all of them).
    on_main = majority_per_group(both.working, both.surfaces, int(both.working.max()) + 1)
    assert np.mean(on_main[both.working] == both.surfaces) > 0.9
    # Units without a colour test are their own surfaces.
    other = surface_units(room.xyz, room.rgb, vox, "smoothness", surfaces=True)
    np.testing.assert_array_equal(other.surfaces, other.working)
    np.testing.assert_array_equal(other.point_surfaces, other.points)


def test_seed_fragments_join_the_small_units_of_the_seed_surface() -> None:
    from model.geometry.region import StepRule
    from model.growth.grow import GrowthConfig, grow

    # A strip of 40 points: one smooth surface of three colour units (20 + 5 + 5 points)
    # and a second surface of one unit (10 points). The policy adds nothing, so every
    # region is its seed region; seeds go in index order.
    feats, keys, local = _strip(40, rows=1)
    feats[:, 12] = np.arange(len(feats)) * 1e-3  # curvature: the seed order
    x = local[:, 0]
    units = np.digitize(x, [20, 25, 30]).astype(np.int64)
    surfaces = (x >= 30).astype(np.int64)
    cfg = GrowthConfig(
        batch_regions=1, rule=StepRule(margin=1), unit_seeds=True, unit_seed_radius=0
    )

    def regions(seed_fragments: int) -> list[set[int]]:
        config = replace(cfg, seed_fragments=seed_fragments)
        result = grow(feats, keys, ConstantAdd(0.1), config, units=units, surfaces=surfaces)
        return [set(x[result.labels == r].tolist()) for r in range(result.regions)]

    assert regions(5) == [set(range(30)), set(range(30, 40))]  # 5-point units join the seed
    expected = [set(range(20)), set(range(20, 25)), set(range(25, 30)), set(range(30, 40))]
    assert regions(4) == expected  # too large to join
    assert regions(0) == expected  # off
    # Without surfaces the option changes nothing.
    off = grow(feats, keys, ConstantAdd(0.1), replace(cfg, seed_fragments=5), units=units)
    assert off.regions == 4


def test_seed_fragments_are_off_by_default_and_can_be_turned_on() -> None:
    from model.growth.grow import growth_config, learned_options
    from model.growth.options import SEED_FRAGMENT_POINTS

    # Off for both learned methods: the rule failed the room-fold selection (docs/accuracy.md).
    assert learned_options("region-transformer", {})["seed_fragments"] == 0
    assert learned_options("lrgnet", {})["seed_fragments"] == 0
    turned_on = learned_options("region-transformer", {"seed_fragments": SEED_FRAGMENT_POINTS})
    assert growth_config({}, None, turned_on, False, 8).seed_fragments == SEED_FRAGMENT_POINTS
    assert growth_config({}, None, learned_options("lrgnet", {}), False, 8).seed_fragments == 0
    given = {"unit_seeds": True, "seed_fragments": "50"}
    assert growth_config({}, None, learned_options("lrgnet", given), False, 8).seed_fragments == 50
    # Without unit seeds the option would do nothing, so it is an error.
    with pytest.raises(GrowthError, match=r"seed_fragments has no effect here.*unit_seeds"):
        learned_options("lrgnet", {"seed_fragments": 50})
    for bad in (-1, 2.5, "many"):
        with pytest.raises(GrowthError, match="seed_fragments"):
            growth_config({}, None, learned_options("lrgnet", {"seed_fragments": bad}), False, 8)


def test_settled_units_and_one_point_inlier_sets_are_off_beside_unit_seeds() -> None:
    from model.growth.grow import growth_config, learned_options

    # The region-transformer's rule selection removed it (docs/accuracy.md); lrgnet keeps it.
    rt = learned_options("region-transformer", {})
    assert rt["unit_settle"] is False and not growth_config({}, None, rt, False, 8).unit_settle
    assert growth_config({}, None, learned_options("lrgnet", {}), False, 8).unit_settle
    turned_on = learned_options("region-transformer", {"unit_settle": True})
    assert growth_config({}, None, turned_on, False, 8).unit_settle
    # One-point inlier sets follow the one-point seeds: off beside the unit seeds.
    assert learned_options("region-transformer", {})["single_seed_inliers"] is False
    assert learned_options("lrgnet", {})["single_seed_inliers"] is True
    assert learned_options("lrgnet", {"unit_seeds": True})["single_seed_inliers"] is False
    given = learned_options("region-transformer", {"single_seed_inliers": True})
    assert growth_config({}, None, given, False, 8).single_seed_inliers


def test_a_stray_piece_of_a_surface_joins_the_region_holding_most_of_it() -> None:
    # Surface 0 is a table (10 points), surface 1 a box face (6), surface 2 a second box
    # face (4). Region 0 is built on the table but took two points of the box face; region 1
    # holds the rest of that face; region 2 is a flat object lying on the table's surface.
    surfaces = np.array([0] * 8 + [1, 1] + [1] * 4 + [2] * 4 + [0, 0])
    labels = np.array([0] * 8 + [0, 0] + [1] * 4 + [1] * 4 + [2, 2])
    np.testing.assert_array_equal(
        follow_surfaces(labels, surfaces), [0] * 8 + [1, 1] + [1] * 8 + [2, 2]
    )
    # A region built on the surface keeps its piece even when another region holds more of
    # it: region 2 (on the table's surface) is not moved into region 0.
    assert (follow_surfaces(labels, surfaces)[-2:] == 2).all()
    # A region made of one piece is built on that piece: it stays, so none is left empty.
    only_piece = np.array([0] * 8 + [3, 3] + [1] * 8 + [2, 2])
    np.testing.assert_array_equal(follow_surfaces(only_piece, surfaces), only_piece)
    assert follow_surfaces(np.array([], np.int64), np.array([], np.int64)).shape == (0,)


def test_a_surface_no_region_is_built_on_goes_to_the_smallest_region_holding_a_share() -> None:
    # Surface 0 is a table (region 0, 20 points), surface 1 an object (region 1, 10) and
    # surface 2 the object's bottom rim: the table holds 4 of its 8 points, the object 3 and
    # a small region built on surface 3 one. No region is built on the rim.
    surfaces = np.array([0] * 20 + [2] * 4 + [1] * 10 + [2] * 3 + [3] * 5 + [2])
    labels = np.array([0] * 24 + [1] * 13 + [2] * 6)
    rim = surfaces == 2
    out = follow_surfaces(labels, surfaces)
    # The rim goes to the object: of the regions holding a quarter of it (the table, 24
    # points, and the object, 13), the smallest; region 2 holds only an eighth of it.
    assert (out[rim] == 1).all()
    np.testing.assert_array_equal(out[~rim], labels[~rim])
    # Before, the region holding most of the rim took it all.
    assert (follow_surfaces(labels, surfaces, guests_to_smallest=False)[rim] == 0).all()
    # Once region 2 is built on the rim (three more of its points are rim), the rim is no
    # longer a guest everywhere: region 2 keeps its piece and the object's piece goes to the
    # region holding most of the rim, as before.
    surfaces[-4:-1] = 2
    out = follow_surfaces(labels, surfaces)
    np.testing.assert_array_equal(out, follow_surfaces(labels, surfaces, guests_to_smallest=False))
    assert (out[(surfaces == 2) & (labels == 1)] == 0).all()
    assert (out[labels == 2] == 2).all()
    assert follow_surfaces(np.array([], np.int64), np.array([], np.int64)).shape == (0,)
    # Every surface some region's main one (no guest at all): nothing moves.
    one = np.zeros(5, dtype=np.int64)
    np.testing.assert_array_equal(follow_surfaces(one, one), one)
    np.testing.assert_array_equal(
        follow_surfaces(np.r_[one, one + 1], np.r_[one, one + 1]), np.r_[one, one + 1]
    )


def _real_scan_runner(dataset: str, folder, name: str, arch: str, voxel: float):
    """(scene, labels(**options) of `arch` on it at seed 0, the smooth surface of every point,
    the detached step's voxel) for a real scan."""
    from model.data.datasets import load_scene
    from model.geometry.features import auto_voxel_size

    scene = framed(load_scene(dataset, folder, name))

    def labels(**options) -> np.ndarray:
        return segment_with_network(arch, scene.xyz, scene.rgb, threads=1, **options).labels

    _, vox = compute_features(scene.xyz, scene.rgb, voxel)
    surfaces = surface_units(scene.xyz, scene.rgb, vox, "region-growing", surfaces=True)
    return scene, labels, surfaces.point_surfaces, auto_voxel_size(scene.xyz)


@pytest.mark.parametrize(("arch", "scan"), [("region-transformer", "test49"), ("lrgnet", "test54")])
def test_guest_surfaces_go_to_the_smallest_host_on_a_real_scan(mosd_dir, arch, scan) -> None:
    # mOSD scans where a piece of an object's surface (lrgnet, test54: the bottom rim of an
    # object) is split between the object and the table, and no region is built on it. On
    # the region-transformer's test51-54 the rule changes nothing (docs/accuracy.md).
    scene, labels, surfaces, voxel = _real_scan_runner("mosd", mosd_dir, scan, arch, 0.025)
    # the rule runs inside the surface snap, which is off by default for the region-transformer
    on, off = labels(surface_snap=True), labels(surface_snap=True, guest_surfaces="false")
    snapped = follow_surfaces(labels(surface_snap=False, detached_snap=False), surfaces)
    np.testing.assert_array_equal(on, join_detached_pieces(snapped, surfaces, scene.xyz, voxel))
    assert not np.array_equal(on, off)
    assert evaluate(on, scene.instances)["ari"] > evaluate(off, scene.instances)["ari"]
    with pytest.raises(GrowthError, match="guest_surfaces must be true or false"):
        labels(surface_snap=True, guest_surfaces="perhaps")


@pytest.mark.parametrize("arch", ["region-transformer", "lrgnet"])
def test_surface_snap_follows_surfaces_after_growth_unless_switched_off(room, arch) -> None:
    # Growth that follows the ground truth ends with regions that cross smooth surfaces
    # where a surface runs over an instance edge, so the snap changes some labels.
    kw = {"voxel_size": 0.1, "detached_snap": False}

    def labels(**options) -> np.ndarray:
        oracle = Oracle(room.instances[voxelize(room.xyz, 0.1).representative])
        return segment_with_network(arch, room.xyz, room.rgb, policy=oracle, **kw, **options).labels

    on, off = labels(surface_snap=True), labels(surface_snap="false")
    default = labels()  # off for the region-transformer (rule selection), on for lrgnet
    np.testing.assert_array_equal(default, off if arch == "region-transformer" else on)
    _, vox = compute_features(room.xyz, room.rgb, 0.1)
    surfaces = surface_units(room.xyz, room.rgb, vox, "region-growing", surfaces=True)
    assert not np.array_equal(on, off)
    np.testing.assert_array_equal(on, follow_surfaces(off, surfaces.point_surfaces))
    # Without units there are no surfaces, and the option changes nothing.
    np.testing.assert_array_equal(labels(units="none"), labels(units="none", surface_snap=False))
    for units in ("auto", "none"):
        with pytest.raises(GrowthError, match="surface_snap must be true or false"):
            labels(units=units, surface_snap="sometimes")


def _grid(x: tuple[float, float], y: tuple[float, float], z: tuple[float, float]) -> np.ndarray:
    """Points every 5 cm over a box (one axis range may be a single value: a plane)."""
    axes = [np.arange(lo, hi + 1e-9, 0.05) for lo, hi in (x, y, z)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def _detached_scene(box_points: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xyz, labels, surfaces): a table (region 0, surface 0, the plane z = 0), a box face
    one metre away (region 1, surface 1), and pieces region 0 took: a face that touches only
    the box (surface 2), a piece of the table's plane that touches only the box (surface 3),
    and a face standing on the table (surface 4). `box_points` more box points far away."""
    parts = [
        (_grid((0, 2), (0, 2), (0, 0)), 0, 0),
        (_grid((3, 3), (0, 2), (0, 1)), 1, 1),
        (_grid((2.95, 2.95), (0.2, 0.4), (0.5, 0.7)), 0, 2),
        (_grid((2.75, 2.95), (1.6, 1.8), (0, 0)), 0, 3),
        (_grid((1, 1.2), (1, 1), (0.05, 0.3)), 0, 4),
    ]
    if box_points:
        far = _grid((3, 3), (3, 13), (0, 3))[:box_points]
        parts.append((far, 1, 1))
    xyz = np.concatenate([p for p, _, _ in parts])
    labels = np.concatenate([np.full(len(p), r) for p, r, _ in parts])
    surfaces = np.concatenate([np.full(len(p), s) for p, _, s in parts])
    return xyz, labels, surfaces


def test_a_detached_piece_joins_the_smaller_region_it_touches() -> None:
    xyz, labels, surfaces = _detached_scene()
    out = join_detached_pieces(labels, surfaces, xyz, 0.1)
    # The face that touches only the box goes to the box region ...
    assert (out[surfaces == 2] == 1).all()
    # ... the piece of the table's own plane stays (the table seen around an occluder),
    # so does the face standing on the table (it touches the rest of its region), and the
    # main pieces never move.
    for surface, region in ((3, 0), (4, 0), (0, 0), (1, 1)):
        assert (out[surfaces == surface] == region).all(), surface
    # Nothing moves into a region larger than the piece's own: there touching says little.
    xyz, labels, surfaces = _detached_scene(box_points=2000)
    assert np.bincount(labels)[1] > np.bincount(labels)[0]
    np.testing.assert_array_equal(join_detached_pieces(labels, surfaces, xyz, 0.1), labels)
    # At a voxel of 1.2 m the face touches the table: attached, it stays.
    xyz, labels, surfaces = _detached_scene()
    np.testing.assert_array_equal(join_detached_pieces(labels, surfaces, xyz, 1.2), labels)
    empty = np.array([], np.int64)
    assert join_detached_pieces(empty, empty, np.zeros((0, 3)), 0.1).shape == (0,)


def test_a_small_guest_of_a_much_larger_region_joins_the_smaller_region_it_touches() -> None:
    # A table (region 0, 6,561 points on z = 0), a box face half a metre past its edge
    # (region 1), and a face standing on the table's edge that reaches the box (190 points):
    # the table took it, and it touches the rest of the table, so it is not detached.
    parts = [
        (_grid((0, 4), (0, 4), (0, 0)), 0, 0),
        (_grid((4.5, 4.5), (0, 1), (0, 1)), 1, 1),
        (_grid((4.0, 4.45), (0.4, 0.4), (0.05, 0.95)), 0, 2),
    ]
    xyz = np.concatenate([p for p, _, _ in parts])
    labels = np.concatenate([np.full(len(p), r) for p, r, _ in parts])
    surfaces = np.concatenate([np.full(len(p), s) for p, _, s in parts])
    face = surfaces == 2
    assert np.bincount(labels)[0] >= 30 * face.sum() > np.bincount(labels)[0] / 40
    # The table is over 30 times the face: the face goes to the box it touches.
    out = join_detached_pieces(labels, surfaces, xyz, 0.1)
    assert (out[face] == 1).all()
    np.testing.assert_array_equal(out[~face], labels[~face])
    # Not as a detached piece alone, nor at a ratio the table does not reach.
    for ratio in (None, 40.0):
        kept = join_detached_pieces(labels, surfaces, xyz, 0.1, small_guest_ratio=ratio)
        np.testing.assert_array_equal(kept, labels)
    # Laid flat in the table's plane (still touching the box), the piece is the table seen
    # past an occluder: it stays.
    flat = xyz.copy()
    flat[face, 1] = 0.4 + xyz[face, 2]
    flat[face, 2] = 0.0
    np.testing.assert_array_equal(join_detached_pieces(labels, surfaces, flat, 0.1)[face], 0)


@pytest.mark.parametrize("arch", ["region-transformer", "lrgnet"])
def test_small_guests_join_in_the_detached_step_on_a_real_scan(scannet_dir, arch) -> None:
    # ScanNet scene0005_00, seed 0: the wall and floor regions hold small pieces of the
    # furniture next to them, which the step gives to the furniture.
    scene, labels, surfaces, voxel = _real_scan_runner(
        "scannet", scannet_dir, "scene0005_00", arch, 0.1
    )
    on, off = labels(), labels(small_guests="false")
    snapped = labels(detached_snap=False)
    np.testing.assert_array_equal(on, join_detached_pieces(snapped, surfaces, scene.xyz, voxel))
    np.testing.assert_array_equal(
        off, join_detached_pieces(snapped, surfaces, scene.xyz, voxel, small_guest_ratio=None)
    )
    assert not np.array_equal(on, off)
    assert evaluate(on, scene.instances)["ari"] > evaluate(off, scene.instances)["ari"]
    with pytest.raises(GrowthError, match="small_guests must be true or false"):
        labels(small_guests="often")


def test_a_region_of_one_surface_is_left_as_it_is() -> None:
    xyz, labels, surfaces = _detached_scene()
    one = surfaces <= 1
    np.testing.assert_array_equal(
        join_detached_pieces(labels[one], surfaces[one], xyz[one], 0.1), labels[one]
    )


@pytest.mark.parametrize("arch", ["region-transformer", "lrgnet"])
def test_detached_snap_runs_after_the_surface_snap_unless_switched_off(arch) -> None:
    from model.geometry.features import auto_voxel_size

    # Growth that follows the ground truth of a small generated plant, untiled: at 20k
    # points its pipes and tray pieces leave detached pieces in neighbouring regions.
    plant = framed(generate_scene("industrial", 20_000, seed=1))
    oracle_labels = plant.instances[voxelize(plant.xyz, 0.1).representative]

    def labels(**options) -> np.ndarray:
        return segment_with_network(
            arch, plant.xyz, plant.rgb, voxel_size=0.1, policy=Oracle(oracle_labels),
            tile_extent=0, **options,
        ).labels  # fmt: skip

    on, off = labels(), labels(detached_snap="false")
    _, vox = compute_features(plant.xyz, plant.rgb, 0.1)
    surfaces = surface_units(plant.xyz, plant.rgb, vox, "region-growing", surfaces=True)
    expected = join_detached_pieces(
        off, surfaces.point_surfaces, plant.xyz, auto_voxel_size(plant.xyz)
    )
    assert not np.array_equal(on, off)
    np.testing.assert_array_equal(on, expected)
    # Whether the step helps here depends on where the voxel grid falls on this sparse plant
    # (docs/accuracy.md measures it on real scans); this test is about its wiring.
    np.testing.assert_array_equal(labels(units="none"), labels(units="none", detached_snap=False))
    for units in ("auto", "none"):
        with pytest.raises(GrowthError, match="detached_snap must be true or false"):
            labels(units=units, detached_snap="maybe")


@pytest.fixture(scope="module")
def noisy_room():
    """A 60k-point generated room with Gaussian noise as large as region-growing's voxel."""
    room = framed(generate_scene("room", 60_000, seed=3))
    sigma = auto_voxel_size(room.xyz)
    noisy = room.xyz + np.random.default_rng(0).normal(0.0, sigma, room.xyz.shape)
    return framed(replace(room, xyz=noisy))


def test_a_cloud_noisy_at_region_growings_scale_takes_the_noisy_units(room, noisy_room) -> None:
    from model.methods import get_method

    _, vox = compute_features(noisy_room.xyz, noisy_room.rgb, 0.1)
    noisy = surface_units(
        noisy_room.xyz, noisy_room.rgb, vox, "region-growing", surfaces=True,
        noisy_units="smoothness",
    )  # fmt: skip
    assert noisy.flatness is not None and noisy.flatness >= NOISY_FLATNESS
    assert noisy.method == "smoothness"
    expected = get_method("smoothness")(noisy_room.xyz, noisy_room.rgb, coordinate_units="m")
    np.testing.assert_array_equal(noisy.points, expected.labels)
    np.testing.assert_array_equal(noisy.point_surfaces, noisy.points)  # no colour test
    plain = surface_units(noisy_room.xyz, noisy_room.rgb, vox, "region-growing")
    assert plain.method == "region-growing" and plain.flatness is None  # not asked: not measured
    # A clean cloud keeps region growing's units, with and without surfaces.
    _, vox = compute_features(room.xyz, room.rgb, 0.1)
    for surfaces in (False, True):
        clean = surface_units(
            room.xyz, room.rgb, vox, "region-growing", surfaces=surfaces, noisy_units="smoothness"
        )
        again = surface_units(room.xyz, room.rgb, vox, "region-growing", surfaces=surfaces)
        assert clean.method == "region-growing" and clean.flatness < NOISY_FLATNESS
        np.testing.assert_array_equal(clean.points, again.points)
        np.testing.assert_array_equal(clean.working, again.working)
    with pytest.raises(UnitError, match="units must be one of"):
        surface_units(room.xyz, room.rgb, vox, "region-growing", noisy_units="dbscan")


def test_auto_units_fall_back_on_a_noisy_cloud_and_named_units_stay(room, noisy_room) -> None:
    kw = {"voxel_size": 0.1, "policy": ConstantAdd(0.6)}

    def unit_method(scene, **options) -> str:
        result = segment_with_network("region-transformer", scene.xyz, scene.rgb, **kw, **options)
        return result.stats["unit_method"]

    assert unit_method(noisy_room) == "smoothness"
    assert unit_method(room) == "region-growing"
    # Units the caller chose, or tuned, are theirs whatever the noise.
    assert unit_method(noisy_room, units="region-growing") == "region-growing"
    assert unit_method(noisy_room, **{"unit.normal_threshold": 0.9}) == "region-growing"
    assert unit_method(noisy_room, units="fpfh") == "fpfh"
    off = segment_with_network("region-transformer", noisy_room.xyz, None, units="none", **kw)
    assert "unit_method" not in off.stats


def test_real_mosd_scan_with_5mm_noise_grows_over_smoothness_units(mosd_dir) -> None:
    from model.data.datasets import load_scene
    from model.eval.robust import VARIANTS

    scene = load_scene("mosd", mosd_dir, "test52")
    noisy = VARIANTS["noise-5mm"].apply(scene, np.random.default_rng(0))

    def purity(labels: np.ndarray, truth: np.ndarray) -> float:
        """Share of points in their unit's most frequent true instance."""
        pairs, count = np.unique(labels * (int(truth.max()) + 1) + truth, return_counts=True)
        best = np.zeros(int(labels.max()) + 1)
        np.maximum.at(best, pairs // (int(truth.max()) + 1), count)
        return float(best.sum() / len(labels))

    for cloud, expected in ((scene, "region-growing"), (noisy, "smoothness")):
        xyz = framed(cloud).xyz
        _, vox = compute_features(xyz, cloud.rgb, 0.025)
        chosen = surface_units(
            xyz, cloud.rgb, vox, "region-growing", surfaces=True, noisy_units="smoothness"
        )
        assert chosen.method == expected
    rg = surface_units(xyz, noisy.rgb, vox, "region-growing")
    # Why: under the noise region growing's units cross objects, smoothness's do not.
    assert purity(rg.points, noisy.instances) < 0.8 < purity(chosen.points, noisy.instances)
