"""A tiled job's split by part tasks over two real workers (worker/tiled.py "split parts").

A stack of its own (embedded Redis, two `regiontx worker` processes) that tiles inputs
above 20,000 points and splits inputs of at least two 12,000-point parts by part tasks, so
the 50k-point hall of tests/test_tiled_jobs.py is read in 5 parts per pass. A job whose
summary declares 20,001 points (under two parts) is split in one task, the same file: the
two ways are compared on the same workers.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import worker_plugins  # noqa: F401 (registers the test methods in this process too)
from stack import Stack, start_stack, wait_until
from test_tiled_jobs import (
    N_POINTS,
    OVERLAP,
    TILE_ABOVE,
    TILE_SIZE,
    labels_of,
    submit,
    tiles_run_by,
)

from model.data.datasets import shared_data_dir
from model.io import PointCloud, read_point_cloud, write_point_cloud
from model.methods import Tiling, segment_cloud
from service.jobs import new_job_id, new_record
from worker.queues import SEGMENT_QUEUE, SEGMENT_TASK

PART_POINTS = 12_000
PARTS = 5  # 50,000 points in parts of 10,000
ONE_TASK_POINTS = 20_001  # above the tiling threshold, under two parts
RESULTS = ("labels_npy", "result_ply", "result_las", "result_laz", "result_json")


@pytest.fixture(scope="module")
def split_stack(tmp_path_factory: pytest.TempPathFactory):
    """Redis + two workers that tile inputs above 20,000 points and split by 12,000-point
    part tasks."""
    stack = start_stack(
        tmp_path_factory.mktemp("split"),
        workers=2,
        api=False,
        REGIONTX_TILE_ABOVE_POINTS=str(TILE_ABOVE),
        REGIONTX_TILE_SIZE=str(TILE_SIZE),
        REGIONTX_TILE_OVERLAP=str(OVERLAP),
        REGIONTX_SPLIT_PART_POINTS=str(PART_POINTS),
    )
    yield stack
    stack.stop()


def result_bytes(stack: Stack, record: Any) -> dict[str, bytes]:
    """Return the bytes of the job's labels, labelled clouds and instance table."""
    out = {}
    for name in RESULTS:
        with stack.storage().local_path(record.results[name]) as path:
            out[name] = path.read_bytes()
    return out


def tiles_gone(stack: Stack, job_id: str) -> None:
    """Wait until the job's tile files (the split's parts among them) are removed (the
    writers' callback removes them right after it marks the job succeeded)."""
    keys = stack.storage().list_keys
    wait_until(lambda: not keys(f"jobs/{job_id}/tiles"), 10, "the tile files to go")


def watch(stack: Stack, job_id: str, timeout_s: float = 180) -> tuple[Any, list[tuple]]:
    """Poll the job until it is final; returns (its record, the (stage, progress) seen)."""
    store = stack.store()
    seen: list[tuple[str, float]] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        record = store.get(job_id)
        seen.append((record.stage, record.progress))
        if record.status in ("succeeded", "failed", "canceled"):
            return record, seen
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} did not end within {timeout_s} s: {seen[-1:]}")


def test_a_split_by_parts_writes_what_a_one_task_split_writes(
    split_stack: Stack, hall: dict[str, Any]
) -> None:
    before = tiles_run_by(split_stack, "regiontx.split_part")
    parts_job = submit(split_stack, hall["path"], "region-growing", min_region_points=8)
    one_job = submit(
        split_stack, hall["path"], "region-growing", min_region_points=8, points=ONE_TASK_POINTS
    )
    parts = split_stack.wait_for_job(parts_job, timeout_s=240)
    one = split_stack.wait_for_job(one_job, timeout_s=240)
    assert parts.status == "succeeded", parts.error
    assert one.status == "succeeded", one.error
    assert parts.tiling["split_parts"] == PARTS and "split_parts" not in one.tiling
    after = tiles_run_by(split_stack, "regiontx.split_part")
    assert sum(after.values()) - sum(before.values()) == 3 * PARTS  # passes sample, sums, picks
    assert "split_parts" not in one.tiling
    assert {k: v for k, v in parts.tiling.items() if k != "split_parts"} == one.tiling
    assert result_bytes(split_stack, parts) == result_bytes(split_stack, one)
    assert parts.metrics["ari"] == one.metrics["ari"] and parts.instances == one.instances
    assert parts.points == one.points == N_POINTS
    expected = segment_cloud(
        hall["cloud"],
        "region-growing",
        tiling=Tiling(TILE_ABOVE, TILE_SIZE, OVERLAP),
        min_region_points=8,
        seed=0,
        device="auto",
    )
    np.testing.assert_array_equal(labels_of(split_stack, parts), expected.labels)
    tiles_gone(split_stack, parts_job)


def test_given_units_and_voxel_size_skip_the_sample_pass_as_laz(
    split_stack: Stack, hall: dict[str, Any], tmp_path: Path
) -> None:
    cloud = hall["cloud"]
    path = tmp_path / "hall.laz"
    write_point_cloud(path, PointCloud(cloud.xyz, cloud.rgb, {}), None)
    given = {"units": "m", "voxel_size": 0.1}
    before = tiles_run_by(split_stack, "regiontx.split_part")
    parts_job = submit_as(split_stack, path, "laz", **given)
    one_job = submit_as(split_stack, path, "laz", points=ONE_TASK_POINTS, **given)
    parts = split_stack.wait_for_job(parts_job, timeout_s=240)
    one = split_stack.wait_for_job(one_job, timeout_s=240)
    assert parts.status == "succeeded", parts.error
    assert one.status == "succeeded", one.error
    after = tiles_run_by(split_stack, "regiontx.split_part")
    assert sum(after.values()) - sum(before.values()) == 2 * PARTS  # passes sums, picks
    assert parts.tiling["split_parts"] == PARTS and parts.tiling["voxel_size"] == 0.1
    assert {k: v for k, v in parts.tiling.items() if k != "split_parts"} == one.tiling
    assert result_bytes(split_stack, parts) == result_bytes(split_stack, one)


REAL_SCAN = "scene0000_00_vh_clean_2.labels.ply"


def test_a_real_scan_as_laz_split_by_parts_writes_what_a_one_task_split_writes(
    split_stack: Stack, tmp_path: Path
) -> None:
    source = shared_data_dir("scannet-raw") / REAL_SCAN
    if not source.is_file():
        pytest.skip(f"real scan {REAL_SCAN} not available ($REGIONTX_SHARED_DATA)")
    cloud = read_point_cloud(source)
    path = tmp_path / "scan.laz"
    write_point_cloud(path, PointCloud(cloud.xyz, cloud.rgb, {}), None)
    n = len(cloud.xyz)  # about 81k points: 7 parts of 12,000
    parts_job = submit_as(split_stack, path, "laz", points=n)
    one_job = submit_as(split_stack, path, "laz", points=ONE_TASK_POINTS)
    parts = split_stack.wait_for_job(parts_job, timeout_s=240)
    one = split_stack.wait_for_job(one_job, timeout_s=240)
    assert parts.status == "succeeded", parts.error
    assert one.status == "succeeded", one.error
    assert parts.tiling["split_parts"] == -(-n // PART_POINTS) and parts.points == n
    assert {k: v for k, v in parts.tiling.items() if k != "split_parts"} == one.tiling
    assert result_bytes(split_stack, parts) == result_bytes(split_stack, one)


def test_split_parts_run_on_both_workers_and_progress_never_goes_back(
    split_stack: Stack, hall: dict[str, Any]
) -> None:
    before = tiles_run_by(split_stack, "regiontx.split_part")
    job_id = submit(split_stack, hall["path"], "test-slow-split")
    record, seen = watch(split_stack, job_id)
    assert record.status == "succeeded", record.error
    progress = [p for _, p in seen]
    assert progress == sorted(progress), seen
    assert any(stage == "reading" and 0.0 < p < 0.1 for stage, p in seen), seen
    after = tiles_run_by(split_stack, "regiontx.split_part")
    ran = {name: after[name] - before.get(name, 0) for name in after}
    assert sum(ran.values()) == 3 * PARTS, ran  # passes sample, sums, picks
    assert all(count >= 1 for count in ran.values()), ran
    assert record.tiling["split_parts"] == PARTS
    tiles_gone(split_stack, job_id)


def test_cancel_while_the_split_parts_run_ends_the_job_canceled_without_files(
    split_stack: Stack, hall: dict[str, Any]
) -> None:
    job_id = submit(split_stack, hall["path"], "test-slow-split")
    store = split_stack.store()

    def splitting() -> bool:
        record = store.get(job_id)
        return (record.tiling or {}).get("split_dispatched") is True

    wait_until(splitting, 120, "the split's part tasks to be sent", interval_s=0.05)
    store.request_cancel(job_id)
    record = split_stack.wait_for_job(job_id, timeout_s=60)
    assert record.status == "canceled"
    assert "tiles" not in (record.tiling or {})  # canceled before any tile was planned
    time.sleep(3)  # parts still running stop; nothing is merged or tiled
    final = store.get(job_id)
    assert final.status == "canceled" and not final.results
    assert "tiles" not in (final.tiling or {})
    storage = split_stack.storage()
    assert storage.list_keys(f"jobs/{job_id}") == [f"jobs/{job_id}/input.ply"]


def test_a_split_part_that_fails_for_good_fails_the_job_naming_it(
    split_stack: Stack, hall: dict[str, Any]
) -> None:
    job_id = submit(split_stack, hall["path"], "test-split-fails")
    record = split_stack.wait_for_job(job_id, timeout_s=180)
    assert record.status == "failed"
    assert record.error["title"] == "Splitting the input failed"
    detail = record.error["detail"]
    assert f"part 2 of {PARTS} (points 10,000 to 20,000)" in detail, detail
    assert "the part reader blew up on purpose" in detail
    assert not record.results and "tiles" not in (record.tiling or {})
    logs = "".join((split_stack.logs / f"{n}.log").read_text() for n in split_stack.processes)
    assert f"split part sums-1 of job {job_id} failed (attempt 1)" in logs  # retried first
    time.sleep(3)  # the other parts and the chord's callback end; nothing is tiled
    final = split_stack.store().get(job_id)
    assert final.status == "failed" and not final.results
    storage = split_stack.storage()
    assert storage.list_keys(f"jobs/{job_id}") == [f"jobs/{job_id}/input.ply"]


def test_a_text_input_is_split_in_one_task(
    split_stack: Stack, hall: dict[str, Any], tmp_path: Path
) -> None:
    cloud = hall["cloud"]
    path = tmp_path / "hall.csv"  # text reads no ranges: the split stays one task
    write_point_cloud(path, PointCloud(cloud.xyz, cloud.rgb, {}), None)
    job_id = submit_as(split_stack, path, "xyz")
    record = split_stack.wait_for_job(job_id, timeout_s=240)
    assert record.status == "succeeded", record.error
    assert "split_parts" not in record.tiling and record.tiling["tiles"] >= 4


def submit_as(stack: Stack, path: Path, fmt: str, points: int = N_POINTS, **params: Any) -> str:
    """Submit `path` (format `fmt`, declaring `points`, no ground truth) as a region-growing
    job with `params` (units, voxel_size); returns its id."""
    store, storage = stack.store(), stack.storage()
    job_id = new_job_id()
    key = f"jobs/{job_id}/input{path.suffix}"
    storage.put_file(key, path)
    summary = {
        "key": key,
        "filename": path.name,
        "format": fmt,
        "points": points,
        "bytes": path.stat().st_size,
    }
    job_params = {"method": "region-growing", "seed": 0, "options": {}, "webhook_url": None}
    store.create(
        new_record("tests", store.ttl, id=job_id, input=summary, params=job_params | params)
    )
    stack.celery.send_task(
        SEGMENT_TASK, args=[job_id], queue=SEGMENT_QUEUE, task_id=job_id, ignore_result=True
    )
    return job_id
