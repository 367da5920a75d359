"""The problem documents for a file `model.io` could not read, worded for the client.

Details name the file by the client's file name and hold no server path.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from service.problems import Problem
from service.redact import scrub_paths


def model_io() -> Any:
    """Return `model.io`, imported on first use (numpy only, no torch)."""
    import model.io

    return model.io


def client_message(exc: BaseException, filename: str, path: Path | None = None) -> str:
    """Return `exc`'s message for the client: server paths replaced by `filename`, prefixed
    with `filename` unless it already names it."""
    message = scrub_paths(str(exc), {path: filename} if path is not None else None)
    return message if message.startswith(filename) else f"{filename}: {message}"


def point_cloud_problem(exc: Exception, filename: str, path: Path | None = None) -> Problem:
    """Return the problem for a model.io error raised while reading `path` (the client's
    `filename`); the detail names the file by `filename` and holds no server path."""
    io = model_io()
    detail = client_message(exc, filename, path)
    if isinstance(exc, io.UnsupportedFormatError):
        return Problem(
            415,
            "unsupported-format",
            "Unsupported point cloud format",
            detail,
            supported=list(io.READ_FORMATS),
        )
    if isinstance(exc, io.EmptyCloudError):
        return Problem(422, "empty-cloud", "The point cloud has no points", detail)
    if isinstance(exc, io.LabelLengthError):
        return Problem(422, "label-length-mismatch", "Ground truth does not match", detail)
    if isinstance(exc, io.PointCloudError):
        return Problem(422, "unreadable-file", "The file cannot be read", detail)
    # A reader tripping over garbage (struct/unicode errors...) is still the file's fault.
    reason = scrub_paths(f"{type(exc).__name__}: {exc}", {path: filename} if path else None)
    return Problem(
        422,
        "unreadable-file",
        "The file cannot be read",
        f"{filename}: not a valid point cloud file ({reason})",
    )
