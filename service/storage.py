"""Where uploads and results live: a local directory (default) or S3-compatible storage.

Keys are relative POSIX paths such as `uploads/<upload_id>/<filename>`,
`jobs/<job_id>/input.<ext>`, `jobs/<job_id>/labels.npy`, `jobs/<job_id>/result.ply`.
`get_storage(settings)` picks the backend from `REGIONTX_STORAGE_URL`.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path, PurePosixPath
from typing import IO, TYPE_CHECKING, Any, BinaryIO
from urllib.parse import urlsplit

if TYPE_CHECKING:
    from service.settings import Settings

CHUNK_BYTES = 1024 * 1024
_KEY_PART = re.compile(r"^[A-Za-z0-9._-]+$")


class StorageError(Exception):
    """Storage is misconfigured or unreachable."""


class StorageKeyError(ValueError):
    """A key that is not a safe relative path (empty part, '..', odd characters)."""


class ObjectNotFoundError(KeyError):
    """No object under that key."""


class UploadTooLargeError(ValueError):
    """A streamed upload passed its size limit (the partial object is removed)."""

    def __init__(self, max_bytes: int) -> None:
        super().__init__(f"upload is larger than the limit of {max_bytes} bytes")
        self.max_bytes = max_bytes


def check_key(key: str) -> str:
    """Return `key` when it is a safe relative key; raises StorageKeyError otherwise."""
    parts = key.split("/")
    if not key or any(p in ("", ".", "..") or not _KEY_PART.match(p) for p in parts):
        raise StorageKeyError(f"invalid storage key {key!r}")
    return key


def safe_filename(name: str, fallback: str = "upload") -> str:
    """Return the base name of a client-given file name, reduced to safe characters."""
    base = PurePosixPath(name.replace("\\", "/")).name
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "_", base).strip("._")
    return cleaned[:200] or fallback


def _chunks(source: Iterable[bytes] | IO[bytes]) -> Iterator[bytes]:
    if hasattr(source, "read"):
        reader: Any = source
        while chunk := reader.read(CHUNK_BYTES):
            yield chunk
    else:
        yield from source  # type: ignore[misc]


class Storage:
    """Interface of both backends (see the module docstring for the key layout)."""

    def put_file(self, key: str, path: Path | str, *, move: bool = False) -> None:
        """Store the file at `path` under `key` (moving it when `move` and cheap)."""
        raise NotImplementedError

    def put_stream(
        self, key: str, source: Iterable[bytes] | IO[bytes], max_bytes: int | None = None
    ) -> int:
        """Store bytes from an iterator or binary file object; returns the byte count.

        Raises UploadTooLargeError as soon as more than `max_bytes` arrived, leaving nothing
        stored under `key`.
        """
        raise NotImplementedError

    def put_bytes(self, key: str, data: bytes) -> None:
        """Store `data` under `key`."""
        self.put_stream(key, [data])

    def move(self, source_key: str, target_key: str) -> None:
        """Move the object `source_key` to `target_key`; raises ObjectNotFoundError."""
        raise NotImplementedError

    def open_read(self, key: str) -> BinaryIO:
        """Return a binary file object reading `key`; raises ObjectNotFoundError."""
        raise NotImplementedError

    def local_path(self, key: str) -> contextlib.AbstractContextManager[Path]:
        """Return a context manager giving a local file path with the object's bytes."""
        raise NotImplementedError

    def exists(self, key: str) -> bool:
        """Return whether an object is stored under `key`."""
        raise NotImplementedError

    def size(self, key: str) -> int:
        """Return the size in bytes of `key`; raises ObjectNotFoundError."""
        raise NotImplementedError

    def delete(self, key: str) -> None:
        """Remove `key` if present."""
        raise NotImplementedError

    def delete_prefix(self, prefix: str) -> int:
        """Remove every object whose key starts with `prefix/`; returns how many."""
        raise NotImplementedError

    def list_keys(self, prefix: str) -> list[str]:
        """Return the keys stored under `prefix/`, sorted."""
        raise NotImplementedError


class LocalStorage(Storage):
    """Objects as files under `root`; writes go to a temp file first, then rename."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, key: str) -> Path:
        """Return the file path of `key` (it may not exist)."""
        return self.root / check_key(key)

    def _temp_beside(self, target: Path) -> tuple[int, Path]:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix=".partial-", dir=target.parent)
        return fd, Path(name)

    def put_file(self, key: str, path: Path | str, *, move: bool = False) -> None:
        """Store the file at `path` under `key` (a rename when `move` on the same disk)."""
        target = self.path(key)
        target.parent.mkdir(parents=True, exist_ok=True)
        if move:
            try:
                os.replace(path, target)
                return
            except OSError:
                pass  # another filesystem: copy, then remove the source
        fd, tmp = self._temp_beside(target)
        os.close(fd)
        try:
            shutil.copyfile(path, tmp)
            os.replace(tmp, target)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        if move:
            Path(path).unlink(missing_ok=True)

    def put_stream(
        self, key: str, source: Iterable[bytes] | IO[bytes], max_bytes: int | None = None
    ) -> int:
        """Write the chunks to a temp file beside the target, then rename; returns bytes."""
        target = self.path(key)
        fd, tmp = self._temp_beside(target)
        total = 0
        try:
            with os.fdopen(fd, "wb") as handle:
                for chunk in _chunks(source):
                    total += len(chunk)
                    if max_bytes is not None and total > max_bytes:
                        raise UploadTooLargeError(max_bytes)
                    handle.write(chunk)
            os.replace(tmp, target)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        return total

    def move(self, source_key: str, target_key: str) -> None:
        """Rename the file of `source_key` to `target_key`."""
        source, target = self.path(source_key), self.path(target_key)
        if not source.is_file():
            raise ObjectNotFoundError(source_key)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(source, target)

    def open_read(self, key: str) -> BinaryIO:
        """Return the open file of `key`; raises ObjectNotFoundError."""
        try:
            return open(self.path(key), "rb")
        except FileNotFoundError as exc:
            raise ObjectNotFoundError(key) from exc

    @contextlib.contextmanager
    def local_path(self, key: str) -> Iterator[Path]:
        """Yield the stored file itself (no copy)."""
        path = self.path(key)
        if not path.is_file():
            raise ObjectNotFoundError(key)
        yield path

    def exists(self, key: str) -> bool:
        """Return whether the file of `key` exists."""
        return self.path(key).is_file()

    def size(self, key: str) -> int:
        """Return the size of the file of `key`."""
        try:
            return self.path(key).stat().st_size
        except FileNotFoundError as exc:
            raise ObjectNotFoundError(key) from exc

    def delete(self, key: str) -> None:
        """Remove the file of `key` if present."""
        self.path(key).unlink(missing_ok=True)

    def delete_prefix(self, prefix: str) -> int:
        """Remove the directory `prefix` and everything in it; returns the files removed."""
        directory = self.path(prefix.rstrip("/"))
        if not directory.is_dir():
            return 0
        count = sum(1 for _ in _files_under(directory))
        shutil.rmtree(directory, ignore_errors=True)
        return count

    def list_keys(self, prefix: str) -> list[str]:
        """Return the keys of the files under `prefix`."""
        directory = self.path(prefix.rstrip("/"))
        if not directory.is_dir():
            return []
        return sorted(
            p.relative_to(self.root).as_posix()
            for p in _files_under(directory)
            if not p.name.startswith(".partial-")
        )


def _files_under(directory: Path) -> Iterator[Path]:
    """Yield the files below `directory`, skipping folders that vanish while it looks (a
    worker deleting a job's tiles as the API lists them): os.walk ignores those, where
    Path.rglob raises FileNotFoundError."""
    for folder, _, names in os.walk(directory):
        for name in names:
            path = Path(folder) / name
            if path.is_file():
                yield path


class S3Storage(Storage):
    """Objects in an S3 bucket under a key prefix (boto3; any S3-compatible endpoint)."""

    def __init__(
        self,
        bucket: str,
        prefix: str = "",
        endpoint_url: str | None = None,
        tmp_dir: Path | str | None = None,
    ) -> None:
        import boto3
        from boto3.s3.transfer import TransferConfig

        self.bucket = bucket
        self.prefix = prefix.strip("/")
        self.tmp_dir = Path(tmp_dir) if tmp_dir is not None else None
        self.client = boto3.client("s3", endpoint_url=endpoint_url)
        self.transfer = TransferConfig(multipart_chunksize=16 * CHUNK_BYTES)

    def _name(self, key: str) -> str:
        check_key(key)
        return f"{self.prefix}/{key}" if self.prefix else key

    def _missing(self, exc: Exception) -> bool:
        code = getattr(exc, "response", {}).get("Error", {}).get("Code", "")
        return code in ("404", "NoSuchKey", "NotFound")

    def _tempfile(self) -> tuple[int, Path]:
        if self.tmp_dir is not None:
            self.tmp_dir.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix="s3-", dir=self.tmp_dir)
        return fd, Path(name)

    def put_file(self, key: str, path: Path | str, *, move: bool = False) -> None:
        """Upload the file at `path` (multipart for large files); removes it when `move`."""
        self.client.upload_file(str(path), self.bucket, self._name(key), Config=self.transfer)
        if move:
            Path(path).unlink(missing_ok=True)

    def put_stream(
        self, key: str, source: Iterable[bytes] | IO[bytes], max_bytes: int | None = None
    ) -> int:
        """Spool the chunks to a local temp file (counting), then upload; returns bytes."""
        fd, tmp = self._tempfile()
        total = 0
        try:
            with os.fdopen(fd, "wb") as handle:
                for chunk in _chunks(source):
                    total += len(chunk)
                    if max_bytes is not None and total > max_bytes:
                        raise UploadTooLargeError(max_bytes)
                    handle.write(chunk)
            self.put_file(key, tmp)
        finally:
            tmp.unlink(missing_ok=True)
        return total

    def move(self, source_key: str, target_key: str) -> None:
        """Copy the object to `target_key` (multipart for large ones), then delete it."""
        if not self.exists(source_key):
            raise ObjectNotFoundError(source_key)
        source = {"Bucket": self.bucket, "Key": self._name(source_key)}
        self.client.copy(source, self.bucket, self._name(target_key), Config=self.transfer)
        self.delete(source_key)

    def open_read(self, key: str) -> BinaryIO:
        """Return the streaming body of the object; raises ObjectNotFoundError."""
        try:
            response = self.client.get_object(Bucket=self.bucket, Key=self._name(key))
        except self.client.exceptions.NoSuchKey as exc:
            raise ObjectNotFoundError(key) from exc
        return response["Body"]

    @contextlib.contextmanager
    def local_path(self, key: str) -> Iterator[Path]:
        """Download the object to a temp file, yield its path, remove it afterwards."""
        fd, tmp = self._tempfile()
        os.close(fd)
        suffix = PurePosixPath(key).suffix
        named = tmp.with_name(tmp.name + suffix)  # readers may pick the format by extension
        try:
            try:
                self.client.download_file(self.bucket, self._name(key), str(tmp))
            except Exception as exc:
                if self._missing(exc):
                    raise ObjectNotFoundError(key) from exc
                raise
            os.replace(tmp, named)
            yield named
        finally:
            tmp.unlink(missing_ok=True)
            named.unlink(missing_ok=True)

    def exists(self, key: str) -> bool:
        """Return whether the object exists (a HEAD request)."""
        try:
            self.client.head_object(Bucket=self.bucket, Key=self._name(key))
        except Exception as exc:
            if self._missing(exc):
                return False
            raise
        return True

    def size(self, key: str) -> int:
        """Return the object's ContentLength."""
        try:
            head = self.client.head_object(Bucket=self.bucket, Key=self._name(key))
        except Exception as exc:
            if self._missing(exc):
                raise ObjectNotFoundError(key) from exc
            raise
        return int(head["ContentLength"])

    def delete(self, key: str) -> None:
        """Remove the object if present."""
        self.client.delete_object(Bucket=self.bucket, Key=self._name(key))

    def _names_under(self, prefix: str) -> Iterator[str]:
        start = self._name(prefix.rstrip("/")) + "/"
        paginator = self.client.get_paginator("list_objects_v2")
        for page in paginator.paginate(Bucket=self.bucket, Prefix=start):
            for item in page.get("Contents", []):
                yield item["Key"]

    def delete_prefix(self, prefix: str) -> int:
        """Remove every object under `prefix/` (batches of 1000); returns how many."""
        names = list(self._names_under(prefix))
        for start in range(0, len(names), 1000):
            batch = [{"Key": name} for name in names[start : start + 1000]]
            self.client.delete_objects(Bucket=self.bucket, Delete={"Objects": batch})
        return len(names)

    def list_keys(self, prefix: str) -> list[str]:
        """Return the keys under `prefix/`, without the storage prefix."""
        cut = len(self.prefix) + 1 if self.prefix else 0
        return sorted(name[cut:] for name in self._names_under(prefix))


def parse_s3_url(url: str) -> tuple[str, str]:
    """Return (bucket, prefix) of `s3://bucket/prefix`; raises StorageError otherwise."""
    parts = urlsplit(url)
    if parts.scheme != "s3" or not parts.netloc:
        raise StorageError(f"storage URL must look like s3://bucket/prefix, got {url!r}")
    return parts.netloc, parts.path.strip("/")


def get_storage(settings: Settings) -> Storage:
    """Return the storage backend the settings select (local directory unless s3://)."""
    if settings.storage_url:
        bucket, prefix = parse_s3_url(settings.storage_url)
        return S3Storage(
            bucket, prefix, endpoint_url=settings.s3_endpoint_url, tmp_dir=settings.tmp_dir
        )
    return LocalStorage(settings.storage_dir)
