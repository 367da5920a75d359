"""Helpers shared by the format modules: file checks and colour/field conversion."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from model.io.cloud import PathLike
from model.io.errors import CorruptFileError, EmptyCloudError, PointCloudError

# Names under which files commonly store colour channels, lowercased.
COLOR_NAMES: tuple[tuple[str, str, str], ...] = (
    ("red", "green", "blue"),
    ("r", "g", "b"),
    ("diffuse_red", "diffuse_green", "diffuse_blue"),
    ("colorred", "colorgreen", "colorblue"),
)


_COLOR_BLOCK = 1 << 16
_REASON_CHARS = 200
# Time limits raised into running code (Celery's) are not the file's fault.
_PASS_THROUGH = frozenset({"SoftTimeLimitExceeded", "TimeLimitExceeded"})


def one_line(err: BaseException) -> str:
    """Return the first non-blank line of `err`'s message (or its type name), at most 200 chars.

    Library errors (C++ exceptions from libE57Format, Rust panics from lazrs) often span many
    lines; a user gets one.
    """
    for line in str(err).splitlines():
        if line.strip():
            return line.strip()[:_REASON_CHARS]
    return type(err).__name__


@contextmanager
def library_errors(path: PathLike, what: str) -> Iterator[None]:
    """Turn any exception a decoding library raises inside the block into a CorruptFileError.

    Rust panics (pyo3's PanicException derives from BaseException, not Exception) are caught
    too; PointCloudError, KeyboardInterrupt, SystemExit, GeneratorExit and MemoryError pass.
    The message is `{path}: {what} ({first line of the library's message})`.
    """
    try:
        yield
    except (PointCloudError, KeyboardInterrupt, SystemExit, GeneratorExit, MemoryError):
        raise
    except BaseException as err:  # a decoder panic must not escape as a traceback
        if type(err).__name__ in _PASS_THROUGH:
            raise
        raise CorruptFileError(f"{path}: {what} ({one_line(err)})") from err


def checked_file(path: PathLike) -> int:
    """Return the size in bytes of `path`; raise PointCloudError if it is missing or empty."""
    p = Path(path)
    if not p.exists():
        raise PointCloudError(f"{p}: file not found")
    if not p.is_file():
        raise PointCloudError(f"{p}: not a regular file")
    size = p.stat().st_size
    if size == 0:
        raise EmptyCloudError(f"{p}: the file is empty (0 bytes)")
    return size


def to_uint8_colors(values: np.ndarray) -> np.ndarray:
    """Return colours as uint8 (N, 3) from uint8, 16-bit, or 0..1 / 0..255 float channels.

    16-bit channels are scaled by 1/257 (65535 -> 255) unless every value is at most 255,
    which some writers store unscaled. Floats all within [0, 1] are scaled by 255.
    """
    values = np.asarray(values)
    if values.dtype == np.uint8:
        return values
    if values.size == 0:
        return values.astype(np.uint8)
    if np.issubdtype(values.dtype, np.floating):
        finite = np.where(np.isfinite(values), values, 0.0)
        if finite.max() <= 1.0 and finite.min() >= 0.0:
            finite = finite * 255.0
        return np.clip(np.round(finite), 0, 255).astype(np.uint8)
    scaled = values.max() > 255
    out = np.empty(values.shape, dtype=np.uint8)
    # Converted in blocks so a 50M-point cloud needs no full-size int64 temporary.
    for start in range(0, len(values), _COLOR_BLOCK):
        block = values[start : start + _COLOR_BLOCK].astype(np.int64)
        if scaled:
            block = (block + 128) // 257
        out[start : start + _COLOR_BLOCK] = np.clip(block, 0, 255)
    return out


def find_color_names(names: list[str]) -> tuple[str, str, str] | None:
    """Return the three names (as spelled in `names`) holding r, g, b, or None if absent."""
    lower = {name.lower(): name for name in names}
    for triple in COLOR_NAMES:
        if all(channel in lower for channel in triple):
            return (lower[triple[0]], lower[triple[1]], lower[triple[2]])
    return None


def field_name(name: str, taken: set[str] | None = None) -> str:
    """Return the name a file's scalar field gets in PointCloud.fields.

    Lowercased; a CloudCompare-style `scalar_` prefix is dropped unless that would clash.
    """
    lowered = name.lower()
    if lowered.startswith("scalar_") and len(lowered) > len("scalar_"):
        stripped = lowered[len("scalar_") :]
        if taken is None or stripped not in taken:
            return stripped
    return lowered


def labels_for_output(labels: np.ndarray | None, n_points: int, finite: np.ndarray) -> np.ndarray:
    """Return int64 labels of length n_points with -1 forced on non-finite points."""
    from model.io.errors import LabelLengthError

    if labels is None:
        raise ValueError("labels_for_output needs labels")
    arr = np.asarray(labels)
    if arr.ndim != 1 or len(arr) != n_points:
        raise LabelLengthError(
            f"got {arr.shape[0] if arr.ndim else 0} labels for {n_points} points; "
            "there must be exactly one label per point"
        )
    if not np.issubdtype(arr.dtype, np.integer):
        if not np.issubdtype(arr.dtype, np.floating) or not np.all(np.isfinite(arr)):
            raise PointCloudError("labels must be integers")
        if np.any(arr != np.round(arr)):
            raise PointCloudError("labels must be integers")
    out = arr.astype(np.int64)
    out[~finite] = -1
    return out
