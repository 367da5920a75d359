"""Instances as objects through the real stack: worker records, paging API, downloads, webhook.

Uses the session stack (real Redis, a `regiontx worker` process, uvicorn). The input is a
generated room moved to UTM coordinates, so the records must come back in that frame.
"""

from __future__ import annotations

import csv
import http.server
import io
import json
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any, ClassVar

import httpx
import numpy as np
import pytest
from stack import API_KEYS, Stack, wait_until

from model.data.synthetic import generate_scene
from model.io import PointCloud, read_point_cloud, write_point_cloud
from model.results.instances import CSV_COLUMNS, instance_table
from service.client import ClientError, RegionTxClient

UTM = np.array([512_345.5, 4_321_987.25, 120.0])


class _Receiver(http.server.BaseHTTPRequestHandler):
    bodies: ClassVar[list[bytes]] = []

    def do_POST(self) -> None:
        self.bodies.append(self.rfile.read(int(self.headers["Content-Length"])))
        self.send_response(204)
        self.end_headers()

    def log_message(self, *args: Any) -> None:
        return


@pytest.fixture(scope="module")
def room(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A 6,000-point generated room in UTM coordinates as a double-precision PLY."""
    scene = generate_scene("room", 6000, seed=2)
    path = tmp_path_factory.mktemp("utm") / "room-utm.ply"
    write_point_cloud(path, PointCloud(scene.xyz + UTM, scene.rgb), None)
    return {"path": path, "cloud": read_point_cloud(path)}


@pytest.fixture(scope="module")
def finished(service_stack: Stack, room: dict[str, Any]) -> Iterator[dict[str, Any]]:
    """A succeeded region-growing job of the room, submitted with a webhook."""
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Receiver)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_address[1]}/done"
    try:
        with RegionTxClient(service_stack.api_url or "", api_key=API_KEYS["alice"]) as client:
            job = client.submit(room["path"], method="region-growing", params={"webhook_url": url})
            job = client.wait(job["id"], timeout_s=120)
            assert job["status"] == "succeeded", job["error"]
            wait_until(lambda: _Receiver.bodies, 30, "the webhook")
            yield {"job": job, "client": client, "webhook": json.loads(_Receiver.bodies[0])}
    finally:
        server.shutdown()


def _get(stack: Stack, path: str, key: str = "alice", **params: Any) -> httpx.Response:
    headers = {"Authorization": f"Bearer {API_KEYS[key]}"}
    return httpx.get(f"{stack.api_url}{path}", params=params, headers=headers, timeout=30)


def test_records_page_through_in_order_and_match_the_labels(
    service_stack: Stack, finished: dict[str, Any], room: dict[str, Any], tmp_path: Path
) -> None:
    job, client = finished["job"], finished["client"]
    labels = np.load(client.download_labels(job["id"], tmp_path / "labels.npy"))
    records = list(client.instances(job["id"], page_size=7))
    assert len(records) == job["instances"] > 7
    sizes = np.bincount(labels)
    assert [r["points"] for r in records] == sorted(sizes[sizes > 0].tolist(), reverse=True)
    expected = instance_table(room["cloud"].xyz, labels, room["cloud"].rgb)
    by_id = {r["id"]: r for r in records}
    for row, ident in enumerate(expected.ids.tolist()):  # float64, in the UTM frame, exactly
        assert by_id[ident]["centroid"] == expected.centroid[row].tolist()
        assert by_id[ident]["aabb"]["min"] == expected.aabb_min[row].tolist()
    assert all(r["centroid"][0] > UTM[0] - 1 for r in records)
    for sort, field in (("volume", "volume"), ("height", "height_above_floor")):
        values = [r[field] for r in client.instances(job["id"], sort=sort, page_size=50)]
        assert values == sorted(values, reverse=True)
    page = _get(service_stack, f"/v1/jobs/{job['id']}/instances", min_points=100).json()
    assert page["matching"] == int((sizes >= 100).sum()) and page["count"] == job["instances"]
    assert all(r["points"] >= 100 for r in page["items"])


def test_status_webhook_and_downloads_carry_the_instances(
    finished: dict[str, Any], tmp_path: Path
) -> None:
    job, client = finished["job"], finished["client"]
    summary = job["instances_summary"]
    assert (
        summary["count"] == job["instances"] and sum(summary["shapes"].values()) == job["instances"]
    )
    assert summary["shapes"]["planar"] >= 3  # floor and walls at least
    assert len(summary["largest"]) == 5 and job["links"]["instances"].endswith("/instances")
    assert finished["webhook"]["instances_summary"] == summary
    document = json.loads(client.download_instances(job["id"], tmp_path / "i.json").read_text())
    assert document["count"] == job["instances"] and document["summary"] == summary
    collection = json.loads(
        client.download_instances(job["id"], tmp_path / "i.geojson").read_text()
    )
    assert len(collection["features"]) == job["instances"]
    assert collection["features"][0]["geometry"]["type"] == "Polygon"
    rows = list(
        csv.reader(
            io.StringIO(client.download_instances(job["id"], tmp_path / "i.csv").read_text())
        )
    )
    assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == job["instances"] + 1


def test_bad_requests_are_problems(
    service_stack: Stack, finished: dict[str, Any], room: dict[str, Any]
) -> None:
    job_id = finished["job"]["id"]
    path = f"/v1/jobs/{job_id}/instances"
    first = _get(service_stack, path, limit=2).json()
    cases = [
        (_get(service_stack, path, sort="volume", limit=2, cursor=first["next_cursor"]), 422),
        (_get(service_stack, path, cursor="not-a-cursor"), 422),
        (_get(service_stack, path, sort="colour"), 422),
        (_get(service_stack, path, limit=0), 422),
        (_get(service_stack, path, min_points=-1), 422),
        (_get(service_stack, path, key="bob"), 404),
        (_get(service_stack, "/v1/jobs/nope/instances"), 404),
    ]
    for response, status in cases:
        assert response.status_code == status, response.text
        assert response.headers["content-type"].startswith("application/problem+json")
        assert response.json()["status"] == status
    client = finished["client"]
    slow = client.submit(room["path"], method="test-slow", params={"options": {"seconds": 30.0}})
    try:
        response = _get(service_stack, f"/v1/jobs/{slow['id']}/instances")
        assert response.status_code == 409 and response.json()["type"].endswith("not-succeeded")
    finally:
        client.cancel(slow["id"])
        client.wait(slow["id"], timeout_s=30)
    with pytest.raises(ClientError):
        client.download_instances(slow["id"], Path("unused.json"))


def test_openapi_describes_the_route_and_the_records(service_stack: Stack) -> None:
    schema = httpx.get(f"{service_stack.api_url}/openapi.json", timeout=30).json()
    route = schema["paths"]["/v1/jobs/{job_id}/instances"]["get"]
    assert {p["name"] for p in route["parameters"]} >= {"min_points", "limit", "cursor", "sort"}
    ok = route["responses"]["200"]["content"]["application/json"]["schema"]
    assert ok["$ref"].endswith("/InstancePage")
    components = schema["components"]["schemas"]
    assert {"centroid", "aabb", "obb", "normal", "planarity", "linearity", "color"} <= set(
        components["Instance"]["properties"]
    )
    assert "face_fractions" in components["Instance"]["required"]
    assert "instances_summary" in components["Job"]["properties"]
    result = schema["paths"]["/v1/jobs/{job_id}/result"]["get"]["parameters"]
    formats = next(p for p in result if p["name"] == "format")["schema"]["enum"]
    assert {"geojson", "csv", "json"} <= set(formats)
