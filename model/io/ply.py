"""PLY: header parsing, validation against file size, memory-mapped binary reads, writing.

Only the `vertex` element is decoded. For binary files the vertex block is memory-mapped
(np.memmap) at its offset, so faces after it are never parsed. Layouts this fast path does
not cover (a list element before the vertices, list properties on vertices) fall back to
plyfile.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path

import numpy as np

from model.io.cloud import CloudInfo, PathLike, PointCloud
from model.io.colors import instance_colors
from model.io.common import checked_file, field_name, find_color_names, to_uint8_colors
from model.io.errors import CorruptFileError, EmptyCloudError

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
    # Outside the PLY spec, but written by real tools:
    "bool": "u1", "int64": "i8", "uint64": "u8", "long": "i8", "ulong": "u8",
    "float16": "f2", "half": "f2", "int8_t": "i1", "uint8_t": "u1", "int16_t": "i2",
    "uint16_t": "u2", "int32_t": "i4", "uint32_t": "u4", "int64_t": "i8", "uint64_t": "u8",
}  # fmt: skip
_NUMPY_TO_PLY = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort",
                 "i4": "int", "u4": "uint", "f4": "float", "f8": "double"}  # fmt: skip
_MAX_HEADER = 1 << 20


@dataclass
class PlyElement:
    """One `element` block of a PLY header: name, row count, (property, numpy type or None)."""

    name: str
    count: int
    properties: list[tuple[str, str | None]] = field(default_factory=list)
    min_row_bytes: int = 0  # binary: scalars plus list counts; what one row needs at least

    @property
    def has_lists(self) -> bool:
        """Return True if any property is a list (variable-size rows)."""
        return any(kind is None for _, kind in self.properties)


@dataclass
class PlyHeader:
    """A parsed PLY header: encoding, elements in file order, and header size in bytes."""

    encoding: str  # "ascii", "binary_little_endian" or "binary_big_endian"
    elements: list[PlyElement]
    header_bytes: int

    def vertex(self) -> PlyElement:
        """Return the vertex element; raise CorruptFileError if there is none."""
        for element in self.elements:
            if element.name == "vertex":
                return element
        raise CorruptFileError("PLY file has no 'vertex' element")


def parse_header(path: PathLike) -> PlyHeader:
    """Return the parsed header of a PLY file; CorruptFileError if it is not a valid PLY header."""
    with open(path, "rb") as f:
        head = f.read(_MAX_HEADER)
    if not head.startswith(b"ply"):
        raise CorruptFileError(f"{path}: not a PLY file (it does not start with 'ply')")
    end = head.find(b"end_header")
    if end < 0:
        raise CorruptFileError(f"{path}: PLY header has no 'end_header' line (truncated?)")
    newline = head.find(b"\n", end)
    if newline < 0:
        raise CorruptFileError(f"{path}: PLY header is not terminated by a newline")
    text = head[:end].decode("latin-1")
    encoding = None
    elements: list[PlyElement] = []
    for line in text.splitlines()[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                encoding = words[1]
            elif words[0] == "element":
                elements.append(PlyElement(words[1], int(words[2])))
            elif words[0] == "property":
                if not elements:
                    raise CorruptFileError(f"{path}: PLY property before any element")
                if words[1] == "list":
                    elements[-1].properties.append((words[4], None))
                    count_type = np.dtype(_TYPES[words[2].lower()]).itemsize
                    _TYPES[words[3].lower()]  # an unknown item type is a malformed header
                    elements[-1].min_row_bytes += count_type
                else:
                    kind = _TYPES[words[1].lower()]
                    elements[-1].properties.append((words[2], kind))
                    elements[-1].min_row_bytes += np.dtype(kind).itemsize
        except (IndexError, ValueError, KeyError) as err:
            raise CorruptFileError(f"{path}: malformed PLY header line {line!r}") from err
    if encoding not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise CorruptFileError(f"{path}: unknown PLY format {encoding!r}")
    if any(element.count < 0 for element in elements):
        raise CorruptFileError(f"{path}: negative element count in PLY header")
    return PlyHeader(encoding, elements, newline + 1)


def _row_dtype(element: PlyElement, encoding: str) -> np.dtype:
    order = ">" if encoding == "binary_big_endian" else "<"
    return np.dtype([(name, order + kind) for name, kind in element.properties])


def _vertex_offset(header: PlyHeader) -> int | None:
    """Byte offset of the vertex block in a binary file, None if a list element precedes it."""
    offset = header.header_bytes
    for element in header.elements:
        if element.name == "vertex":
            return offset
        if element.has_lists:
            return None
        offset += element.count * _row_dtype(element, header.encoding).itemsize
    return None


def inspect(path: PathLike) -> CloudInfo:
    """Return the header summary of a PLY file after checking its size against the header."""
    size = checked_file(path)
    header = parse_header(path)
    vertex = header.vertex()
    if vertex.count == 0:
        raise EmptyCloudError(f"{path}: the PLY header declares 0 vertices")
    names = [name for name, _ in vertex.properties]
    if _xyz_names(names) is None:
        raise CorruptFileError(f"{path}: PLY vertices have no x, y, z properties")
    body = size - header.header_bytes
    if header.encoding == "ascii":
        # Every value needs at least one character and one separator.
        needed = vertex.count * 2 * len(vertex.properties)
        if body < needed:
            raise CorruptFileError(
                f"{path}: the PLY header declares {vertex.count:,} vertices but the file has "
                f"only {body:,} bytes after the header (truncated or lying header)"
            )
    else:
        offset = _vertex_offset(header)
        if not vertex.has_lists and offset is not None:
            needed = offset + vertex.count * _row_dtype(vertex, header.encoding).itemsize
            if size < needed:
                raise CorruptFileError(
                    f"{path}: the PLY header declares {vertex.count:,} vertices "
                    f"({needed - offset:,} bytes) but the file has only {size - offset:,} bytes "
                    "of vertex data (truncated or lying header)"
                )
    # Every element's rows need at least this many bytes (ascii: a value and a separator
    # per property), so no lying count anywhere in the header sends a reader into a long loop.
    minimum = sum(
        e.count * (2 * len(e.properties) if header.encoding == "ascii" else e.min_row_bytes)
        for e in header.elements
    )
    if body < minimum:
        raise CorruptFileError(
            f"{path}: the PLY header declares elements needing at least {minimum:,} bytes but "
            f"the file has only {body:,} bytes after the header (truncated or lying header)"
        )
    scalars = [name for name, kind in vertex.properties if kind is not None]
    fields = list(_field_names(scalars).values())
    return CloudInfo("ply", vertex.count, find_color_names(names) is not None, fields)


def _xyz_names(names: list[str]) -> tuple[str, str, str] | None:
    """Return the property names (as spelled) holding x, y, z, matched case-insensitively."""
    lower = {name.lower(): name for name in reversed(names)}
    if not {"x", "y", "z"} <= set(lower):
        return None
    return (lower["x"], lower["y"], lower["z"])


def _field_names(names: list[str]) -> dict[str, str]:
    """Map the vertex properties that become PointCloud fields to their field names.

    Coordinates, colour channels and alpha are not fields.
    """
    colors = find_color_names(names)
    skip = {*(_xyz_names(names) or ()), *(colors or ())}
    lowered = {n.lower() for n in names}
    return {
        name: field_name(name, lowered)
        for name in names
        if name not in skip and name.lower() not in ("alpha", "a")
    }


def _cloud_from_rows(rows: np.ndarray) -> PointCloud:
    """Build a PointCloud from a structured vertex array (memmap or in memory)."""
    names = list(rows.dtype.names or ())
    xyz = np.empty((len(rows), 3), dtype=np.float64)
    for axis, name in enumerate(_xyz_names(names) or "xyz"):
        xyz[:, axis] = rows[name]
    colors = find_color_names(names)
    rgb = None
    if colors is not None:
        rgb = to_uint8_colors(np.stack([np.asarray(rows[c]) for c in colors], axis=1))
    fields: dict[str, np.ndarray] = {}
    for name, key in _field_names(names).items():
        values = np.asarray(rows[name])
        fields[key] = values.astype(values.dtype.newbyteorder("="))
    return PointCloud(xyz=xyz, rgb=rgb, fields=fields)


def _read_ascii_vertices(path: PathLike, header: PlyHeader, start: int, count: int) -> np.ndarray:
    vertex = header.vertex()
    skip_lines = 0
    for element in header.elements:
        if element.name == "vertex":
            break
        skip_lines += element.count
    with open(path, "rb") as raw:
        raw.seek(header.header_bytes)
        text = io.TextIOWrapper(raw, encoding="latin-1")
        lines = islice(text, skip_lines + start, skip_lines + start + count)
        try:
            values = np.loadtxt(lines, dtype=np.float64, ndmin=2)
        except ValueError as err:
            raise CorruptFileError(f"{path}: malformed PLY vertex data: {err}") from err
    if values.shape[0] != count:
        raise CorruptFileError(
            f"{path}: expected {count:,} vertex lines, found {values.shape[0]:,} (truncated?)"
        )
    if values.shape[1] != len(vertex.properties):
        raise CorruptFileError(
            f"{path}: vertex lines have {values.shape[1]} values, the header lists "
            f"{len(vertex.properties)} properties"
        )
    rows = np.empty(count, dtype=_row_dtype(vertex, "binary_little_endian"))
    for column, (name, _) in enumerate(vertex.properties):
        rows[name] = values[:, column]
    return rows


def _read_with_plyfile(path: PathLike) -> np.ndarray:
    from plyfile import PlyData

    try:
        data = PlyData.read(str(path))
        rows = data["vertex"].data
    except Exception as err:
        raise CorruptFileError(f"{path}: cannot parse PLY file: {err}") from err
    scalar = [
        n for n in rows.dtype.names if rows.dtype[n].shape == () and rows.dtype[n].kind != "O"
    ]
    return rows[scalar]


def _vertex_rows(path: PathLike, header: PlyHeader, start: int, count: int) -> np.ndarray:
    vertex = header.vertex()
    if vertex.has_lists:
        return _read_with_plyfile(path)[start : start + count]
    if header.encoding == "ascii":
        return _read_ascii_vertices(path, header, start, count)
    offset = _vertex_offset(header)
    if offset is None:
        return _read_with_plyfile(path)[start : start + count]
    dtype = _row_dtype(vertex, header.encoding)
    return np.memmap(
        path, dtype=dtype, mode="r", offset=offset + start * dtype.itemsize, shape=(count,)
    )


def read(path: PathLike) -> PointCloud:
    """Return the vertices of a PLY file (ascii or binary) as a PointCloud."""
    info = inspect(path)
    header = parse_header(path)
    return _cloud_from_rows(_vertex_rows(path, header, 0, info.points))


def iter_chunks(
    path: PathLike, chunk_points: int, start: int = 0, stop: int | None = None
) -> Iterator[PointCloud]:
    """Yield the vertices [start, stop) of a PLY file (stop None: to the end) in consecutive
    PointClouds of at most chunk_points, cut on multiples of chunk_points."""
    info = inspect(path)
    header = parse_header(path)
    end = info.points if stop is None else min(stop, info.points)
    first = start
    while first < end:
        last = min(end, (first // chunk_points + 1) * chunk_points)
        yield _cloud_from_rows(_vertex_rows(path, header, first, last - first))
        first = last


def reads_ranges(path: PathLike) -> bool:
    """Return whether a range of the file's vertices is read without the vertices before it
    (a memory-map slice of a binary body; an ascii body skips lines without parsing them)."""
    header = parse_header(path)
    if header.vertex().has_lists:
        return False
    return header.encoding == "ascii" or _vertex_offset(header) is not None


def _ply_storable(values: np.ndarray) -> np.ndarray:
    """Return values in a dtype PLY has: bool -> uchar, 64-bit ints -> int32 when they fit."""
    if values.dtype == bool:
        return values.astype(np.uint8)
    if values.dtype.kind in "iu" and values.dtype.itemsize == 8:
        small = values.size == 0 or (values.min() >= -(2**31) and values.max() < 2**31)
        return values.astype(np.int32 if small else np.float64)
    return values


def vertex_columns(
    cloud: PointCloud, labels: np.ndarray | None, extra_fields: bool = True
) -> list[tuple[str, np.ndarray]]:
    """Return the (property name, values) columns `write` stores for `cloud` and `labels`."""
    columns: list[tuple[str, np.ndarray]] = [
        ("x", cloud.xyz[:, 0]),
        ("y", cloud.xyz[:, 1]),
        ("z", cloud.xyz[:, 2]),
    ]
    colors = instance_colors(labels) if labels is not None else cloud.rgb
    if colors is not None:
        columns += [("red", colors[:, 0]), ("green", colors[:, 1]), ("blue", colors[:, 2])]
    if labels is not None:
        columns.append(("scalar_instance", np.asarray(labels).astype(np.int32)))
    if extra_fields:
        used = {"instance"} if labels is not None else set()
        for name, values in cloud.fields.items():
            if name in used or values.dtype.kind not in "biuf":
                continue
            columns.append((f"scalar_{name}", _ply_storable(values)))
            used.add(name)
    return columns


def vertex_dtype(columns: list[tuple[str, np.ndarray]]) -> np.dtype:
    """Return the little-endian row dtype of `columns` (as returned by `vertex_columns`)."""
    return np.dtype([(name, values.dtype.newbyteorder("<").str) for name, values in columns])


def header_bytes(dtype: np.dtype, n: int) -> bytes:
    """Return the header of a binary little-endian PLY of `n` vertices with rows `dtype`."""
    lines = ["ply", "format binary_little_endian 1.0", "comment written by regiontx"]
    lines.append(f"element vertex {n}")
    for name in dtype.names or ():
        lines.append(f"property {_NUMPY_TO_PLY[dtype[name].str[1:]]} {name}")
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def vertex_rows(columns: list[tuple[str, np.ndarray]], dtype: np.dtype) -> np.ndarray:
    """Return the structured rows of `columns` in `dtype` (values cast where they differ)."""
    rows = np.empty(len(columns[0][1]), dtype=dtype)
    for name, values in columns:
        if name in dtype.names:
            rows[name] = values
    return rows


def write(
    path: PathLike, cloud: PointCloud, labels: np.ndarray | None, extra_fields: bool = True
) -> None:
    """Write a binary little-endian PLY with double x, y, z and uchar red, green, blue.

    With labels, colours are per-instance colours (`instance_colors`) and the labels are
    stored as `property int scalar_instance` (CloudCompare loads `scalar_*` properties as
    scalar fields; -1 marks unprocessed points). Without labels, the cloud's own colours are
    written. Other cloud fields are written as `scalar_<name>` unless they clash.
    """
    columns = vertex_columns(cloud, labels, extra_fields)
    dtype = vertex_dtype(columns)
    with open(Path(path), "wb") as f:
        f.write(header_bytes(dtype, len(cloud)))
        vertex_rows(columns, dtype).tofile(f)
