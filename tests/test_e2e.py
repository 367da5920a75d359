"""The whole service through HTTP: real uvicorn, real Redis, real Celery worker processes.

Every input format through a multipart submit, a streamed upload, every label and result
format, metrics with ground truth from a file and from a field, cancel of queued and running
jobs, idempotency, auth isolation between two keys, a signed webhook, S3 storage against a
moto server, `regiontx serve` and `regiontx demo` as the user runs them.
"""

from __future__ import annotations

import contextlib
import http.server
import io
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any, ClassVar

import httpx
import numpy as np
import pytest
from stack import (
    API_KEYS,
    REPO,
    WEBHOOK_SECRET,
    Stack,
    start_stack,
    wait_until,
    write_every_format,
)

import model.io as mio
from model.data.synthetic import generate_scene
from model.eval.metrics import evaluate
from model.results.display import decode_sample
from service.client import ClientError, RegionTxClient
from worker import webhooks

N_POINTS = 2500
FORMATS = ("ply", "las", "laz", "pcd", "xyz", "npy", "npz", "e57")


@pytest.fixture(scope="module")
def scene() -> Any:
    """A small synthetic room (with per-point instance ids)."""
    return generate_scene("room", N_POINTS, seed=5)


@pytest.fixture(scope="module")
def files(scene: Any, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One input file per readable format, a ground-truth .npy and a PLY with an id field."""
    return write_every_format(scene, tmp_path_factory.mktemp("inputs"))


@pytest.fixture
def alice(service_stack: Stack) -> Iterator[RegionTxClient]:
    """A client of the session stack's API with alice's key."""
    with RegionTxClient(service_stack.api_url or "", api_key=API_KEYS["alice"]) as client:
        yield client


@pytest.fixture
def bob(service_stack: Stack) -> Iterator[RegionTxClient]:
    """A client of the session stack's API with bob's key."""
    with RegionTxClient(service_stack.api_url or "", api_key=API_KEYS["bob"]) as client:
        yield client


def _labels(client: RegionTxClient, job_id: str, tmp_path: Path, fmt: str = "npy") -> np.ndarray:
    path = client.download_labels(job_id, tmp_path / f"{job_id}.{fmt}")
    if fmt == "npy":
        return np.load(path)
    if fmt == "json":
        data = json.loads(path.read_text())
        return np.asarray(data["labels"] if isinstance(data, dict) else data, dtype=np.int64)
    rows = path.read_text().splitlines()
    if rows and not rows[0].split(",")[-1].strip().lstrip("-").isdigit():
        rows = rows[1:]  # a header line
    return np.asarray([int(row.split(",")[-1]) for row in rows], dtype=np.int64)


def test_a_job_in_millimetres_gets_the_labels_of_the_same_scan_in_metres(
    alice: RegionTxClient, scene: Any, files: dict[str, Path], tmp_path: Path
) -> None:
    # Stored as scanners store them (float32), the coordinates and their copy in mm give
    # identical labels; float64 copies of a generated scene's exact planes need not (a
    # relative change of 1e-15 flips points across voxel boundaries: ARI 0.997).
    xyz = scene.xyz.astype(np.float32).astype(np.float64)
    m, mm = tmp_path / "scene-m.ply", tmp_path / "scene-mm.ply"
    mio.write_point_cloud(m, mio.PointCloud(xyz, scene.rgb), None)
    mio.write_point_cloud(mm, mio.PointCloud(xyz * 1000.0, scene.rgb), None)
    metres = alice.submit(m, method="region-growing", ground_truth=files["gt"])
    jobs = {
        units: alice.submit(
            mm, method="region-growing", params={"units": units}, ground_truth=files["gt"]
        )
        for units in ("auto", "mm")
    }
    expected = _labels(alice, alice.wait(metres["id"], timeout_s=120)["id"], tmp_path)
    for units, job in jobs.items():
        assert job["params"]["units"] == units
        job = alice.wait(job["id"], timeout_s=120)
        assert job["status"] == "succeeded", job["error"]
        stats = alice.metrics(job["id"])["stats"]
        assert stats["units"] == "mm" and stats["unit_factor"] == 0.001
        assert stats["units_source"] == ("spacing" if units == "auto" else "given")
        np.testing.assert_array_equal(_labels(alice, job["id"], tmp_path), expected)


@pytest.mark.parametrize("fmt", FORMATS)
def test_lifecycle_of_every_input_format(
    alice: RegionTxClient, files: dict[str, Path], tmp_path: Path, fmt: str
) -> None:
    job = alice.submit(files[fmt], method="region-growing")
    assert job["status"] in ("queued", "running", "succeeded")
    assert job["input"]["format"] == fmt and job["input"]["points"] == N_POINTS
    job = alice.wait(job["id"], timeout_s=120)
    assert job["status"] == "succeeded", job["error"]
    assert job["progress"] == 1.0 and job["stage"] == "done"
    assert job["points"] == N_POINTS and job["instances"] > 1
    assert job["started_at"] <= job["finished_at"]
    labels = _labels(alice, job["id"], tmp_path)
    assert labels.dtype == np.int32 and labels.shape == (N_POINTS,)
    assert labels.min() == 0 and len(np.unique(labels)) == job["instances"]


def test_streamed_upload_with_every_download_and_metrics(
    service_stack: Stack, alice: RegionTxClient, files: dict[str, Path], scene: Any, tmp_path: Path
) -> None:
    job = alice.submit(files["laz"], method="region-growing", ground_truth=files["gt"], stream=True)
    # While unfinished, the API says when to ask again.
    raw = httpx.get(
        f"{service_stack.api_url}/v1/jobs/{job['id']}",
        headers={"Authorization": f"Bearer {API_KEYS['alice']}"},
    )
    if raw.json()["status"] not in ("succeeded", "failed", "canceled"):
        assert int(raw.headers["Retry-After"]) >= 1
    job = alice.wait(job["id"], timeout_s=120)
    assert job["status"] == "succeeded", job["error"]
    labels = _labels(alice, job["id"], tmp_path, "npy")
    for fmt in ("json", "csv"):
        np.testing.assert_array_equal(_labels(alice, job["id"], tmp_path, fmt), labels)
    for fmt in ("ply", "las", "laz"):
        path = alice.download_result(job["id"], tmp_path / f"result.{fmt}")
        result = mio.read_point_cloud(path)
        np.testing.assert_array_equal(result.fields["instance"], labels)
        np.testing.assert_allclose(result.xyz, scene.xyz, atol=1e-3)
        assert result.rgb is not None
    metrics = alice.metrics(job["id"])
    expected = evaluate(labels, scene.instances)
    for name in ("ari", "ami", "nmi", "precision", "recall", "miou"):
        assert metrics[name] == pytest.approx(expected[name]), name
    assert metrics["instances"] == job["instances"]
    assert metrics["instance_size"]["min"] >= 1


def test_metrics_from_a_ground_truth_field(alice: RegionTxClient, files: dict[str, Path]) -> None:
    # region-growing: dbscan finds one cluster in a room this small (ARI 0, nothing to check)
    job = alice.submit(
        files["labelled_ply"], method="region-growing", ground_truth_field="instance"
    )
    job = alice.wait(job["id"], timeout_s=120)
    assert job["status"] == "succeeded", job["error"]
    metrics = alice.metrics(job["id"])
    assert 0.0 < metrics["ari"] <= 1.0 and metrics["instances_true"] > 1


def test_intensity_grey_job_colours_a_las_file_without_colour(
    alice: RegionTxClient, tmp_path: Path
) -> None:
    from test_intensity import COLOUR_TEST, halves_split, two_tone_plane

    cloud = two_tone_plane()
    path, gt = tmp_path / "plane.las", tmp_path / "halves.npy"
    mio.write_point_cloud(path, cloud, None)
    np.save(gt, np.where(cloud.xyz[:, 0] < 1002.0, 1, 2))
    params = {"voxel_size": COLOUR_TEST["voxel_size"], "intensity": "grey"}
    params["options"] = {"color_threshold": COLOUR_TEST["color_threshold"]}
    job = alice.submit(path, method="region-growing", params=params, ground_truth=gt)
    job = alice.wait(job["id"], timeout_s=120)
    assert job["status"] == "succeeded", job["error"]
    assert job["params"]["intensity"] == "grey" and job["input"]["has_rgb"] is False
    metrics = alice.metrics(job["id"])
    assert metrics["stats"]["intensity_as_grey"] is True and metrics["ari"] > 0.9
    assert halves_split(cloud, _labels(alice, job["id"], tmp_path))


def test_cancel_of_a_running_and_a_queued_job(
    alice: RegionTxClient, files: dict[str, Path]
) -> None:
    slow = {"options": {"seconds": 60.0, "steps": 600}}
    running = alice.submit(files["ply"], method="test-slow", params=slow)
    queued = alice.submit(files["ply"], method="region-growing")
    wait_until(lambda: alice.job(running["id"])["status"] == "running", 60, "the slow job to start")
    assert alice.job(queued["id"])["status"] == "queued"  # one worker, busy
    assert alice.cancel(queued["id"])["status"] == "canceled"
    asked = time.monotonic()
    answer = alice.cancel(running["id"])
    assert answer["status"] in ("running", "canceled") and answer["cancel_requested"]
    done = alice.wait(running["id"], timeout_s=20)
    assert done["status"] == "canceled" and time.monotonic() - asked < 10
    # The worker then takes the canceled job's message and drops it without running it.
    after = alice.wait(alice.submit(files["ply"], method="region-growing")["id"], timeout_s=60)
    assert after["status"] == "succeeded"
    never = alice.job(queued["id"])
    assert never["status"] == "canceled" and never["started_at"] is None
    assert never["attempts"] == 0
    with pytest.raises(ClientError) as err:
        alice.download_labels(queued["id"], Path(os.devnull))
    assert 400 <= err.value.status < 500


def test_failed_job_reports_a_readable_error(
    alice: RegionTxClient, files: dict[str, Path], tmp_path: Path
) -> None:
    job = alice.wait(alice.submit(files["ply"], method="test-error")["id"], timeout_s=60)
    assert job["status"] == "failed"
    assert job["error"]["type"] == "urn:regiontx:problem:segmentation-failed"
    assert "blew up on purpose" in job["error"]["detail"] and job["error"]["title"]
    with pytest.raises(ClientError) as err:
        alice.download_result(job["id"], tmp_path / "none.ply")
    assert 400 <= err.value.status < 500


def test_idempotent_submit_runs_once(
    service_stack: Stack, alice: RegionTxClient, files: dict[str, Path]
) -> None:
    key = uuid.uuid4().hex
    first = alice.submit(files["ply"], method="region-growing", idempotency_key=key)
    second = alice.submit(files["ply"], method="region-growing", idempotency_key=key)
    assert second["id"] == first["id"]
    done = alice.wait(first["id"], timeout_s=60)
    assert done["status"] == "succeeded" and done["attempts"] == 1
    ids = [job["id"] for job in alice.jobs()]
    assert ids.count(first["id"]) == 1


def test_jobs_are_invisible_to_another_key(
    alice: RegionTxClient, bob: RegionTxClient, files: dict[str, Path], tmp_path: Path
) -> None:
    job = alice.wait(alice.submit(files["ply"], method="region-growing")["id"], timeout_s=60)
    assert job["status"] == "succeeded"
    for call in (
        lambda: bob.job(job["id"]),
        lambda: bob.metrics(job["id"]),
        lambda: bob.cancel(job["id"]),
        lambda: bob.download_labels(job["id"], tmp_path / "x.npy"),
        lambda: bob.delete(job["id"]),
    ):
        with pytest.raises(ClientError) as err:
            call()
        assert err.value.status == 404
    assert job["id"] not in [j["id"] for j in bob.jobs()]
    assert alice.job(job["id"])["status"] == "succeeded"  # untouched by bob's attempts


class _Receiver(http.server.BaseHTTPRequestHandler):
    deliveries: ClassVar[list[tuple[dict[str, str], bytes]]] = []

    def do_POST(self) -> None:
        body = self.rfile.read(int(self.headers["Content-Length"]))
        self.deliveries.append((dict(self.headers.items()), body))
        self.send_response(204)
        self.end_headers()

    def log_message(self, *args: Any) -> None:
        return


def test_webhook_on_completion_is_signed(alice: RegionTxClient, files: dict[str, Path]) -> None:
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Receiver)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_address[1]}/done"
    try:
        job = alice.submit(files["ply"], method="region-growing", params={"webhook_url": url})
        job = alice.wait(job["id"], timeout_s=60)
        wait_until(lambda: _Receiver.deliveries, 30, "the webhook")
    finally:
        server.shutdown()
    headers, body = _Receiver.deliveries[0]
    assert webhooks.verify_signature(
        WEBHOOK_SECRET,
        headers[webhooks.TIMESTAMP_HEADER],
        body,
        headers[webhooks.SIGNATURE_HEADER],
    )
    payload = json.loads(body)
    assert payload["id"] == job["id"] and payload["status"] == "succeeded"
    assert payload["links"]["labels_npy"].endswith("format=npy")


# -- S3 storage ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def s3_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """A second stack (Redis, one worker, API) whose storage is a bucket on a moto server."""
    import boto3
    from moto.server import ThreadedMotoServer

    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    endpoint = f"http://{host}:{port}"
    aws = {
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_DEFAULT_REGION": "us-east-1",
    }
    boto3.client("s3", endpoint_url=endpoint, **_boto_args(aws)).create_bucket(Bucket="scans")
    stack = start_stack(
        tmp_path_factory.mktemp("s3stack"),
        workers=1,
        REGIONTX_STORAGE_URL="s3://scans/regiontx",
        REGIONTX_S3_ENDPOINT_URL=endpoint,
        **aws,
    )
    stack.s3_endpoint = endpoint  # type: ignore[attr-defined]
    yield stack
    stack.stop()
    server.stop()


def _boto_args(aws: dict[str, str]) -> dict[str, str]:
    return {
        "aws_access_key_id": aws["AWS_ACCESS_KEY_ID"],
        "aws_secret_access_key": aws["AWS_SECRET_ACCESS_KEY"],
        "region_name": aws["AWS_DEFAULT_REGION"],
    }


def test_lifecycle_on_s3_storage(
    s3_stack: Stack, files: dict[str, Path], scene: Any, tmp_path: Path
) -> None:
    import boto3

    with RegionTxClient(s3_stack.api_url or "", api_key=API_KEYS["alice"]) as client:
        job = client.submit(files["las"], method="region-growing", ground_truth=files["gt"])
        job = client.wait(job["id"], timeout_s=120)
        assert job["status"] == "succeeded", job["error"]
        labels = np.load(client.download_labels(job["id"], tmp_path / "labels.npy"))
        result = mio.read_point_cloud(client.download_result(job["id"], tmp_path / "r.ply"))
        assert "ari" in client.metrics(job["id"])
    np.testing.assert_array_equal(result.fields["instance"], labels)
    s3 = boto3.client(
        "s3",
        endpoint_url=s3_stack.s3_endpoint,  # type: ignore[attr-defined]
        aws_access_key_id="testing",
        aws_secret_access_key="testing",
        region_name="us-east-1",
    )
    names = {o["Key"] for o in s3.list_objects_v2(Bucket="scans")["Contents"]}
    prefix = f"regiontx/jobs/{job['id']}/"
    assert {prefix + n for n in ("labels.npy", "result.ply", "result.las", "result.laz")} <= names
    body = s3.get_object(Bucket="scans", Key=prefix + "labels.npy")["Body"].read()
    stored = np.load(io.BytesIO(body))
    np.testing.assert_array_equal(stored, labels)
    # the console's pictures and points from the bucket, a new size stored there too
    auth = {"Authorization": f"Bearer {API_KEYS['alice']}"}
    base = f"{s3_stack.api_url}/v1/jobs/{job['id']}"
    points = httpx.get(f"{base}/points", params={"limit": 100}, headers=auth)
    assert points.status_code == 200 and decode_sample(points.content).total_points == N_POINTS
    assert len(decode_sample(points.content)) == 100
    for query in ({"view": "perspective"}, {"width": 200, "height": 150}):
        picture = httpx.get(f"{base}/preview.png", params=query, headers=auth)
        assert picture.status_code == 200 and picture.content.startswith(b"\x89PNG")
    names = {o["Key"] for o in s3.list_objects_v2(Bucket="scans")["Contents"]}
    assert prefix + "preview-top-200x150.png" in names and prefix + "display.bin" in names
    assert not (Path(s3_stack.env["REGIONTX_DATA_DIR"]) / "storage").exists()


# -- the commands ----------------------------------------------------------------------------


def _clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("REGIONTX_")}
    env.pop("REDIS_URL", None)
    env.update({"OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1", **extra})
    return env


def _demo_argv(data: Path, points: int, method: str) -> list[str]:
    """Return the `regiontx demo` command line the demo tests run."""
    argv = [sys.executable, "-m", "service.cli", "demo", "--points", str(points)]
    return [*argv, "--method", method, "--data-dir", str(data), "--no-progress"]


def test_demo_runs_the_stack_end_to_end_and_stops_it(tmp_path: Path) -> None:
    data = tmp_path / "demo"
    argv = _demo_argv(data, 5000, "region-growing")
    out = subprocess.run(
        argv,
        cwd=REPO,
        env=_clean_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert "succeeded with region-growing" in out.stdout and "ari" in out.stdout
    assert "the stack exited with code" not in out.stdout + out.stderr  # clean Ctrl-C stop
    result = data / "outputs" / "room-5000-seed0.ply"
    labels = np.load(data / "outputs" / "room-5000-seed0.npy")
    assert labels.shape == (5000,)
    np.testing.assert_array_equal(mio.read_point_cloud(result).fields["instance"], labels)
    log = (data / "serve.log").read_text()
    assert "auth:    on (1 API key" in log and "regiontx: stopped" in log
    assert not (data / "service" / "redis" / "redis.sock").exists()  # Redis shut down
    assert (data / "service" / "redis" / "appendonly.aof").exists()  # with persistence


def test_demo_failure_is_one_clear_message_and_a_stopped_stack(tmp_path: Path) -> None:
    data = tmp_path / "demo"
    argv = _demo_argv(data, 500, "no-such-method")
    out = subprocess.run(
        argv, cwd=REPO, env=_clean_env(), capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 1
    assert "regiontx demo failed: Unknown segmentation method (HTTP 422)" in out.stderr
    assert "Traceback" not in out.stderr + out.stdout
    assert "regiontx: stopped" in (data / "serve.log").read_text()


def test_serve_stops_every_child_on_sigterm(tmp_path: Path) -> None:
    port = _free_port()
    process = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--workers", "1"],
        cwd=REPO,
        env=_clean_env(REGIONTX_DATA_DIR=str(tmp_path / "data")),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        wait_until(lambda: _ready(port), 90, "regiontx serve to be ready", interval_s=0.3)
        children = _children(process.pid)
        assert len(children) >= 3  # redis-server, a worker, uvicorn (+ pool processes)
        process.send_signal(signal.SIGTERM)
        output, _ = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, output
    assert "auth:    OFF" in output and "regiontx: stopped" in output
    alive = [pid for pid in children if Path(f"/proc/{pid}").exists() and not _zombie(pid)]
    assert alive == [], f"children still running: {alive}"


def test_serve_restarts_dead_children_and_stops_on_a_crash_loop(tmp_path: Path) -> None:
    """A SIGKILLed worker and API come back (the API keeps answering while the worker is
    down); a temp leftover of a killed run is gone at start; a second death of the same
    worker within the window is a crash loop (--max-restarts 1): exit 1, no child left."""
    port = _free_port()
    data = tmp_path / "data"
    (data / "tmp" / f"job-{'a' * 32}-killed").mkdir(parents=True)  # left by a killed worker
    log = tmp_path / "serve.log"

    def logged(text: str) -> bool:
        return text in log.read_text()

    argv = [sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--workers", "1"]
    with open(log, "w") as out:
        process = subprocess.Popen(
            [*argv, "--max-restarts", "1"],
            cwd=REPO,
            env=_clean_env(REGIONTX_DATA_DIR=str(data)),
            stdout=out,
            stderr=subprocess.STDOUT,
            text=True,
        )
    base = f"http://127.0.0.1:{port}"
    children: list[int] = []
    try:
        wait_until(lambda: _ready(port), 90, "regiontx serve to be ready", interval_s=0.3)
        assert not (data / "tmp" / f"job-{'a' * 32}-killed").exists()
        assert logged("removed 1 temp leftover(s)")

        def worker_pid() -> int | None:
            for pid in _children(process.pid):
                line = _cmdline(pid)
                if b"service.cli\x00worker" in line and b"webhooks" not in line:
                    return pid
            return None

        first = worker_pid()
        assert first is not None
        os.kill(first, signal.SIGKILL)  # like the OOM killer
        assert httpx.get(f"{base}/healthz", timeout=5).status_code == 200  # still serving
        wait_until(lambda: logged("worker 0 restarted"), 60, "worker 0 to be restarted")
        assert logged("worker 0 exited with code -9; restarting it in 1 s")
        with RegionTxClient(base) as client:
            job = client.submit(files_ply(tmp_path), method="region-growing")
            assert client.wait(job["id"], timeout_s=90)["status"] == "succeeded"

        api = next(p for p in _children(process.pid) if b"uvicorn" in _cmdline(p))
        os.kill(api, signal.SIGKILL)
        wait_until(lambda: logged("api restarted"), 60, "the API to be restarted")
        wait_until(lambda: _ready(port), 60, "the restarted API", interval_s=0.3)

        children = _children(process.pid)
        second = worker_pid()
        assert second is not None and second != first
        os.kill(second, signal.SIGKILL)
        process.wait(timeout=90)
    finally:
        if process.poll() is None:
            process.kill()
    output = log.read_text()
    assert process.returncode == 1, output
    assert "worker 0 exited with code -9, 2 times within 300 s (crash loop)" in output
    alive = [pid for pid in children if Path(f"/proc/{pid}").exists() and not _zombie(pid)]
    assert alive == [], f"children still running: {alive}"


def test_serve_reruns_a_job_interrupted_by_killing_the_whole_stack(tmp_path: Path) -> None:
    env = _clean_env(
        REGIONTX_DATA_DIR=str(tmp_path / "data"),
        REGIONTX_WORKER_PLUGINS="worker_plugins",
        REGIONTX_EXTRA_METHODS="test-slow",
        PYTHONPATH=os.pathsep.join([str(REPO), str(REPO / "tests")]),
    )

    def serve() -> tuple[subprocess.Popen[str], int]:
        port = _free_port()
        process = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--workers", "1"],
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        wait_until(lambda: _ready(port), 90, "regiontx serve to be ready", interval_s=0.3)
        return process, port

    first, port = serve()
    try:
        with RegionTxClient(f"http://127.0.0.1:{port}") as client:
            job = client.submit(
                files_ply(tmp_path), method="test-slow", params={"options": {"seconds": 4.0}}
            )
            wait_until(lambda: client.job(job["id"])["status"] == "running", 60, "a start")
        time.sleep(1.0)  # let Redis write the append-only file
        for pid in [first.pid, *_children(first.pid)]:  # power cut: nobody cleans up
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        first.communicate(timeout=30)
    finally:
        if first.poll() is None:
            first.kill()
    second, port = serve()
    try:
        with RegionTxClient(f"http://127.0.0.1:{port}") as client:
            done = client.wait(job["id"], timeout_s=60)
        second.send_signal(signal.SIGTERM)
        output, _ = second.communicate(timeout=60)
    finally:
        if second.poll() is None:
            second.kill()
        _kill_leftovers(tmp_path)
    assert done["status"] == "succeeded" and done["attempts"] == 2, done
    assert "requeued 1 job(s) interrupted by the last stop" in output


def files_ply(tmp_path: Path) -> Path:
    """Write a small PLY scene under tmp_path; returns its path."""
    scene = generate_scene("room", 2000, seed=2)
    path = tmp_path / "small.ply"
    mio.write_point_cloud(path, mio.PointCloud(scene.xyz, scene.rgb), None)
    return path


def _kill_leftovers(tmp_path: Path) -> None:
    """SIGKILL any process still running on files under tmp_path (the simulated power cut
    can orphan the first stack's Redis server, which would outlive the test)."""
    marker = str(tmp_path).encode()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and marker in _cmdline(int(entry.name)):
            with contextlib.suppress(ProcessLookupError):
                os.kill(int(entry.name), signal.SIGKILL)


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def test_serve_refuses_a_busy_port(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        out = subprocess.run(
            [sys.executable, "-m", "service.cli", "serve", "--port", str(port)],
            cwd=REPO,
            env=_clean_env(REGIONTX_DATA_DIR=str(tmp_path / "data")),
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert out.returncode == 2
    assert f"port {port}" in out.stderr and "Traceback" not in out.stderr


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _ready(port: int) -> bool:
    try:
        return httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


def _children(pid: int) -> list[int]:
    """Return every descendant pid of `pid` (from /proc)."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            parents[int(entry.name)] = int(fields[1])
    found, frontier = [], [pid]
    while frontier:
        current = frontier.pop()
        kids = [child for child, parent in parents.items() if parent == current]
        found += kids
        frontier += kids
    return found


def _zombie(pid: int) -> bool:
    try:
        return (Path(f"/proc/{pid}") / "stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


def test_serve_shares_cores_between_cpu_workers() -> None:
    from service.server import cpu_thread_env
    from service.settings import Settings

    cores = os.cpu_count() or 1
    assert cpu_thread_env(Settings(), 2, {}) == {
        "OMP_NUM_THREADS": str(max(1, cores // 2)),
        "MKL_NUM_THREADS": str(max(1, cores // 2)),
    }
    assert cpu_thread_env(Settings(device="cuda"), 2, {}) == {}  # one GPU each
    assert cpu_thread_env(Settings(), 1, {}) == {}
    assert cpu_thread_env(Settings(), 4, {"OMP_NUM_THREADS": "3"}) == {}  # the user's choice


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_demo_stopped_by_a_signal_shuts_its_stack_down(tmp_path: Path, sig: int) -> None:
    """`timeout make run` or a closed terminal must not leave Redis, the API and the
    workers running without the demo that started them."""
    data = tmp_path / "demo"
    process = subprocess.Popen(
        _demo_argv(data, 200_000, "region-growing"),
        cwd=REPO,
        env=_clean_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 240
        ready = False
        while time.monotonic() < deadline and process.poll() is None:
            log = data / "serve.log"
            if log.exists() and "auth:" in log.read_text():  # the stack printed its banner
                ready = True
                break
            time.sleep(0.2)
        assert ready, "the demo's stack did not start"
        process.send_signal(sig)
        _, err = process.communicate(timeout=90)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 128 + sig, err
    assert "stopped by" in err and "the stack was shut down" in err
    assert "Traceback" not in err
    assert "regiontx: stopped" in (data / "serve.log").read_text()
    assert not (data / "service" / "redis" / "redis.sock").exists()  # Redis shut down
