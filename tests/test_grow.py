"""Growth inference: reference and batched loops, termination rules, merging, cancellation,
determinism, real networks and a real scan."""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from policies import ColourOracle, Oracle, framed

from model.data.synthetic import generate_scene
from model.eval.metrics import evaluate
from model.geometry.features import auto_voxel_size, compute_features, voxelize
from model.geometry.region import REFERENCE_RULE
from model.growth.grow import (
    _REPORT_INTERVAL,
    LEARNED_AUTO_VOXEL,
    GrowthConfig,
    GrowthError,
    NetworkPolicy,
    grow,
    segment_with_network,
)
from model.methods import SegmentationCancelled, get_method, method_in_given_frame, own_frame


def _oracle_for(scene, voxel_size: float) -> Oracle:
    vox = voxelize(own_frame(scene.xyz), voxel_size)
    return Oracle(scene.instances[vox.representative])


@pytest.fixture(scope="module")
def room():
    return framed(generate_scene("room", 30_000, seed=3))


@pytest.mark.parametrize("kind", ["room", "industrial"])
@pytest.mark.parametrize("options", [{"reference": True}, {"batch_regions": 16}])
def test_oracle_growth_recovers_generated_instances(kind: str, options: dict) -> None:
    scene = generate_scene(kind, 30_000, seed=4)
    vs = 0.1 if kind == "room" else 0.2
    oracle = _oracle_for(scene, vs)
    # The Oracle answers by working-set index, which tiles renumber: grow the plant whole.
    result = segment_with_network(
        "region-transformer", scene.xyz, scene.rgb, voxel_size=vs, policy=oracle,
        tile_extent=0, **options,
    )  # fmt: skip
    assert result.labels.shape == (len(scene.xyz),)
    assert result.labels.min() == 0
    ari = evaluate(result.labels, scene.instances)["ari"]
    # The sparse generated plant has occlusion gaps wider than a voxel that split instances
    # (ARI 0.61-0.7 for the plant, by where the voxel grid falls on it).
    assert ari > (0.8 if kind == "room" else 0.55), ari
    assert result.stats["network_calls"] == oracle.calls > 0
    if not options.get("reference"):
        assert max(oracle.batch_sizes) > 1  # several regions per call


def test_batched_needs_fewer_calls_than_reference(room) -> None:
    ref = segment_with_network(
        "region-transformer",
        room.xyz,
        room.rgb,
        voxel_size=0.1,
        policy=_oracle_for(room, 0.1),
        reference=True,
    )
    fast = segment_with_network(
        "region-transformer",
        room.xyz,
        room.rgb,
        voxel_size=0.1,
        policy=_oracle_for(room, 0.1),
        batch_regions=16,
    )
    assert fast.stats["network_calls"] * 4 < ref.stats["network_calls"]
    agreement = evaluate(fast.labels, ref.labels.astype(np.int64) + 1)["ari"]
    assert agreement > 0.8


@pytest.mark.parametrize(
    "options",
    [
        {"reference": True},
        {"batch_regions": 8},  # the region-transformer's unit seeds
        {"batch_regions": 8, "unit_seeds": False},
        {"batch_regions": 8, "sampling": "bernoulli"},
    ],
)
def test_growth_is_deterministic(room, options: dict) -> None:
    runs = [
        segment_with_network(
            "region-transformer",
            room.xyz,
            room.rgb,
            voxel_size=0.1,
            policy=_NoisyPolicy(_oracle_for(room, 0.1)),
            seed=7,
            **options,
        ).labels
        for _ in range(2)
    ]
    np.testing.assert_array_equal(runs[0], runs[1])


class _NoisyPolicy:
    """Oracle probabilities blurred towards 0.5, so Bernoulli sampling has work to do."""

    def __init__(self, oracle: Oracle) -> None:
        self.oracle = oracle

    def __call__(self, *args):
        remove, add = self.oracle(*args)
        return 0.15 + 0.7 * remove, 0.15 + 0.7 * add


def _line(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Working set of n voxels in a row along x, with flat features (curvature rises with x)."""
    keys = np.stack([np.arange(n), np.zeros(n, int), np.zeros(n, int)], axis=1)
    feats = np.zeros((n, 13), dtype=np.float32)
    feats[:, 0] = np.arange(n) * 0.1 + 0.05
    feats[:, 12] = np.arange(n) / n
    return feats, keys


def _reference(**kw) -> GrowthConfig:
    return GrowthConfig(inlier_points=16, neighbour_points=16, rule=REFERENCE_RULE, **kw)


def test_rule_no_neighbours_left_stops_without_a_call() -> None:
    feats, keys = _line(3)

    def add_everything(inl, nb, ii, ni):
        return np.zeros(inl.shape[:2]), np.ones(nb.shape[:2])

    # Seed 0 adds 1, then 2; then the box holds no free point: finished without a 3rd call.
    result = grow(feats, keys, add_everything, _reference(), reference=True)
    assert result.network_calls == 2
    assert result.regions == 1 and np.all(result.labels == 0)


def test_rule_empty_add_set_stops_the_region() -> None:
    feats, keys = _line(5)

    def add_nothing(inl, nb, ii, ni):
        return np.zeros(inl.shape[:2]), np.zeros(nb.shape[:2])

    result = grow(feats, keys, add_nothing, _reference(), reference=True)
    # One call per 1-point region; the last point has no free neighbour left (rule 1).
    assert result.regions == 5 and result.network_calls == 4
    np.testing.assert_array_equal(np.sort(result.labels), np.arange(5))


def _swap_one(inl, nb, ii, ni):
    """Add the first neighbour and remove the first inlier (a step never removes all)."""
    remove = np.zeros(inl.shape[:2])
    add = np.zeros(nb.shape[:2])
    remove[:, 0] = 1.0
    add[:, 0] = 1.0
    return remove, add


def test_rule_no_expansion_for_two_steps_stops_the_region() -> None:
    feats, keys = _line(30)
    # {0} -> {0,1} (grows) -> {1,2} (no growth) -> {0,2} (no growth twice): finished.
    result = grow(feats, keys, _swap_one, _reference(patience=2), reference=True)
    assert result.labels[0] == result.labels[2] != result.labels[1]
    # Every 3 points: one 3-call region of 2 points and one 1-point region with no call.
    assert result.regions == 20 and result.network_calls == 30
    longer = grow(feats, keys, _swap_one, _reference(patience=3), reference=True)
    assert longer.network_calls > result.network_calls
    with pytest.raises(GrowthError):
        GrowthConfig(patience=0)


def test_small_regions_merge_into_their_nearest_region() -> None:
    rng = np.random.default_rng(0)
    block = rng.uniform(0, 1, size=(4000, 3))
    stray = np.array([[1.35, 0.5, 0.5], [0.5, 1.45, 0.5], [-0.4, 0.5, 0.5]])
    xyz = np.vstack([block, stray])
    gt = np.r_[np.ones(4000, np.int64), [2, 3, 4]]
    vox = voxelize(own_frame(xyz), 0.1)
    oracle = Oracle(gt[vox.representative])
    result = segment_with_network(
        "region-transformer", xyz, None, voxel_size=0.1, policy=oracle, reference=True
    )
    assert result.stats["regions"] == 4  # the block and three single-point regions
    assert result.stats["instances"] == 1
    assert np.all(result.labels == 0)


def test_progress_reports_and_cancels(room) -> None:
    seen: list[float] = []

    def record(fraction: float, info: dict) -> None:
        seen.append(fraction)

    segment_with_network(
        "region-transformer",
        room.xyz,
        room.rgb,
        voxel_size=0.1,
        policy=_oracle_for(room, 0.1),
        progress=record,
    )
    assert seen[0] == 0.0 and seen[-1] == 1.0
    assert all(b >= a for a, b in itertools.pairwise(seen))

    def cancel_after_two_regions(fraction: float, info: dict) -> bool:
        return info["regions"] >= 2

    # Progress (and so cancellation) is reported at most every _REPORT_INTERVAL seconds; a
    # policy that takes that long per call makes every step a chance to cancel, however
    # fast the growth itself is.
    oracle = _oracle_for(room, 0.1)

    def slow_oracle(*args):
        time.sleep(_REPORT_INTERVAL)
        return oracle(*args)

    for options in (
        {"reference": True},
        {"batch_regions": 4},
        {"batch_regions": 4, "unit_seeds": False},
    ):
        with pytest.raises(SegmentationCancelled):
            segment_with_network(
                "region-transformer",
                room.xyz,
                room.rgb,
                voxel_size=0.1,
                policy=slow_oracle,
                progress=cancel_after_two_regions,
                **options,
            )


def test_local_search_keeps_the_largest_restart() -> None:
    feats, keys = _line(40)

    def coin(inl, nb, ii, ni):
        return np.zeros(inl.shape[:2]), np.full(nb.shape[:2], 0.5)

    cfg = _reference(sampling="bernoulli")
    plain = grow(feats, keys, coin, cfg, reference=True, seed=3)
    searched = grow(feats, keys, coin, GrowthConfig(**{**cfg.__dict__, "local_search": 5}), seed=3)
    # Both start from seed 0 with the same random stream: the first attempt is the same
    # growth, and local search keeps the largest of six.
    first_plain = np.count_nonzero(plain.labels == plain.labels[0])
    first_searched = np.count_nonzero(searched.labels == searched.labels[0])
    assert first_searched >= first_plain
    assert np.bincount(searched.labels).mean() > np.bincount(plain.labels).mean()
    assert searched.network_calls > plain.network_calls


@pytest.mark.parametrize("arch", ["region-transformer", "lrgnet"])
def test_registered_method_runs_a_saved_network(arch: str, tmp_path: Path) -> None:
    import torch

    from model.nn.network import build_network, save_weights

    torch.manual_seed(0)
    net = build_network(arch, "tiny")
    path = tmp_path / f"{arch}.pt"
    save_weights(
        path,
        net,
        {"config": "tiny", "inlier_points": 32, "neighbour_points": 32, "voxel_size": 0.25},
    )
    scene = generate_scene("room", 8_000, seed=5)
    method = get_method(arch)
    a = method(scene.xyz, scene.rgb, weights=str(path), device="cpu", batch_regions=4)
    b = method(scene.xyz, scene.rgb, weights=str(path), device="cpu", batch_regions=4)
    assert a.labels.shape == (len(scene.xyz),) and a.labels.dtype == np.int32
    assert a.labels.min() == 0
    np.testing.assert_array_equal(a.labels, b.labels)
    for key in ("working_points", "regions", "network_calls", "steps", "seconds"):
        assert key in a.stats
    # "auto" by LEARNED_AUTO_VOXEL (the weights' own voxel_size is informational only)
    assert a.stats["voxel_size"] == auto_voxel_size(scene.xyz, LEARNED_AUTO_VOXEL)
    with pytest.raises(ValueError, match="not found"):
        method(scene.xyz, scene.rgb, weights=str(tmp_path / "missing.pt"), device="cpu")
    with pytest.raises(GrowthError, match="unknown option"):
        method(scene.xyz, scene.rgb, weights=str(path), device="cpu", batch_size=3)


def test_batched_agrees_with_reference_on_a_real_scan(scannet_dir: Path) -> None:
    vert = np.load(scannet_dir / "scene0005_00_vert.npy")
    gt = np.load(scannet_dir / "scene0005_00_ins_label.npy").astype(np.int64)
    xyz, rgb = vert[:, :3].astype(np.float64), vert[:, 3:6].astype(np.uint8)
    _, vox = compute_features(own_frame(xyz), rgb, 0.1)
    oracle = Oracle(gt[vox.representative])
    ref = segment_with_network(
        "region-transformer", xyz, rgb, voxel_size=0.1, policy=oracle, reference=True
    )
    fast = segment_with_network(
        "region-transformer", xyz, rgb, voxel_size=0.1, policy=oracle, batch_regions=16
    )
    ari_ref = evaluate(ref.labels, gt)["ari"]
    ari_fast = evaluate(fast.labels, gt)["ari"]
    assert ari_ref > 0.8 and ari_fast > ari_ref - 0.1, (ari_ref, ari_fast)
    assert fast.stats["network_calls"] * 4 < ref.stats["network_calls"]


@pytest.mark.parametrize("reference", [True, False])
def test_every_working_point_ends_in_a_region(room, reference: bool) -> None:
    # Noisy Bernoulli decisions remove points that were once in a region, so points behind
    # the seed pointer become free again; every one must still end up in some region.
    feats, vox = compute_features(room.xyz, room.rgb, 0.1)
    policy = _NoisyPolicy(Oracle(room.instances[vox.representative]))
    cfg = GrowthConfig(sampling="bernoulli", batch_regions=8, fragment_points=8)
    result = grow(feats, vox.keys, policy, cfg, reference=reference, seed=2)
    assert (result.labels >= 0).all()
    assert result.labels.max() + 1 == result.regions
    sizes, steps = result.extra["region_steps"].T
    assert sizes.sum() == len(feats) and steps.sum() == result.evaluations


def test_learned_methods_pick_the_trained_voxel_for_rooms_and_tabletops() -> None:
    """ "auto" (the default) keeps ~40 voxels across the largest extent within the trained
    0.025-0.1 m: a 5 m room gets 0.1 m, a 1 m tabletop 0.025 m, a 2 m scene in between."""
    rng = np.random.default_rng(0)
    for extent, expected in ((5.0, 0.1), (1.0, 0.025), (2.0, 0.05), (60.0, 0.1), (0.2, 0.025)):
        xyz = rng.uniform(0, extent, size=(20_000, 3))
        assert auto_voxel_size(xyz, LEARNED_AUTO_VOXEL) == pytest.approx(expected, rel=0.05)
    scene = generate_scene("room", 8_000, seed=5)
    oracle = _oracle_for(scene, 0.1)
    auto = segment_with_network("lrgnet", scene.xyz, scene.rgb, policy=oracle)
    assert auto.stats["voxel_size"] == auto_voxel_size(scene.xyz, LEARNED_AUTO_VOXEL)
    small = scene.xyz * 0.1  # the same room shrunk to a tabletop
    oracle_small = _oracle_for(type(scene)(**{**scene.__dict__, "xyz": small}), 0.025)
    shrunk = segment_with_network("lrgnet", small, scene.rgb, policy=oracle_small)
    assert shrunk.stats["voxel_size"] == 0.025
    fixed = segment_with_network("lrgnet", scene.xyz, scene.rgb, policy=oracle, voxel_size=0.1)
    assert fixed.stats["voxel_size"] == 0.1
    for bad in ("fine", -1.0, float("nan")):
        with pytest.raises(GrowthError, match="voxel size"):
            segment_with_network("lrgnet", scene.xyz, scene.rgb, policy=oracle, voxel_size=bad)


def test_streamed_and_tiled_runs_use_the_learned_auto_rule(tmp_path: Path) -> None:
    from model.io import PointCloud, write_point_cloud
    from model.large.streaming import resolve_voxel_size
    from model.methods import auto_voxel_rule

    assert auto_voxel_rule("region-transformer") == LEARNED_AUTO_VOXEL
    assert auto_voxel_rule("lrgnet") == LEARNED_AUTO_VOXEL
    assert auto_voxel_rule("region-growing") != LEARNED_AUTO_VOXEL
    xyz = np.random.default_rng(1).uniform(0, 1.0, size=(30_000, 3))
    path = tmp_path / "table.ply"
    write_point_cloud(path, PointCloud(xyz=xyz), None)
    assert resolve_voxel_size(path, "region-transformer", None) == 0.025
    assert resolve_voxel_size(path, "region-growing", None) == pytest.approx(0.01, abs=5e-4)
    assert resolve_voxel_size(path, "lrgnet", 0.05) == 0.05


def test_decisions_spread_along_surfaces_not_across_them() -> None:
    """A floor point at a wall's foot takes the decision of the nearest sampled floor point,
    not of the (closer) sampled wall point, once normals take part in the spreading."""
    from model.geometry.region import spread_decisions
    from model.growth.grow import _spread_coordinates

    features = np.zeros((3, 13), dtype=np.float32)
    features[0, :3] = (0.0, 0.0, 0.0)  # sampled floor point, normal z
    features[1, :3] = (0.3, 0.0, 0.05)  # sampled wall point, normal x
    features[2, :3] = (0.22, 0.0, 0.0)  # unsampled floor point, closer to the wall sample
    features[[0, 2], 11] = 1.0
    features[1, 9] = 1.0
    sampled, decisions = np.array([0, 1]), np.array([True, False])
    plain = spread_decisions(_spread_coordinates(features, 0.0), sampled, decisions)
    along = spread_decisions(_spread_coordinates(features, 0.2), sampled, decisions)
    assert plain.tolist() == [True, False, False]
    assert along.tolist() == [True, False, True]
    assert _spread_coordinates(features, 0.2).shape == (3, 6)
    with pytest.raises(GrowthError, match="spread_normal"):
        GrowthConfig(spread_normal=-1.0)


def test_spread_normal_option_scales_with_the_voxel(room) -> None:
    oracle = _oracle_for(room, 0.1)
    a = segment_with_network("lrgnet", room.xyz, room.rgb, policy=oracle, voxel_size=0.1)
    b = segment_with_network(
        "lrgnet",
        room.xyz,
        room.rgb,
        policy=_oracle_for(room, 0.1),
        voxel_size=0.1,
        spread_normal=0.0,
    )
    ari_a = evaluate(a.labels, room.instances)["ari"]
    ari_b = evaluate(b.labels, room.instances)["ari"]
    assert ari_a > 0.8 and ari_b > 0.8, (ari_a, ari_b)
    assert not np.array_equal(a.labels, b.labels)  # the option reaches the growth loop


def test_set_size_options_change_what_the_policy_sees(room) -> None:
    seen: list[tuple[int, int]] = []
    oracle = _oracle_for(room, 0.1)

    def recording(inl, nb, inlier_index, neighbour_index):
        seen.append((inl.shape[1], nb.shape[1]))
        return oracle(inl, nb, inlier_index, neighbour_index)

    kw = {"voxel_size": 0.1, "policy": recording, "single_seed_inliers": False}
    segment_with_network("lrgnet", room.xyz, room.rgb, **kw)
    assert set(seen) == {(128, 128)}  # the trained sizes (the network config's defaults)
    seen.clear()
    segment_with_network("lrgnet", room.xyz, room.rgb, inlier_points=32, neighbour_points=48, **kw)
    assert set(seen) == {(32, 48)}


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"inlier_points": "abc"}, "option inlier_points must be a whole number, got 'abc'"),
        ({"neighbour_points": 2.5}, "option neighbour_points must be a whole number"),
        ({"inlier_points": 0}, "inlier_points must be >= 1"),
        ({"batch_regions": "many"}, "option batch_regions must be a whole number"),
        ({"margin": "nan"}, "option margin must be a whole number"),
        ({"patience": True}, "option patience must be a whole number"),
    ],
)
def test_whole_number_options_reject_other_values(room, options: dict, message: str) -> None:
    with pytest.raises(GrowthError, match=message):
        segment_with_network(
            "lrgnet", room.xyz, room.rgb, voxel_size=0.1, policy=_oracle_for(room, 0.1), **options
        )


@pytest.mark.parametrize("arch", ["region-transformer", "lrgnet"])
def test_one_point_inlier_set_gives_the_outputs_of_its_copies(arch: str) -> None:
    from model.nn.network import build_network

    net = build_network(arch, "tiny").eval()
    policy = NetworkPolicy(net, torch.device("cpu"))
    rng = np.random.default_rng(0)
    seed = rng.normal(size=(2, 1, 13)).astype(np.float32)
    nb = rng.normal(size=(2, 40, 13)).astype(np.float32)
    index = np.zeros((2, 1), np.int64)
    one_remove, one_add = policy(seed, nb, index, index)
    many_remove, many_add = policy(np.repeat(seed, 64, axis=1), nb, index, index)
    assert one_remove.shape == (2, 1) and many_remove.shape == (2, 64)
    np.testing.assert_allclose(many_remove, np.repeat(one_remove, 64, axis=1), atol=1e-5)
    np.testing.assert_allclose(many_add, one_add, atol=1e-5)


def test_single_seed_calls_change_calls_but_not_labels() -> None:
    scene = generate_scene("room", 8_000, seed=5)
    # one-point seeds: unit seeds rarely leave a region of one point to evaluate
    kw = {"voxel_size": 0.1, "device": "cpu", "threads": 1, "unit_seeds": False}
    split = segment_with_network("region-transformer", scene.xyz, scene.rgb, **kw)
    joined = segment_with_network(
        "region-transformer", scene.xyz, scene.rgb, single_seed_inliers=False, **kw
    )
    np.testing.assert_array_equal(split.labels, joined.labels)
    assert split.stats["evaluations"] == joined.stats["evaluations"]
    assert split.stats["network_calls"] > joined.stats["network_calls"]


def _colour_coded(kind: str, points: int, seed: int):
    """A generated scene whose every instance has a colour of its own (for ColourOracle), in
    its own frame (tiles cut by hand then lie where the method's tiles lie)."""
    scene = framed(generate_scene(kind, points, seed=seed))
    palette = np.random.default_rng(seed).permutation(256**3 - 1)[: scene.instances.max() + 1]
    codes = palette[scene.instances]
    rgb = np.stack([codes >> 16, (codes >> 8) & 255, codes & 255], axis=1).astype(np.uint8)
    return scene, rgb


def test_wide_clouds_grow_in_tiles_stitched_into_whole_instances() -> None:
    from functools import partial

    from model.growth.grow import TILE_ABOVE_FACTOR
    from model.growth.options import CARRY_FRACTION, DEFAULT_TILE_EXTENT
    from model.large.tiling import TileMethod, segment_large

    plant, rgb = _colour_coded("industrial", 200_000, seed=2)  # 38 x 45 m
    kw = {"voxel_size": 0.1, "policy": ColourOracle()}
    tiled = segment_with_network(
        "region-transformer", plant.xyz, rgb, tile_extent=DEFAULT_TILE_EXTENT, **kw
    )
    assert tiled.stats["tiles"] > 1 and tiled.stats["tile_size"] == DEFAULT_TILE_EXTENT
    assert (tiled.labels >= 0).all() and len(tiled.labels) == len(plant.xyz)
    # The same as tiling by hand: the cloud carried at a fifth of the voxel, 10 m tiles, 1 m
    # overlap, none tiled again.
    in_frame = method_in_given_frame("region-transformer")  # tiles are not moved again
    carried = TileMethod(
        run=partial(in_frame, tile_extent=0), carry=lambda options, colour: CARRY_FRACTION
    )
    by_hand = segment_large(
        plant.xyz, rgb, carried, tile_size=DEFAULT_TILE_EXTENT, overlap=1.0, **kw,
    )  # fmt: skip
    assert by_hand.stats["carried_voxel_size"] == pytest.approx(0.1 * CARRY_FRACTION)
    np.testing.assert_array_equal(tiled.labels, by_hand.labels)
    per_tile = by_hand.stats["per_tile"]
    assert tiled.stats["evaluations"] == sum(t["evaluations"] for t in per_tile)
    assert tiled.stats["working_points"] == by_hand.stats["working_points"]
    # Instances cut by tile borders are joined again: as good as growing it whole.
    whole = segment_with_network("region-transformer", plant.xyz, rgb, tile_extent=0, **kw)
    assert "tiles" not in whole.stats
    ari_tiled = evaluate(tiled.labels, plant.instances)["ari"]
    assert ari_tiled > 0.9 and ari_tiled > evaluate(whole.labels, plant.instances)["ari"] - 0.05
    # Clouds narrower than TILE_ABOVE_FACTOR tiles are grown whole even when tiles are asked.
    room, room_rgb = _colour_coded("room", 20_000, seed=2)
    assert np.ptp(room.xyz[:, :2], axis=0).max() < TILE_ABOVE_FACTOR * DEFAULT_TILE_EXTENT
    small = segment_with_network(
        "region-transformer", room.xyz, room_rgb, tile_extent=DEFAULT_TILE_EXTENT, **kw
    )
    assert "tiles" not in small.stats


def test_a_tile_of_a_real_scan_grows_as_well_as_the_whole_scan(scannet_dir: Path) -> None:
    """Tiles carry the points under each working voxel, not one representative: the surface
    units and features need them. Carried at the working voxel itself, one tile holding all
    of scene0005_00 grew it at ARI 0.39 against 0.80 for the whole-cloud run."""
    from model.data.datasets import load_scene
    from model.large.tiling import segment_large
    from model.methods import tile_method

    scene = load_scene("scannet", scannet_dir, "scene0005_00")
    whole = segment_with_network(
        "region-transformer", scene.xyz, scene.rgb, voxel_size=0.1, threads=1
    )
    tile = segment_large(
        scene.xyz, scene.rgb, tile_method("region-transformer"), voxel_size=0.1,
        tile_size=100.0, threads=1,
    )  # fmt: skip
    assert tile.stats["tiles"] == 1 and tile.stats["carried_voxel_size"] < 0.1
    assert tile.stats["working_points"] > 5 * whole.stats["working_points"]
    ari_whole = evaluate(whole.labels, scene.instances)["ari"]
    ari_tile = evaluate(tile.labels, scene.instances)["ari"]
    assert ari_whole > 0.75 and ari_tile > ari_whole - 0.03
    # Without surface units the tiles carry the working set itself.
    plain = segment_large(
        scene.xyz[:5000], scene.rgb[:5000], tile_method("region-transformer"), voxel_size=0.1,
        tile_size=100.0, units="none", threads=1,
    )  # fmt: skip
    assert plain.stats["carried_voxel_size"] == 0.1
    # Nor do they without colour (the geometry-only file was fine-tuned on such tiles), unless
    # tile_carry says otherwise.
    bare = segment_large(
        scene.xyz[:5000], None, tile_method("region-transformer"), voxel_size=0.1,
        tile_size=100.0, threads=1,
    )  # fmt: skip
    assert bare.stats["carried_voxel_size"] == 0.1
    asked = segment_large(
        scene.xyz[:5000], None, tile_method("region-transformer"), voxel_size=0.1,
        tile_size=100.0, tile_carry=0.5, threads=1,
    )  # fmt: skip
    assert asked.stats["carried_voxel_size"] == pytest.approx(0.05)


def test_the_region_transformer_tiles_wide_clouds_by_default_and_lrgnet_does_not() -> None:
    from model.growth.options import DEFAULT_TILE_EXTENT

    plant, rgb = _colour_coded("industrial", 30_000, seed=4)
    xyz, truth, policy = plant.xyz, plant.instances, ColourOracle()
    assert np.ptp(xyz[:, :2], axis=0).max() > 2 * DEFAULT_TILE_EXTENT
    # The surface snap only moves an oracle's pieces where smooth surfaces run over two
    # instances, as they do here (0.80 -> 0.79 whole); this test is about the tiles alone,
    # so they carry the working set (tile_carry=1: on this sparse plant, nearly one point
    # per voxel, the oracle's own units differ with the 10% more points of 0.2).
    kw = {"voxel_size": 0.1, "policy": policy, "surface_snap": False, "tile_carry": 1.0}
    rt = segment_with_network("region-transformer", xyz, rgb, **kw)
    assert rt.stats["tiles"] > 1 and rt.stats["tile_size"] == DEFAULT_TILE_EXTENT
    whole = segment_with_network("region-transformer", xyz, rgb, tile_extent=0, **kw)
    assert "tiles" not in whole.stats
    # This sparse plant is hard even for the oracle (ARI 0.80 whole); tiles must not cost.
    tiled_ari = evaluate(rt.labels, truth)["ari"]
    assert tiled_ari > 0.7 and tiled_ari > evaluate(whole.labels, truth)["ari"] - 0.03
    lrg = segment_with_network("lrgnet", xyz, rgb, voxel_size=0.1, policy=policy)
    assert "tiles" not in lrg.stats


def test_tiled_runs_of_a_learned_method_are_its_own_tiles_not_tiled_again() -> None:
    from model.io import PointCloud
    from model.large.tiling import segment_large
    from model.methods import Tiling, segment_cloud, tile_method

    # 20 m tiles asked of the engine (segment_cloud above --tile-above, the streamed and the
    # service's tiled paths) are cut at the region-transformer's own 10 m and grown with
    # tile_extent=0: the same tiles, so the same labels, as the method tiling it by itself.
    plant, rgb = _colour_coded("industrial", 6_000, seed=4)  # 29 x 22 m
    kw = {"voxel_size": 0.2, "policy": ColourOracle()}
    own = get_method("region-transformer")(plant.xyz, rgb, **kw)
    assert own.stats["tiles"] > 2 and own.stats["tile_size"] == 10.0
    outer = segment_large(plant.xyz, rgb, tile_method("region-transformer"), tile_size=20.0, **kw)
    assert outer.stats["tile_size"] == 10.0 and outer.stats["tiles"] == own.stats["tiles"]
    assert not any("tiles" in tile for tile in outer.stats["per_tile"])  # none tiled again
    np.testing.assert_array_equal(outer.labels, own.labels)
    tiling = Tiling(above_points=1_000, tile_size=20.0)
    cloud = segment_cloud(PointCloud(plant.xyz, rgb), "region-transformer", tiling=tiling, **kw)
    np.testing.assert_array_equal(cloud.labels, own.labels)


def test_tiles_grow_in_parallel_processes_with_the_serial_labels() -> None:
    from model.io import PointCloud
    from model.methods import Tiling, segment_cloud

    # The shipped network itself: each tile process loads the weights and grows its tiles
    # with one thread, so the labels must equal those of growing the tiles in turn here.
    # The two processes come from segment_cloud's tiling, as `regiontx segment --workers 2`.
    plant, rgb = _colour_coded("industrial", 6_000, seed=4)  # 29 x 22 m: 9 tiles of 10 m
    kw = {"voxel_size": 0.2, "tile_extent": 10.0}  # 8 instances, not one swallowing all
    serial = segment_with_network("region-transformer", plant.xyz, rgb, tile_workers=1, **kw)
    cloud = PointCloud(xyz=plant.xyz, rgb=rgb)
    two = Tiling(above_points=None, workers=2)
    parallel = segment_cloud(cloud, "region-transformer", tiling=two, **kw)
    assert serial.stats["tiles"] > 2 and serial.stats["tile_workers"] == 1
    assert parallel.stats["tile_workers"] == 2
    assert len(np.unique(serial.labels)) > 3
    np.testing.assert_array_equal(serial.labels, parallel.labels)
    assert parallel.stats["network_calls"] == serial.stats["network_calls"]
    for run in (serial, parallel):  # the tiles' wall times, where the pool's time went
        assert len(run.stats["tile_seconds"]) == run.stats["tiles"]
        assert min(run.stats["tile_seconds"]) > 0
    # A given policy runs its tiles in turn unless asked; one that cannot be sent to another
    # process always does.
    oracle = ColourOracle()
    local = segment_with_network("region-transformer", plant.xyz, rgb, policy=oracle, **kw)
    assert local.stats["tile_workers"] == 1
    closure = segment_with_network(
        "region-transformer", plant.xyz, rgb, tile_workers=2, policy=lambda *a: oracle(*a), **kw
    )
    assert closure.stats["tile_workers"] == 1
    np.testing.assert_array_equal(local.labels, closure.labels)
    with pytest.raises(GrowthError, match="tile_workers"):
        segment_with_network("region-transformer", plant.xyz, rgb, tile_workers=0, **kw)


def test_tiled_growth_reports_progress_over_all_tiles_and_can_be_cancelled() -> None:
    plant, rgb = _colour_coded("industrial", 30_000, seed=4)  # 29 x 22 m: tiled by default
    reports: list[tuple[float, dict]] = []

    def record(fraction: float, info: dict) -> bool:
        reports.append((fraction, info))
        return False

    kw = {"voxel_size": 0.1, "policy": ColourOracle()}
    result = segment_with_network("region-transformer", plant.xyz, rgb, progress=record, **kw)
    fractions = [f for f, _ in reports]
    assert result.stats["tiles"] > 1
    assert fractions == sorted(fractions) and fractions[-1] == pytest.approx(1.0)
    assert {info["tile"] for _, info in reports if "tile" in info} == set(
        range(result.stats["tiles"])
    )
    # Asking to stop once a third of the tile points are done stops the run there.
    with pytest.raises(SegmentationCancelled):
        segment_with_network(
            "region-transformer", plant.xyz, rgb, progress=lambda f, _: f > 1 / 3, **kw
        )


@pytest.mark.parametrize("bad", ["wide", -1, float("nan"), True])
def test_tile_extent_must_be_metres(bad) -> None:
    xyz = np.random.default_rng(0).uniform(0, 30, size=(2000, 3))
    with pytest.raises(GrowthError, match="tile_extent"):
        segment_with_network(
            "region-transformer", xyz, None, tile_extent=bad, policy=ColourOracle()
        )


def test_a_cloud_without_colour_grows_with_the_geometry_only_file(tmp_path: Path) -> None:
    from model.nn.network import build_network, save_weights

    torch.manual_seed(0)
    meta = {"config": "tiny", "inlier_points": 32, "neighbour_points": 32}
    coloured, geometry = tmp_path / "colour.pt", tmp_path / "geometry.pt"
    save_weights(coloured, build_network("region-transformer", "tiny"), meta)
    torch.manual_seed(1)
    save_weights(geometry, build_network("region-transformer", "tiny"), {**meta, "colour": False})
    scene = generate_scene("room", 6_000, seed=5)
    method = get_method("region-transformer")
    files = {"weights": str(coloured), "colourless_weights": str(geometry)}
    run = {"device": "cpu", "batch_regions": 4, **files}
    with_colour = method(scene.xyz, scene.rgb, **run)
    without = method(scene.xyz, None, **run)
    assert with_colour.stats["weights"] == "colour.pt"
    assert without.stats["weights"] == "geometry.pt"
    # A geometry-only file never reads colour: a coloured cloud grows as if it had none.
    forced = method(scene.xyz, scene.rgb, device="cpu", batch_regions=4, weights=str(geometry))
    np.testing.assert_array_equal(forced.labels, without.labels)
    # One constant colour (an unset RGB field) is no colour.
    flat = np.full_like(scene.rgb, 128)
    assert method(scene.xyz, flat, **run).stats["weights"] == "geometry.pt"


def test_weights_path_prefers_what_the_caller_names(tmp_path: Path, monkeypatch) -> None:
    from model.growth.grow import weights_path
    from model.nn import network

    shipped_geometry = tmp_path / "rt-geometry.pt"
    monkeypatch.setitem(network.GEOMETRY_WEIGHTS, "region-transformer", shipped_geometry)
    opts = {"weights": None, "colourless_weights": None}
    shipped = network.DEFAULT_WEIGHTS["region-transformer"]
    assert weights_path("region-transformer", opts, coloured=False) == shipped  # none shipped
    shipped_geometry.write_bytes(b"")
    assert weights_path("region-transformer", opts, coloured=False) == shipped_geometry
    assert weights_path("region-transformer", opts, coloured=True) == shipped
    mine = {"weights": "mine.pt", "colourless_weights": None}
    assert weights_path("region-transformer", mine, coloured=False) == Path("mine.pt")
    both = {"weights": "mine.pt", "colourless_weights": "geo.pt"}
    assert weights_path("region-transformer", both, coloured=False) == Path("geo.pt")
    assert weights_path("region-transformer", both, coloured=True) == Path("mine.pt")
