"""PCD (Point Cloud Library): header parsing and validation, ascii/binary/binary_compressed.

Field names are matched case-insensitively (`FIELDS X Y Z RGB` reads like `x y z rgb`).

ascii and binary bodies are decoded with numpy (binary is memory-mapped). binary_compressed
bodies are LZF-compressed; they are decoded by open3d's tensor reader (imported only here),
which keeps extra fields such as mOSD's `label` (open3d's legacy reader drops them). The
header alone (plus the 8-byte size prefix of a compressed body) is enough to validate a file
against its size, so `inspect` never decodes a body.
"""

from __future__ import annotations

import io
import shutil
import struct
import tempfile
from dataclasses import dataclass
from itertools import islice
from pathlib import Path

import numpy as np

from model.io.cloud import CloudInfo, PathLike, PointCloud
from model.io.common import checked_file, field_name, one_line
from model.io.errors import CorruptFileError, EmptyCloudError, PointCloudError

_MAX_HEADER = 1 << 16
_COLOR_FIELDS = ("rgb", "rgba")
_MAX_FIELDS = 4096


@dataclass
class PcdHeader:
    """A parsed PCD header: per-field name/numpy type/count, point count, data encoding."""

    names: list[str]
    types: list[str]  # numpy type strings such as "<f4"
    counts: list[int]
    width: int
    height: int
    points: int
    data: str  # "ascii", "binary" or "binary_compressed"
    header_bytes: int

    def row_dtype(self) -> np.dtype:
        """Return the structured dtype of one point (binary layout)."""
        entries = []
        for index, (name, kind, count) in enumerate(
            zip(self.names, self.types, self.counts, strict=True)
        ):
            unique = f"{name}__{index}" if name == "_" else name
            entries.append((unique, kind) if count == 1 else (unique, kind, (count,)))
        return np.dtype(entries)


def parse_header(path: PathLike) -> PcdHeader:
    """Return the parsed header of a PCD file; CorruptFileError if it is malformed."""
    with open(path, "rb") as f:
        head = f.read(_MAX_HEADER)
    values: dict[str, list[str]] = {}
    offset = 0
    for raw_line in head.split(b"\n"):
        offset += len(raw_line) + 1
        line = raw_line.decode("latin-1").strip()
        if not line or line.startswith("#"):
            continue
        words = line.split()
        values[words[0].upper()] = words[1:]
        if words[0].upper() == "DATA":
            break
    else:
        raise CorruptFileError(f"{path}: not a PCD file (no DATA line in its header)")
    if offset > len(head):
        raise CorruptFileError(f"{path}: PCD header is not terminated by a newline")
    try:
        names = [name.lower() for name in values["FIELDS"]]  # PCL writes x; others X
        sizes = [int(s) for s in values["SIZE"]]
        kinds = values["TYPE"]
        counts = [int(c) for c in values.get("COUNT", ["1"] * len(names))]
        width = int(values["WIDTH"][0])
        height = int(values.get("HEIGHT", ["1"])[0])
        points = int(values["POINTS"][0]) if "POINTS" in values else width * height
        data = values["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as err:
        raise CorruptFileError(f"{path}: malformed PCD header ({err})") from err
    if not len(names) == len(sizes) == len(kinds) == len(counts):
        raise CorruptFileError(f"{path}: PCD header FIELDS/SIZE/TYPE/COUNT lengths differ")
    types = []
    for kind, size in zip(kinds, sizes, strict=True):
        code = {"F": "f", "I": "i", "U": "u"}.get(kind.upper())
        if code is None or size not in (1, 2, 4, 8) or (code == "f" and size not in (4, 8)):
            raise CorruptFileError(f"{path}: unsupported PCD field type {kind}{size}")
        types.append(f"<{code}{size}")
    if data not in ("ascii", "binary", "binary_compressed"):
        raise CorruptFileError(f"{path}: unknown PCD DATA encoding {data!r}")
    if len(names) > _MAX_FIELDS:
        raise CorruptFileError(f"{path}: the PCD header declares {len(names):,} fields")
    if points < 0 or width < 0 or height < 0 or any(c < 1 for c in counts):
        raise CorruptFileError(f"{path}: negative point count or field count in PCD header")
    return PcdHeader(names, types, counts, width, height, points, data, offset)


def _compressed_sizes(path: PathLike, header: PcdHeader) -> tuple[int, int]:
    with open(path, "rb") as f:
        f.seek(header.header_bytes)
        prefix = f.read(8)
    if len(prefix) < 8:
        raise CorruptFileError(f"{path}: binary_compressed PCD body is missing (truncated)")
    compressed, uncompressed = struct.unpack("<II", prefix)
    return compressed, uncompressed


def inspect(path: PathLike) -> CloudInfo:
    """Return the header summary of a PCD file after checking the body size against it."""
    size = checked_file(path)
    header = parse_header(path)
    if header.points == 0:
        raise EmptyCloudError(f"{path}: the PCD header declares 0 points")
    if not {"x", "y", "z"} <= set(header.names):
        raise CorruptFileError(f"{path}: PCD fields {header.names} have no x, y, z")
    body = size - header.header_bytes
    row_bytes = header.row_dtype().itemsize
    lying = (
        f"{path}: the PCD header declares {header.points:,} points but the file is too short "
        "for them (truncated or lying header)"
    )
    if header.data == "binary" and body < header.points * row_bytes:
        raise CorruptFileError(lying)
    if header.data == "ascii" and body < header.points * 2 * sum(header.counts):
        raise CorruptFileError(lying)
    if header.data == "binary_compressed":
        compressed, uncompressed = _compressed_sizes(path, header)
        if uncompressed != header.points * row_bytes:
            raise CorruptFileError(
                f"{path}: the PCD header declares {header.points:,} points "
                f"({header.points * row_bytes:,} bytes) but the compressed body holds "
                f"{uncompressed:,} bytes (lying header)"
            )
        if body < 8 + compressed:
            raise CorruptFileError(lying)
    has_rgb = any(name in _COLOR_FIELDS for name in header.names)
    fields = [field_name(n) for n in header.names if n not in ("x", "y", "z", "_", *_COLOR_FIELDS)]
    return CloudInfo("pcd", header.points, has_rgb, fields)


def _unpack_colors(packed: np.ndarray) -> np.ndarray:
    """Return uint8 (N, 3) r, g, b from PCL's packed 0x00RRGGBB (float32 or uint32 bits)."""
    bits = np.ascontiguousarray(packed).view(np.uint32) if packed.dtype.itemsize == 4 else None
    if bits is None:
        bits = packed.astype(np.uint32)
    return np.stack([(bits >> 16) & 255, (bits >> 8) & 255, bits & 255], axis=1).astype(np.uint8)


def _cloud_from_columns(header: PcdHeader, columns: dict[str, np.ndarray]) -> PointCloud:
    xyz = np.stack([columns["x"], columns["y"], columns["z"]], axis=1)
    rgb = None
    fields: dict[str, np.ndarray] = {}
    for name, values in columns.items():
        if name in ("x", "y", "z") or name.startswith("_"):
            continue
        if name in _COLOR_FIELDS and rgb is None and values.ndim == 1:
            rgb = _unpack_colors(values)
        elif values.ndim == 1:
            fields[field_name(name)] = np.ascontiguousarray(values)
        else:
            for k in range(values.shape[1]):
                fields[f"{field_name(name)}_{k}"] = np.ascontiguousarray(values[:, k])
    return PointCloud(xyz=xyz, rgb=rgb, fields=fields)


def _read_binary(path: PathLike, header: PcdHeader) -> PointCloud:
    dtype = header.row_dtype()
    rows = np.memmap(
        path, dtype=dtype, mode="r", offset=header.header_bytes, shape=(header.points,)
    )
    columns = {name: np.array(rows[name]) for name in dtype.names}
    return _cloud_from_columns(header, columns)


def _read_ascii(path: PathLike, header: PcdHeader) -> PointCloud:
    with open(path, "rb") as raw:
        raw.seek(header.header_bytes)
        text = io.TextIOWrapper(raw, encoding="latin-1")
        try:
            values = np.loadtxt(islice(text, header.points), dtype=np.float64, ndmin=2)
        except ValueError as err:
            raise CorruptFileError(f"{path}: malformed PCD ascii data: {err}") from err
    if values.shape[0] != header.points:
        raise CorruptFileError(
            f"{path}: the PCD header declares {header.points:,} points, the body has "
            f"{values.shape[0]:,} lines (truncated or lying header)"
        )
    if values.shape[1] != sum(header.counts):
        raise CorruptFileError(
            f"{path}: PCD lines have {values.shape[1]} values, the header declares "
            f"{sum(header.counts)}"
        )
    columns: dict[str, np.ndarray] = {}
    start = 0
    for name, kind, count in zip(header.names, header.types, header.counts, strict=True):
        block = values[:, start : start + count]
        start += count
        if name in _COLOR_FIELDS and kind == "<f4":
            block = block.astype(np.float32)  # packed colour bits live in the float32 value
        else:
            block = block.astype(kind)
        columns[name] = block[:, 0] if count == 1 else block
    return _cloud_from_columns(header, columns)


def _with_lowercase_fields(path: PathLike, header: PcdHeader, tmp: Path) -> Path:
    """Return `path`, or a copy in `tmp` whose FIELDS line is lowercased (open3d needs x y z)."""
    with open(path, "rb") as f:
        head = f.read(header.header_bytes)
        lines = head.split(b"\n")
        fixed = [
            b"FIELDS " + line.strip()[6:].strip().lower()
            if line.strip().upper().startswith(b"FIELDS")
            else line
            for line in lines
        ]
        if fixed == lines:
            return Path(path)
        copy = tmp / "lowercase.pcd"
        with open(copy, "wb") as out:
            out.write(b"\n".join(fixed))
            shutil.copyfileobj(f, out, 1 << 20)
    return copy


def _read_compressed(path: PathLike, header: PcdHeader) -> PointCloud:
    try:
        import open3d as o3d
    except ImportError as err:
        raise PointCloudError(
            f"{path}: reading binary_compressed PCD needs open3d (pip install open3d)"
        ) from err
    with tempfile.TemporaryDirectory(prefix="pcd-") as tmp:
        source = _with_lowercase_fields(path, header, Path(tmp))
        try:
            tcloud = o3d.t.io.read_point_cloud(
                str(source), remove_nan_points=False, remove_infinite_points=False
            )
        except Exception as err:
            raise CorruptFileError(
                f"{path}: cannot decode binary_compressed PCD: {one_line(err)}"
            ) from err
    attributes = {key: tcloud.point[key].numpy() for key in tcloud.point}
    if "positions" not in attributes or len(attributes["positions"]) != header.points:
        raise CorruptFileError(
            f"{path}: decoded {len(attributes.get('positions', ()))} points, "
            f"the header declares {header.points:,} (corrupt compressed body)"
        )
    xyz = attributes.pop("positions")
    rgb = attributes.pop("colors", None)
    if rgb is not None and rgb.dtype != np.uint8:
        rgb = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)
    fields: dict[str, np.ndarray] = {}
    normals = attributes.pop("normals", None)
    if normals is not None:
        for axis, name in enumerate(("normal_x", "normal_y", "normal_z")):
            fields[name] = np.ascontiguousarray(normals[:, axis])
    for key, values in attributes.items():
        if key.startswith("_"):
            continue
        if values.ndim == 2 and values.shape[1] == 1:
            fields[field_name(key)] = np.ascontiguousarray(values[:, 0])
        elif values.ndim == 1:
            fields[field_name(key)] = values
    return PointCloud(xyz=xyz, rgb=rgb, fields=fields)


def read(path: PathLike) -> PointCloud:
    """Return the points of a PCD file (ascii, binary or binary_compressed) as a PointCloud."""
    inspect(path)
    header = parse_header(path)
    if header.data == "binary":
        return _read_binary(path, header)
    if header.data == "ascii":
        return _read_ascii(path, header)
    return _read_compressed(path, header)


def _lzf_literal(data: bytes) -> bytes:
    """Return `data` as a valid LZF stream of literal runs only (no back references)."""
    raw = np.frombuffer(data, dtype=np.uint8)
    full, rest = divmod(len(raw), 32)
    blocks = np.empty((full, 33), dtype=np.uint8)
    blocks[:, 0] = 31
    blocks[:, 1:] = raw[: full * 32].reshape(full, 32)
    tail = b"" if rest == 0 else bytes([rest - 1]) + raw[full * 32 :].tobytes()
    return blocks.tobytes() + tail


def write(path: PathLike, cloud: PointCloud, data: str = "binary") -> None:
    """Write a PCD v0.7 file (x y z float32, packed rgb, every field) as ascii/binary/compressed.

    binary_compressed bodies are written as literal-only LZF runs: valid for every LZF reader
    (PCL, open3d) though not smaller than binary. Used to make test files; fields keep dtypes.
    """
    columns: list[tuple[str, np.ndarray]] = [
        (axis, cloud.xyz[:, k].astype(np.float32)) for k, axis in enumerate("xyz")
    ]
    if cloud.rgb is not None:
        rgb = cloud.rgb.astype(np.uint32)
        packed = (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]
        columns.append(("rgb", packed))
    for name, values in cloud.fields.items():
        if values.dtype.kind in "iuf":
            columns.append((name, values.astype(values.dtype.newbyteorder("<"))))
    n = len(cloud)
    type_code = {"f": "F", "i": "I", "u": "U"}
    lines = [
        "# .PCD v0.7 - Point Cloud Data file format",
        "VERSION 0.7",
        "FIELDS " + " ".join(name for name, _ in columns),
        "SIZE " + " ".join(str(v.dtype.itemsize) for _, v in columns),
        "TYPE " + " ".join(type_code[v.dtype.kind] for _, v in columns),
        "COUNT " + " ".join("1" for _ in columns),
        f"WIDTH {n}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {n}",
        f"DATA {data}",
    ]
    head = ("\n".join(lines) + "\n").encode("ascii")
    with open(path, "wb") as f:
        f.write(head)
        if data == "ascii":
            table = np.column_stack([v for _, v in columns])
            formats = ["%.9g" if v.dtype.kind == "f" else "%d" for _, v in columns]
            np.savetxt(f, table, fmt=formats)
        elif data == "binary":
            rows = np.empty(n, dtype=[(name, v.dtype.str) for name, v in columns])
            for name, v in columns:
                rows[name] = v
            rows.tofile(f)
        elif data == "binary_compressed":
            body = b"".join(v.tobytes() for _, v in columns)
            compressed = _lzf_literal(body)
            f.write(struct.pack("<II", len(compressed), len(body)))
            f.write(compressed)
        else:
            raise ValueError(f"unknown PCD data encoding {data!r}")
