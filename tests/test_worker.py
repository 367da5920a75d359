"""The Celery worker against a real Redis and a real `regiontx worker` process.

Jobs are created here directly in the job store and storage (what the API does at submit
time) and sent by task name, so these tests check the worker alone: outputs, metrics,
progress, cancellation, the attempt counter, time limits, webhooks and the expiry sweep.
"""

from __future__ import annotations

import contextlib
import http.server
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from datetime import timedelta
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
from stack import (
    MAX_ATTEMPTS,
    REPO,
    WEBHOOK_SECRET,
    Stack,
    start_stack,
    stop_process,
    wait_until,
)

from model.data.synthetic import generate_scene
from model.eval.metrics import evaluate
from model.io import PointCloud, read_point_cloud, write_point_cloud
from service.jobs import UploadStore, isoformat, new_job_id, new_record, utcnow
from service.records import JobRecord
from worker import webhooks
from worker.queues import SEGMENT_QUEUE, SEGMENT_TASK, SWEEP_TASK

N_POINTS = 3000


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A small synthetic room as a binary PLY (with an `instance` field) and a GT .npy."""
    root = tmp_path_factory.mktemp("scene")
    scene = generate_scene("room", N_POINTS, seed=1)
    cloud = PointCloud(scene.xyz, scene.rgb)
    ply = root / "room.ply"
    write_point_cloud(ply, cloud, scene.instances.astype(np.int32))
    gt = root / "gt.npy"
    np.save(gt, scene.instances)
    return {"ply": ply, "gt": gt, "instances": scene.instances, "xyz": scene.xyz}


def submit_direct(
    stack: Stack,
    path: Path,
    fmt: str,
    *,
    method: str = "region-growing",
    options: dict[str, Any] | None = None,
    gt_path: Path | None = None,
    gt_field: str | None = None,
    webhook_url: str | None = None,
    send: bool = True,
    **task_options: Any,
) -> str:
    """Create a queued job for `path` the way the API does and enqueue it; returns its id."""
    store, storage = stack.store(), stack.storage()
    job_id = new_job_id()
    key = f"jobs/{job_id}/input.{fmt}"
    storage.put_file(key, path)
    summary: dict[str, Any] = {
        "key": key,
        "filename": path.name,
        "format": fmt,
        "points": N_POINTS,
        "bytes": path.stat().st_size,
    }
    if gt_path is not None:
        summary["ground_truth_key"] = f"jobs/{job_id}/ground_truth.npy"
        storage.put_file(summary["ground_truth_key"], gt_path)
    if gt_field is not None:
        summary["ground_truth_field"] = gt_field
    params = {
        "method": method,
        "voxel_size": None,
        "min_region_points": 8,
        "device": None,
        "seed": 0,
        "options": options or {},
        "webhook_url": webhook_url,
    }
    store.create(new_record("tests", store.ttl, id=job_id, input=summary, params=params))
    if send:
        enqueue(stack, job_id, **task_options)
    return job_id


def enqueue(stack: Stack, job_id: str, **task_options: Any) -> None:
    """Send the segment task of `job_id` the way service/queue.py does."""
    stack.celery.send_task(
        SEGMENT_TASK,
        args=[job_id],
        queue=SEGMENT_QUEUE,
        task_id=job_id,
        ignore_result=True,
        **task_options,
    )


def test_job_succeeds_with_every_output_and_metrics(
    worker_stack: Stack, scene_files: dict[str, Any], tmp_path: Path
) -> None:
    job_id = submit_direct(worker_stack, scene_files["ply"], "ply", gt_path=scene_files["gt"])
    record = worker_stack.wait_for_job(job_id)
    assert record.status == "succeeded", record.error
    assert record.progress == 1.0 and record.stage == "done"
    assert record.attempts == 1
    assert record.started_at and record.finished_at
    assert record.points == N_POINTS
    storage = worker_stack.storage()
    assert set(record.results) == {
        "labels_npy",
        *(f"result_{fmt}" for fmt in ("ply", "las", "laz", "json", "geojson", "csv")),
        "display",
        "preview_top",
        "preview_perspective",
    }
    with storage.local_path(record.results["labels_npy"]) as path:
        labels = np.load(path)
    assert labels.dtype == np.int32 and labels.shape == (N_POINTS,)
    assert labels.min() == 0 and record.instances == len(np.unique(labels)) > 1
    with storage.local_path(record.results["result_json"]) as path:
        records = json.loads(path.read_text())["instances"]
    assert [r["points"] for r in records] == np.bincount(labels).tolist()
    assert record.instances_summary["count"] == record.instances
    for fmt in ("ply", "las", "laz"):
        with storage.local_path(record.results[f"result_{fmt}"]) as path:
            result = read_point_cloud(path)
        assert len(result) == N_POINTS
        np.testing.assert_array_equal(result.fields["instance"], labels)
        np.testing.assert_allclose(result.xyz, scene_files["xyz"], atol=1e-3)
    metrics = record.metrics
    for name in ("ari", "ami", "nmi", "precision", "recall", "miou"):
        assert 0.0 <= metrics[name] <= 1.0, name
    expected = evaluate(labels, scene_files["instances"])
    for name in ("ari", "ami", "nmi", "precision", "recall", "miou"):
        assert metrics[name] == pytest.approx(expected[name]), name
    assert metrics["ari"] > 0.1  # far from a random labelling
    assert metrics["instances"] == record.instances
    assert metrics["instance_size"]["max"] >= metrics["instance_size"]["min"] >= 1
    assert metrics["method"] == "region-growing"


def test_ground_truth_from_a_field_and_non_finite_points(
    worker_stack: Stack, scene_files: dict[str, Any], tmp_path: Path
) -> None:
    cloud = read_point_cloud(scene_files["ply"])
    cloud.xyz[:10] = np.nan
    path = tmp_path / "holes.ply"
    write_point_cloud(path, PointCloud(cloud.xyz, cloud.rgb), cloud.fields["instance"])
    job_id = submit_direct(worker_stack, path, "ply", gt_field="instance")
    record = worker_stack.wait_for_job(job_id)
    assert record.status == "succeeded", record.error
    with worker_stack.storage().local_path(record.results["labels_npy"]) as labels_path:
        labels = np.load(labels_path)
    assert (labels[:10] == -1).all() and (labels[10:] >= 0).all()
    assert record.metrics["unlabelled_points"] == 10
    assert "ari" in record.metrics


@pytest.mark.parametrize(
    ("method", "slug", "needle"),
    [
        ("test-error", "segmentation-failed", "blew up on purpose"),
        ("no-such-method", "unknown-method", "no-such-method"),
    ],
)
def test_failures_inside_the_job_end_failed_with_a_readable_error(
    worker_stack: Stack, scene_files: dict[str, Any], method: str, slug: str, needle: str
) -> None:
    job_id = submit_direct(worker_stack, scene_files["ply"], "ply", method=method)
    record = worker_stack.wait_for_job(job_id)
    assert record.status == "failed"
    assert record.error["type"].endswith(slug)
    assert needle in record.error["detail"]
    assert record.results == {} and record.finished_at


def test_unreadable_input_fails_as_invalid_input(worker_stack: Stack, tmp_path: Path) -> None:
    path = tmp_path / "lying.ply"
    header = "ply\nformat binary_little_endian 1.0\nelement vertex 1000\n"
    header += "property float x\nproperty float y\nproperty float z\nend_header\n"
    path.write_bytes(header.encode() + b"\x00" * 120)  # 10 points' worth, header says 1000
    record = worker_stack.wait_for_job(submit_direct(worker_stack, path, "ply"))
    assert record.status == "failed"
    assert record.error["type"].endswith("invalid-input"), record.error
    detail = record.error["detail"]
    assert detail.startswith("lying.ply"), detail  # the client's name, not the stored file
    data_dir = str(Path(worker_stack.env["REGIONTX_DATA_DIR"]).resolve())
    assert data_dir not in detail and "jobs/" not in detail and "input.ply" not in detail


def test_garbage_las_vlr_count_fails_as_invalid_input_at_once(
    worker_stack: Stack, scene_files: dict[str, Any], tmp_path: Path
) -> None:
    source, path = tmp_path / "room.las", tmp_path / "vlrs.las"
    write_point_cloud(source, PointCloud(scene_files["xyz"]), scene_files["instances"])
    data = bytearray(source.read_bytes())
    data[100:104] = (0xFFFFFF00).to_bytes(4, "little")  # the header's VLR count
    path.write_bytes(bytes(data))
    started = time.monotonic()
    record = worker_stack.wait_for_job(submit_direct(worker_stack, path, "las"), timeout_s=30)
    assert record.status == "failed"
    assert record.error["type"].endswith("invalid-input"), record.error
    assert "VLR" in record.error["detail"]
    assert time.monotonic() - started < 30


def test_read_time_limit_interrupts_a_slow_read() -> None:
    from worker.finish import error_for_exception
    from worker.read_limit import ReadTimeLimitError, read_time_limit

    started = time.monotonic()
    with pytest.raises(ReadTimeLimitError) as caught, read_time_limit(0.2) as armed:
        assert armed
        while time.monotonic() - started < 10:  # a reader looping in Python
            pass
    assert time.monotonic() - started < 5
    assert error_for_exception(caught.value)["type"].endswith("invalid-input")
    with read_time_limit(0.2):
        pass
    time.sleep(0.3)  # disarmed on exit: no stray alarm


def test_canceled_queued_job_never_starts(worker_stack: Stack, scene_files: dict[str, Any]) -> None:
    store = worker_stack.store()
    canceled = submit_direct(worker_stack, scene_files["ply"], "ply", send=False)
    assert store.request_cancel(canceled).status == "canceled"
    # Cancel requested but the record still says queued (the API died between the two).
    flagged = submit_direct(worker_stack, scene_files["ply"], "ply", send=False)
    store.update(flagged, cancel_requested=True)
    enqueue(worker_stack, canceled)
    enqueue(worker_stack, flagged)
    after = submit_direct(worker_stack, scene_files["ply"], "ply")
    assert worker_stack.wait_for_job(after).status == "succeeded"  # one worker: FIFO
    for job_id in (canceled, flagged):
        record = worker_stack.wait_for_job(job_id)
        assert record.status == "canceled"
        assert record.attempts == 0 and record.started_at is None
        assert record.results == {}
        assert worker_stack.storage().list_keys(f"jobs/{job_id}") == [f"jobs/{job_id}/input.ply"]


def test_running_job_stops_at_the_next_step_when_canceled(
    worker_stack: Stack, scene_files: dict[str, Any]
) -> None:
    options = {"seconds": 30.0, "steps": 300}
    job_id = submit_direct(
        worker_stack, scene_files["ply"], "ply", method="test-slow", options=options
    )
    store = worker_stack.store()
    running = worker_stack.wait_for_job(job_id, statuses=frozenset({"running"}))
    assert running.attempts == 1

    def segmenting() -> JobRecord | None:
        record = store.get(job_id)
        return record if record and record.stage == "segmenting" else None

    moving = wait_until(segmenting, 30, "the job to report segmentation progress")
    assert 0.05 <= moving.progress < 0.9
    asked = time.monotonic()
    assert store.request_cancel(job_id).cancel_requested is True
    record = worker_stack.wait_for_job(job_id, timeout_s=10)
    assert record.status == "canceled"
    assert time.monotonic() - asked < 5  # well before the 30 s the method would take
    assert record.results == {} and record.finished_at


def test_job_that_kills_its_worker_fails_after_max_attempts(
    worker_stack: Stack, scene_files: dict[str, Any]
) -> None:
    job_id = submit_direct(worker_stack, scene_files["ply"], "ply", method="test-crash")
    record = worker_stack.wait_for_job(job_id, timeout_s=90)
    assert record.status == "failed"
    assert record.error["type"].endswith("worker-lost")
    assert record.attempts == MAX_ATTEMPTS
    assert f"REGIONTX_MAX_ATTEMPTS={MAX_ATTEMPTS}" in record.error["detail"]
    # The worker replaced its dead pool process and still runs jobs.
    after = submit_direct(worker_stack, scene_files["ply"], "ply")
    assert worker_stack.wait_for_job(after).status == "succeeded"


def test_soft_time_limit_fails_the_job(worker_stack: Stack, scene_files: dict[str, Any]) -> None:
    job_id = submit_direct(
        worker_stack,
        scene_files["ply"],
        "ply",
        method="test-slow",
        options={"seconds": 30.0, "steps": 30},
        soft_time_limit=1,
        time_limit=20,
    )
    record = worker_stack.wait_for_job(job_id, timeout_s=30)
    assert record.status == "failed"
    assert record.error["type"].endswith("time-limit"), record.error


def test_hard_time_limit_fails_the_job_instead_of_leaving_it_running(
    worker_stack: Stack, scene_files: dict[str, Any]
) -> None:
    job_id = submit_direct(
        worker_stack,
        scene_files["ply"],
        "ply",
        method="test-hang",
        soft_time_limit=1,
        time_limit=3,
    )
    record = worker_stack.wait_for_job(job_id, timeout_s=30)
    assert record.status == "failed"
    assert record.error["type"].endswith("time-limit"), record.error
    assert record.attempts == 1  # a time-limit kill is final, not redelivered
    after = submit_direct(worker_stack, scene_files["ply"], "ply")
    assert worker_stack.wait_for_job(after).status == "succeeded"


class _Receiver(http.server.BaseHTTPRequestHandler):
    """Webhook receiver: answers 500 to the first POST, 200 afterwards; records them all."""

    deliveries: ClassVar[list[tuple[dict[str, str], bytes]]] = []

    def do_POST(self) -> None:
        body = self.rfile.read(int(self.headers["Content-Length"]))
        self.deliveries.append((dict(self.headers.items()), body))
        self.send_response(500 if len(self.deliveries) == 1 else 200)
        self.send_header("Content-Length", "0")
        self.end_headers()

    def log_message(self, *args: Any) -> None:
        return


def test_webhook_is_signed_and_retried_until_delivered(
    worker_stack: Stack, scene_files: dict[str, Any]
) -> None:
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Receiver)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_address[1]}/hook"
    try:
        job_id = submit_direct(worker_stack, scene_files["ply"], "ply", webhook_url=url)
        assert worker_stack.wait_for_job(job_id).status == "succeeded"
        wait_until(lambda: len(_Receiver.deliveries) >= 2, 30, "the retried webhook")
    finally:
        server.shutdown()
    (first_headers, _), (headers, body) = _Receiver.deliveries[:2]
    assert first_headers[webhooks.DELIVERY_HEADER] == headers[webhooks.DELIVERY_HEADER]
    assert headers[webhooks.EVENT_HEADER] == "job.succeeded"
    timestamp = headers[webhooks.TIMESTAMP_HEADER]
    signature = headers[webhooks.SIGNATURE_HEADER]
    assert webhooks.verify_signature(WEBHOOK_SECRET, timestamp, body, signature)
    assert not webhooks.verify_signature("another-secret", timestamp, body, signature)
    assert not webhooks.verify_signature(WEBHOOK_SECRET, timestamp, body + b" ", signature)
    payload = json.loads(body)
    assert payload["id"] == job_id and payload["status"] == "succeeded"
    assert "owner" not in payload and "results" not in payload  # the public job view


class _SilentReceiver:
    """A TCP listener that accepts webhook connections and never answers them."""

    def __init__(self) -> None:
        self.listener = socket.create_server(("127.0.0.1", 0), backlog=16)
        self.port = int(self.listener.getsockname()[1])
        self.accepted: list[tuple[float, socket.socket]] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        with contextlib.suppress(OSError):
            while True:
                conn, _ = self.listener.accept()
                self.accepted.append((time.monotonic(), conn))

    def close(self) -> None:
        self.listener.close()
        for _, conn in self.accepted:
            conn.close()


def test_hanging_webhooks_never_delay_a_segmentation(
    worker_stack: Stack, scene_files: dict[str, Any]
) -> None:
    """Three hooks to a receiver that never answers are in flight (each waits up to the 10 s
    delivery timeout) while a job submitted behind them runs: it finishes promptly, since
    deliveries run in the webhook worker, not in the segmentation worker's pool process."""
    receiver = _SilentReceiver()
    url = f"http://127.0.0.1:{receiver.port}/hook"
    try:
        hooked = [
            submit_direct(worker_stack, scene_files["ply"], "ply", webhook_url=url)
            for _ in range(3)
        ]
        for job_id in hooked:
            assert worker_stack.wait_for_job(job_id).status == "succeeded"
        wait_until(lambda: len(receiver.accepted) >= 3, 8, "three hanging webhook deliveries")
        started = time.monotonic()
        behind = submit_direct(worker_stack, scene_files["ply"], "ply")
        assert worker_stack.wait_for_job(behind, timeout_s=30).status == "succeeded"
        finished = time.monotonic()
        assert finished - started < 8.0, f"the job took {finished - started:.1f} s"
        first_accept = receiver.accepted[0][0]
        assert finished - first_accept < 10.0  # worker.tasks.WEBHOOK_TIMEOUT_S: still hanging
    finally:
        receiver.close()


def test_expiry_sweep_removes_expired_jobs_and_uploads(
    worker_stack: Stack, scene_files: dict[str, Any]
) -> None:
    store, storage = worker_stack.store(), worker_stack.storage()
    expired = submit_direct(worker_stack, scene_files["ply"], "ply", send=False)
    kept = submit_direct(worker_stack, scene_files["ply"], "ply", send=False)
    past = isoformat(utcnow() - timedelta(seconds=5))
    store.update(expired, status="canceled", expires_at=past)
    uploads = UploadStore(store.redis, store.ttl)
    upload = uploads.create("tests", "uploads/u1/room.ply", "room.ply", 10, upload_id="u1")
    storage.put_file(upload["key"], scene_files["ply"])
    store.redis.zadd("regiontx:uploads:expiry", {"u1": time.time() - 5})
    removed = worker_stack.celery.send_task(SWEEP_TASK).get(timeout=30)
    assert removed["jobs"] >= 1 and removed["uploads"] >= 1
    assert store.get(expired) is None and storage.list_keys(f"jobs/{expired}") == []
    assert uploads.get("u1") is None and storage.list_keys("uploads/u1") == []
    assert store.get(kept) is not None and storage.exists(f"jobs/{kept}/input.ply")


def test_leftovers_of_killed_processes_are_removed_from_tmp(
    worker_stack: Stack, scene_files: dict[str, Any]
) -> None:
    """What a worker SIGKILLed while writing leaves (`tmp/job-<id>-*`) goes when the job
    reruns; the sweep removes those of final or deleted jobs and spools older than a day."""
    tmp = Path(worker_stack.env["REGIONTX_DATA_DIR"]) / "tmp"
    tmp.mkdir(parents=True, exist_ok=True)
    rerun = submit_direct(worker_stack, scene_files["ply"], "ply", send=False)
    interrupted = tmp / f"job-{rerun}-killed"
    (interrupted / "half").mkdir(parents=True)
    (interrupted / "half" / "result.laz").write_bytes(b"")  # empty: killed mid-write
    enqueue(worker_stack, rerun)
    assert worker_stack.wait_for_job(rerun).status == "succeeded"
    assert not interrupted.exists()

    gone_job = tmp / f"job-{'f' * 32}-left"  # its job no longer exists
    waiting = submit_direct(worker_stack, scene_files["ply"], "ply", send=False)
    live_job = tmp / f"job-{waiting}-running"  # a queued job: kept
    old_spool, new_spool = tmp / "form-old", tmp / "upload-new"
    for path in (gone_job, live_job, old_spool, new_spool):
        path.mkdir()
    day_ago = time.time() - 25 * 3600
    os.utime(old_spool, (day_ago, day_ago))
    removed = worker_stack.celery.send_task(SWEEP_TASK).get(timeout=30)
    assert removed["tmp"] >= 2
    assert not gone_job.exists() and not old_spool.exists()
    assert live_job.exists() and new_spool.exists()
    worker_stack.store().request_cancel(waiting)
    worker_stack.celery.send_task(SWEEP_TASK).get(timeout=30)
    assert not live_job.exists()  # final now
    new_spool.rmdir()


def test_worker_modules_do_not_import_torch() -> None:
    code = (
        "import sys, worker.celery_app, worker.tasks, worker.main; "
        "print('torch' in sys.modules, 'model.growth.grow' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True
    )
    assert out.stdout.split() == ["False", "False"]


def test_worker_command_without_redis_url_says_why() -> None:
    env = {k: v for k, v in os.environ.items() if k != "REDIS_URL"}
    out = subprocess.run(
        [sys.executable, "-m", "service.cli", "worker"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert "REDIS_URL is not set" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.skipif(
    not (REPO / "model" / "weights" / "region-transformer.pt").exists(),
    reason="model/weights/region-transformer.pt not trained yet",
)
def test_region_transformer_job(worker_stack: Stack, scene_files: dict[str, Any]) -> None:
    job_id = submit_direct(
        worker_stack,
        scene_files["ply"],
        "ply",
        method="region-transformer",
        gt_path=scene_files["gt"],
    )
    record = worker_stack.wait_for_job(job_id, timeout_s=300)
    assert record.status == "succeeded", record.error
    assert record.instances > 1 and record.metrics["ari"] > 0.0
    # Options of the unit method travel with the job; a bad one fails it with its message.
    finer = {"unit.normal_threshold": 0.995}
    bad = {"unit.normal_threshold": "steep"}
    ok_id, bad_id = (
        submit_direct(
            worker_stack, scene_files["ply"], "ply", method="region-transformer", options=o
        )
        for o in (finer, bad)
    )
    ok = worker_stack.wait_for_job(ok_id, timeout_s=300)
    assert ok.status == "succeeded", ok.error
    failed = worker_stack.wait_for_job(bad_id, timeout_s=300)
    assert failed.status == "failed"
    assert "normal_threshold" in str(failed.error) and "steep" in str(failed.error)


def test_weights_are_loaded_once_per_process_and_reloaded_when_retrained(
    tmp_path: Path,
) -> None:
    from model.nn.network import build_network, load_weights_cached, save_weights

    path = tmp_path / "rt.pt"
    net = build_network("region-transformer", "small")
    save_weights(path, net, {})
    first, meta = load_weights_cached(path, "cpu", "region-transformer")
    again, _ = load_weights_cached(path, "cpu", "region-transformer")
    assert again is first and meta["arch"] == "region-transformer"
    os.utime(path, ns=(time.time_ns(), time.time_ns() + 1_000_000_000))  # "retrained"
    reloaded, _ = load_weights_cached(path, "cpu", "region-transformer")
    assert reloaded is not first


class _OkReceiver(http.server.BaseHTTPRequestHandler):
    """Webhook receiver that accepts everything and records it."""

    deliveries: ClassVar[list[tuple[dict[str, str], bytes]]] = []

    def do_POST(self) -> None:
        body = self.rfile.read(int(self.headers["Content-Length"]))
        self.deliveries.append((dict(self.headers.items()), body))
        self.send_response(200)
        self.send_header("Content-Length", "0")
        self.end_headers()

    def log_message(self, *args: Any) -> None:
        return


def test_job_canceled_while_queued_still_gets_its_webhook_once(
    worker_stack: Stack, scene_files: dict[str, Any]
) -> None:
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _OkReceiver)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_address[1]}/hook"
    try:
        job_id = submit_direct(worker_stack, scene_files["ply"], "ply", webhook_url=url, send=False)
        worker_stack.store().request_cancel(job_id)
        enqueue(worker_stack, job_id)
        enqueue(worker_stack, job_id)  # a duplicate delivery must not announce it twice
        after = submit_direct(worker_stack, scene_files["ply"], "ply")
        assert worker_stack.wait_for_job(after).status == "succeeded"
        wait_until(lambda: _OkReceiver.deliveries, 30, "the canceled job's webhook")
        time.sleep(1.0)
    finally:
        server.shutdown()
    assert len(_OkReceiver.deliveries) == 1
    headers, body = _OkReceiver.deliveries[0]
    assert headers[webhooks.EVENT_HEADER] == "job.canceled"
    assert json.loads(body)["id"] == job_id


def test_job_deleted_while_running_stops_and_leaves_no_files(
    worker_stack: Stack, scene_files: dict[str, Any]
) -> None:
    store, storage = worker_stack.store(), worker_stack.storage()
    options = {"seconds": 30.0, "steps": 300}
    job_id = submit_direct(
        worker_stack, scene_files["ply"], "ply", method="test-slow", options=options
    )
    worker_stack.wait_for_job(job_id, statuses=frozenset({"running"}))
    store.delete(job_id)  # what DELETE /v1/jobs/{id} does
    storage.delete_prefix(f"jobs/{job_id}")
    after = submit_direct(worker_stack, scene_files["ply"], "ply")
    # The slow job would hold the only worker for 30 s; it stops at its next step instead.
    assert worker_stack.wait_for_job(after, timeout_s=15).status == "succeeded"
    assert store.get(job_id) is None and storage.list_keys(f"jobs/{job_id}") == []


def test_device_pinning_and_worker_command_line(tmp_path: Path) -> None:
    import argparse

    from worker.main import celery_argv, configure_parser, device_environment

    assert device_environment("cuda:3") == {"CUDA_VISIBLE_DEVICES": "3", "REGIONTX_DEVICE": "cuda"}
    assert device_environment("cpu") == {"REGIONTX_DEVICE": "cpu"}
    parser = argparse.ArgumentParser()
    configure_parser(parser)
    args = parser.parse_args(["--beat", "--name", "gpu0@%h"])
    argv = celery_argv(args, 1, tmp_path)
    assert argv[:2] == ["worker", "-Q"] and argv[2] == "segment,maintenance"
    assert argv[argv.index("--pool") + 1] == "prefork" and argv[argv.index("-c") + 1] == "1"
    assert argv[argv.index("-s") + 1] == str(tmp_path / "celerybeat-schedule") and "-B" in argv


def test_webhook_backoff_and_instance_statistics() -> None:
    from worker.finish import instance_statistics

    delays = [webhooks.backoff_delay(attempt, 1.0, 10.0) for attempt in range(6)]
    assert delays == [1.0, 2.0, 4.0, 8.0, 10.0, 10.0]
    stats = instance_statistics(np.array([0, 0, 0, 2, 2, -1], dtype=np.int32))
    assert stats["instances"] == 2 and stats["unlabelled_points"] == 1
    assert stats["instance_size"] == {"min": 2, "median": 2.5, "mean": 2.5, "max": 3}
    with pytest.raises(webhooks.WebhookUrlError):
        webhooks.post_once("ftp://example.org/hook", {}, "job.succeeded", None, "d")


def test_celery_app_is_configured_not_to_lose_jobs() -> None:
    from service.settings import Settings
    from worker.celery_app import make_celery

    settings = Settings(
        REDIS_URL="unix:///tmp/r.sock",
        task_time_limit=100,
        task_soft_time_limit=90,
        visibility_timeout=200,
    )
    conf = make_celery(settings).conf
    assert conf.broker_url == "redis+socket:///tmp/r.sock"
    assert conf.task_acks_late and conf.task_reject_on_worker_lost
    assert conf.worker_prefetch_multiplier == 1
    assert conf.broker_transport_options["visibility_timeout"] == 200
    assert conf.result_backend_transport_options["visibility_timeout"] == 200
    assert (conf.task_soft_time_limit, conf.task_time_limit) == (90, 100)
    assert conf.task_routes["regiontx.segment"]["queue"] == "segment"
    assert conf.beat_schedule["sweep-expired-results"]["task"] == "regiontx.sweep_expired"


def test_worker_error_types_match_the_api_problem_types() -> None:
    from service.problems import problem_type
    from worker.finish import error_info

    assert error_info("time-limit", "t", "d")["type"] == problem_type("time-limit")


def _child_pids(pid: int) -> list[int]:
    children = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(stat[1]) == pid:
                children.append(int(entry.name))
    return children


def _maps_torch(pid: int) -> bool:
    return "libtorch" in Path(f"/proc/{pid}/maps").read_text()


def test_torch_loads_in_the_pool_process_never_in_the_worker_parent(
    worker_stack: Stack, scene_files: dict[str, Any], tmp_path: Path
) -> None:
    missing = tmp_path / "missing.pt"
    job_id = submit_direct(
        worker_stack,
        scene_files["ply"],
        "ply",
        method="region-transformer",
        options={"weights": str(missing)},
    )
    record = worker_stack.wait_for_job(job_id, timeout_s=120)
    assert record.status == "failed"
    assert "weights file not found" in record.error["detail"]  # torch code ran, then failed
    parent = worker_stack.processes["worker0"].pid
    pool = _child_pids(parent)
    assert pool, "the prefork worker has no pool process"
    assert any(_maps_torch(pid) for pid in pool)
    assert not _maps_torch(parent)  # CUDA cannot have been initialised before fork


def test_cold_shutdown_puts_the_running_job_back_on_its_queue(
    worker_stack: Stack, scene_files: dict[str, Any]
) -> None:
    # A worker of its own on a queue of its own, so the session worker stays out of it.
    worker_stack.start_worker("cold-a", queues="cold")
    job_id = submit_direct(
        worker_stack,
        scene_files["ply"],
        "ply",
        method="test-slow",
        options={"seconds": 30.0, "steps": 300},
        send=False,
    )
    worker_stack.celery.send_task(SEGMENT_TASK, args=[job_id], queue="cold", task_id=job_id)
    worker_stack.wait_for_job(job_id, statuses=frozenset({"running"}))
    cold = worker_stack.processes.pop("cold-a")
    cold.send_signal(signal.SIGQUIT)  # what `docker stop` sends with REMAP_SIGTERM=SIGQUIT
    assert cold.wait(timeout=30) == 0
    redis_client = worker_stack.redis()
    assert redis_client.llen("cold") == 1
    # (the webhook worker may hold retries of other tests' webhooks unacknowledged)
    held = [json.loads(raw)[0]["headers"]["id"] for raw in redis_client.hvals("unacked")]
    assert job_id not in held
    store = worker_stack.store()  # make the rerun quick
    store.update(job_id, params={**store.get(job_id).params, "options": {"seconds": 0.5}})
    worker_stack.start_worker("cold-b", queues="cold")
    record = worker_stack.wait_for_job(job_id, timeout_s=60)
    assert record.status == "succeeded" and record.attempts == 2
    stop_process(worker_stack.processes.pop("cold-b"))


def test_beat_runs_the_expiry_sweep_on_its_schedule(
    tmp_path_factory: pytest.TempPathFactory, scene_files: dict[str, Any]
) -> None:
    # A stack of its own: a one-second sweep would race the other tests' expiry checks.
    stack = start_stack(tmp_path_factory.mktemp("beat"), workers=0, api=False)
    try:
        expired = submit_direct(stack, scene_files["ply"], "ply", send=False)
        past = isoformat(utcnow() - timedelta(seconds=5))
        stack.store().update(expired, status="canceled", expires_at=past)
        stack.start_worker(
            "beat", queues="maintenance", beat=True, extra_env={"REGIONTX_SWEEP_INTERVAL": "1"}
        )
        wait_until(lambda: stack.store().get(expired) is None, 30, "beat's sweep")
        assert stack.storage().list_keys(f"jobs/{expired}") == []
    finally:
        stack.stop()
