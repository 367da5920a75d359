"""Both storage backends: a local directory and S3 through a real moto server on loopback."""

from __future__ import annotations

import io
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.settings import Settings
from service.storage import (
    LocalStorage,
    ObjectNotFoundError,
    S3Storage,
    Storage,
    StorageError,
    StorageKeyError,
    UploadTooLargeError,
    get_storage,
    safe_filename,
)


@pytest.fixture(scope="module")
def s3_endpoint() -> Iterator[str]:
    from moto.server import ThreadedMotoServer

    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    yield f"http://{host}:{port}"
    server.stop()


@pytest.fixture
def aws_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")


@pytest.fixture(params=["local", "s3"])
def storage(
    request: pytest.FixtureRequest, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> Storage:
    if request.param == "local":
        return get_storage(Settings(data_dir=tmp_path))
    endpoint = request.getfixturevalue("s3_endpoint")
    request.getfixturevalue("aws_env")
    bucket = f"bucket-{abs(hash(str(tmp_path))) % 10**8}"
    backend = get_storage(
        Settings(
            data_dir=tmp_path,
            storage_url=f"s3://{bucket}/some/prefix",
            s3_endpoint_url=endpoint,
        )
    )
    assert isinstance(backend, S3Storage)
    backend.client.create_bucket(Bucket=bucket)
    return backend


def test_round_trip_file_stream_and_bytes(storage: Storage, tmp_path: Path) -> None:
    source = tmp_path / "cloud.ply"
    payload = bytes(range(256)) * 5000  # > one chunk
    source.write_bytes(payload)
    storage.put_file("jobs/j1/input.ply", source)
    assert source.exists()  # copied, not moved
    assert storage.exists("jobs/j1/input.ply") and storage.size("jobs/j1/input.ply") == len(payload)
    with storage.open_read("jobs/j1/input.ply") as handle:
        assert handle.read() == payload
    with storage.local_path("jobs/j1/input.ply") as path:
        assert path.suffix == ".ply" and path.read_bytes() == payload

    chunks = [b"a" * 1000, b"b" * 2000, b"c"]
    assert storage.put_stream("uploads/u1/scene.las", iter(chunks), max_bytes=3001) == 3001
    assert storage.size("uploads/u1/scene.las") == 3001
    assert storage.put_stream("uploads/u1/other.bin", io.BytesIO(b"xyz" * 10)) == 30
    storage.put_bytes("jobs/j1/labels.npy", b"\x93NUMPY")
    assert storage.list_keys("jobs/j1") == ["jobs/j1/input.ply", "jobs/j1/labels.npy"]

    moved = tmp_path / "moved.bin"
    moved.write_bytes(b"moving")
    storage.put_file("jobs/j1/ground_truth.npy", moved, move=True)
    assert not moved.exists()
    with storage.open_read("jobs/j1/ground_truth.npy") as handle:
        assert handle.read() == b"moving"


def test_stream_over_limit_leaves_nothing(storage: Storage) -> None:
    def endless() -> Iterator[bytes]:
        while True:
            yield b"x" * 4096

    with pytest.raises(UploadTooLargeError, match="10000 bytes"):
        storage.put_stream("uploads/u2/big.ply", endless(), max_bytes=10_000)
    assert not storage.exists("uploads/u2/big.ply")
    assert storage.list_keys("uploads/u2") == []


def test_missing_objects_and_delete_prefix(storage: Storage) -> None:
    assert not storage.exists("jobs/none/labels.npy")
    with pytest.raises(ObjectNotFoundError):
        storage.open_read("jobs/none/labels.npy")
    with pytest.raises(ObjectNotFoundError):
        storage.size("jobs/none/labels.npy")
    with pytest.raises(ObjectNotFoundError), storage.local_path("jobs/none/labels.npy"):
        pass
    for name in ("a.npy", "b.ply", "sub/c.las"):
        storage.put_bytes(f"jobs/j9/{name}", b"1")
    storage.put_bytes("jobs/j90/keep.npy", b"1")  # a sibling sharing the id prefix
    assert storage.delete_prefix("jobs/j9") == 3
    assert storage.list_keys("jobs/j9") == []
    assert storage.exists("jobs/j90/keep.npy")
    assert storage.delete_prefix("jobs/j9") == 0
    storage.delete("jobs/j90/keep.npy")
    assert not storage.exists("jobs/j90/keep.npy")


@pytest.mark.parametrize("key", ["", "/etc/passwd", "../x", "jobs/../x", "jobs//x", "jobs/a b"])
def test_unsafe_keys_are_refused(tmp_path: Path, key: str) -> None:
    with pytest.raises(StorageKeyError):
        LocalStorage(tmp_path).put_bytes(key, b"1")


def test_safe_filename_and_bad_url(tmp_path: Path) -> None:
    assert safe_filename("../../etc/passwd") == "passwd"
    assert safe_filename("C:\\scans\\my scan (1).laz") == "my_scan_1_.laz"
    assert safe_filename("...") == "upload"
    with pytest.raises(StorageError, match="s3://"):
        from service.storage import parse_s3_url

        parse_s3_url("s3:///nobucket")


def test_move_between_keys(storage: Storage) -> None:
    storage.put_bytes("uploads/u5/scan.laz", b"laz bytes")
    storage.move("uploads/u5/scan.laz", "jobs/j5/input.laz")
    assert not storage.exists("uploads/u5/scan.laz")
    with storage.open_read("jobs/j5/input.laz") as handle:
        assert handle.read() == b"laz bytes"
    with pytest.raises(ObjectNotFoundError):
        storage.move("uploads/u5/scan.laz", "jobs/j5/again.laz")


def test_listing_survives_a_folder_deleted_while_it_looks(tmp_path: Path, monkeypatch) -> None:
    import os
    import shutil

    from service.storage import LocalStorage

    storage = LocalStorage(tmp_path)
    for name in ("input.ply", "tiles/parts/0.npy", "tiles/parts/1.npy"):
        storage.put_bytes(f"jobs/j1/{name}", b"1")
    real_walk, tiles = os.walk, tmp_path / "jobs" / "j1" / "tiles"

    def walk_while_a_worker_deletes(top, *args, **kwargs):
        # the worker's clean-up removes the tiles between the listing of jobs/j1 and the
        # descent into it, as it did under load in CI (Path.rglob raised there)
        for step in real_walk(top, *args, **kwargs):
            yield step
            shutil.rmtree(tiles, ignore_errors=True)

    monkeypatch.setattr(os, "walk", walk_while_a_worker_deletes)
    assert storage.list_keys("jobs/j1") == ["jobs/j1/input.ply"]
    storage.put_bytes("jobs/j1/tiles/parts/0.npy", b"1")
    assert storage.delete_prefix("jobs/j1") == 1  # the tiles went before they were counted
    assert storage.list_keys("jobs/j1") == []
