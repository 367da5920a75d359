"""Result downloads: stored files as attachments, and labels as streamed JSON or CSV text."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numpy as np
from fastapi.responses import FileResponse, StreamingResponse

from service.problems import Problem
from service.storage import CHUNK_BYTES, LocalStorage, Storage

LABEL_MEDIA = {"npy": "application/octet-stream", "json": "application/json", "csv": "text/csv"}
RESULT_MEDIA = {
    "ply": "application/octet-stream",
    "las": "application/vnd.las",
    "laz": "application/vnd.laszip",
    "json": "application/json",
    "geojson": "application/geo+json",
    "csv": "text/csv",
}


def file_download(
    storage: Storage, key: str, media_type: str, filename: str
) -> FileResponse | StreamingResponse:
    """Return stored object `key` as an attachment named `filename` (404 problem if gone)."""
    disposition = {"Content-Disposition": f'attachment; filename="{filename}"'}
    if isinstance(storage, LocalStorage):
        path = storage.path(key)
        if not path.is_file():
            raise Problem(404, "result-missing", "Result not available", f"{filename} is gone")
        return FileResponse(path, media_type=media_type, headers=disposition)

    def chunks() -> Iterator[bytes]:
        with contextlib.closing(storage.open_read(key)) as handle:
            while chunk := handle.read(CHUNK_BYTES):
                yield chunk

    if not storage.exists(key):
        raise Problem(404, "result-missing", "Result not available", f"{filename} is gone")
    return StreamingResponse(chunks(), media_type=media_type, headers=disposition)


def label_text(labels: np.ndarray, separator: str) -> str:
    """Return the labels as decimal text joined by `separator` (formatted once per value)."""
    values, inverse = np.unique(labels, return_inverse=True)
    words = np.array([str(int(v)) for v in values], dtype=object)[inverse.reshape(-1)]
    return separator.join(words)


def labels_text_stream(storage: Storage, key: str, fmt: str) -> Iterator[bytes]:
    """Yield the labels as `{"labels": [...]}` (json) or one per line (csv), in chunks.

    Both are what `model.io.write_labels` writes and `model.io.read_labels` reads.
    """
    step = 1 << 20
    with storage.local_path(key) as path:
        labels = np.load(path, mmap_mode="r", allow_pickle=False).reshape(-1)
        if fmt == "json":
            yield b'{"labels": ['
        for start in range(0, labels.shape[0], step):
            chunk = np.asarray(labels[start : start + step])
            if fmt == "json":
                yield (b", " if start else b"") + label_text(chunk, ", ").encode()
            else:
                yield label_text(chunk, "\n").encode() + b"\n"
        if fmt == "json":
            yield b"]}"
