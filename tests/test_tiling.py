"""Tiling of large scenes: tile plans, the overlap merge, and tiled segmentation end to end."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from model.large.tiling import (
    Tile,
    TilingError,
    merge_tile_labels,
    plan_tiles,
    segment_large,
    segment_tiled,
)
from model.methods import SegmentationCancelled, SegmentResult

LINK_RADIUS = 0.15  # connected-components linking distance; objects are >= 0.35 m apart


def connected_components_method(
    xyz: np.ndarray, rgb: np.ndarray | None, *, progress: Any = None, **_: Any
) -> SegmentResult:
    """A local method with a known answer: points closer than LINK_RADIUS share a label."""
    pairs = cKDTree(xyz).query_pairs(LINK_RADIUS, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), (len(xyz),) * 2)
    _, labels = connected_components(graph, directed=False)
    if progress is not None and progress(1.0, {"regions": int(labels.max()) + 1}):
        raise SegmentationCancelled("cancelled")
    return SegmentResult(labels=labels.astype(np.int32), stats={"points": len(xyz)})


def _plate(rng: np.random.Generator, x0, y0, x1, y1, density: float = 400.0) -> np.ndarray:
    n = int(density * (x1 - x0) * (y1 - y0))
    return np.column_stack(
        [rng.uniform(x0, x1, n), rng.uniform(y0, y1, n), rng.normal(0.0, 0.004, n)]
    )


# Plates on a 20 x 20 m floor plan cut into 2 x 2 tiles of 10 m (core borders at x, y = 10)
# with a 1.5 m overlap (tiles see 8.5..11.5 across a border).
PLATES = {
    "corner_marker_low": (0.0, 0.0, 0.5, 0.5),
    "corner_marker_high": (19.5, 19.5, 20.0, 20.0),
    "spans_four_tiles": (8.0, 8.0, 12.0, 12.0),
    "in_overlap_across_border": (9.6, 3.0, 10.4, 4.0),
    "in_overlap_one_core": (10.2, 6.0, 10.8, 6.8),
    "long_bar": (2.0, 15.0, 18.0, 15.4),
    "inside_core": (3.0, 3.0, 5.0, 5.0),
    "inside_other_core": (14.0, 16.0, 15.5, 18.5),
}
# A U whose base lies beyond the left tiles' reach: they see its two arms apart.
U_PARTS = {"arm_thin": (7.0, 1.0, 12.3, 1.2), "arm_thick": (7.0, 2.0, 12.3, 2.6)}
U_BASE = (12.0, 1.0, 12.3, 2.6)


def _scene(with_u: bool = True) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    parts, gt = [], []
    for i, box in enumerate(PLATES.values()):
        parts.append(_plate(rng, *box))
        gt.append(np.full(len(parts[-1]), i + 1))
    if with_u:
        for box in (*U_PARTS.values(), U_BASE):
            parts.append(_plate(rng, *box))
            gt.append(np.full(len(parts[-1]), len(PLATES) + 1))
    xyz = np.concatenate(parts)
    order = rng.permutation(len(xyz))
    return xyz[order], np.concatenate(gt)[order]


def _same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    pairs = np.unique(np.column_stack([a, b]), axis=0)
    return len(pairs) == len(np.unique(a)) == len(np.unique(b))


def _instances_of(labels: np.ndarray, mask: np.ndarray) -> int:
    return len(np.unique(labels[mask]))


# ----------------------------------------------------------------------------- plan_tiles


def test_cores_partition_the_points_and_tiles_hold_their_expanded_bounds() -> None:
    rng = np.random.default_rng(1)
    xyz = np.column_stack(
        [rng.uniform(0, 50, 20_000), rng.uniform(0, 30, 20_000), np.zeros(20_000)]
    )
    tiles = plan_tiles(xyz, tile_size=10.0, overlap=2.0)
    assert len(tiles) == 15
    assert [t.index for t in tiles] == list(range(15))
    cores = np.concatenate([t.points[t.in_core] for t in tiles])
    assert np.array_equal(np.sort(cores), np.arange(len(xyz)))
    for t in tiles:
        x0, y0, x1, y1 = t.bounds
        inside = (xyz[:, 0] >= x0) & (xyz[:, 0] <= x1) & (xyz[:, 1] >= y0) & (xyz[:, 1] <= y1)
        assert np.array_equal(t.points, np.flatnonzero(inside))
        cx0, cy0, cx1, cy1 = t.core
        assert cx1 - cx0 <= 10.0 + 1e-9 and cy1 - cy0 <= 10.0 + 1e-9
        assert np.isclose(cx0 - x0, 2.0) and np.isclose(y1 - cy1, 2.0)
        core_pts = xyz[t.points[t.in_core]]
        assert (core_pts[:, 0] >= cx0 - 1e-9).all() and (core_pts[:, 0] <= cx1 + 1e-9).all()


def test_small_or_flat_clouds_give_one_tile_per_occupied_cell() -> None:
    rng = np.random.default_rng(2)
    small = rng.uniform(0, 3, (500, 3))
    [tile] = plan_tiles(small, tile_size=10.0, overlap=1.0)
    assert np.array_equal(tile.points, np.arange(500)) and tile.in_core.all()
    line = np.column_stack([np.full(300, 5.0), rng.uniform(0, 25, 300), np.zeros(300)])
    tiles = plan_tiles(line, tile_size=10.0, overlap=0.0)  # zero x extent, three cells in y
    assert len(tiles) == 3 and sum(int(t.in_core.sum()) for t in tiles) == 300
    assert plan_tiles(np.empty((0, 3)), 10.0, 1.0) == []


def test_empty_cells_are_left_out() -> None:
    rng = np.random.default_rng(3)
    xyz = np.concatenate([rng.uniform(0, 1, (100, 3)), rng.uniform(29, 30, (100, 3))])
    tiles = plan_tiles(xyz, tile_size=10.0, overlap=0.5)
    assert len(tiles) == 2  # 3 x 3 grid, only the two opposite corners hold points


@pytest.mark.parametrize(
    ("tile_size", "overlap"),
    [(0.0, 1.0), (-5.0, 1.0), (float("nan"), 1.0), (10.0, -1.0), (2.0, 2.0), (1e-6, 0.0)],
)
def test_bad_tiling_parameters_are_refused(tile_size: float, overlap: float) -> None:
    with pytest.raises(TilingError, match="tile"):
        plan_tiles(np.array([[0.0, 0.0, 0.0], [50.0, 50.0, 1.0]]), tile_size, overlap)


def test_bad_points_are_refused() -> None:
    bad = np.zeros((10, 3))
    bad[3, 0] = np.nan
    with pytest.raises(TilingError, match="non-finite"):
        plan_tiles(bad, 10.0, 1.0)
    with pytest.raises(TilingError, match="shape"):
        plan_tiles(np.zeros(10), 10.0, 1.0)
    assert issubclass(TilingError, ValueError)


# ----------------------------------------------------------------------------- merge


def _two_tiles() -> tuple[np.ndarray, list[Tile]]:
    """Points on x in [0, 20]: two tiles, core border x = 10, overlap 2."""
    xyz = np.column_stack([np.linspace(0, 20, 2001), np.zeros(2001), np.zeros(2001)])
    tiles = plan_tiles(xyz, tile_size=10.0, overlap=2.0)
    assert len(tiles) == 2
    return xyz, tiles


def test_object_wholly_inside_an_overlap_is_not_duplicated_even_without_joins() -> None:
    xyz, tiles = _two_tiles()
    obj = (xyz[:, 0] >= 10.5) & (xyz[:, 0] <= 11.5)  # seen by both tiles, right core only
    tile_labels = [np.where(obj[t.points], 1, 0) for t in tiles]
    labels = merge_tile_labels(len(xyz), tiles, tile_labels, min_overlap_iou=2.0, min_shared=None)
    assert _instances_of(labels, obj) == 1
    assert not np.isin(labels[obj], labels[~obj]).any()


def test_instances_agreeing_in_the_overlap_are_joined() -> None:
    xyz, tiles = _two_tiles()
    # each tile calls everything one instance, but numbers it differently
    tile_labels = [np.zeros(len(tiles[0]), int), np.full(len(tiles[1]), 3)]
    labels = merge_tile_labels(len(xyz), tiles, tile_labels)
    assert labels.dtype == np.int32 and np.array_equal(labels, np.zeros(len(xyz)))
    split = merge_tile_labels(len(xyz), tiles, tile_labels, min_overlap_iou=2.0, min_shared=None)
    assert set(np.unique(split)) == {0, 1}


def test_merge_is_deterministic_and_independent_of_tile_numbering() -> None:
    xyz, gt = _scene()
    tiles = plan_tiles(xyz, 10.0, 1.5)
    tile_labels = [connected_components_method(xyz[t.points], None).labels for t in tiles]
    first = merge_tile_labels(len(xyz), tiles, tile_labels)
    again = merge_tile_labels(len(xyz), tiles, [lab.copy() for lab in tile_labels])
    assert np.array_equal(first, again)
    rng = np.random.default_rng(5)
    renumbered = [rng.permutation(int(lab.max()) + 1)[lab] for lab in tile_labels]
    assert np.array_equal(first, merge_tile_labels(len(xyz), tiles, renumbered))
    assert _same_partition(first, gt)


def test_unlabelled_points_stay_minus_one_and_bad_label_arrays_are_refused() -> None:
    xyz, tiles = _two_tiles()
    tile_labels = [np.zeros(len(t), int) for t in tiles]
    tile_labels[0][:5] = -1  # the first five points lie in tile 0's core
    labels = merge_tile_labels(len(xyz), tiles, tile_labels)
    assert (labels[:5] == -1).all() and (labels[5:] == 0).all()
    with pytest.raises(TilingError, match="labels for"):
        merge_tile_labels(len(xyz), tiles, [np.zeros(3, int), tile_labels[1]])
    with pytest.raises(TilingError, match="tiles"):
        merge_tile_labels(len(xyz), tiles, tile_labels[:1])
    assert (merge_tile_labels(4, [], []) == -1).all()


# ----------------------------------------------------------------------------- segment_tiled


def test_tiled_segmentation_recovers_every_object() -> None:
    xyz, gt = _scene()
    assert _same_partition(connected_components_method(xyz, None).labels, gt)  # untiled
    result = segment_tiled(xyz, None, connected_components_method, tile_size=10.0, overlap=1.5)
    assert result.stats["tiles"] == 4
    assert result.labels.dtype == np.int32 and len(result.labels) == len(xyz)
    assert _same_partition(result.labels, gt)  # the four-tile plate is one instance, etc.
    assert result.stats["joined_instances"] > 0


def test_shared_point_count_joins_an_object_that_one_tile_sees_in_pieces() -> None:
    xyz, gt = _scene()
    u = gt == gt.max()
    by_iou_only = segment_tiled(
        xyz, None, connected_components_method, tile_size=10.0, overlap=1.5, min_shared=None
    )
    assert _instances_of(by_iou_only.labels, u) == 2  # the thin arm's IoU is only ~0.25
    joined = segment_tiled(
        xyz, None, connected_components_method, tile_size=10.0, overlap=1.5, min_shared=50
    )
    assert _instances_of(joined.labels, u) == 1


def test_parallel_tiles_give_the_sequential_result_and_progress_sums_over_tiles() -> None:
    xyz, _ = _scene(with_u=False)
    seen: list[float] = []
    sequential = segment_tiled(
        xyz,
        None,
        connected_components_method,
        tile_size=10.0,
        overlap=1.5,
        progress=lambda f, info: seen.append(f),
    )
    assert seen == sorted(seen) and seen[-1] == pytest.approx(1.0)
    assert len(seen) >= 8  # inside every tile and after it
    parallel_seen: list[float] = []
    parallel = segment_tiled(
        xyz,
        None,
        connected_components_method,
        tile_size=10.0,
        overlap=1.5,
        workers=2,
        progress=lambda f, info: parallel_seen.append(f),
    )
    assert np.array_equal(sequential.labels, parallel.labels)
    assert parallel_seen[-1] == pytest.approx(1.0) and len(parallel_seen) == 4
    for result in (sequential, parallel):  # each tile's wall time, timed where it ran
        spent = result.stats["tile_seconds"]
        assert len(spent) == result.stats["tiles"] and all(s > 0 for s in spent)
        assert sum(spent) <= result.stats["seconds"] * result.stats["workers"]


def test_progress_can_cancel() -> None:
    xyz, _ = _scene(with_u=False)
    with pytest.raises(SegmentationCancelled):
        segment_tiled(
            xyz,
            None,
            connected_components_method,
            tile_size=10.0,
            overlap=1.5,
            progress=lambda f, info: f > 0.3,
        )


def test_a_registered_baseline_runs_tiled_on_a_generated_scene() -> None:

    from model.data.synthetic import generate_scene
    from model.methods import get_method, method_names, own_frame, tile_method

    if "dbscan" not in method_names():
        pytest.skip("dbscan is not registered")
    get_method("dbscan")
    scene = generate_scene("industrial", 60_000, seed=0)
    keep = scene.instances > 5  # drop floor and walls: the objects stand apart
    xyz = own_frame(scene.xyz[keep])  # one voxel grid for the tiled and the whole run
    dbscan = tile_method("dbscan")
    tiled = segment_tiled(xyz, None, dbscan, tile_size=12.0, overlap=1.0, voxel_size=0.15)
    whole = get_method("dbscan")(xyz, None, voxel_size=0.15)
    assert tiled.stats["tiles"] >= 4
    assert len(np.unique(tiled.labels)) == pytest.approx(len(np.unique(whole.labels)), rel=0.15)
    agree = np.unique(np.column_stack([tiled.labels, whole.labels]), axis=0)
    assert len(agree) <= 1.25 * len(np.unique(whole.labels))  # 1.1-1.2 by where the grid falls


def test_unknown_method_and_bad_workers_fail_early() -> None:
    from model.methods import tile_method

    xyz, _ = _scene(with_u=False)
    with pytest.raises(ValueError, match="unknown method"):
        tile_method("no-such-method")
    with pytest.raises(TilingError, match="function"):
        segment_tiled(xyz, None, "dbscan", tile_size=10.0, overlap=1.0)  # a name: tile_method
    with pytest.raises(TilingError, match="workers"):
        segment_tiled(xyz, None, connected_components_method, 10.0, 1.0, workers=0)
    dbscan = tile_method("dbscan")
    with pytest.raises(TilingError, match="tile size"):
        segment_tiled(xyz, None, dbscan, tile_size=-1.0, overlap=1.0)
    assert len(segment_tiled(np.empty((0, 3)), None, dbscan).labels) == 0


def _record_tile_options(
    xyz: np.ndarray, rgb: np.ndarray | None, *, tile_extent: float = -1.0, **options: Any
) -> SegmentResult:
    """A method that tiles by itself (`tile_extent`): labels all its points by the extent it
    was given, so the test can read which extent every tile got."""
    return SegmentResult(np.zeros(len(xyz), dtype=np.int32), {"tile_extent": tile_extent})


def test_a_method_that_tiles_by_itself_gets_tiles_of_its_own_extent_never_tiled_again() -> None:
    from model.large.tiling import TileMethod, plan_for, segment_tiled

    xyz, _ = _scene(with_u=False)  # 20 x 16 m
    own = TileMethod(run=_record_tile_options, tile_extent=5.0)
    plan = plan_for(xyz, own, 20.0, 1.0, {})
    assert plan.tile_size == 5.0 and plan.options == {"tile_extent": 0.0}
    assert all(t.core[2] - t.core[0] <= 5.0 + 1e-9 for t in plan.tiles)
    assert plan_for(xyz, own, 4.0, 1.0, {}).tile_size == 4.0  # smaller asked: smaller cut
    assert plan_for(xyz, own, 20.0, 1.0, {"tile_extent": 8}).tile_size == 8.0
    assert plan_for(xyz, own, 20.0, 1.0, {"tile_extent": 0}).tile_size == 20.0  # its own off
    result = segment_tiled(xyz, None, own, tile_size=20.0, overlap=1.0)
    assert result.stats["tile_size"] == 5.0 and result.stats["tiles"] == len(plan.tiles)
    assert {s["tile_extent"] for s in result.stats["per_tile"]} == {0.0}
    with pytest.raises(TilingError, match="tile_extent"):
        plan_for(xyz, own, 20.0, 1.0, {"tile_extent": "wide"})
    # a method without its own tiles is cut at the size asked, its options untouched
    plain = plan_for(xyz, TileMethod(run=_record_tile_options), 20.0, 1.0, {"seed": 3})
    assert plain.tile_size == 20.0 and plain.options == {"seed": 3}


def test_the_pool_cuts_a_tile_only_when_a_process_is_about_to_need_it() -> None:
    from model.large.tiling import ProcessPoolTileExecutor, TileMethod, plan_for

    xyz, _ = _scene()
    plan = plan_for(xyz, TileMethod(run=connected_components_method), 5.0, 1.0, {})
    assert len(plan.tiles) >= 8
    cut: list[int] = []
    cut_when_done: list[int] = []

    def tile_input(tile):
        cut.append(tile.index)
        return xyz[tile.points], None

    def progress(fraction: float, info: dict) -> None:
        cut_when_done.append(len(cut))

    results = ProcessPoolTileExecutor(2).run(
        TileMethod(run=connected_components_method), plan.tiles, tile_input, {}, progress
    )
    # two running and one waiting: the first finished tile finds three cut, never all
    assert cut_when_done[0] == 3 and cut_when_done == sorted(cut_when_done)
    assert sorted(cut) == list(range(len(plan.tiles)))
    sizes = [len(t) for t in plan.tiles]
    assert [sizes[i] for i in cut] == sorted(sizes, reverse=True)  # biggest first
    assert [len(r.labels) for r in results] == sizes


def test_every_executor_gives_the_same_labels() -> None:
    from model.large.tiling import InProcessExecutor, ProcessPoolTileExecutor, local_executor

    xyz, gt = _scene()
    runs = [
        segment_tiled(xyz, None, connected_components_method, 10.0, 1.5, executor=executor)
        for executor in (InProcessExecutor(), ProcessPoolTileExecutor(2))
    ]
    assert [r.stats["workers"] for r in runs] == [1, 2]
    np.testing.assert_array_equal(runs[0].labels, runs[1].labels)
    assert _same_partition(runs[0].labels, gt)
    assert isinstance(local_executor(1), InProcessExecutor)
    assert isinstance(local_executor(2), ProcessPoolTileExecutor)


def test_segment_large_tiles_the_working_set_and_labels_every_input_point() -> None:
    from model.geometry.features import voxelize

    xyz, gt = _scene()
    result = segment_large(
        xyz, None, connected_components_method, voxel_size=0.05, tile_size=10.0, overlap=1.5
    )
    vox = voxelize(xyz, 0.05)
    assert result.stats["working_points"] == len(vox.representative) < len(xyz)
    assert result.labels.shape == (len(xyz),) and result.labels.dtype == np.int32
    # every point carries its voxel representative's label
    rep_labels = result.labels[vox.representative]
    assert np.array_equal(result.labels, rep_labels[vox.inverse])
    assert _same_partition(result.labels, gt)


def test_a_plan_survives_a_round_trip_through_a_file(tmp_path) -> None:
    from model.large.tiling import load_plan, save_plan

    xyz, _ = _scene()
    tiles = plan_tiles(xyz, 10.0, 1.5)
    save_plan(tmp_path / "plan.npz", tiles, len(xyz))
    loaded, n_points = load_plan(tmp_path / "plan.npz")
    assert n_points == len(xyz) and len(loaded) == len(tiles)
    for a, b in zip(tiles, loaded, strict=True):
        assert (a.index, a.bounds, a.core) == (b.index, b.bounds, b.core)
        assert np.array_equal(a.points, b.points) and np.array_equal(a.in_core, b.in_core)
    (tmp_path / "broken.npz").write_bytes(b"not a plan")
    with pytest.raises(TilingError, match="tile plan"):
        load_plan(tmp_path / "broken.npz")


def test_a_border_shift_between_two_segments_does_not_join_them() -> None:
    # a dense 2 x 20 m strip, two tiles across x = 10; both tiles see two segments split at
    # y ~ 1 but tile 1 puts the split 4 cm higher: hundreds of shared points, no join
    rng = np.random.default_rng(7)
    xyz = np.column_stack([rng.uniform(0, 20, 40_000), rng.uniform(0, 2, 40_000), np.zeros(40_000)])
    tiles = plan_tiles(xyz, 10.0, 2.0)
    y = [xyz[t.points, 1] for t in tiles]
    tile_labels = [(y[0] > 1.0).astype(int), (y[1] > 1.04).astype(int)]
    labels = merge_tile_labels(len(xyz), tiles, tile_labels, min_shared=50)
    assert len(np.unique(labels)) == 2
    low, high = xyz[:, 1] < 0.99, xyz[:, 1] > 1.05
    assert _instances_of(labels, low) == 1 and _instances_of(labels, high) == 1
    assert not np.isin(labels[low], labels[high]).any()
    # without the containment condition the shared strip would chain everything together
    chained = merge_tile_labels(len(xyz), tiles, tile_labels, min_shared=50, min_contained=0.0)
    assert len(np.unique(chained)) == 1


def _segment_in_daemon(queue) -> None:  # runs in a daemonic child process
    xyz, gt = _scene(with_u=False)
    result = segment_tiled(xyz, None, connected_components_method, 10.0, 1.5, workers=2)
    queue.put((result.stats["workers"], _same_partition(result.labels, gt)))


def test_a_daemonic_process_runs_its_tiles_in_turn() -> None:
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    child = ctx.Process(target=_segment_in_daemon, args=(queue,), daemon=True)
    child.start()
    workers, same = queue.get(timeout=60)
    child.join(timeout=30)
    assert workers == 1 and same


def test_local_workers_are_the_cores_except_inside_a_tile_process(monkeypatch) -> None:
    import os

    from model.large.tiling import local_workers

    assert local_workers(None) == len(os.sched_getaffinity(0))
    assert local_workers(3) == 3
    monkeypatch.setenv("REGIONTX_TILE_PROCESS", "1")  # what the tile pool's initializer sets
    assert local_workers(None) == 1 and local_workers(3) == 1
