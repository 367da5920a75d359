"""Choosing a format from a path, and the read / inspect / write entry points per format."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from model.io import arrays, e57, las, pcd, ply, text
from model.io.cloud import CloudInfo, PathLike, PointCloud
from model.io.common import checked_file, labels_for_output
from model.io.errors import EmptyCloudError, UnsupportedFormatError

READ_FORMATS: tuple[str, ...] = ("ply", "las", "laz", "pcd", "xyz", "npy", "npz", "e57")
WRITE_FORMATS: tuple[str, ...] = ("ply", "las", "laz", "npy", "npz", "csv")

# File extension (lowercase) -> format name, for reading and for writing.
READ_EXTENSIONS: dict[str, str] = {
    ".ply": "ply", ".las": "las", ".laz": "laz", ".pcd": "pcd",
    ".xyz": "xyz", ".txt": "xyz", ".csv": "xyz", ".pts": "xyz", ".asc": "xyz",
    ".xyzrgb": "xyz", ".xyzn": "xyz",
    ".npy": "npy", ".npz": "npz", ".e57": "e57",
}  # fmt: skip
WRITE_EXTENSIONS: dict[str, str] = {
    ".ply": "ply", ".las": "las", ".laz": "laz", ".npy": "npy", ".npz": "npz",
    ".csv": "csv", ".txt": "csv", ".xyz": "csv",
}  # fmt: skip
_ALIASES = {"txt": "xyz", "pts": "xyz", "csv": "xyz", "asc": "xyz", "xyzrgb": "xyz", "xyzn": "xyz"}
DEFAULT_CHUNK_POINTS = 1_000_000


def _canonical(format: str, table: tuple[str, ...], aliases: dict[str, str], path: PathLike) -> str:
    fmt = format.lower().lstrip(".")
    fmt = aliases.get(fmt, fmt)
    if fmt not in table:
        raise UnsupportedFormatError(
            f"{path}: unsupported format {format!r}; supported: {', '.join(table)}"
        )
    return fmt


def detect_format(path: PathLike, format: str | None = None) -> str:
    """Return the read format (one of READ_FORMATS): `format` if given, else by extension."""
    if format:
        return _canonical(format, READ_FORMATS, _ALIASES, path)
    suffix = Path(path).suffix.lower()
    if suffix not in READ_EXTENSIONS:
        known = ", ".join(sorted(READ_EXTENSIONS))
        raise UnsupportedFormatError(
            f"{path}: unknown point cloud extension {suffix or '(none)'!r}; "
            f"supported extensions: {known} (or pass an explicit format)"
        )
    return READ_EXTENSIONS[suffix]


def detect_write_format(path: PathLike, format: str | None = None) -> str:
    """Return the write format (one of WRITE_FORMATS): `format` if given, else by extension."""
    if format:
        return _canonical(format, WRITE_FORMATS, {"txt": "csv", "xyz": "csv"}, path)
    suffix = Path(path).suffix.lower()
    if suffix not in WRITE_EXTENSIONS:
        known = ", ".join(sorted(WRITE_EXTENSIONS))
        raise UnsupportedFormatError(
            f"{path}: cannot write extension {suffix or '(none)'!r}; supported: {known}"
        )
    return WRITE_EXTENSIONS[suffix]


_INSPECT = {
    "ply": ply.inspect, "las": las.inspect, "laz": las.inspect, "pcd": pcd.inspect,
    "xyz": text.inspect, "npy": arrays.inspect_npy, "npz": arrays.inspect_npz,
    "e57": e57.inspect,
}  # fmt: skip
_READ = {
    "ply": ply.read, "las": las.read, "laz": las.read, "pcd": pcd.read, "xyz": text.read,
    "npy": arrays.read_npy, "npz": arrays.read_npz, "e57": e57.read,
}  # fmt: skip


def inspect_point_cloud(path: PathLike, format: str | None = None) -> CloudInfo:
    """Return what the file's header says (format, points, colour, fields) without decoding it.

    Raises a PointCloudError subclass for an unknown extension, a missing or empty file, a
    malformed header, or a header that declares more points than the file has bytes for.
    """
    fmt = detect_format(path, format)
    checked_file(path)
    info = _INSPECT[fmt](path)
    if fmt not in ("las", "laz"):  # las/laz: report what the header says, not the extension
        info.format = fmt
    return info


def read_point_cloud(path: PathLike, format: str | None = None) -> PointCloud:
    """Return the whole file as a PointCloud; headers are validated before any decoding.

    Non-finite points are kept (see PointCloud.finite_mask); a file where no point has
    finite coordinates raises EmptyCloudError.
    """
    fmt = detect_format(path, format)
    checked_file(path)
    cloud = _READ[fmt](path)
    if len(cloud) == 0:
        raise EmptyCloudError(f"{path}: the file holds no points")
    if cloud.invalid_count() == len(cloud):
        raise EmptyCloudError(f"{path}: all {len(cloud):,} points have NaN or infinite coordinates")
    return cloud


def iter_point_chunks(
    path: PathLike,
    chunk_points: int = DEFAULT_CHUNK_POINTS,
    format: str | None = None,
    start: int = 0,
    stop: int | None = None,
) -> Iterator[PointCloud]:
    """Yield the file's points [start, stop) (stop None: to the end) in order as
    PointClouds of at most `chunk_points` points, cut on multiples of `chunk_points`: a
    range's chunks are the whole file's chunks, cut at `start` and `stop`.

    LAS/LAZ decode chunk by chunk (seeking to `start`), binary PLY slices a memory map,
    text files parse `chunk_points` lines at a time (a whole text file comes in those
    blocks, which hold fewer points where comment lines are; a range is parsed from the
    first line and cut on multiples); other formats are read whole and then sliced.
    `reads_ranges` tells for which files a range costs only its own points.
    """
    if chunk_points < 1:
        raise ValueError("chunk_points must be at least 1")
    if start < 0 or (stop is not None and stop < start):
        raise ValueError(f"bad point range [{start}, {stop})")
    fmt = detect_format(path, format)
    checked_file(path)
    if fmt in ("las", "laz"):
        yield from las.iter_chunks(path, chunk_points, start, stop)
    elif fmt == "ply":
        yield from ply.iter_chunks(path, chunk_points, start, stop)
    elif fmt == "xyz" and start == 0 and stop is None:
        yield from text.iter_chunks(path, chunk_points)  # blocks of lines, as ever
    elif fmt == "xyz":
        yield from _cut(text.iter_chunks(path, chunk_points), chunk_points, start, stop)
    else:
        cloud = _READ[fmt](path)
        end = len(cloud) if stop is None else min(stop, len(cloud))
        first = start
        while first < end:
            last = min(end, (first // chunk_points + 1) * chunk_points)
            yield cloud.subset(np.arange(first, last))
            first = last


def _cut(
    chunks: Iterator[PointCloud], chunk_points: int, start: int, stop: int | None
) -> Iterator[PointCloud]:
    """Yield the points [start, stop) of the whole-file `chunks`, cut on multiples of
    `chunk_points` (a text file's blocks can hold fewer points than lines)."""
    done = 0
    for chunk in chunks:
        first, last = max(start, done), len(chunk) + done
        if stop is not None:
            last = min(last, stop)
        while first < last:
            cut = min(last, (first // chunk_points + 1) * chunk_points)
            yield chunk.subset(np.arange(first - done, cut - done))
            first = cut
        done += len(chunk)
        if stop is not None and done >= stop:
            return


def reads_ranges(path: PathLike, format: str | None = None) -> bool:
    """Return whether `iter_point_chunks` reads a range of the file without decoding the
    points before it: LAS and LAZ (a seek), PLY without list properties (a memory-map slice
    of a binary body, lines skipped unparsed in an ascii one); not text, PCD, npy/npz, E57."""
    fmt = detect_format(path, format)
    if fmt in ("las", "laz"):
        return True
    return fmt == "ply" and ply.reads_ranges(path)


def write_point_cloud(
    path: PathLike, cloud: PointCloud, labels: np.ndarray | None, format: str | None = None
) -> None:
    """Write `cloud` with per-point `labels` (or none) in the format of `path` / `format`.

    Labels of points with non-finite coordinates are written as -1, whatever was passed.
    ply: binary, double x y z, per-instance colours, `property int scalar_instance`.
    las/laz: see model.io.las (int32 extra dimension `instance`, -1 = unprocessed).
    npy: float64 (N, 3|4|6|7) x y z [r g b] [label]. npz: xyz, rgb, labels (int32), fields.
    csv: header line `x,y,z[,r,g,b][,label][,fields]` (space separated for .txt/.xyz),
    coordinates with 6 decimals.
    Raises LabelLengthError when the label count differs from the point count.
    """
    fmt = detect_write_format(path, format)
    finite = cloud.finite_mask()
    out = None if labels is None else labels_for_output(labels, len(cloud), finite)
    if fmt == "ply":
        ply.write(path, cloud, out)
    elif fmt in ("las", "laz"):
        las.write(path, cloud, out)
    elif fmt == "npy":
        arrays.write_npy(path, cloud, out)
    elif fmt == "npz":
        arrays.write_npz(path, cloud, out)
    else:
        text.write_csv(path, cloud, out)
