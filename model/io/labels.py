"""Per-point label files: reading ground truth or predictions, writing predictions."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from model.io.cloud import PathLike
from model.io.common import checked_file
from model.io.errors import (
    CorruptFileError,
    LabelLengthError,
    PointCloudError,
    UnsupportedFormatError,
)
from model.io.textfmt import format_rows

LABEL_FORMATS = ("npy", "csv", "txt", "json", "label")


def _label_format(path: PathLike, format: str | None) -> str:
    fmt = (format or Path(path).suffix.lstrip(".")).lower()
    if fmt not in LABEL_FORMATS:
        raise UnsupportedFormatError(
            f"{path}: unsupported label file format {fmt!r}; use one of {', '.join(LABEL_FORMATS)}"
        )
    return fmt


def _as_integer_labels(values: np.ndarray, where: str) -> np.ndarray:
    values = np.asarray(values)
    if values.ndim == 2 and values.shape[1] == 1:
        values = values[:, 0]
    if values.ndim != 1:
        raise CorruptFileError(
            f"{where}: labels must be one value per point, got shape {values.shape}"
        )
    if np.issubdtype(values.dtype, np.integer):
        return values.astype(np.int64)
    if np.issubdtype(values.dtype, np.floating):
        if not np.all(np.isfinite(values)) or np.any(values != np.round(values)):
            raise CorruptFileError(f"{where}: labels must be whole numbers")
        return values.astype(np.int64)
    raise CorruptFileError(f"{where}: labels must be integers, got dtype {values.dtype}")


def read_labels(
    path: PathLike, n_points: int | None = None, format: str | None = None
) -> np.ndarray:
    """Return int64 labels, one per point, from .npy, .txt/.csv (one per line), .json or .label.

    `.json` is `{"labels": [...]}` or a bare list; `.label` is SemanticKITTI's uint32 binary
    (raw packed values; 4294967295 reads as -1, which is how write_labels stores -1).
    Raises LabelLengthError when `n_points` is given and the count differs.
    """
    fmt = _label_format(path, format)
    checked_file(path)
    try:
        if fmt == "npy":
            values = np.load(path, allow_pickle=False)
        elif fmt == "label":
            raw = np.fromfile(path, dtype="<u4")
            values = np.where(raw == 0xFFFFFFFF, -1, raw.astype(np.int64))
        elif fmt == "json":
            data = json.loads(Path(path).read_text())
            values = np.asarray(data["labels"] if isinstance(data, dict) else data)
        else:
            values = np.loadtxt(path, dtype=np.float64, delimiter="," if fmt == "csv" else None,
                                ndmin=1, comments=("#", "//"))  # fmt: skip
    except PointCloudError:
        raise
    except (ValueError, KeyError, OSError, EOFError) as err:
        raise CorruptFileError(f"{path}: cannot read labels ({err})") from err
    labels = _as_integer_labels(values, str(path))
    if n_points is not None and len(labels) != n_points:
        raise LabelLengthError(
            f"{path}: {len(labels):,} labels for {n_points:,} points; "
            "there must be exactly one label per point"
        )
    return labels


def write_labels(path: PathLike, labels: np.ndarray, format: str | None = None) -> None:
    """Write labels as .npy (int32), .csv/.txt (one per line) or .json ({"labels": [...]})."""
    fmt = _label_format(path, format)
    values = _as_integer_labels(labels, "labels")
    if fmt == "npy":
        with open(path, "wb") as f:
            np.save(f, values.astype(np.int32))
    elif fmt in ("csv", "txt"):
        with open(path, "wb") as f:
            for block in format_rows([values], [None]):
                f.write(block)
    elif fmt == "json":
        Path(path).write_text(json.dumps({"labels": values.tolist()}))
    else:
        values.astype("<u4").tofile(path)
