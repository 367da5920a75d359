"""A streaming multipart/form-data reader that writes file parts straight to disk.

Starlette's form parser spools files into the system temp dir and knows no total size
limit. This one writes each file part into a directory we choose (on the data disk), counts
bytes while the body streams in, and stops with UploadTooLargeError the moment a part passes
its limit, so a 20 GB upload never sits in memory and an oversized one is refused early.
"""

from __future__ import annotations

import contextlib
import hashlib
import shutil
import tempfile
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, parse_options_header

from service.storage import UploadTooLargeError, safe_filename

MAX_FIELD_BYTES = 64 * 1024
MAX_PARTS = 16


class MalformedFormError(ValueError):
    """The request body is not valid multipart/form-data (or breaks a part limit)."""


@dataclass
class SavedFile:
    """One uploaded file part, saved under a safe name in the form's directory."""

    field_name: str
    filename: str
    path: Path
    size: int
    sha256: str | None = None  # hex digest of the content, when the parse was asked for it


@dataclass
class ParsedForm:
    """Text fields and saved files of one request; `close()` removes the files."""

    directory: Path
    fields: dict[str, str] = field(default_factory=dict)
    files: dict[str, SavedFile] = field(default_factory=dict)

    def close(self) -> None:
        """Delete the directory holding the saved files."""
        shutil.rmtree(self.directory, ignore_errors=True)


class _Collector:
    """python-multipart callbacks that route field bytes to memory and file bytes to disk."""

    def __init__(self, form: ParsedForm, max_file_bytes: int, hash_files: bool = False) -> None:
        self.form = form
        self.max_file_bytes = max_file_bytes
        self.hash_files = hash_files
        self._hash: Any = None
        self.parts = 0
        self._header_name = b""
        self._header_value = b""
        self._disposition = b""
        self._name = ""
        self._filename: str | None = None
        self._data = bytearray()
        self._handle: IO[bytes] | None = None
        self._size = 0

    def on_part_begin(self) -> None:
        self.parts += 1
        if self.parts > MAX_PARTS:
            raise MalformedFormError(f"too many form parts (at most {MAX_PARTS})")
        self._disposition = b""
        self._data = bytearray()
        self._size = 0

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._header_name += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._header_value += data[start:end]

    def on_header_end(self) -> None:
        if self._header_name.lower() == b"content-disposition":
            self._disposition = self._header_value
        self._header_name = b""
        self._header_value = b""

    def on_headers_finished(self) -> None:
        _, options = parse_options_header(self._disposition)
        if b"name" not in options:
            raise MalformedFormError("a form part has no name in its Content-Disposition")
        self._name = options[b"name"].decode("utf-8", "replace")
        if self._name in self.form.fields or self._name in self.form.files:
            raise MalformedFormError(f"form field {self._name!r} was sent twice")
        if b"filename" in options:
            self._filename = options[b"filename"].decode("utf-8", "replace")
            # A per-part subdirectory keeps the client's (sanitised) name and extension.
            part_dir = Path(tempfile.mkdtemp(prefix="part-", dir=self.form.directory))
            path = part_dir / safe_filename(self._filename, fallback=self._name)
            self._handle = open(path, "wb")  # noqa: SIM115 - closed in on_part_end/close
            self._hash = hashlib.sha256() if self.hash_files else None
        else:
            self._filename = None
            self._handle = None

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        size = end - start
        if self._handle is None:
            if len(self._data) + size > MAX_FIELD_BYTES:
                raise MalformedFormError(
                    f"form field {self._name!r} is longer than {MAX_FIELD_BYTES} bytes"
                )
            self._data.extend(data[start:end])
            return
        self._size += size
        if self._size > self.max_file_bytes:
            raise UploadTooLargeError(self.max_file_bytes)
        self._handle.write(data[start:end])
        if self._hash is not None:
            self._hash.update(data[start:end])

    def on_part_end(self) -> None:
        if self._handle is None:
            self.form.fields[self._name] = self._data.decode("utf-8", "replace")
            return
        self._handle.close()
        path = Path(self._handle.name)
        self._handle = None
        digest = self._hash.hexdigest() if self._hash is not None else None
        self.form.files[self._name] = SavedFile(
            self._name, self._filename or path.name, path, self._size, digest
        )

    def close(self) -> None:
        if self._handle is not None:
            self._handle.close()
            self._handle = None


async def parse_multipart(
    content_type: str,
    stream: AsyncIterator[bytes],
    directory: Path,
    max_file_bytes: int,
    hash_files: bool = False,
) -> ParsedForm:
    """Read a multipart body into a ParsedForm whose files lie under a new dir in `directory`.

    With `hash_files`, every saved file carries the SHA-256 of its content (computed while
    it streams in, for Idempotency-Key checks).

    Raises MalformedFormError for a broken body and UploadTooLargeError as soon as one file
    part passes `max_file_bytes`; in both cases nothing is left on disk.
    """
    _, params = parse_options_header(content_type)
    boundary = params.get(b"boundary")
    if not boundary:
        raise MalformedFormError("multipart/form-data request without a boundary")
    directory.mkdir(parents=True, exist_ok=True)
    form = ParsedForm(Path(tempfile.mkdtemp(prefix="form-", dir=directory)))
    collector = _Collector(form, max_file_bytes, hash_files)
    callbacks = {
        name: getattr(collector, name)
        for name in (
            "on_part_begin",
            "on_part_data",
            "on_part_end",
            "on_header_field",
            "on_header_value",
            "on_header_end",
            "on_headers_finished",
        )
    }
    parser = MultipartParser(boundary, callbacks)  # type: ignore[arg-type]
    try:
        async for chunk in stream:
            parser.write(chunk)
        parser.finalize()
    except FormParserError as exc:
        collector.close()
        form.close()
        raise MalformedFormError(f"the multipart body is malformed: {exc}") from exc
    except BaseException:
        collector.close()
        form.close()
        raise
    with contextlib.suppress(Exception):
        collector.close()
    return form
