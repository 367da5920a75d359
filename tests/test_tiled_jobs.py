"""Large jobs through the service: split, a chord of tile tasks over two real workers, merge.

A stack of its own (embedded Redis, two `regiontx worker` processes) with a small tiling
threshold, so a 50k-point generated hall is cut into 10 m tiles (4+ tiles).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import worker_plugins  # noqa: F401 (registers the test methods in this process too)
from scipy.spatial import cKDTree
from stack import Stack, start_stack

from model.data.datasets import shared_data_dir
from model.eval.metrics import evaluate
from model.io import PointCloud, read_point_cloud, write_point_cloud
from model.large.streaming import resolve_voxel_size, stream_labels, stream_working_set
from model.large.tiling import plan_tiles
from model.methods import Tiling, segment_cloud
from model.results.display import decode_sample
from model.results.instances import instance_table
from service.jobs import new_job_id, new_record
from service.records import JobRecord
from worker.queues import SEGMENT_QUEUE, SEGMENT_TASK

N_POINTS = 50_000
TILE_ABOVE = 20_000
TILE_SIZE = 10.0
OVERLAP = 1.0


@pytest.fixture(scope="module")
def tile_stack(tmp_path_factory: pytest.TempPathFactory):
    """Redis + two worker processes that tile inputs above 20,000 points into 10 m tiles."""
    stack = start_stack(
        tmp_path_factory.mktemp("tiles"),
        workers=2,
        api=False,
        REGIONTX_TILE_ABOVE_POINTS=str(TILE_ABOVE),
        REGIONTX_TILE_SIZE=str(TILE_SIZE),
        REGIONTX_TILE_OVERLAP=str(OVERLAP),
    )
    yield stack
    stack.stop()


def submit(stack: Stack, path: Path, method: str, options: dict | None = None, **params) -> str:
    """Create a queued job for `path` the way the API does and send its task; returns its id."""
    store, storage = stack.store(), stack.storage()
    job_id = new_job_id()
    key = f"jobs/{job_id}/input.ply"
    storage.put_file(key, path)
    summary = {
        "key": key,
        "filename": path.name,
        "format": "ply",
        "points": params.get("points", N_POINTS),
        "bytes": path.stat().st_size,
        "ground_truth_field": "gt",
    }
    job_params = {
        "method": method,
        "voxel_size": params.get("voxel_size"),
        "min_region_points": params.get("min_region_points"),
        "device": None,
        "seed": 0,
        "intensity": params.get("intensity"),
        "options": options or {},
        "webhook_url": None,
    }
    store.create(new_record("tests", store.ttl, id=job_id, input=summary, params=job_params))
    stack.celery.send_task(
        SEGMENT_TASK, args=[job_id], queue=SEGMENT_QUEUE, task_id=job_id, ignore_result=True
    )
    return job_id


def labels_of(stack: Stack, record: JobRecord) -> np.ndarray:
    """Return the job's labels.npy."""
    with stack.storage().local_path(record.results["labels_npy"]) as path:
        return np.load(path)


def tiles_run_by(stack: Stack, task: str = "regiontx.segment_tile") -> dict[str, int]:
    """Return how many `task` tasks (default: tile tasks) each worker's log shows it finished."""
    counts = {}
    for name in stack.processes:
        lines = (stack.logs / f"{name}.log").read_text().splitlines()
        counts[name] = sum(f"{task}[" in line and "succeeded" in line for line in lines)
    return counts


def assert_results_match_one_pass(stack: Stack, record: JobRecord, path: Path, tmp: Path) -> None:
    """Assert the job's labels.npy and result clouds are byte for byte what one streaming
    pass writing them all at once (`stream_labels(also=...)`) writes from the same labels."""
    labels = labels_of(stack, record)
    # the job's grid: its voxel size in metres over the file's coordinate units
    grid = record.tiling["voxel_size"] / record.tiling.get("unit_factor", 1.0)
    working = stream_working_set(path, grid)
    outputs = {fmt: tmp / f"one-pass.{fmt}" for fmt in ("ply", "las", "laz")}
    stream_labels(path, working, labels[working.source_index], tmp / "one-pass.npy", also=outputs)
    expected = {"labels_npy": tmp / "one-pass.npy"}
    expected.update({f"result_{fmt}": out for fmt, out in outputs.items()})
    for name, one_pass in expected.items():
        with stack.storage().local_path(record.results[name]) as got:
            assert got.read_bytes() == one_pass.read_bytes(), name


def test_chord_over_two_workers_matches_the_in_process_tiled_run(
    tile_stack: Stack, hall: dict[str, Any], tmp_path: Path
) -> None:
    job_id = submit(tile_stack, hall["path"], "region-growing", min_region_points=8)
    record = tile_stack.wait_for_job(job_id, timeout_s=240)
    assert record.status == "succeeded", record.error
    assert record.tiling["tiles"] >= 4
    with tile_stack.storage().local_path(record.results["result_json"]) as path:
        records = json.loads(path.read_text())["instances"]
    tiled_labels = labels_of(tile_stack, record)
    assert [r["points"] for r in records] == np.bincount(tiled_labels).tolist()
    assert record.instances_summary["count"] == record.instances == len(records)
    expected = instance_table(hall["cloud"].xyz, tiled_labels, hall["cloud"].rgb)
    np.testing.assert_allclose([r["centroid"] for r in records], expected.centroid, atol=1e-9)
    np.testing.assert_allclose(
        [r["obb"]["extents"] for r in records], expected.obb_extents, atol=1e-9
    )
    assert record.progress == 1.0 and record.points == N_POINTS
    labels = labels_of(tile_stack, record)
    expected = segment_cloud(
        hall["cloud"],
        "region-growing",
        tiling=Tiling(TILE_ABOVE, TILE_SIZE, OVERLAP),
        min_region_points=8,
        seed=0,
        device="auto",
    )
    assert expected.stats["tiles"] == record.tiling["tiles"]
    np.testing.assert_array_equal(labels, expected.labels)
    for fmt in ("ply", "las", "laz"):
        with tile_stack.storage().local_path(record.results[f"result_{fmt}"]) as path:
            np.testing.assert_array_equal(read_point_cloud(path).fields["instance"], labels)
    # ground truth from the input's `gt` field; the metrics task scores what was written
    expected_metrics = evaluate(labels, hall["instances"])
    assert record.metrics["ari"] > 0.5
    for key in ("ari", "ami", "nmi", "precision", "recall", "miou"):
        assert record.metrics[key] == pytest.approx(expected_metrics[key], abs=1e-12), key
    assert record.instances == len(np.unique(labels[labels >= 0]))
    # the pictures, sampled from the streamed input: every point with its true label
    sample = decode_sample(tile_stack.storage().path(record.results["display"]).read_bytes())
    assert len(sample) == N_POINTS
    assert np.array_equal(sample.instance_sizes, np.bincount(labels[labels >= 0]))
    distance, index = cKDTree(hall["cloud"].xyz).query(sample.world_xyz())
    assert distance.max() < 1e-3 and np.array_equal(sample.labels, labels[index])
    for view in ("top", "perspective"):
        png = tile_stack.storage().path(record.results[f"preview_{view}"]).read_bytes()
        assert png.startswith(b"\x89PNG")
    # the tile files are gone once the job is done
    assert not tile_stack.storage().list_keys(f"jobs/{job_id}/tiles")
    # written side by side by the writer tasks, the same bytes as one pass writing them all
    assert_results_match_one_pass(tile_stack, record, hall["path"], tmp_path)


def test_intensity_grey_reaches_the_tiles_of_a_split_job(tile_stack: Stack, tmp_path: Path) -> None:
    # a 24 x 2 m plane, 30,000 points, whose halves differ only in intensity: 3 tiles
    x, y = np.meshgrid(np.arange(0, 24, 0.04), np.arange(0, 2, 0.04), indexing="ij")
    xyz = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    left = xyz[:, 0] < 12.0
    intensity = np.where(left, 200, 3000).astype(np.uint16)
    path = tmp_path / "plane.ply"
    fields = {"intensity": intensity, "gt": np.where(left, 1, 2).astype(np.int32)}
    write_point_cloud(path, PointCloud(xyz, None, fields), None)
    options = {"color_threshold": 0.3}
    common = {"points": len(xyz), "voxel_size": 0.1, "min_region_points": 8}
    job_id = submit(tile_stack, path, "region-growing", options, intensity="grey", **common)
    record = tile_stack.wait_for_job(job_id, timeout_s=180)
    assert record.status == "succeeded", record.error
    assert record.tiling["tiles"] >= 3 and record.tiling["intensity_as_grey"] is True
    assert record.metrics["stats"]["intensity_as_grey"] is True and record.metrics["ari"] > 0.9
    job_id = submit(tile_stack, path, "region-growing", options, **common)  # ignore
    record = tile_stack.wait_for_job(job_id, timeout_s=180)
    assert record.status == "succeeded", record.error
    assert "intensity_as_grey" not in record.tiling and record.instances == 1


def test_tiles_run_on_both_workers_and_progress_sums_over_tiles(
    tile_stack: Stack, hall: dict[str, Any]
) -> None:
    before = tiles_run_by(tile_stack)
    job_id = submit(tile_stack, hall["path"], "test-slow", {"seconds": 0.6, "steps": 6})
    store = tile_stack.store()
    seen: list[float] = []
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        record = store.get(job_id)
        if record.status in ("succeeded", "failed", "canceled"):
            break
        if record.stage == "segmenting":
            seen.append(record.progress)
        time.sleep(0.1)
    assert record.status == "succeeded", record.error
    assert any(0.1 < p < 0.85 for p in seen), seen  # part-way through the tiles
    after = tiles_run_by(tile_stack)
    ran = {name: after[name] - before.get(name, 0) for name in after}
    assert sum(ran.values()) == record.tiling["tiles"]
    assert all(count >= 1 for count in ran.values()), ran
    expected = segment_cloud(
        hall["cloud"],
        "test-slow",
        tiling=Tiling(TILE_ABOVE, TILE_SIZE, OVERLAP),
        seconds=0.0,
        steps=1,
    )
    np.testing.assert_array_equal(labels_of(tile_stack, record), expected.labels)


def test_a_method_with_tiles_of_its_own_gets_job_tiles_of_its_extent_not_tiled_again(
    tile_stack: Stack, hall: dict[str, Any]
) -> None:
    from worker_plugins import OWN_TILE_EXTENT

    job_id = submit(tile_stack, hall["path"], "test-own-tiles", {"cell": 2.0})
    record = tile_stack.wait_for_job(job_id, timeout_s=180)
    assert record.status == "succeeded", record.error  # the method raises when nested
    assert record.tiling["tile_size"] == OWN_TILE_EXTENT < TILE_SIZE
    expected = segment_cloud(
        hall["cloud"],
        "test-own-tiles",
        tiling=Tiling(TILE_ABOVE, 2 * TILE_SIZE, OVERLAP),
        cell=2.0,
    )
    assert expected.stats["tiles"] == record.tiling["tiles"]
    np.testing.assert_array_equal(labels_of(tile_stack, record), expected.labels)


def test_a_tile_that_fails_for_good_fails_the_job_naming_it(
    tile_stack: Stack, hall: dict[str, Any]
) -> None:
    path = hall["path"]
    voxel = resolve_voxel_size(path, "test-fail-west", None)
    working = stream_working_set(path, voxel)
    tiles = plan_tiles(working.xyz, TILE_SIZE, OVERLAP)
    west = float(working.xyz[:, 0].min()) + 0.5  # only the westmost column of tiles fails
    failing = sorted(t.index for t in tiles if working.xyz[t.points, 0].min() < west)
    assert 0 < len(failing) < len(tiles)

    job_id = submit(tile_stack, path, "test-fail-west", {"west": west})
    record = tile_stack.wait_for_job(job_id, timeout_s=180)
    assert record.status == "failed"
    assert not record.results
    assert record.error["title"] == "Tiles failed"
    detail = record.error["detail"]
    assert "test-fail-west" in detail
    # every recorded failure is a failing tile; the chord's first failure ends the job
    named = record.tiling["failed_tiles"]
    assert named and set(named) <= set(failing), (named, failing)
    for index in named:
        assert f"tile {index}:" in detail
    logs = "".join((tile_stack.logs / f"{n}.log").read_text() for n in tile_stack.processes)
    assert f"of job {job_id} failed (attempt 1)" in logs  # retried before failing for good
    time.sleep(3)  # tiles still running finish; the job stays failed, never succeeded
    final = tile_stack.store().get(job_id)
    assert final.status == "failed"
    assert set(final.tiling["failed_tiles"]) <= set(failing)


def test_cancel_while_tiles_run_stops_the_job(tile_stack: Stack, hall: dict[str, Any]) -> None:
    job_id = submit(tile_stack, hall["path"], "test-slow", {"seconds": 3.0, "steps": 30})
    store = tile_stack.store()
    tile_stack.wait_for_job(job_id, timeout_s=60, statuses=frozenset({"running"}))

    def tiles_started() -> bool:
        record = store.get(job_id)
        return record.stage == "segmenting" and record.progress > 0.1

    from stack import wait_until

    wait_until(tiles_started, 60, "the first tile to report progress")
    store.request_cancel(job_id)
    record = tile_stack.wait_for_job(job_id, timeout_s=60)
    assert record.status == "canceled"
    time.sleep(4)  # tiles already taken stop at their next step; nothing merges
    final = store.get(job_id)
    assert final.status == "canceled" and not final.results
    assert not tile_stack.storage().exists(f"jobs/{job_id}/labels.npy")


REAL_SCAN = "scene0000_00_vh_clean_2.labels.ply"


def test_a_real_scan_as_a_tiled_job_writes_what_one_pass_writes(
    tile_stack: Stack, tmp_path: Path
) -> None:
    path = shared_data_dir("scannet-raw") / REAL_SCAN
    if not path.is_file():
        pytest.skip(f"real scan {REAL_SCAN} not available ($REGIONTX_SHARED_DATA)")
    cloud = read_point_cloud(path)
    local = tmp_path / "scan.ply"  # the scan's own `label` field as the `gt` ground truth
    write_point_cloud(local, PointCloud(cloud.xyz, cloud.rgb, {"gt": cloud.fields["label"]}), None)
    job_id = submit(tile_stack, local, "region-growing", points=len(cloud.xyz))
    record = tile_stack.wait_for_job(job_id, timeout_s=240)
    assert record.status == "succeeded", record.error
    assert record.tiling["tiles"] >= 1 and record.points == len(cloud.xyz)
    assert "ari" in record.metrics
    assert_results_match_one_pass(tile_stack, record, local, tmp_path)
    assert not tile_stack.storage().list_keys(f"jobs/{job_id}/tiles")


def test_writers_run_on_both_workers_and_progress_never_goes_back(
    tile_stack: Stack, hall: dict[str, Any]
) -> None:
    before = tiles_run_by(tile_stack, "regiontx.write_result")
    job_id = submit(tile_stack, hall["path"], "test-slow-write")
    store = tile_stack.store()
    seen: list[tuple[str, float]] = []
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        record = store.get(job_id)
        seen.append((record.stage, record.progress))
        if record.status in ("succeeded", "failed", "canceled"):
            break
        time.sleep(0.05)
    assert record.status == "succeeded", record.error
    progress = [p for _, p in seen]
    assert progress == sorted(progress), seen
    assert any(stage == "writing" and 0.9 < p < 0.99 for stage, p in seen), seen
    after = tiles_run_by(tile_stack, "regiontx.write_result")
    ran = {name: after[name] - before.get(name, 0) for name in after}
    assert sum(ran.values()) == 5, ran  # ply, las, laz, table, metrics
    assert all(count >= 1 for count in ran.values()), ran
    assert set(record.results) >= {"labels_npy", "result_ply", "result_las", "result_laz"}
    assert not tile_stack.storage().list_keys(f"jobs/{job_id}/tiles")


def test_cancel_while_results_are_written_ends_the_job_canceled_without_files(
    tile_stack: Stack, hall: dict[str, Any]
) -> None:
    from stack import wait_until

    job_id = submit(tile_stack, hall["path"], "test-slow-write")
    store = tile_stack.store()

    def writing() -> bool:
        record = store.get(job_id)
        return record.stage == "writing" and record.progress > 0.9

    wait_until(writing, 120, "the writer tasks to report progress", interval_s=0.05)
    store.request_cancel(job_id)
    record = tile_stack.wait_for_job(job_id, timeout_s=60)
    assert record.status == "canceled"
    time.sleep(4)  # writers still running stop at their next step; nothing is published
    final = store.get(job_id)
    assert final.status == "canceled" and not final.results
    storage = tile_stack.storage()
    assert storage.list_keys(f"jobs/{job_id}") == [f"jobs/{job_id}/input.ply"]


def test_a_writer_that_fails_for_good_fails_the_job_naming_it(
    tile_stack: Stack, hall: dict[str, Any]
) -> None:
    job_id = submit(tile_stack, hall["path"], "test-write-fails")
    record = tile_stack.wait_for_job(job_id, timeout_s=180)
    assert record.status == "failed"
    assert record.error["title"] == "Writing the results failed"
    assert "result.las" in record.error["detail"]
    assert "the LAS writer blew up on purpose" in record.error["detail"]
    assert not record.results
    logs = "".join((tile_stack.logs / f"{n}.log").read_text() for n in tile_stack.processes)
    assert f"writer las of job {job_id} failed (attempt 1)" in logs  # retried first
    time.sleep(3)  # the other writers and the chord's callback end; nothing is published
    final = tile_stack.store().get(job_id)
    assert final.status == "failed" and not final.results
    storage = tile_stack.storage()
    assert storage.list_keys(f"jobs/{job_id}") == [f"jobs/{job_id}/input.ply"]
