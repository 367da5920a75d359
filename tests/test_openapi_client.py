"""The OpenAPI document is good enough for a generated client: openapi-python-client builds
one from the live `/openapi.json`, and that client does a full round trip against the real
test stack (upload, multipart and JSON submits, polling, list, labels, metrics, problems).
Also: the document's shape (problem schema, bearer scheme, per-route statuses) and the 405
Allow header.
"""

from __future__ import annotations

import importlib
import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from stack import API_KEYS, Stack

import model.io as mio
from model.data.synthetic import generate_scene

N_POINTS = 2000
PROBLEM_REF = "#/components/schemas/ProblemDetails"


def _generate_client(spec: dict[str, Any], out: Path) -> Any:
    """Run openapi-python-client on `spec`; returns the imported generated package."""
    pytest.importorskip("openapi_python_client", reason="dev extra openapi-python-client")
    path = out / "openapi.json"
    path.write_text(json.dumps(spec))
    bin_dir = str(Path(sys.executable).parent)
    env = {**os.environ, "PATH": bin_dir + os.pathsep + os.environ.get("PATH", "")}
    argv = [os.path.join(bin_dir, "openapi-python-client"), "generate", "--path", str(path)]
    argv += ["--meta", "none", "--output-path", str(out / "regiontx_client")]
    generated = subprocess.run(
        argv,
        cwd=out,
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert generated.returncode == 0, generated.stdout + generated.stderr
    assert "Warning" not in generated.stdout + generated.stderr, generated.stdout
    sys.path.insert(0, str(out))
    try:
        return importlib.import_module("regiontx_client")
    finally:
        sys.path.remove(str(out))


@pytest.fixture(scope="module")
def spec(service_stack: Stack) -> dict[str, Any]:
    return httpx.get(f"{service_stack.api_url}/openapi.json", timeout=10).json()


def test_openapi_document_is_what_generators_need(spec: dict[str, Any]) -> None:
    schemas = spec["components"]["schemas"]
    assert schemas["Job"]["properties"]["params"] == {"$ref": "#/components/schemas/ResolvedParams"}
    assert set(schemas["ProblemDetails"]["required"]) >= {"type", "title", "status", "detail"}
    assert "HTTPValidationError" not in schemas
    assert spec["components"]["securitySchemes"]["bearerAuth"]["scheme"] == "bearer"
    upload = spec["paths"]["/v1/uploads"]["post"]
    assert "application/octet-stream" in upload["requestBody"]["content"]
    statuses = {
        (method, path): set(op["responses"])
        for path, ops in spec["paths"].items()
        for method, op in ops.items()
    }
    assert statuses[("get", "/healthz")] == {"200"}
    assert statuses[("get", "/v1/jobs/{job_id}")] == {"200", "401", "404"}
    assert statuses[("post", "/v1/jobs/{job_id}/cancel")] == {"200", "202", "401", "404", "409"}
    for path, ops in spec["paths"].items():
        for op in ops.values():
            assert ("security" in op) == path.startswith("/v1/"), path
            for code, response in op["responses"].items():
                if code.startswith(("4", "5")):
                    content = response["content"]["application/problem+json"]
                    assert content["schema"] == {"$ref": PROBLEM_REF}, (path, code)


def test_405_allow_lists_every_method_of_the_path(service_stack: Stack) -> None:
    headers = {"Authorization": f"Bearer {API_KEYS['alice']}"}
    response = httpx.put(f"{service_stack.api_url}/v1/jobs/abc", headers=headers, timeout=10)
    assert response.status_code == 405
    assert response.headers["allow"] == "DELETE, GET"
    assert response.headers["content-type"].startswith("application/problem+json")
    jobs = httpx.patch(f"{service_stack.api_url}/v1/jobs", headers=headers, timeout=10)
    assert jobs.headers["allow"] == "GET, POST"


def test_generated_client_round_trip(
    service_stack: Stack, spec: dict[str, Any], tmp_path: Path
) -> None:
    client_pkg = _generate_client(spec, tmp_path)
    from regiontx_client.api.jobs import cancel_job, create_job, get_job, list_jobs
    from regiontx_client.api.results import get_labels, get_metrics
    from regiontx_client.api.uploads import create_upload
    from regiontx_client.models import (
        CreateJobFilesBody,
        Job,
        JobFromUpload,
        JobList,
        JobStatus,
        ProblemDetails,
        Upload,
    )
    from regiontx_client.types import File

    scene = generate_scene("room", N_POINTS, seed=5)
    ply, gt = tmp_path / "room.ply", tmp_path / "gt.npy"
    mio.write_point_cloud(ply, mio.PointCloud(scene.xyz, scene.rgb), None)
    np.save(gt, scene.instances.astype(np.int64))
    client = client_pkg.AuthenticatedClient(
        base_url=service_stack.api_url, token=API_KEYS["alice"], timeout=httpx.Timeout(30)
    )
    with client:
        form = CreateJobFilesBody(
            file=File(payload=io.BytesIO(ply.read_bytes()), file_name="room.ply"),
            ground_truth=File(payload=io.BytesIO(gt.read_bytes()), file_name="gt.npy"),
            params=json.dumps({"method": "region-growing", "seed": 1}),
        )
        job = create_job.sync(client=client, body=form, idempotency_key=f"gen-{time.time_ns()}")
        assert isinstance(job, Job), job
        assert job.params.method == "region-growing" and job.input_.points == N_POINTS

        deadline = time.monotonic() + 90
        while job.status not in (JobStatus.SUCCEEDED, JobStatus.FAILED):
            assert time.monotonic() < deadline, "the job did not finish"
            time.sleep(0.3)
            job = get_job.sync(job.id, client=client)
            assert isinstance(job, Job)
        assert job.status == JobStatus.SUCCEEDED, job.error

        page = list_jobs.sync(client=client, limit=100)
        assert isinstance(page, JobList) and job.id in [item.id for item in page.items]
        labels = get_labels.sync_detailed(job.id, client=client)
        assert labels.status_code == 200
        assert np.load(io.BytesIO(labels.content)).shape == (N_POINTS,)
        metrics = get_metrics.sync(job.id, client=client)
        assert 0.0 <= metrics.additional_properties["ari"] <= 1.0
        finished = cancel_job.sync(job.id, client=client)
        assert isinstance(finished, ProblemDetails) and finished.status == 409

        upload = create_upload.sync(
            client=client, body=File(payload=io.BytesIO(ply.read_bytes())), filename="room.ply"
        )
        assert isinstance(upload, Upload) and upload.bytes_ == ply.stat().st_size
        queued = create_job.sync(client=client, body=JobFromUpload(upload_id=upload.id))
        assert isinstance(queued, Job) and queued.input_.filename == "room.ply"
        missing = get_job.sync("no-such-job", client=client)
        assert isinstance(missing, ProblemDetails) and missing.status == 404
