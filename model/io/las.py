"""LAS and LAZ (laspy, with lazrs for LAZ): chunked reading, header validation, writing.

Reading decodes `CHUNK_POINTS` points at a time into preallocated output arrays, so peak
memory is the output plus one chunk. Colours are 16-bit in LAS and are scaled to 8 bits
(value / 257, rounded) unless no value exceeds 255 (files that store 8-bit values unscaled).
Kept fields: `intensity`, `classification`, every extra dimension (our `instance` included),
and `withheld` when any point has that flag.

Written files: LAS 1.4, point format 7 (with rgb) or 6, scale 0.001 (mm; coarser only when
the extent does not fit 32-bit integers at mm), offset = floor of the finite minimum.
Labels go into the uint32 extra dimension `instance`, where -1 (unprocessed point) is stored
as 4294967295; reading back maps 4294967295 to -1 again. LAS cannot store NaN, so a point
with non-finite coordinates is written at the offset corner with the `withheld` flag set
and instance 4294967295, which keeps the output aligned point for point with the input.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from model.io.cloud import CloudInfo, PathLike, PointCloud
from model.io.common import checked_file, field_name, to_uint8_colors
from model.io.errors import CorruptFileError, EmptyCloudError

CHUNK_POINTS = 500_000
UNPROCESSED = np.uint32(0xFFFFFFFF)
_LASZIP_USER_ID = b"laszip encoded"
_LASZIP_RECORD_ID = 22204
_VARIABLE_CHUNKS = 0xFFFFFFFF
_STANDARD = ("intensity", "classification")


def _open(path: PathLike):
    import laspy

    try:
        return laspy.open(str(path))
    except Exception as err:
        raise CorruptFileError(f"{path}: not a valid LAS/LAZ file ({err})") from err


def _laz_chunk_problem(path: PathLike, size: int, count: int) -> str | None:
    """Return why a LAZ file's point count cannot match its chunk table, or None if it can.

    LAZ bodies are split into chunks of `chunk_size` points (laszip VLR); the chunk table,
    whose offset is the first 8 bytes of the point data, starts with the number of chunks.
    Declared points must fit those chunks. Only headers and the table's 8-byte start are read.
    """
    with open(path, "rb") as f:
        head = f.read(375)
        if len(head) < 104:
            return "the LAS header is truncated"
        header_size, offset, n_vlrs = struct.unpack_from("<HII", head, 94)
        f.seek(header_size)
        chunk_size = None
        for _ in range(min(n_vlrs, 1000)):
            vlr = f.read(54)
            if len(vlr) < 54:
                return "the VLR block is truncated"
            user_id = vlr[2:18].rstrip(b"\0")
            record_id, length = struct.unpack_from("<HH", vlr, 18)
            data = f.read(length)
            if user_id == _LASZIP_USER_ID and record_id == _LASZIP_RECORD_ID and length >= 16:
                chunk_size = struct.unpack_from("<I", data, 12)[0]
        if chunk_size is None or chunk_size in (0, _VARIABLE_CHUNKS):
            return None
        f.seek(offset)
        prefix = f.read(8)
        if len(prefix) < 8:
            return "the point data is missing"
        table = struct.unpack("<q", prefix)[0]
        if table == -1:  # writer could not seek back: the table offset is the file's last 8 bytes
            f.seek(size - 8)
            table = struct.unpack("<q", f.read(8))[0]
        if not offset + 8 <= table <= size - 8:
            return f"its chunk table offset {table:,} lies outside the file ({size:,} bytes)"
        f.seek(table)
        _, chunks = struct.unpack("<II", f.read(8))
    if not (chunks - 1) * chunk_size < count <= chunks * chunk_size:
        return f"its chunk table holds {chunks:,} chunks of up to {chunk_size:,} points"
    return None


def inspect(path: PathLike) -> CloudInfo:
    """Return the header summary of a LAS/LAZ file after checking the file size against it."""
    size = checked_file(path)
    with _open(path) as reader:
        header = reader.header
        count = int(header.point_count)
        offset = int(header.offset_to_point_data)
        record = int(header.point_format.size)
        compressed = bool(header.are_points_compressed)
        names = list(header.point_format.dimension_names)
        extra = list(header.point_format.extra_dimension_names)
        low = tuple(float(v) for v in header.mins)
        high = tuple(float(v) for v in header.maxs)
    if count == 0:
        raise EmptyCloudError(f"{path}: the LAS header declares 0 points")
    body = size - offset
    if not compressed and body < count * record:
        raise CorruptFileError(
            f"{path}: the LAS header declares {count:,} points but the file has only "
            f"{max(body, 0):,} bytes of point data (truncated or lying header)"
        )
    problem = _laz_chunk_problem(path, size, count) if compressed else None
    if problem is not None:
        raise CorruptFileError(
            f"{path}: the LAZ header declares {count:,} points but {problem} "
            "(truncated or lying header)"
        )
    fmt = "laz" if compressed else "las"
    fields = [*_STANDARD, *(field_name(n) for n in extra)]
    bounds = (low, high) if len(low) == 3 and len(high) == 3 else None
    return CloudInfo(fmt, count, "red" in names, fields, bounds)  # type: ignore[arg-type]


def _chunks(path: PathLike, chunk_points: int) -> Iterator[tuple[int, object]]:
    with _open(path) as reader:
        start = 0
        try:
            for points in reader.chunk_iterator(chunk_points):
                yield start, points
                start += len(points)
        except CorruptFileError:
            raise
        except Exception as err:
            raise CorruptFileError(f"{path}: LAS/LAZ point data is corrupt ({err})") from err


def _fields_of(points, extra: list[str]) -> dict[str, np.ndarray]:
    fields = {name: np.asarray(points[name]) for name in _STANDARD}
    for name in extra:
        values = np.asarray(points[name])
        if values.ndim == 1:
            fields[field_name(name)] = values
    return fields


def _finish_fields(fields: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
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


def iter_chunks(path: PathLike, chunk_points: int) -> Iterator[PointCloud]:
    """Yield the points of a LAS/LAZ file as consecutive PointClouds of chunk_points each."""
    inspect(path)
    with _open(path) as reader:
        extra = list(reader.header.point_format.extra_dimension_names)
    for _, points in _chunks(path, chunk_points):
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
        stored = np.asarray(labels, dtype=np.int64).astype(np.uint32)  # -1 wraps to 0xFFFFFFFF
        extras.append(("instance", stored))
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
        description = "-1 (unprocessed) = 4294967295" if name == "instance" else ""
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
