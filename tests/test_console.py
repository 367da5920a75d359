"""The console's routes through the real stack (uvicorn, Redis, a Celery worker process):
`/`, its assets and config, `GET /v1/jobs/{id}/preview.png` and `GET /v1/jobs/{id}/points`.
The browser itself is driven in tests/test_console_browser.py."""

from __future__ import annotations

import io
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from matplotlib.image import imread
from scipy.spatial import cKDTree
from stack import API_KEYS, Stack

import model.io as mio
from model.data.synthetic import generate_scene
from model.io import instance_colors
from model.results.display import decode_sample, read_header
from service.client import RegionTxClient

N_POINTS = 3000
PROBLEM = "application/problem+json"


@pytest.fixture(scope="module")
def scene() -> Any:
    """A small generated room with instance ids."""
    return generate_scene("room", N_POINTS, seed=7)


@pytest.fixture(scope="module")
def finished(service_stack: Stack, scene: Any, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A succeeded region-growing job of alice's on the room, with its labels."""
    root = tmp_path_factory.mktemp("console")
    path = root / "room.ply"
    mio.write_point_cloud(path, mio.PointCloud(xyz=scene.xyz, rgb=scene.rgb), None)
    with RegionTxClient(service_stack.api_url or "", api_key=API_KEYS["alice"]) as client:
        job = client.wait(client.submit(path, method="region-growing")["id"], timeout_s=120)
        assert job["status"] == "succeeded", job["error"]
        labels = np.load(client.download_labels(job["id"], root / "labels.npy"))
    return {"job": job, "labels": labels}


@pytest.fixture
def http(service_stack: Stack) -> Iterator[httpx.Client]:
    """An HTTP client of the stack's API with alice's key."""
    headers = {"Authorization": f"Bearer {API_KEYS['alice']}"}
    with httpx.Client(base_url=service_stack.api_url or "", headers=headers, timeout=60) as c:
        yield c


def _pixels(png: bytes) -> np.ndarray:
    image = imread(io.BytesIO(png), format="png")
    return np.round(image[..., :3] * 255).astype(np.uint8)


def test_console_page_assets_and_config(http: httpx.Client) -> None:
    page = httpx.get(f"{http.base_url}/")  # the page itself needs no key
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert '<script type="module" src="/console/console.js">' in page.text
    assert "https://" not in page.text  # nothing from a CDN
    for name, media in (("console.js", "text/javascript"), ("viewer.js", "text/javascript")):
        asset = httpx.get(f"{http.base_url}/console/{name}")
        assert asset.status_code == 200 and asset.headers["content-type"].startswith(media)
        assert "https://" not in asset.text
    assert httpx.get(f"{http.base_url}/console/console.css").status_code == 200
    missing = httpx.get(f"{http.base_url}/console/secrets.txt")
    assert missing.status_code == 404 and missing.headers["content-type"] == PROBLEM
    config = httpx.get(f"{http.base_url}/console/config.json").json()
    assert "region-growing" in config["methods"] and config["auth_required"] is True
    assert "voxel_size" in config["params_schema"]["properties"]


@pytest.mark.parametrize("view", ["top", "perspective"])
def test_preview_of_a_finished_job(http: httpx.Client, finished: dict, view: str) -> None:
    job = finished["job"]
    assert job["links"][f"preview_{view}"] == f"/v1/jobs/{job['id']}/preview.png?view={view}"
    response = http.get(job["links"][f"preview_{view}"])
    assert response.status_code == 200 and response.headers["content-type"] == "image/png"
    pixels = _pixels(response.content)
    assert pixels.shape == (720, 960, 3)
    labels = finished["labels"]
    palette = {tuple(int(v) for v in c) for c in instance_colors(np.unique(labels))}
    seen = {tuple(int(v) for v in p) for p in pixels.reshape(-1, 3)}
    assert len(seen & palette) >= min(5, len(palette))


def test_preview_of_another_size_is_rendered_and_kept(
    service_stack: Stack, http: httpx.Client, finished: dict
) -> None:
    job_id = finished["job"]["id"]
    response = http.get(f"/v1/jobs/{job_id}/preview.png", params={"width": 320, "height": 200})
    assert response.status_code == 200
    assert _pixels(response.content).shape == (200, 320, 3)
    keys = service_stack.storage().list_keys(f"jobs/{job_id}")
    assert f"jobs/{job_id}/preview-top-320x200.png" in keys
    again = http.get(f"/v1/jobs/{job_id}/preview.png", params={"width": 320, "height": 200})
    assert again.content == response.content


@pytest.mark.parametrize(
    "query",
    [{"view": "side"}, {"width": 10}, {"height": 5000}, {"width": "wide"}, {"limit": 0}],
)
def test_bad_picture_requests_are_422_problems(
    http: httpx.Client, finished: dict, query: dict
) -> None:
    job_id = finished["job"]["id"]
    route = "points" if "limit" in query else "preview.png"
    response = http.get(f"/v1/jobs/{job_id}/{route}", params=query)
    assert response.status_code == 422, response.text
    assert response.headers["content-type"] == PROBLEM
    assert response.json()["status"] == 422


def test_points_are_a_subsample_with_the_true_labels(
    http: httpx.Client, finished: dict, scene: Any
) -> None:
    job = finished["job"]
    labels = finished["labels"]
    every = http.get(job["links"]["points"])
    assert every.status_code == 200
    sample = decode_sample(every.content)
    assert len(sample) == N_POINTS and sample.total_points == N_POINTS
    assert np.array_equal(sample.instance_sizes, np.bincount(labels))
    distance, index = cKDTree(scene.xyz).query(sample.world_xyz())
    assert distance.max() < 1e-3 and len(np.unique(index)) == N_POINTS
    assert np.array_equal(sample.labels, labels[index])
    some = http.get(job["links"]["points"], params={"limit": 500})
    assert int(some.headers["x-points"]) == 500 == read_header(some.content).count
    head = decode_sample(some.content)
    assert np.array_equal(head.labels, sample.labels[:500])
    assert np.array_equal(head.xyz, sample.xyz[:500])


def _finished_room_job(service_stack: Stack, scene: Any, tmp_path: Path) -> dict[str, Any]:
    """Return alice's succeeded dbscan job of the room, submitted as a PLY without colour."""
    path = tmp_path / "room.ply"
    mio.write_point_cloud(path, mio.PointCloud(xyz=scene.xyz), None)
    with RegionTxClient(service_stack.api_url or "", api_key=API_KEYS["alice"]) as client:
        job = client.wait(client.submit(path, method="dbscan")["id"], timeout_s=120)
    assert job["status"] == "succeeded", job["error"]
    return job


def test_pictures_are_private_and_go_with_the_job(
    service_stack: Stack, http: httpx.Client, scene: Any, tmp_path: Path
) -> None:
    job = _finished_room_job(service_stack, scene, tmp_path)
    bob = {"Authorization": f"Bearer {API_KEYS['bob']}"}
    for route in ("preview.png", "points"):
        assert http.get(f"/v1/jobs/{job['id']}/{route}", headers=bob).status_code == 404
        assert httpx.get(f"{http.base_url}/v1/jobs/{job['id']}/{route}").status_code == 401
    assert http.get(f"/v1/jobs/{job['id']}/preview.png", params={"width": 100}).status_code == 200
    storage = service_stack.storage()
    keys = storage.list_keys(f"jobs/{job['id']}")
    assert {f"jobs/{job['id']}/{name}" for name in ("display.bin", "preview-top.png")} <= set(keys)
    assert http.delete(f"/v1/jobs/{job['id']}").status_code == 204
    assert storage.list_keys(f"jobs/{job['id']}") == []


def test_no_pictures_before_the_job_succeeded(http: httpx.Client, tmp_path: Path) -> None:
    path = tmp_path / "tiny.ply"
    xyz = np.random.default_rng(0).random((200, 3))
    mio.write_point_cloud(path, mio.PointCloud(xyz=xyz), None)
    with path.open("rb") as handle:
        created = http.post(
            "/v1/jobs",
            files={"file": ("tiny.ply", handle)},
            data={"params": '{"method": "test-slow", "options": {"seconds": 3}}'},
        )
    assert created.status_code == 202, created.text
    job_id = created.json()["id"]
    response = http.get(f"/v1/jobs/{job_id}/preview.png")
    assert response.status_code == 409 and response.headers["content-type"] == PROBLEM
    http.post(f"/v1/jobs/{job_id}/cancel")


def test_pictures_expire_with_the_results(
    service_stack: Stack, http: httpx.Client, scene: Any, tmp_path: Path
) -> None:
    from service.jobs import isoformat, utcnow
    from worker.queues import SWEEP_TASK

    job = _finished_room_job(service_stack, scene, tmp_path)
    sized = http.get(f"/v1/jobs/{job['id']}/preview.png", params={"height": 100})
    assert sized.status_code == 200
    storage = service_stack.storage()
    assert f"jobs/{job['id']}/preview-top-960x100.png" in storage.list_keys(f"jobs/{job['id']}")
    service_stack.store().update(job["id"], expires_at=isoformat(utcnow()))
    removed = service_stack.celery.send_task(SWEEP_TASK).get(timeout=30)
    assert removed["jobs"] >= 1
    assert storage.list_keys(f"jobs/{job['id']}") == []
    assert http.get(f"/v1/jobs/{job['id']}/preview.png").status_code == 404
