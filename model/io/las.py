"""LAS and LAZ (laspy; LAZ via lazrs, then the laszip package): chunked reads, checks, writing.

Reading decodes `CHUNK_POINTS` points at a time into preallocated output arrays, so peak
memory is the output plus one chunk. Colours are 16-bit in LAS and are scaled to 8 bits
(value / 257, rounded) unless no value exceeds 255 (files that store 8-bit values unscaled).
Kept fields: `intensity`, `classification`, every extra dimension (our `instance` included),
and `withheld` when any point has that flag.

Written files: LAS 1.4, point format 7 (with rgb) or 6, scale 0.001 (mm; coarser only when
the extent does not fit 32-bit integers at mm), offset = floor of the finite minimum.
Labels go into the signed int32 extra dimension `instance`, -1 marking an unprocessed point
(files written before used uint32 with -1 stored as 4294967295; reading maps that back to
-1). LAS cannot store NaN, so a point with non-finite coordinates is written at the offset
corner with the `withheld` flag set and instance -1, which keeps the output aligned point
for point with the input.

Reading accepts LAS 1.0-1.4 (1.5 where laspy reads it), point formats 0-10, COPC (a LAZ
1.4 file to this reader). Before laspy sees a file, `read_layout` checks the header's counts
(VLRs, EVLRs, points, offsets) against the file size, so a hostile header costs O(header).
A LAZ body is decoded with lazrs and, where lazrs fails or panics, again with the laszip
package; decoder errors and panics become a one-line CorruptFileError.
"""

from __future__ import annotations

import io
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from model.io.cloud import CloudInfo, PathLike, PointCloud
from model.io.common import checked_file, field_name, library_errors, to_uint8_colors
from model.io.errors import CorruptFileError, EmptyCloudError

CHUNK_POINTS = 500_000
UNPROCESSED = np.uint32(0xFFFFFFFF)
_LASZIP_USER_ID = b"laszip encoded"
_LASZIP_RECORD_ID = 22204
_VARIABLE_CHUNKS = 0xFFFFFFFF
# Constant points compress to about 150 per byte; far beyond that a count is a lie, and
# decoding it would cost time out of proportion to the file.
_MAX_LAZ_POINTS_PER_BYTE = 4096
_POINTWISE = 1  # LASzip 1.x sequential compression: no chunks, no chunk table
_CHUNKED_COMPRESSORS = (2, 3)  # LASzip "pointwise chunked" and "layered chunked" (LAS 1.4)
_COMPRESSORS = (0, 1, 2, 3)  # none, pointwise, pointwise chunked, layered chunked
_LASZIP_FIXED = 34  # LASzip VLR bytes before its item list (6 bytes per item)
_MAX_ITEM_TYPE = 14  # BYTE14, the last LASzip item type
_MAX_ITEM_VERSION = 4
_STANDARD = ("intensity", "classification")
_MINOR_OFFSET = 25  # the version minor byte of the LAS header
_VLR_HEADER = 54
_EVLR_HEADER = 60
# Smallest record of each point format 0-10 (bytes); extra bytes may follow.
_RECORD_MIN = (20, 28, 26, 34, 57, 63, 30, 36, 38, 59, 67)


@dataclass
class LasLayout:
    """What the fixed LAS header and the VLRs say, read with struct before laspy sees the file."""

    version: tuple[int, int]
    point_format: int
    record_length: int
    points: int
    offset: int  # offset to point data
    compressed: bool
    compressor: int | None  # LASzip VLR compressor (1 pointwise, 2/3 chunked), None if absent
    chunk_size: int | None


def _vlr_walk(
    path: PathLike, f: BinaryIO, start: int, stop: int, count: int
) -> tuple[int | None, int | None]:
    """Walk `count` VLRs from `start`; return the LASzip (compressor, chunk_size) if present."""
    if count * _VLR_HEADER > stop - start:
        raise CorruptFileError(
            f"{path}: the LAS header declares {count:,} VLRs but only {max(stop - start, 0):,} "
            f"bytes lie between the header and the point data (each VLR needs {_VLR_HEADER}; "
            "garbage VLR count)"
        )
    compressor = chunk_size = None
    position = start
    f.seek(start)
    for _ in range(count):  # bounded: every VLR consumes at least 54 of the checked bytes
        vlr = f.read(_VLR_HEADER)
        if len(vlr) < _VLR_HEADER or position + _VLR_HEADER > stop:
            raise CorruptFileError(f"{path}: the LAS VLR block is truncated")
        record_id, length = struct.unpack_from("<HH", vlr, 18)
        position += _VLR_HEADER + length
        if position > stop:
            raise CorruptFileError(
                f"{path}: a LAS VLR runs past the start of the point data (corrupt VLR block)"
            )
        data = f.read(length)
        if vlr[2:18].rstrip(b"\0") == _LASZIP_USER_ID and record_id == _LASZIP_RECORD_ID:
            compressor, chunk_size = _laszip_vlr(path, data)
    return compressor, chunk_size


def _laszip_vlr(path: PathLike, data: bytes) -> tuple[int, int]:
    """Return (compressor, chunk_size) of a LASzip VLR payload; CorruptFileError if garbled."""
    if len(data) < _LASZIP_FIXED:
        raise CorruptFileError(f"{path}: the LAZ compression VLR is truncated ({len(data)} bytes)")
    compressor = struct.unpack_from("<H", data, 0)[0]
    chunk_size = struct.unpack_from("<I", data, 12)[0]
    n_items = struct.unpack_from("<H", data, 32)[0]
    if compressor not in _COMPRESSORS:
        raise CorruptFileError(f"{path}: the LAZ compression VLR names compressor {compressor}")
    if _LASZIP_FIXED + 6 * n_items > len(data) or n_items == 0:
        raise CorruptFileError(
            f"{path}: the LAZ compression VLR declares {n_items:,} items in {len(data)} bytes"
        )
    items = np.frombuffer(data, dtype="<u2", count=3 * n_items, offset=_LASZIP_FIXED)
    kinds, versions = items[0::3], items[2::3]
    if kinds.max() > _MAX_ITEM_TYPE or versions.max() > _MAX_ITEM_VERSION:
        raise CorruptFileError(
            f"{path}: the LAZ compression VLR lists an unknown item (type "
            f"{int(kinds.max())}, version {int(versions.max())})"
        )
    return compressor, chunk_size


def read_layout(path: PathLike) -> LasLayout:
    """Return the LAS header fields after checking every count in it against the file size.

    Runs before laspy opens the file, so a garbage VLR/EVLR/point count or offset is refused
    with a CorruptFileError in O(header) time instead of sending a reader into a long loop.
    """
    size = checked_file(path)
    with open(path, "rb") as f:
        head = f.read(375)
        if len(head) < 227:
            raise CorruptFileError(f"{path}: the LAS header is truncated ({len(head)} bytes)")
        if head[:4] != b"LASF":
            raise CorruptFileError(f"{path}: not a LAS/LAZ file (it does not start with 'LASF')")
        major, minor = head[24], head[25]
        if major != 1 or minor > 5:
            raise CorruptFileError(f"{path}: unknown LAS version {major}.{minor}")
        header_size, offset, n_vlrs = struct.unpack_from("<HII", head, 94)
        format_id, record_length, legacy_count = struct.unpack_from("<BHI", head, 104)
        if not 227 <= header_size <= size:
            raise CorruptFileError(f"{path}: invalid LAS header size {header_size:,}")
        if not header_size <= offset <= size:
            raise CorruptFileError(
                f"{path}: the LAS point data offset {offset:,} lies outside the file "
                f"({size:,} bytes) or inside its header"
            )
        point_format = format_id & 0x3F
        if point_format > 10:
            raise CorruptFileError(f"{path}: unknown LAS point format {point_format}")
        if record_length < _RECORD_MIN[point_format]:
            raise CorruptFileError(
                f"{path}: LAS point format {point_format} needs records of at least "
                f"{_RECORD_MIN[point_format]} bytes, the header says {record_length}"
            )
        count = legacy_count
        if minor >= 4 and len(head) >= 255 and header_size >= 255:
            count = struct.unpack_from("<Q", head, 247)[0] or legacy_count
            evlr_start, n_evlrs = struct.unpack_from("<QI", head, 235)
            if n_evlrs and not (
                offset <= evlr_start and n_evlrs * _EVLR_HEADER <= size - evlr_start
            ):
                raise CorruptFileError(
                    f"{path}: the LAS header declares {n_evlrs:,} EVLRs at offset "
                    f"{evlr_start:,}, which the file ({size:,} bytes) cannot hold"
                )
        compressor, chunk_size = _vlr_walk(path, f, header_size, offset, n_vlrs)
    compressed = bool(format_id & 0x80) or compressor is not None
    return LasLayout(
        (major, minor), point_format, record_length, count, offset, compressed, compressor,
        chunk_size,
    )  # fmt: skip


def _backends(layout: LasLayout) -> list:
    """Return the laspy LAZ backends to try in order; [None] for uncompressed LAS.

    lazrs first, then the laszip package; laszip first for LASzip 1.x pointwise
    (non-chunked) bodies, which lazrs cannot decode (it panics, printing to stderr).
    """
    import laspy

    if not layout.compressed:
        return [None]
    available = laspy.LazBackend.detect_available()
    order = [laspy.LazBackend.Lazrs, laspy.LazBackend.Laszip]
    if layout.compressor == _POINTWISE:
        order.reverse()
    return [backend for backend in order if backend in available] or [None]


class _AsVersion11(io.RawIOBase):
    """A LAS 1.0 file read as LAS 1.1 (laspy has no 1.0): same layout, minor version patched."""

    def __init__(self, path: PathLike) -> None:
        self._file = open(path, "rb")  # noqa: SIM115 - closed with this object

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._file.seek(offset, whence)

    def tell(self) -> int:
        return self._file.tell()

    def readinto(self, buffer: bytearray | memoryview) -> int:
        start = self._file.tell()
        count = self._file.readinto(buffer)
        if count and start <= _MINOR_OFFSET < start + count:
            memoryview(buffer)[_MINOR_OFFSET - start] = 1
        return count

    def close(self) -> None:
        self._file.close()
        super().close()


def _open(path: PathLike, backend=None):
    import laspy

    with open(path, "rb") as f:
        version = f.read(_MINOR_OFFSET + 1)[-2:]
    source = _AsVersion11(path) if version == b"\x01\x00" else str(path)
    with library_errors(path, "not a valid LAS/LAZ file"):
        if isinstance(source, str):
            return laspy.open(source, laz_backend=backend)
        return laspy.open(io.BufferedReader(source), laz_backend=backend, closefd=True)


def _laz_chunk_problem(path: PathLike, size: int, layout: LasLayout) -> str | None:
    """Return why a LAZ file's point count cannot match its chunk table, or None if it can.

    Chunked LAZ bodies are split into chunks of `chunk_size` points (laszip VLR); the chunk
    table, whose offset is the first 8 bytes of the point data, starts with the number of
    chunks. Declared points must fit those chunks. Only the table's 8-byte start is read.
    Pointwise (LASzip 1.x, non-chunked) files have no table and are not checked.
    """
    count, chunk_size = layout.points, layout.chunk_size
    if layout.compressor not in _CHUNKED_COMPRESSORS:
        return None
    if chunk_size is None or chunk_size in (0, _VARIABLE_CHUNKS):
        return None
    with open(path, "rb") as f:
        f.seek(layout.offset)
        prefix = f.read(8)
        if len(prefix) < 8:
            return "the point data is missing"
        table = struct.unpack("<q", prefix)[0]
        if table == -1:  # writer could not seek back: the table offset is the file's last 8 bytes
            f.seek(size - 8)
            table = struct.unpack("<q", f.read(8))[0]
        if not layout.offset + 8 <= table <= size - 8:
            return f"its chunk table offset {table:,} lies outside the file ({size:,} bytes)"
        f.seek(table)
        _, chunks = struct.unpack("<II", f.read(8))
    if not (chunks - 1) * chunk_size < count <= chunks * chunk_size:
        return f"its chunk table holds {chunks:,} chunks of up to {chunk_size:,} points"
    return None


def inspect(path: PathLike) -> CloudInfo:
    """Return the header summary of a LAS/LAZ file after checking the file size against it."""
    size = checked_file(path)
    layout = read_layout(path)
    with _open(path) as reader:
        header = reader.header
        count = int(header.point_count)
        names = list(header.point_format.dimension_names)
        extra = list(header.point_format.extra_dimension_names)
        low = tuple(float(v) for v in header.mins)
        high = tuple(float(v) for v in header.maxs)
    if count == 0:
        raise EmptyCloudError(f"{path}: the LAS header declares 0 points")
    body = size - layout.offset
    if not layout.compressed and body < count * layout.record_length:
        raise CorruptFileError(
            f"{path}: the LAS header declares {count:,} points but the file has only "
            f"{max(body, 0):,} bytes of point data (truncated or lying header)"
        )
    if layout.compressed and count > body * _MAX_LAZ_POINTS_PER_BYTE:
        raise CorruptFileError(
            f"{path}: the LAZ header declares {count:,} points but the file has only "
            f"{max(body, 0):,} bytes of compressed point data (truncated or lying header)"
        )
    problem = _laz_chunk_problem(path, size, layout) if layout.compressed else None
    if problem is not None:
        raise CorruptFileError(
            f"{path}: the LAZ header declares {count:,} points but {problem} "
            "(truncated or lying header)"
        )
    fmt = "laz" if layout.compressed else "las"
    fields = [*_STANDARD, *(field_name(n) for n in extra)]
    bounds = (low, high) if len(low) == 3 and len(high) == 3 else None
    return CloudInfo(fmt, count, "red" in names, fields, bounds)  # type: ignore[arg-type]


def _chunks(
    path: PathLike, chunk_points: int, start: int = 0, stop: int | None = None
) -> Iterator[tuple[int, object]]:
    """Yield (first point index, laspy points) chunk by chunk over points [start, stop)
    (stop None: to the end), each chunk ending on a multiple of `chunk_points` (or at
    `stop`), so a range's chunks are the whole file's chunks cut at `start` and `stop`.

    The reader seeks to `start` (a LAZ reader to the compressed chunk holding it). A LAZ
    body that one backend cannot decode (a lazrs panic on a LASzip 1.x pointwise file, an
    item version it lacks) is decoded again with the next backend from the first point not
    yet yielded. When every backend fails the first error is raised.
    """
    done = start
    first_error: CorruptFileError | None = None
    for backend in _backends(read_layout(path)):
        try:
            with (
                _open(path, backend) as reader,
                library_errors(path, "LAS/LAZ point data is corrupt"),
            ):
                end = int(reader.header.point_count) if stop is None else stop
                _seek_point(reader, done, end)
                while done < end:
                    points = reader.read_points(min(end, _next_boundary(done, chunk_points)) - done)
                    if len(points) == 0:
                        break
                    yield done, points
                    done += len(points)
            return
        except CorruptFileError as err:
            first_error = first_error or err
    if first_error is not None:
        raise first_error


def _next_boundary(index: int, chunk_points: int) -> int:
    """Return the first multiple of `chunk_points` after point `index`."""
    return (index // chunk_points + 1) * chunk_points


def _seek_point(reader: Any, index: int, end: int) -> None:
    """Move `reader` to point `index` (nothing to do at 0 or at/after `end`): a seek, or for
    a body laspy cannot seek in (pointwise LAZ) reading and dropping the points before it."""
    if index <= 0 or index >= min(end, int(reader.header.point_count)):
        return
    try:
        reader.seek(index)
    except (OSError, ValueError, NotImplementedError, RuntimeError):
        skipped = 0
        while skipped < index:
            read = len(reader.read_points(min(CHUNK_POINTS, index - skipped)))
            if read == 0:
                break
            skipped += read


def _fields_of(points, extra: list[str]) -> dict[str, np.ndarray]:
    fields = {name: np.asarray(points[name]) for name in _STANDARD}
    for name in extra:
        values = np.asarray(points[name])
        if values.ndim == 1:
            fields[field_name(name)] = values
    return fields


def _finish_fields(fields: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Return `fields` with an old-style uint32 `instance` (-1 stored as 4294967295) as int64."""
    if "instance" in fields and fields["instance"].dtype == np.uint32:
        instance = fields["instance"].astype(np.int64)
        instance[fields["instance"] == UNPROCESSED] = -1
        fields["instance"] = instance
    return fields


def read(path: PathLike, chunk_points: int = CHUNK_POINTS) -> PointCloud:
    """Return the points of a LAS/LAZ file, decoded chunk by chunk into one PointCloud."""
    info = inspect(path)
    n = info.points
    xyz = np.empty((n, 3), dtype=np.float64)
    rgb16 = np.empty((n, 3), dtype=np.uint16) if info.has_rgb else None
    fields: dict[str, np.ndarray] = {}
    withheld = np.zeros(n, dtype=bool)
    with _open(path) as reader:
        extra = list(reader.header.point_format.extra_dimension_names)
    filled = 0
    for start, points in _chunks(path, chunk_points):
        stop = start + len(points)
        if stop > n:
            raise CorruptFileError(f"{path}: more points than the header declares ({n:,})")
        xyz[start:stop, 0] = points.x
        xyz[start:stop, 1] = points.y
        xyz[start:stop, 2] = points.z
        if rgb16 is not None:
            rgb16[start:stop] = np.stack([points.red, points.green, points.blue], axis=1)
        for name, values in _fields_of(points, extra).items():
            if name not in fields:
                fields[name] = np.empty(n, dtype=values.dtype)
            fields[name][start:stop] = values
        withheld[start:stop] = np.asarray(points.withheld, dtype=bool)
        filled = stop
    if filled != n:
        raise CorruptFileError(
            f"{path}: the LAS header declares {n:,} points but only {filled:,} could be read "
            "(truncated or lying header)"
        )
    if withheld.any():
        fields["withheld"] = withheld
    rgb = to_uint8_colors(rgb16) if rgb16 is not None else None
    return PointCloud(xyz=xyz, rgb=rgb, fields=_finish_fields(fields))


def iter_chunks(
    path: PathLike, chunk_points: int, start: int = 0, stop: int | None = None
) -> Iterator[PointCloud]:
    """Yield the points [start, stop) of a LAS/LAZ file (stop None: to the end) as
    consecutive PointClouds of at most chunk_points, cut on multiples of chunk_points."""
    inspect(path)
    with _open(path) as reader:
        extra = list(reader.header.point_format.extra_dimension_names)
    for _, points in _chunks(path, chunk_points, start, stop):
        xyz = np.stack([points.x, points.y, points.z], axis=1).astype(np.float64)
        rgb = None
        if "red" in points.point_format.dimension_names:
            rgb = to_uint8_colors(np.stack([points.red, points.green, points.blue], axis=1))
        yield PointCloud(xyz=xyz, rgb=rgb, fields=_finish_fields(_fields_of(points, extra)))


def _scale_and_offset(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    finite = xyz[np.isfinite(xyz).all(axis=1)]
    if len(finite) == 0:
        return np.full(3, 0.001), np.zeros(3)
    return scale_and_offset_for(finite.min(axis=0), finite.max(axis=0))


def scale_and_offset_for(low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (scales, offsets) for finite coordinates within [low, high]: mm unless too wide."""
    low = np.floor(np.asarray(low, dtype=np.float64))
    extent = float((np.asarray(high, dtype=np.float64) - low).max())
    scale = 0.001
    while extent / scale > 2**31 - 2:
        scale *= 10.0
    return np.full(3, scale), low


def _extras(cloud: PointCloud, labels: np.ndarray | None) -> list[tuple[str, np.ndarray]]:
    """Return the extra dimensions (name, values) written for `cloud` and `labels`."""
    extras: list[tuple[str, np.ndarray]] = []
    if labels is not None:
        extras.append(("instance", np.asarray(labels, dtype=np.int64).astype(np.int32)))
    for name, values in cloud.fields.items():
        if name in _STANDARD or name == "withheld" or values.dtype.kind not in "iuf":
            continue
        if labels is not None and name == "instance":
            continue
        extras.append((name[:32], values))
    return extras


def make_header(
    cloud: PointCloud, labels: np.ndarray | None, scales: np.ndarray, offsets: np.ndarray
):
    """Return the laspy header `write` uses for `cloud` (or any chunk of it) and `labels`."""
    import laspy

    header = laspy.LasHeader(point_format=7 if cloud.rgb is not None else 6, version="1.4")
    header.scales = scales
    header.offsets = offsets
    for name, values in _extras(cloud, labels):
        description = "instance id, -1 = unprocessed" if name == "instance" else ""
        header.add_extra_dim(
            laspy.ExtraBytesParams(name=name, type=values.dtype, description=description)
        )
    return header


def point_record(header, cloud: PointCloud, labels: np.ndarray | None):
    """Return the laspy LasData of `cloud` with `labels` under `header` (from make_header)."""
    import laspy

    finite = cloud.finite_mask()
    offsets = np.asarray(header.offsets)
    las = laspy.LasData(header)
    xyz = np.where(finite[:, None], cloud.xyz, offsets[None, :])
    las.x = xyz[:, 0]
    las.y = xyz[:, 1]
    las.z = xyz[:, 2]
    if cloud.rgb is not None:
        rgb16 = cloud.rgb.astype(np.uint16) * 257
        las.red, las.green, las.blue = rgb16[:, 0], rgb16[:, 1], rgb16[:, 2]
    if "intensity" in cloud.fields:
        intensity = np.nan_to_num(cloud.fields["intensity"].astype(np.float64))
        if (
            cloud.fields["intensity"].dtype.kind == "f"
            and 0 <= intensity.min() <= intensity.max() <= 1
        ):
            intensity = intensity * 65535.0  # normalized intensity -> the 16-bit LAS range
        las.intensity = np.clip(np.round(intensity), 0, 65535).astype(np.uint16)
    if "classification" in cloud.fields:
        las.classification = np.clip(cloud.fields["classification"], 0, 255).astype(np.uint8)
    las.withheld = (~finite).astype(np.uint8)
    names = set(header.point_format.extra_dimension_names)
    for name, values in _extras(cloud, labels):
        if name in names:
            las[name] = values
    return las


def write(path: PathLike, cloud: PointCloud, labels: np.ndarray | None) -> None:
    """Write LAS or LAZ (by the path's extension) with mm coordinates, rgb and `instance`."""
    scales, offsets = _scale_and_offset(cloud.xyz)
    header = make_header(cloud, labels, scales, offsets)
    point_record(header, cloud, labels).write(str(Path(path)))
