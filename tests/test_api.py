"""The HTTP API against a real Redis server, served by uvicorn on a loopback port.

No Celery worker runs here: submitted jobs stay queued (their task messages are checked in
Redis), and finished jobs are prepared by writing results into storage the way the worker
does. The full lifecycle through real workers is in tests/test_e2e.py.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import uvicorn
from stack import write_every_format

import model.io as mio
from model.data.synthetic import generate_scene
from service.app import create_app
from service.embedded_redis import EmbeddedRedis
from service.jobs import isoformat, utcnow
from service.settings import Settings

REPO = Path(__file__).resolve().parents[1]
N_POINTS = 2000
MAX_UPLOAD = 1_500_000
KEYS = {"alice": "alice-key-0123456789", "bob": "bob-key-0123456789", "carol": "carol-key-0123"}
PROBLEM = "application/problem+json"


@dataclass
class Api:
    """One running app: its settings, the live app object and a base URL."""

    settings: Settings
    app: Any
    url: str

    def client(self, who: str | None = "alice") -> httpx.Client:
        headers = {"Authorization": f"Bearer {KEYS[who]}"} if who else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=30)

    @property
    def ctx(self) -> Any:
        return self.app.state.ctx

    def queued_task_ids(self) -> list[str]:
        messages = self.ctx.redis.lrange("segment", 0, -1)
        return [json.loads(m)["headers"]["id"] for m in messages]

    def spool_files(self) -> list[Path]:
        tmp = self.settings.tmp_dir
        return [p for p in tmp.rglob("*") if p.is_file()] if tmp.exists() else []


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.fixture(scope="module")
def redis_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[EmbeddedRedis]:
    server = EmbeddedRedis(tmp_path_factory.mktemp("redis"), appendonly=False).start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def api(redis_server: EmbeddedRedis, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    settings = Settings(
        redis_url=redis_server.url,
        data_dir=tmp_path_factory.mktemp("data"),
        api_keys=list(KEYS.values()),
        max_upload_bytes=MAX_UPLOAD,
        default_method="dbscan",
    )
    app = create_app(settings)
    port = _free_port()
    server = uvicorn.Server(
        uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="off")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        assert time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.02)
    yield Api(settings, app, f"http://127.0.0.1:{port}")
    server.should_exit = True
    thread.join(timeout=10)


@pytest.fixture(scope="module")
def scene() -> Any:
    return generate_scene("room", N_POINTS, seed=3)


@pytest.fixture(scope="module")
def files(scene: Any, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One input file per readable format, a ground-truth .npy and a labelled PLY."""
    return write_every_format(scene, tmp_path_factory.mktemp("inputs"))


def _submit(
    client: httpx.Client,
    path: Path,
    *,
    params: dict[str, Any] | None = None,
    ground_truth: Path | None = None,
    data: dict[str, str] | None = None,
    headers: dict[str, str] | None = None,
) -> httpx.Response:
    file_parts: dict[str, Any] = {"file": (path.name, path.read_bytes())}
    if ground_truth is not None:
        file_parts["ground_truth"] = (ground_truth.name, ground_truth.read_bytes())
    form = dict(data or {})
    if params is not None:
        form["params"] = json.dumps(params)
    return client.post("/v1/jobs", files=file_parts, data=form, headers=headers)


def _assert_problem(response: httpx.Response, status: int, slug: str) -> dict[str, Any]:
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith(PROBLEM)
    body = response.json()
    assert body["type"] == f"urn:regiontx:problem:{slug}", body
    assert body["status"] == status and body["title"] and body["detail"]
    return body


# -- basics ----------------------------------------------------------------------------------


def test_health_openapi_and_docs(api: Api) -> None:
    anonymous = api.client(None)
    assert anonymous.get("/healthz").json() == {"status": "ok"}
    spec = anonymous.get("/openapi.json").json()
    for path in (
        "/v1/jobs",
        "/v1/uploads",
        "/v1/jobs/{job_id}",
        "/v1/jobs/{job_id}/labels",
        "/v1/jobs/{job_id}/result",
        "/v1/jobs/{job_id}/metrics",
        "/v1/jobs/{job_id}/cancel",
    ):
        assert path in spec["paths"], path
    body = spec["paths"]["/v1/jobs"]["post"]["requestBody"]["content"]
    assert set(body) == {"multipart/form-data", "application/json"}
    assert "JobFromUpload" in spec["components"]["schemas"]
    assert "JobParams" in spec["components"]["schemas"]
    docs = anonymous.get("/docs")
    assert docs.status_code == 200 and "swagger" in docs.text.lower()


def test_readyz_says_no_worker(api: Api) -> None:
    _assert_problem(api.client(None).get("/readyz"), 503, "not-ready")


def test_unknown_route_and_method_are_problems(api: Api) -> None:
    client = api.client()
    _assert_problem(client.get("/v1/nothing"), 404, "not-found")
    _assert_problem(client.put("/v1/jobs"), 405, "method-not-allowed")
    _assert_problem(client.get("/v1/jobs/0123abc"), 404, "not-found")


# -- submission ------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["ply", "las", "laz", "pcd", "xyz", "npy", "npz", "e57"])
def test_submit_every_format_queues_a_task(api: Api, files: dict[str, Path], fmt: str) -> None:
    client = api.client()
    response = _submit(client, files[fmt], params={"method": "dbscan", "voxel_size": 0.05})
    assert response.status_code == 202, response.text
    job = response.json()
    assert response.headers["location"] == f"/v1/jobs/{job['id']}"
    assert job["status"] == "queued" and job["stage"] == "queued" and job["progress"] == 0
    assert job["input"]["format"] == fmt and job["input"]["points"] == N_POINTS
    assert job["input"]["filename"] == f"scene.{fmt}"
    assert job["input"]["bytes"] == files[fmt].stat().st_size
    assert job["params"]["method"] == "dbscan" and job["params"]["voxel_size"] == 0.05
    assert job["id"] in api.queued_task_ids()
    record = api.ctx.jobs.get(job["id"])
    stored = record.input["key"]
    assert stored == f"jobs/{job['id']}/input.{fmt}"
    with api.ctx.storage.open_read(stored) as handle:
        assert handle.read() == files[fmt].read_bytes()
    polled = client.get(f"/v1/jobs/{job['id']}")
    assert polled.status_code == 200 and polled.headers["retry-after"] == "2"
    assert polled.json()["id"] == job["id"]
    assert not api.spool_files()


def test_submit_with_ground_truth_file_and_field(api: Api, files: dict[str, Path]) -> None:
    client = api.client()
    with_file = _submit(client, files["ply"], ground_truth=files["gt"])
    assert with_file.status_code == 202, with_file.text
    job = with_file.json()
    assert job["input"]["ground_truth"] == "file"
    assert job["params"]["method"] == "dbscan"  # the deployment default of this app
    key = api.ctx.jobs.get(job["id"]).input["ground_truth_key"]
    assert key == f"jobs/{job['id']}/ground_truth.npy"
    with api.ctx.storage.local_path(key) as path:
        np.testing.assert_array_equal(np.load(path), np.load(files["gt"]))

    with_field = _submit(client, files["labelled_ply"], data={"ground_truth_field": "instance"})
    assert with_field.status_code == 202, with_field.text
    # the PLY property scalar_instance reads back as the per-point field "instance"
    assert with_field.json()["input"]["ground_truth"] == "field:instance"


def _garbage_ply(tmp: Path) -> Path:
    path = tmp / "garbage.ply"
    path.write_bytes(b"this is not a point cloud at all\n" * 10)
    return path


def _lying_ply(tmp: Path, source: Path) -> Path:
    path = tmp / "lying.ply"
    data = source.read_bytes()
    path.write_bytes(
        data.replace(f"element vertex {N_POINTS}\n".encode(), b"element vertex 9000000\n")
    )
    return path


BAD_SUBMISSIONS: dict[str, tuple[int, str]] = {
    "unsupported-extension": (415, "unsupported-format"),
    "unsupported-format-field": (415, "unsupported-format"),
    "garbage-file": (422, "unreadable-file"),
    "lying-header": (422, "unreadable-file"),
    "empty-file": (422, "empty-cloud"),
    "truncated-las": (422, "unreadable-file"),
    "garbage-vlr-count-las": (422, "unreadable-file"),
    "bad-compression-vlr-laz": (422, "unreadable-file"),
    "gt-length-mismatch": (422, "label-length-mismatch"),
    "gt-float": (422, "invalid-ground-truth"),
    "gt-not-npy": (422, "unreadable-ground-truth"),
    "gt-field-unknown": (422, "unknown-ground-truth-field"),
    "gt-both": (422, "invalid-request"),
    "params-not-json": (422, "invalid-params"),
    "params-not-object": (422, "invalid-params"),
    "params-unknown-key": (422, "invalid-params"),
    "params-negative-voxel": (422, "invalid-params"),
    "params-bad-device": (422, "invalid-params"),
    "params-reserved-option": (422, "invalid-params"),
    "params-bad-option-name": (422, "invalid-params"),
    "params-bad-webhook": (422, "invalid-params"),
    "params-bad-intensity": (422, "invalid-params"),
    "params-intensity-as-option": (422, "invalid-params"),
    "voxel-too-small": (422, "voxel-size-too-small"),
    "voxel-tiny-las": (422, "voxel-size-too-small"),
    "voxel-too-large": (422, "voxel-size-too-large"),
    "all-nan-cloud": (422, "empty-cloud"),
    "webhook-metadata": (422, "invalid-params"),
    "webhook-loopback": (422, "invalid-params"),
    "webhook-hex-ip": (422, "invalid-params"),
    "webhook-mapped-ipv6": (422, "invalid-params"),
    "webhook-unresolvable": (422, "invalid-params"),
    "params-nan": (422, "invalid-params"),
    "params-nan-option": (422, "invalid-params"),
    "option-unknown": (422, "invalid-params"),
    "option-bad-value": (422, "invalid-params"),
    "option-without-effect": (422, "invalid-params"),
    "option-bad-unit-option": (422, "invalid-params"),
    "params-deep-nesting": (422, "invalid-params"),
    "unknown-method": (422, "unknown-method"),
    "missing-file": (422, "missing-file"),
    "file-as-text": (422, "missing-file"),
    "unknown-field": (422, "invalid-request"),
}


@pytest.mark.parametrize("case", sorted(BAD_SUBMISSIONS))
def test_bad_submissions_are_4xx_before_queueing(
    api: Api, files: dict[str, Path], tmp_path: Path, case: str
) -> None:
    client = api.client("alice")
    before_tasks = api.queued_task_ids()
    before_jobs = api.ctx.jobs.count_by_status()
    ply = files["ply"]
    if case == "unsupported-extension":
        obj = tmp_path / "mesh.obj"
        obj.write_bytes(ply.read_bytes())
        response = _submit(client, obj)
    elif case == "unsupported-format-field":
        response = _submit(client, ply, data={"format": "obj"})
    elif case == "garbage-file":
        response = _submit(client, _garbage_ply(tmp_path))
    elif case == "lying-header":
        response = _submit(client, _lying_ply(tmp_path, ply))
    elif case == "empty-file":
        empty = tmp_path / "empty.las"
        empty.write_bytes(b"")
        response = _submit(client, empty)
    elif case == "truncated-las":
        cut = tmp_path / "cut.las"
        cut.write_bytes(files["las"].read_bytes()[:-5000])
        response = _submit(client, cut)
    elif case == "garbage-vlr-count-las":
        data = bytearray(files["las"].read_bytes())
        data[100:104] = (0xFFFFFF00).to_bytes(4, "little")  # the header's VLR count
        (tmp_path / "vlrs.las").write_bytes(bytes(data))
        response = _submit(client, tmp_path / "vlrs.las")
    elif case == "bad-compression-vlr-laz":
        from fixture_corpus import laszip_vlr_offset

        laz = tmp_path / "good.laz"
        mio.write_point_cloud(laz, mio.read_point_cloud(files["las"]), None)
        data = bytearray(laz.read_bytes())
        vlr = laszip_vlr_offset(laz)
        data[vlr : vlr + 2] = (99).to_bytes(2, "little")  # an unknown compressor
        (tmp_path / "compressor.laz").write_bytes(bytes(data))
        response = _submit(client, tmp_path / "compressor.laz")
    elif case == "gt-length-mismatch":
        short = tmp_path / "short.npy"
        np.save(short, np.ones(N_POINTS - 1, dtype=np.int64))
        response = _submit(client, ply, ground_truth=short)
    elif case == "gt-float":
        floats = tmp_path / "floats.npy"
        np.save(floats, np.ones(N_POINTS, dtype=np.float32))
        response = _submit(client, ply, ground_truth=floats)
    elif case == "gt-not-npy":
        fake = tmp_path / "fake.npy"
        fake.write_bytes(b"not numpy")
        response = _submit(client, ply, ground_truth=fake)
    elif case == "gt-field-unknown":
        response = _submit(client, ply, data={"ground_truth_field": "instance_id"})
    elif case == "gt-both":
        response = _submit(
            client, ply, ground_truth=files["gt"], data={"ground_truth_field": "instance"}
        )
    elif case == "params-not-json":
        response = _submit(client, ply, data={"params": "{method: dbscan"})
    elif case == "params-not-object":
        response = _submit(client, ply, data={"params": "[1, 2]"})
    elif case == "params-unknown-key":
        response = _submit(client, ply, params={"methd": "dbscan"})
    elif case == "params-negative-voxel":
        response = _submit(client, ply, params={"voxel_size": -1})
    elif case == "params-bad-device":
        response = _submit(client, ply, params={"device": "tpu"})
    elif case == "params-reserved-option":
        response = _submit(client, ply, params={"options": {"voxel_size": 0.1}})
    elif case == "params-bad-option-name":
        response = _submit(client, ply, params={"options": {"unit..k": 8}})
    elif case == "params-bad-intensity":
        response = _submit(client, ply, params={"intensity": "gray"})
    elif case == "params-intensity-as-option":
        response = _submit(client, ply, params={"options": {"intensity": "grey"}})
    elif case == "params-bad-webhook":
        response = _submit(client, ply, params={"webhook_url": "ftp://example.org/hook"})
    elif case == "voxel-too-small":
        response = _submit(client, ply, params={"voxel_size": 1e-5})
    elif case == "voxel-tiny-las":  # extent from the LAS header
        response = _submit(client, files["las"], params={"voxel_size": 1e-9})
    elif case == "voxel-too-large":
        response = _submit(client, files["npy"], params={"voxel_size": 50})
    elif case == "all-nan-cloud":
        nan = tmp_path / "nan.npy"
        np.save(nan, np.full((N_POINTS, 3), np.nan))
        response = _submit(client, nan)
    elif case.startswith("webhook-"):
        url = {
            "webhook-metadata": "http://169.254.169.254/latest/meta-data/",
            "webhook-loopback": "http://localhost:6379/",
            "webhook-hex-ip": "http://0xa9fea9fe/",
            "webhook-mapped-ipv6": "http://[::ffff:10.0.0.1]/",
            "webhook-unresolvable": "http://user:pw@no-such-host.invalid/hook",
        }[case]
        response = _submit(client, ply, params={"webhook_url": url})
    elif case == "params-nan":
        response = _submit(client, ply, data={"params": '{"voxel_size": NaN}'})
    elif case == "params-nan-option":
        response = _submit(client, ply, data={"params": '{"options": {"eps": Infinity}}'})
    elif case.startswith("option-"):
        method, options = {
            "option-unknown": ("dbscan", {"epz": 1.0}),
            "option-bad-value": ("region-growing", {"k": "many"}),
            "option-without-effect": ("lrgnet", {"seed_fragments": 50}),
            "option-bad-unit-option": ("region-transformer", {"unit.k": 0}),
        }[case]
        response = _submit(client, ply, params={"method": method, "options": options})
    elif case == "params-deep-nesting":
        response = _submit(client, ply, data={"params": "[" * 30000 + "]" * 30000})
    elif case == "unknown-method":
        response = _submit(client, ply, params={"method": "magic"})
    elif case == "missing-file":
        gt_part = {"ground_truth": ("gt.npy", files["gt"].read_bytes())}
        response = client.post("/v1/jobs", data={"params": "{}"}, files=gt_part)
    elif case == "file-as-text":
        gt_part = {"ground_truth": ("gt.npy", files["gt"].read_bytes())}
        response = client.post("/v1/jobs", data={"file": "scene.ply"}, files=gt_part)
    else:  # unknown-field
        response = _submit(client, ply, data={"colour": "red"})
    status, slug = BAD_SUBMISSIONS[case]
    body = _assert_problem(response, status, slug)
    if case == "unknown-method":
        assert "dbscan" in body["methods"] and "region-transformer" in body["methods"]
    if case == "gt-length-mismatch":
        assert str(N_POINTS - 1) in body["detail"] and str(N_POINTS) in body["detail"]
    if case.startswith("webhook-"):
        assert body["field"] == "webhook_url" and "pw" not in body["detail"]
    if case == "params-bad-intensity":
        assert [e["loc"] for e in body["errors"]] == [["intensity"]]
        assert body["detail"].startswith("intensity:") and "'ignore' or 'grey'" in body["detail"]
    if case == "params-intensity-as-option":
        assert "'intensity' is a top-level parameter" in body["detail"]
    if case.startswith("option-"):  # the options model names the option
        name = {"option-unknown": "epz", "option-bad-value": "k"}.get(case)
        name = name or {"option-without-effect": "seed_fragments"}.get(case, "unit.k")
        assert body["field"] == f"options.{name}" and body["option"] == name
        assert name in body["detail"]
    if case.startswith("voxel-"):
        assert body["field"] == "voxel_size"
        limit = body.get("smallest_voxel_size", body.get("largest_voxel_size"))
        assert f"{limit:g} m" in body["detail"]
    # nothing was queued, recorded or left on disk
    assert api.queued_task_ids() == before_tasks
    assert api.ctx.jobs.count_by_status() == before_jobs
    assert not api.spool_files()


def test_intensity_parameter_is_stored_and_shown(api: Api, files: dict[str, Path]) -> None:
    client = api.client()
    default = _submit(client, files["las"], params={"method": "dbscan"}).json()
    assert default["params"]["intensity"] == "ignore"
    response = _submit(client, files["las"], params={"method": "dbscan", "intensity": "grey"})
    assert response.status_code == 202, response.text
    job = response.json()
    assert job["params"]["intensity"] == "grey"
    assert api.ctx.jobs.get(job["id"]).params["intensity"] == "grey"


def test_suggested_voxel_limits_are_accepted(api: Api, files: dict[str, Path]) -> None:
    """The limits a 422 names are themselves accepted, for the decoded and the header path."""
    client = api.client()
    for path in (files["ply"], files["las"]):
        small = _submit(client, path, params={"voxel_size": 1e-4}).json()
        accepted = _submit(client, path, params={"voxel_size": small["smallest_voxel_size"]})
        assert accepted.status_code == 202, accepted.text
        large = _submit(client, path, params={"voxel_size": 99}).json()
        accepted = _submit(client, path, params={"voxel_size": large["largest_voxel_size"]})
        assert accepted.status_code == 202, accepted.text
        assert 0.005 < small["smallest_voxel_size"] < 0.05 < large["largest_voxel_size"] < 2


def test_problem_details_never_hold_server_paths(
    api: Api, files: dict[str, Path], tmp_path: Path
) -> None:
    """A corrupt file, sent in a form or as an upload, is named by the client's file name."""
    client = api.client()
    corrupt = tmp_path / "random.laz"
    corrupt.write_bytes(np.random.default_rng(0).bytes(4096))
    cut = tmp_path / "scan.npy"
    cut.write_bytes(files["npy"].read_bytes()[:-100])
    server_dirs = [str(api.settings.data_dir), str(Path(api.settings.data_dir).resolve())]
    details = []
    for path in (corrupt, cut):
        details.append(_assert_problem(_submit(client, path), 422, "unreadable-file")["detail"])
        upload = client.post(f"/v1/uploads?filename={path.name}", content=path.read_bytes()).json()
        response = client.post("/v1/jobs", json={"upload_id": upload["id"]})
        details.append(_assert_problem(response, 422, "unreadable-file")["detail"])
    for detail, name in zip(details, ["random.laz"] * 2 + ["scan.npy"] * 2, strict=True):
        assert detail.startswith(f"{name}: "), detail
        for marker in (*server_dirs, "/tmp", "form-", "part-", "uploads/", "storage"):
            assert marker not in detail, detail


def test_wrong_media_type_and_broken_forms(api: Api) -> None:
    client = api.client()
    _assert_problem(
        client.post("/v1/jobs", content=b"x", headers={"Content-Type": "text/plain"}),
        415,
        "unsupported-media-type",
    )
    _assert_problem(
        client.post("/v1/jobs", content=b"x", headers={"Content-Type": "multipart/form-data"}),
        400,
        "malformed-form",
    )
    _assert_problem(
        client.post("/v1/jobs", content=b"{nope", headers={"Content-Type": "application/json"}),
        400,
        "invalid-json",
    )
    deep = b'{"upload_id": ' + b"[" * 100000 + b"]" * 100000 + b"}"
    _assert_problem(
        client.post("/v1/jobs", content=deep, headers={"Content-Type": "application/json"}),
        400,
        "invalid-json",
    )
    _assert_problem(client.post("/v1/jobs", json={"upload": "x"}), 422, "invalid-params")
    _assert_problem(client.post("/v1/jobs", json=[1]), 422, "invalid-request")
    _assert_problem(client.post("/v1/jobs", json={"upload_id": "nope"}), 404, "not-found")
    _assert_problem(
        client.post(
            "/v1/jobs", files={"file": ("a.ply", b"x")}, headers={"Idempotency-Key": "\x01"}
        ),
        400,
        "invalid-idempotency-key",
    )
    assert not api.spool_files()


# -- auth, idempotency -----------------------------------------------------------------------


def test_auth_required_and_jobs_isolated_between_keys(api: Api, files: dict[str, Path]) -> None:
    anonymous = api.client(None)
    missing = _assert_problem(anonymous.get("/v1/jobs"), 401, "unauthorized")
    assert "bearer" in anonymous.get("/v1/jobs").headers["www-authenticate"].lower()
    assert "Authorization" in missing["detail"]
    wrong = httpx.Client(base_url=api.url, headers={"Authorization": "Bearer guessed"})
    _assert_problem(wrong.get("/v1/jobs"), 401, "unauthorized")
    basic = httpx.Client(base_url=api.url, headers={"Authorization": f"Basic {KEYS['alice']}"})
    _assert_problem(basic.get("/v1/jobs"), 401, "unauthorized")

    alice, bob = api.client("alice"), api.client("bob")
    job = _submit(alice, files["ply"]).json()
    assert api.ctx.jobs.get(job["id"]).owner != KEYS["alice"]  # no key material stored
    for method, path in (
        ("GET", f"/v1/jobs/{job['id']}"),
        ("GET", f"/v1/jobs/{job['id']}/labels"),
        ("GET", f"/v1/jobs/{job['id']}/result"),
        ("GET", f"/v1/jobs/{job['id']}/metrics"),
        ("POST", f"/v1/jobs/{job['id']}/cancel"),
        ("DELETE", f"/v1/jobs/{job['id']}"),
    ):
        _assert_problem(bob.request(method, path), 404, "not-found")
    assert job["id"] not in [j["id"] for j in bob.get("/v1/jobs?limit=100").json()["items"]]
    assert alice.get(f"/v1/jobs/{job['id']}").json()["status"] == "queued"


def test_auth_off_without_keys(
    redis_server: EmbeddedRedis, tmp_path: Path, files: dict[str, Path], caplog: Any
) -> None:
    from fastapi.testclient import TestClient

    with caplog.at_level("WARNING", logger="regiontx.api"):
        app = create_app(Settings(redis_url=redis_server.url, data_dir=tmp_path))
    assert "authentication is OFF" in caplog.text
    with TestClient(app) as client:
        job = _submit(client, files["npy"]).json()  # type: ignore[arg-type]
        assert client.get(f"/v1/jobs/{job['id']}").status_code == 200
        # the configured default (REGIONTX_DEFAULT_METHOD, set for the tests in conftest.py;
        # tests/test_auto.py checks the shipped one)
        assert job["params"]["method"] == os.environ["REGIONTX_DEFAULT_METHOD"]


def test_ops_endpoints_can_require_a_key(redis_server: EmbeddedRedis, tmp_path: Path) -> None:
    from fastapi.testclient import TestClient

    settings = Settings(
        redis_url=redis_server.url,
        data_dir=tmp_path,
        api_keys=[KEYS["alice"]],
        require_key_for_ops=True,
    )
    with TestClient(create_app(settings)) as client:
        good = {"Authorization": f"Bearer {KEYS['alice']}"}
        bad = {"Authorization": "Bearer guessed"}
        for path in ("/metrics", "/openapi.json", "/docs", "/redoc"):
            _assert_problem(client.get(path), 401, "unauthorized")  # type: ignore[arg-type]
            _assert_problem(client.get(path, headers=bad), 401, "unauthorized")  # type: ignore[arg-type]
            assert client.get(path, headers=good).status_code == 200, path
        assert client.get("/healthz").status_code == 200  # probes stay open
    with TestClient(create_app(settings.model_copy(update={"require_key_for_ops": False}))) as c:
        assert c.get("/metrics").status_code == 200 and c.get("/openapi.json").status_code == 200


def test_redis_down_is_a_503_problem(tmp_path: Path) -> None:
    from fastapi.testclient import TestClient

    app = create_app(Settings(redis_url="redis://127.0.0.1:1/0", data_dir=tmp_path))
    with TestClient(app, raise_server_exceptions=False) as client:
        for path in ("/v1/jobs", "/v1/jobs/abc"):
            response = client.get(path)
            body = _assert_problem(response, 503, "redis-unavailable")  # type: ignore[arg-type]
            assert response.headers["retry-after"] == "2" and "Traceback" not in body["detail"]


def test_idempotency_key_gives_the_same_job(api: Api, files: dict[str, Path]) -> None:
    alice, bob = api.client("alice"), api.client("bob")
    key = {"Idempotency-Key": f"scan-{time.time_ns()}"}
    first = _submit(alice, files["las"], headers=key)
    second = _submit(alice, files["las"], headers=key)
    assert first.status_code == second.status_code == 202
    assert first.json()["id"] == second.json()["id"]
    assert second.headers["idempotent-replayed"] == "true"
    assert "idempotent-replayed" not in first.headers
    assert api.queued_task_ids().count(first.json()["id"]) == 1
    other = _submit(bob, files["las"], headers=key)
    assert other.status_code == 202 and other.json()["id"] != first.json()["id"]


@pytest.mark.parametrize("units", ["km", "", "metres", 3])
def test_an_unknown_unit_is_a_422_naming_the_field(
    api: Api, files: dict[str, Path], units: Any
) -> None:
    client = api.client("alice")
    before_tasks = api.queued_task_ids()
    response = _submit(client, files["ply"], params={"units": units})
    body = _assert_problem(response, 422, "invalid-params")
    if isinstance(units, str):  # a number is pydantic's to refuse (not a string)
        assert body["field"] == "units"
        assert "units must be one of auto, m, cm, mm, ft, us-ft, in" in body["detail"]
    assert "units" in body["detail"]
    assert api.queued_task_ids() == before_tasks


def test_units_travel_with_the_job_and_scale_the_voxel_size_check(
    api: Api, scene: Any, tmp_path: Path
) -> None:
    client = api.client("alice")
    path = tmp_path / "room-mm.npy"
    np.save(path, scene.xyz * 1000.0)  # a room in millimetres: about 5000 units across
    default = _submit(client, path, params={"method": "dbscan"})
    assert default.status_code == 202 and default.json()["params"]["units"] == "auto"
    for units in ("mm", "MM"):
        response = _submit(client, path, params={"voxel_size": 0.05, "units": units})
        assert response.status_code == 202, response.text
        job = response.json()
        assert job["params"]["units"] == "mm" and job["params"]["voxel_size"] == 0.05
        assert api.ctx.jobs.get(job["id"]).params["units"] == "mm"
    # "auto" is checked as metres: 0.05 m voxels on a 5 km cloud, with a hint to say mm
    body = _assert_problem(
        _submit(client, path, params={"voxel_size": 0.05}), 422, "voxel-size-too-small"
    )
    assert "set units to mm" in body["detail"]


def test_idempotency_key_with_a_different_request_is_422(api: Api, files: dict[str, Path]) -> None:
    alice = api.client("alice")
    key = {"Idempotency-Key": f"changed-{time.time_ns()}"}
    first = _submit(alice, files["ply"], params={"method": "dbscan"}, headers=key)
    assert first.status_code == 202
    before = api.queued_task_ids()
    for changed in (
        _submit(alice, files["ply"], params={"method": "dbscan", "seed": 1}, headers=key),
        _submit(alice, files["npy"], params={"method": "dbscan"}, headers=key),
        _submit(
            alice, files["ply"], params={"method": "dbscan"}, headers=key, ground_truth=files["gt"]
        ),
    ):
        body = _assert_problem(changed, 422, "idempotency-key-reused")
        assert body["job_id"] == first.json()["id"]
    assert api.queued_task_ids() == before and not api.spool_files()
    # the same request (same bytes, same params written differently) still replays
    again = _submit(alice, files["ply"], data={"params": '{ "method" : "dbscan" }'}, headers=key)
    assert again.status_code == 202 and again.json()["id"] == first.json()["id"]
    assert again.headers["idempotent-replayed"] == "true"
    # a JSON submission naming an upload: another upload id under the same key is refused
    uploads = [
        alice.post("/v1/uploads?filename=scene.las", content=files["las"].read_bytes()).json()
        for _ in range(2)
    ]
    json_key = {"Idempotency-Key": f"changed-json-{time.time_ns()}"}
    made = alice.post("/v1/jobs", json={"upload_id": uploads[0]["id"]}, headers=json_key)
    assert made.status_code == 202
    other = alice.post("/v1/jobs", json={"upload_id": uploads[1]["id"]}, headers=json_key)
    _assert_problem(other, 422, "idempotency-key-reused")
    same = alice.post("/v1/jobs", json={"upload_id": uploads[0]["id"]}, headers=json_key)
    assert same.status_code == 202 and same.json()["id"] == made.json()["id"]


def test_concurrent_submits_with_one_key_make_one_job(api: Api, files: dict[str, Path]) -> None:
    key = {"Idempotency-Key": f"race-{time.time_ns()}"}
    answers: list[httpx.Response] = []

    def submit() -> None:
        with api.client("alice") as client:
            answers.append(_submit(client, files["npy"], headers=key))

    threads = [threading.Thread(target=submit) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert [a.status_code for a in answers] == [202] * 4
    ids = {a.json()["id"] for a in answers}
    assert len(ids) == 1
    (job_id,) = ids
    assert api.queued_task_ids().count(job_id) == 1
    # the losers' jobs were removed again, files included
    owner = api.ctx.jobs.get(job_id).owner
    mine = [j.id for j in api.ctx.jobs.list(owner, limit=100)[0]]
    assert job_id in mine
    stored = {k.split("/")[1] for k in api.ctx.storage.list_keys("jobs")}
    assert all(api.ctx.jobs.get(i) is not None for i in stored)


# -- streamed uploads ------------------------------------------------------------------------


def _chunks(path: Path, size: int = 65536) -> Iterator[bytes]:
    data = path.read_bytes()
    for start in range(0, len(data), size):
        yield data[start : start + size]


def test_streamed_upload_then_json_job(api: Api, files: dict[str, Path]) -> None:
    alice, bob = api.client("alice"), api.client("bob")
    up = alice.post(
        "/v1/uploads", params={"filename": "big scan.laz"}, content=_chunks(files["laz"])
    )
    assert up.status_code == 201, up.text
    upload = up.json()
    assert upload["filename"] == "big_scan.laz" and upload["bytes"] == files["laz"].stat().st_size
    assert up.headers["location"] == f"/v1/uploads/{upload['id']}"
    assert alice.get(f"/v1/uploads/{upload['id']}").json()["bytes"] == upload["bytes"]
    _assert_problem(bob.get(f"/v1/uploads/{upload['id']}"), 404, "not-found")
    gt = alice.post("/v1/uploads", params={"filename": "gt.npy"}, content=files["gt"].read_bytes())
    assert gt.status_code == 201

    # bob may not use alice's upload
    _assert_problem(bob.post("/v1/jobs", json={"upload_id": upload["id"]}), 404, "not-found")
    response = alice.post(
        "/v1/jobs",
        json={
            "upload_id": upload["id"],
            "ground_truth_upload_id": gt.json()["id"],
            "params": {"method": "region-growing", "min_region_points": 20},
        },
    )
    assert response.status_code == 202, response.text
    job = response.json()
    assert job["input"]["format"] == "laz" and job["input"]["points"] == N_POINTS
    assert job["input"]["ground_truth"] == "file"
    assert job["params"]["min_region_points"] == 20
    assert job["id"] in api.queued_task_ids()
    record = api.ctx.jobs.get(job["id"])
    assert api.ctx.storage.exists(record.input["key"])
    assert api.ctx.storage.exists(record.input["ground_truth_key"])
    # the upload moved into the job: it is gone and cannot start a second job
    assert api.ctx.storage.list_keys(f"uploads/{upload['id']}") == []
    _assert_problem(alice.get(f"/v1/uploads/{upload['id']}"), 404, "not-found")
    _assert_problem(alice.post("/v1/jobs", json={"upload_id": upload["id"]}), 404, "not-found")


def test_format_field_overrides_the_name(api: Api, files: dict[str, Path], tmp_path: Path) -> None:
    odd = tmp_path / "scene.dat"
    odd.write_bytes(files["ply"].read_bytes())
    client = api.client()
    _assert_problem(_submit(client, odd), 415, "unsupported-format")
    response = _submit(client, odd, data={"format": "PLY"})
    assert response.status_code == 202, response.text
    assert response.json()["input"]["format"] == "ply"
    record = api.ctx.jobs.get(response.json()["id"])
    assert record.input["key"].endswith("/input.ply")


def test_vanished_upload_is_404(api: Api, files: dict[str, Path]) -> None:
    alice = api.client()
    up = alice.post("/v1/uploads", params={"filename": "s.ply"}, content=files["ply"].read_bytes())
    api.ctx.storage.delete_prefix(f"uploads/{up.json()['id']}")  # e.g. removed by the sweep
    _assert_problem(alice.post("/v1/jobs", json={"upload_id": up.json()["id"]}), 404, "not-found")


def test_non_finite_metrics_render_as_null(api: Api, files: dict[str, Path]) -> None:
    alice = api.client()
    job_id = _submit(alice, files["ply"], ground_truth=files["gt"]).json()["id"]
    _finish_like_a_worker(api, job_id, np.zeros(N_POINTS, dtype=np.int32), None)
    api.ctx.jobs.update(job_id, metrics={"ari": float("nan"), "miou": float("inf"), "nmi": 0.5})
    response = alice.get(f"/v1/jobs/{job_id}/metrics")
    assert response.status_code == 200
    assert response.json()["ari"] is None and response.json()["miou"] is None
    assert response.json()["nmi"] == 0.5


def test_upload_validation_happens_at_job_time(api: Api, tmp_path: Path) -> None:
    alice = api.client("alice")
    up = alice.post("/v1/uploads", params={"filename": "scan.ply"}, content=b"junk" * 100)
    assert up.status_code == 201
    _assert_problem(
        alice.post("/v1/jobs", json={"upload_id": up.json()["id"]}), 422, "unreadable-file"
    )
    # a refused job leaves the upload in place (fix the format and try again, or delete it)
    assert alice.get(f"/v1/uploads/{up.json()['id']}").status_code == 200
    assert alice.delete(f"/v1/uploads/{up.json()['id']}").status_code == 204
    assert alice.get(f"/v1/uploads/{up.json()['id']}").status_code == 404
    _assert_problem(alice.post("/v1/uploads", content=b""), 422, "empty-upload")


@pytest.mark.anyio
@pytest.mark.parametrize("anyio_backend", ["asyncio"])
async def test_streamed_upload_stops_at_the_limit(api: Api, anyio_backend: str) -> None:
    """413 as soon as the limit is passed: the rest of a 50 MB body is never read."""
    sent = 0

    async def endless() -> Any:
        nonlocal sent
        for _ in range(800):  # 800 x 64 KiB = 50 MiB
            sent += 65536
            yield b"\0" * 65536

    transport = httpx.ASGITransport(app=api.app, raise_app_exceptions=False)
    headers = {"Authorization": f"Bearer {KEYS['alice']}"}
    async with httpx.AsyncClient(transport=transport, base_url="http://api") as client:
        response = await client.post(
            "/v1/uploads", params={"filename": "huge.ply"}, content=endless(), headers=headers
        )
        body = _assert_problem(response, 413, "upload-too-large")
        assert body["max_bytes"] == MAX_UPLOAD
        assert sent < MAX_UPLOAD + 4 * 65536
        # a declared Content-Length over the limit is refused before any byte is read
        declared = await client.post(
            "/v1/uploads",
            content=b"\0" * (MAX_UPLOAD + 1),
            headers={**headers, "Content-Length": str(MAX_UPLOAD + 1)},
        )
        _assert_problem(declared, 413, "upload-too-large")
    assert api.ctx.storage.list_keys("uploads") == [
        k for k in api.ctx.storage.list_keys("uploads") if not k.endswith("huge.ply")
    ]
    assert not api.spool_files()


def test_multipart_over_the_limit_is_413(api: Api, tmp_path: Path) -> None:
    big = tmp_path / "big.ply"
    big.write_bytes(b"\0" * (MAX_UPLOAD + 10))
    before = api.ctx.jobs.count_by_status()
    response = _submit(api.client(), big)
    _assert_problem(response, 413, "upload-too-large")
    assert api.ctx.jobs.count_by_status() == before
    assert not api.spool_files()


# -- listing ---------------------------------------------------------------------------------


def test_list_newest_first_with_cursor_pagination(api: Api, files: dict[str, Path]) -> None:
    carol = api.client("carol")
    ids = [_submit(carol, files["npy"]).json()["id"] for _ in range(5)]
    carol.post(f"/v1/jobs/{ids[0]}/cancel")
    seen: list[str] = []
    url: str | None = "/v1/jobs?limit=2"
    pages = 0
    while url:
        page = carol.get(url)
        assert page.status_code == 200
        body = page.json()
        seen.extend(item["id"] for item in body["items"])
        url = body["links"].get("next")
        assert (url is None) == (body["next_cursor"] is None)
        pages += 1
    assert seen == ids[::-1] and pages == 3
    canceled = carol.get("/v1/jobs", params={"status": "canceled"}).json()
    assert [j["id"] for j in canceled["items"]] == [ids[0]]
    _assert_problem(carol.get("/v1/jobs", params={"cursor": "garbage!"}), 422, "invalid-cursor")
    _assert_problem(carol.get("/v1/jobs", params={"limit": 0}), 422, "invalid-request")
    _assert_problem(carol.get("/v1/jobs", params={"status": "sleeping"}), 422, "invalid-request")


# -- results ---------------------------------------------------------------------------------


def _finish_like_a_worker(api: Api, job_id: str, labels: np.ndarray, gt: np.ndarray | None) -> None:
    """Write labels and results into storage and mark the job succeeded, as the worker does."""
    from model.eval.metrics import evaluate

    record = api.ctx.jobs.get(job_id)
    with api.ctx.storage.local_path(record.input["key"]) as path:
        cloud = mio.read_point_cloud(path)
    tmp = api.settings.data_dir / "worker-out"
    tmp.mkdir(exist_ok=True)
    results = {}
    mio.write_labels(tmp / "labels.npy", labels, "npy")
    api.ctx.storage.put_file(f"jobs/{job_id}/labels.npy", tmp / "labels.npy", move=True)
    results["labels_npy"] = f"jobs/{job_id}/labels.npy"
    for fmt in ("ply", "las", "laz"):
        mio.write_point_cloud(tmp / f"result.{fmt}", cloud, labels)
        api.ctx.storage.put_file(f"jobs/{job_id}/result.{fmt}", tmp / f"result.{fmt}", move=True)
        results[f"result_{fmt}"] = f"jobs/{job_id}/result.{fmt}"
    metrics = {"instances": int(labels.max()) + 1}
    if gt is not None:
        metrics.update({k: float(v) for k, v in evaluate(labels, gt).items()})
    api.ctx.jobs.update(job_id, status="running")
    api.ctx.jobs.update(job_id, progress=0.5, stage="segmenting")
    api.ctx.jobs.update(
        job_id,
        status="succeeded",
        stage="done",
        progress=1.0,
        results=results,
        metrics=metrics,
        instances=metrics["instances"],
    )


def test_downloads_in_every_format(api: Api, files: dict[str, Path], scene: Any) -> None:
    alice = api.client()
    job = _submit(alice, files["ply"], ground_truth=files["gt"]).json()
    job_id = job["id"]
    _assert_problem(alice.get(f"/v1/jobs/{job_id}/labels"), 409, "job-not-succeeded")
    _assert_problem(alice.get(f"/v1/jobs/{job_id}/metrics"), 409, "job-not-succeeded")

    # a running job shows an ETA and a Retry-After
    api.ctx.jobs.update(job_id, status="running", started_at=isoformat(utcnow()))
    api.ctx.jobs.update(job_id, progress=0.25, stage="segmenting")
    time.sleep(0.05)
    running = alice.get(f"/v1/jobs/{job_id}")
    assert running.json()["eta_seconds"] is not None and running.json()["eta_seconds"] > 0
    assert int(running.headers["retry-after"]) >= 1
    api.ctx.jobs.delete(job_id)
    job_id = _submit(alice, files["ply"], ground_truth=files["gt"]).json()["id"]

    rng = np.random.default_rng(0)
    labels = (scene.instances + rng.integers(0, 2, N_POINTS)).astype(np.int32) % 7
    labels[:3] = -1  # points a method did not process
    _finish_like_a_worker(api, job_id, labels, scene.instances)

    done = alice.get(f"/v1/jobs/{job_id}")
    assert done.status_code == 200 and "retry-after" not in done.headers
    view = done.json()
    assert view["status"] == "succeeded" and view["finished_at"] and view["eta_seconds"] is None
    assert {"labels_npy", "labels_json", "labels_csv", "result_ply", "result_las"} <= set(
        view["links"]
    )

    out = api.settings.data_dir / "downloads"
    out.mkdir(exist_ok=True)
    for fmt in ("npy", "json", "csv"):
        response = alice.get(f"/v1/jobs/{job_id}/labels", params={"format": fmt})
        assert response.status_code == 200, response.text
        (out / f"labels.{fmt}").write_bytes(response.content)
        np.testing.assert_array_equal(mio.read_labels(out / f"labels.{fmt}", N_POINTS), labels)
    assert np.load(out / "labels.npy").dtype == np.int32

    for fmt in ("ply", "las", "laz"):
        response = alice.get(f"/v1/jobs/{job_id}/result", params={"format": fmt})
        assert response.status_code == 200
        assert f"{job_id}-instances.{fmt}" in response.headers["content-disposition"]
        (out / f"result.{fmt}").write_bytes(response.content)
        cloud = mio.read_point_cloud(out / f"result.{fmt}")
        np.testing.assert_allclose(cloud.xyz, scene.xyz, atol=1e-3)
        got = np.asarray(cloud.fields["instance"]).astype(np.int64)
        np.testing.assert_array_equal(np.where(labels < 0, -1, got), labels)

    metrics = alice.get(f"/v1/jobs/{job_id}/metrics")
    assert metrics.status_code == 200
    values = metrics.json()
    for name in ("ari", "ami", "nmi", "precision", "recall", "miou", "instances"):
        assert name in values
    assert 0.0 < values["ari"] < 1.0
    _assert_problem(alice.get(f"/v1/jobs/{job_id}/labels?format=xml"), 422, "invalid-request")
    _assert_problem(alice.get(f"/v1/jobs/{job_id}/result?format=obj"), 422, "invalid-request")


def test_metrics_need_ground_truth(api: Api, files: dict[str, Path], scene: Any) -> None:
    alice = api.client()
    job_id = _submit(alice, files["ply"]).json()["id"]
    _finish_like_a_worker(api, job_id, np.zeros(N_POINTS, dtype=np.int32), None)
    _assert_problem(alice.get(f"/v1/jobs/{job_id}/metrics"), 404, "no-ground-truth")
    assert "metrics" not in alice.get(f"/v1/jobs/{job_id}").json()["links"]


def test_cancel_and_delete(api: Api, files: dict[str, Path], scene: Any) -> None:
    alice = api.client()
    queued = _submit(alice, files["ply"]).json()["id"]
    response = alice.post(f"/v1/jobs/{queued}/cancel")
    assert response.status_code == 200 and response.json()["status"] == "canceled"
    assert alice.post(f"/v1/jobs/{queued}/cancel").json()["status"] == "canceled"

    running = _submit(alice, files["ply"]).json()["id"]
    api.ctx.jobs.update(running, status="running")
    response = alice.post(f"/v1/jobs/{running}/cancel")
    assert response.status_code == 202
    assert response.json()["status"] == "running" and response.json()["cancel_requested"]

    done = _submit(alice, files["ply"]).json()["id"]
    _finish_like_a_worker(api, done, np.zeros(N_POINTS, dtype=np.int32), None)
    _assert_problem(alice.post(f"/v1/jobs/{done}/cancel"), 409, "job-finished")

    assert api.ctx.storage.list_keys(f"jobs/{done}")
    assert alice.delete(f"/v1/jobs/{done}").status_code == 204
    assert api.ctx.storage.list_keys(f"jobs/{done}") == []
    _assert_problem(alice.get(f"/v1/jobs/{done}"), 404, "not-found")
    # deleting a running job asks it to stop and removes it
    assert alice.delete(f"/v1/jobs/{running}").status_code == 204
    assert api.ctx.jobs.get(running) is None


def test_expired_results_are_removed_on_access(api: Api, files: dict[str, Path]) -> None:
    alice = api.client()
    job_id = _submit(alice, files["ply"]).json()["id"]
    _finish_like_a_worker(api, job_id, np.zeros(N_POINTS, dtype=np.int32), None)
    api.ctx.jobs.update(job_id, expires_at=isoformat(utcnow()))
    assert job_id in api.ctx.jobs.expired()
    _assert_problem(alice.get(f"/v1/jobs/{job_id}/result"), 404, "expired")
    assert api.ctx.jobs.get(job_id) is None
    assert api.ctx.storage.list_keys(f"jobs/{job_id}") == []


# -- operations ------------------------------------------------------------------------------


def test_prometheus_metrics(api: Api, files: dict[str, Path]) -> None:
    alice = api.client()
    job_id = _submit(alice, files["ply"]).json()["id"]
    alice.get(f"/v1/jobs/{job_id}")
    text = api.client(None).get("/metrics").text
    assert (
        'regiontx_http_requests_total{method="GET",route="/v1/jobs/{job_id}",status="200"}' in text
    )
    assert (
        'regiontx_http_request_duration_seconds_bucket{le="0.005",method="POST",route="/v1/jobs"}'
        in text
    )
    queued = api.ctx.jobs.count_by_status()["queued"]
    assert f'regiontx_jobs{{status="queued"}} {float(queued)}' in text
    assert f"regiontx_queue_depth {float(len(api.queued_task_ids()))}" in text
    assert 'regiontx_job_duration_seconds_count{status="succeeded"}' in text


def test_api_process_never_imports_torch(redis_server: EmbeddedRedis, tmp_path: Path) -> None:
    """Import the app, submit a real file through it, and check torch never got imported."""
    script = f"""
import json, sys
import numpy as np
from fastapi.testclient import TestClient
import model.io as mio
from service.app import create_app
from service.settings import Settings
app = create_app(Settings(redis_url={redis_server.url!r}, data_dir={str(tmp_path)!r}))
path = {str(tmp_path / "c.ply")!r}
mio.write_point_cloud(path, mio.PointCloud(xyz=np.random.default_rng(0).random((50, 3))), None)
with TestClient(app) as client:
    r = client.post("/v1/jobs", files={{"file": ("c.ply", open(path, "rb").read())}},
                    data={{"params": json.dumps({{"method": "region-transformer"}})}})
    assert r.status_code == 202, r.text
    assert client.get(r.headers["location"]).status_code == 200
heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "open3d", "sklearn")
               or m in ("model.nn.network", "model.growth.grow", "model.baselines.classic",
                        "worker.tasks"))
print(json.dumps(heavy))
"""
    result = subprocess.run(
        [sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout.strip().splitlines()[-1]) == []


@pytest.fixture(scope="module")
def s3_endpoint() -> Iterator[str]:
    from moto.server import ThreadedMotoServer

    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    yield f"http://{host}:{port}"
    server.stop()


def test_s3_storage_backend(
    redis_server: EmbeddedRedis,
    s3_endpoint: str,
    files: dict[str, Path],
    scene: Any,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Uploads, validation, results and deletion with S3 storage (a moto server on loopback)."""
    from fastapi.testclient import TestClient

    for name, value in (
        ("AWS_ACCESS_KEY_ID", "testing"),
        ("AWS_SECRET_ACCESS_KEY", "testing"),
        ("AWS_DEFAULT_REGION", "us-east-1"),
    ):
        monkeypatch.setenv(name, value)
    settings = Settings(
        redis_url=redis_server.url,
        data_dir=tmp_path,
        storage_url="s3://regiontx-results/deploy-a",
        s3_endpoint_url=s3_endpoint,
        api_keys=[KEYS["alice"]],
    )
    app = create_app(settings)
    s3 = app.state.ctx.storage
    s3.client.create_bucket(Bucket="regiontx-results")
    headers = {"Authorization": f"Bearer {KEYS['alice']}"}
    with TestClient(app, headers=headers) as client:
        up = client.post(
            "/v1/uploads", params={"filename": "scan.laz"}, content=files["laz"].read_bytes()
        )
        assert up.status_code == 201, up.text
        job = client.post("/v1/jobs", json={"upload_id": up.json()["id"]})
        assert job.status_code == 202, job.text
        job_id = job.json()["id"]
        assert job.json()["input"]["points"] == N_POINTS
        names = [o["Key"] for o in s3.client.list_objects_v2(Bucket="regiontx-results")["Contents"]]
        assert names == [f"deploy-a/jobs/{job_id}/input.laz"]

        labels = (scene.instances % 5).astype(np.int32)
        _finish_like_a_worker(Api(settings, app, ""), job_id, labels, None)
        result = client.get(f"/v1/jobs/{job_id}/result", params={"format": "laz"})
        assert result.status_code == 200
        (tmp_path / "r.laz").write_bytes(result.content)
        cloud = mio.read_point_cloud(tmp_path / "r.laz")
        np.testing.assert_array_equal(np.asarray(cloud.fields["instance"]).astype(np.int32), labels)
        csv = client.get(f"/v1/jobs/{job_id}/labels", params={"format": "csv"})
        (tmp_path / "l.csv").write_bytes(csv.content)
        np.testing.assert_array_equal(mio.read_labels(tmp_path / "l.csv", N_POINTS), labels)

        assert client.delete(f"/v1/jobs/{job_id}").status_code == 204
        assert "Contents" not in s3.client.list_objects_v2(Bucket="regiontx-results")
    # S3 downloads for inspection and text labels went through temp copies, all removed
    assert not [p for p in settings.tmp_dir.rglob("*") if p.is_file()]
