"""The Python client and `regiontx submit`, through the real stack (Redis, worker, uvicorn)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

import model.io as mio
from model.data.synthetic import generate_scene
from service.client import ClientError, RegionTxClient, ServiceUnavailableError, WaitTimeoutError

REPO = Path(__file__).resolve().parents[1]
N_POINTS = 3000


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    scene = generate_scene("room", N_POINTS, seed=11)
    out = tmp_path_factory.mktemp("client-inputs")
    cloud = mio.PointCloud(xyz=scene.xyz, rgb=scene.rgb)
    paths: dict[str, Any] = {"scene": scene}
    for fmt in ("ply", "las"):
        paths[fmt] = out / f"room.{fmt}"
        mio.write_point_cloud(paths[fmt], cloud, None)
    paths["gt"] = out / "gt.npy"
    np.save(paths["gt"], scene.instances)
    paths["garbage"] = out / "garbage.ply"
    paths["garbage"].write_bytes(b"ply\nformat nonsense\n")
    return paths


@pytest.fixture(scope="module")
def api_key(service_stack: Any) -> str | None:
    """The key of the stack's API when it requires one (tests/stack.py API_KEYS), else None."""
    if httpx.get(f"{service_stack.api_url}/v1/jobs", timeout=10).status_code != 401:
        return None
    from stack import API_KEYS

    return API_KEYS["alice"]


@pytest.fixture
def client(service_stack: Any, api_key: str | None) -> Any:
    with RegionTxClient(service_stack.api_url, api_key) as api_client:
        yield api_client


def _key_args(api_key: str | None) -> list[str]:
    return ["--api-key", api_key] if api_key else []


def _run_submit(*args: str, timeout: float = 180) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("REGIONTX_")}
    env["OMP_NUM_THREADS"] = "1"
    return subprocess.run(
        [sys.executable, "-m", "service.cli", "submit", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_client_multipart_lifecycle_with_metrics(
    client: RegionTxClient, scene_files: dict[str, Any], tmp_path: Path
) -> None:
    job = client.submit(
        scene_files["ply"],
        method="dbscan",
        ground_truth=scene_files["gt"],
    )
    assert job["status"] == "queued" and job["input"]["points"] == N_POINTS
    seen: list[tuple[str, float]] = []
    done = client.wait(
        job["id"], timeout_s=120, on_progress=lambda j: seen.append((j["status"], j["progress"]))
    )
    assert done["status"] == "succeeded", done
    # how many instances dbscan finds is the method's business; here it must be consistent
    assert done["progress"] == 1.0 and done["instances"] >= 1
    progress = [p for _, p in seen]
    assert progress == sorted(progress)  # never goes backwards

    labels = np.load(client.download_labels(job["id"], tmp_path / "labels.npy"))
    assert labels.dtype == np.int32 and labels.shape == (N_POINTS,)
    assert np.unique(labels[labels >= 0]).size == done["instances"]
    result = mio.read_point_cloud(client.download_result(job["id"], tmp_path / "out.laz"))
    np.testing.assert_array_equal(np.asarray(result.fields["instance"]).astype(np.int32), labels)
    metrics = client.metrics(job["id"])
    assert -1.0 <= metrics["ari"] <= 1.0 and metrics["instances"] == done["instances"]
    for name in ("ami", "nmi", "precision", "recall", "miou"):
        assert isinstance(metrics[name], float)
    assert job["id"] in [j["id"] for j in client.jobs()]


def test_client_streamed_upload_and_cancel(
    client: RegionTxClient, scene_files: dict[str, Any]
) -> None:
    job = client.submit(
        scene_files["las"],
        method="test-slow",
        params={"options": {"seconds": 30.0, "steps": 300}},
        ground_truth=scene_files["gt"],
        stream=True,
    )
    assert job["input"]["format"] == "las" and job["input"]["ground_truth"] == "file"
    with pytest.raises(WaitTimeoutError, match="still"):
        client.wait(job["id"], timeout_s=0.5)
    deadline = time.monotonic() + 60
    while client.job(job["id"])["stage"] != "segmenting" and time.monotonic() < deadline:
        time.sleep(0.1)
    running = client.job(job["id"])
    assert running["status"] == "running" and running["stage"] == "segmenting"
    answer = client.cancel(job["id"])
    assert answer["cancel_requested"]
    final = client.wait(job["id"], timeout_s=60)
    assert final["status"] == "canceled"
    with pytest.raises(ClientError) as info:
        client.download_labels(job["id"], Path("never.npy"))
    assert info.value.status == 409 and not Path("never.npy").exists()
    client.delete(job["id"])
    with pytest.raises(ClientError) as gone:
        client.job(job["id"])
    assert gone.value.status == 404


def test_submit_command_waits_and_downloads(
    service_stack: Any, api_key: str | None, scene_files: dict[str, Any], tmp_path: Path
) -> None:
    out = tmp_path / "labelled.ply"
    result = _run_submit(
        str(scene_files["ply"]),
        "--url",
        service_stack.api_url,
        "--method",
        "dbscan",
        "--ground-truth",
        str(scene_files["gt"]),
        "--voxel-size",
        "0.05",
        "-o",
        str(out),
        *_key_args(api_key),
    )
    assert result.returncode == 0, result.stderr
    job_id = result.stdout.strip().splitlines()[-1]
    assert len(job_id) == 32
    assert "metrics: ari=" in result.stderr and f"saved {out}" in result.stderr
    cloud = mio.read_point_cloud(out)
    assert len(cloud) == N_POINTS and "instance" in cloud.fields

    labels_out = tmp_path / "labels.csv"
    again = _run_submit(
        str(scene_files["las"]),
        "--url",
        service_stack.api_url,
        "--wait",
        "-o",
        str(labels_out),
        *_key_args(api_key),
    )
    assert again.returncode == 0, again.stderr
    assert mio.read_labels(labels_out, N_POINTS).shape == (N_POINTS,)


def test_submit_command_without_wait_prints_the_job_id(
    service_stack: Any, api_key: str | None, scene_files: dict[str, Any]
) -> None:
    result = _run_submit(
        str(scene_files["ply"]), "--url", service_stack.api_url, *_key_args(api_key)
    )
    assert result.returncode == 0, result.stderr
    job_id = result.stdout.strip()
    with RegionTxClient(service_stack.api_url, api_key) as api_client:
        assert api_client.wait(job_id, timeout_s=120)["status"] == "succeeded"


@pytest.mark.parametrize(
    "case", ["unreadable", "missing-file", "unknown-method", "bad-output", "unreachable"]
)
def test_submit_command_errors_are_messages(
    service_stack: Any, api_key: str | None, scene_files: dict[str, Any], tmp_path: Path, case: str
) -> None:
    url = service_stack.api_url
    if case == "unreadable":
        args = [str(scene_files["garbage"]), "--url", url]
        expected = "The file cannot be read (HTTP 422)"
    elif case == "missing-file":
        args = [str(tmp_path / "nope.ply"), "--url", url]
        expected = "no such file"
    elif case == "unknown-method":
        args = [str(scene_files["ply"]), "--url", url, "--method", "magic"]
        expected = "unknown method 'magic'"
    elif case == "bad-output":
        args = [str(scene_files["ply"]), "--url", url, "-o", str(tmp_path / "out.obj")]
        expected = "-o must end in"
    else:
        args = [str(scene_files["ply"]), "--url", "http://127.0.0.1:9"]
        expected = "cannot reach the regiontx service"
    result = _run_submit(*args, *_key_args(api_key), timeout=60)
    assert result.returncode != 0
    assert expected in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


def test_client_reports_unreachable_service() -> None:
    with (
        RegionTxClient("http://127.0.0.1:9", timeout_s=2) as api_client,
        pytest.raises(ServiceUnavailableError, match="cannot reach"),
    ):
        api_client.job("x")


def test_submit_command_with_a_wrong_key(service_stack: Any, scene_files: dict[str, Any]) -> None:
    if httpx.get(f"{service_stack.api_url}/v1/jobs", timeout=10).status_code != 401:
        pytest.skip("the test stack's API runs without keys")
    result = _run_submit(
        str(scene_files["ply"]), "--url", service_stack.api_url, "--api-key", "wrong-key"
    )
    assert result.returncode == 1 and "Invalid API key (HTTP 401)" in result.stderr


def test_readyz_with_a_live_worker(service_stack: Any) -> None:
    response = httpx.get(f"{service_stack.api_url}/readyz", timeout=10)
    assert response.status_code == 200, response.text
    assert response.json()["workers"] >= 1
