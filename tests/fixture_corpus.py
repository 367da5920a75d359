"""A corpus of point cloud files written by the writers at hand, plus hand-made malformed ones.

Every builder writes small files into a folder and returns what each must read back as:
`las_files` (laspy, LAS 1.0-1.4 x point formats 0-10, LAZ with the lazrs and the laszip
backends, LASzip 1.2 pointwise, item version 4, COPC), `ply_files` (plyfile ascii/binary,
upper-case names, `bool`, faces), `pcd_files` (upper-case FIELDS), `huge_extent_files` (+-2e9 m),
`open3d_files` (ply, pcd, xyz, xyzrgb, pts), `e57_files` (pye57, 16-bit colour like
las2e57), `text_files` (PDAL/CloudCompare-style headers), `cloudcompare_files` (CloudCompare
run headless, only when installed), `own_files` (what regiontx writes), and
`malformed_files` (lying counts, truncated bodies, garbage VLR counts, bad compression VLRs)
with the error each must raise.

    python -m tests.fixture_corpus DIR    # writes DIR/valid/* and DIR/malformed/*

writes the whole corpus for `bench/read_corpus.py`.
"""

from __future__ import annotations

import io
import os
import shutil
import struct
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import model.io as mio
from model.io import pcd as pcd_module

N = 300
_RGB_FORMATS = (2, 3, 5, 7, 8, 10)
_VERSION_FORMATS = {
    "1.1": range(2),
    "1.2": range(4),
    "1.3": range(6),
    "1.4": range(11),
}
CLOUDCOMPARE = shutil.which("CloudCompare")


@dataclass
class Fixture:
    """A valid file and what reading it must give: xyz (within atol), rgb, a few fields."""

    path: Path
    writer: str
    xyz: np.ndarray
    rgb: np.ndarray | None = None
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    atol: float = 1e-9


@dataclass
class Malformed:
    """A file that must be refused with `error` (a PointCloudError subclass) naming `match`."""

    path: Path
    error: type[mio.PointCloudError]
    match: str


def reference(n: int = N, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (xyz on a mm grid within 0..20 m, uint8 rgb, uint16 intensity) of n points."""
    rng = np.random.default_rng(seed)
    xyz = np.round(rng.uniform(0.0, 20.0, (n, 3)), 3) + np.array([1000.0, 2000.0, 10.0])
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    intensity = rng.integers(0, 4000, n).astype(np.uint16)
    return xyz, rgb, intensity


def _laspy_file(path: Path, version: str, point_format: int, backend=None) -> Fixture:
    import laspy

    xyz, rgb, intensity = reference()
    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales = np.full(3, 0.001)
    header.offsets = np.floor(xyz.min(axis=0))
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.intensity = intensity
    has_rgb = point_format in _RGB_FORMATS
    if has_rgb:
        rgb16 = rgb.astype(np.uint16) * 257
        las.red, las.green, las.blue = rgb16[:, 0], rgb16[:, 1], rgb16[:, 2]
    las.write(str(path), laz_backend=backend)
    return Fixture(
        path, f"laspy {version} fmt {point_format}", xyz, rgb if has_rgb else None,
        {"intensity": intensity}, atol=1e-6,
    )  # fmt: skip


def las_files(directory: Path) -> list[Fixture]:
    """Write LAS and LAZ 1.0-1.4 in every point format 0-10 laspy allows; LAZ both backends."""
    import laspy

    out = []
    for version, formats in _VERSION_FORMATS.items():
        for point_format in formats:
            for ext in ("las", "laz"):
                name = f"laspy_{version.replace('.', '')}_fmt{point_format}.{ext}"
                out.append(_laspy_file(directory / name, version, point_format))
    if laspy.LazBackend.Laszip in laspy.LazBackend.detect_available():
        for version, point_format in (("1.2", 3), ("1.4", 6), ("1.4", 7), ("1.4", 8)):
            name = f"laszip_{version.replace('.', '')}_fmt{point_format}.laz"
            out.append(
                _laspy_file(directory / name, version, point_format, laspy.LazBackend.Laszip)
            )
    out.append(pointwise_laz(directory / "laszip12_pointwise.laz"))
    for point_format in range(6, 11):
        name = f"item_v4_fmt{point_format}.laz"
        out.append(item_version4_laz(directory / name, point_format))
    out.append(copc_laz(directory / "copc.copc.laz"))
    for ext in ("las", "laz"):  # LAS 1.0: laspy writes 1.1, whose layout 1.0 shares
        fixture = _laspy_file(directory / f"las10.{ext}", "1.1", 1)
        data = bytearray(fixture.path.read_bytes())
        data[25] = 0
        fixture.path.write_bytes(bytes(data))
        fixture.writer = "LAS 1.0 (patched laspy 1.1)"
        out.append(fixture)
    return out


def pointwise_laz(path: Path) -> Fixture:
    """Write a LASzip 1.2 pointwise (non-chunked) LAZ, which lazrs cannot decode.

    A one-chunk chunked LAZ holds the same arithmetic-coded stream; dropping the chunk table
    offset before it and the table after it and setting the VLR's compressor to 1 gives the
    layout LASzip 1.2 wrote.
    """
    fixture = _laspy_file(path, "1.2", 3)
    data = bytearray(path.read_bytes())
    offset = struct.unpack_from("<I", data, 96)[0]
    vlr = laszip_vlr_offset(path)
    table = struct.unpack_from("<q", data, offset)[0]
    struct.pack_into("<H", data, vlr, 1)
    struct.pack_into("<I", data, vlr + 12, 0xFFFFFFFF)
    path.write_bytes(bytes(data[:offset]) + bytes(data[offset + 8 : table]))
    fixture.writer = "LASzip 1.2 pointwise (laszip backend)"
    return fixture


def item_version4_laz(path: Path, point_format: int) -> Fixture:
    """Write a LAS 1.4 LAZ whose LASzip items say version 4 (newer LASzip; lazrs refuses it).

    The version-3 layered encoding laspy writes is what those items hold; only the version
    numbers in the LASzip VLR's item list change.
    """
    fixture = _laspy_file(path, "1.4", point_format)
    data = bytearray(path.read_bytes())
    at = laszip_vlr_offset(path)
    for item in range(struct.unpack_from("<H", data, at + 32)[0]):
        version_at = at + 34 + 6 * item + 4
        if struct.unpack_from("<H", data, version_at)[0] == 3:
            struct.pack_into("<H", data, version_at, 4)
    path.write_bytes(bytes(data))
    fixture.writer = f"LAZ 1.4 fmt {point_format}, item version 4 (laszip backend)"
    return fixture


def copc_laz(path: Path) -> Fixture:
    """Write a one-node COPC file (LAZ 1.4 format 7, variable-size chunks, hierarchy EVLR).

    laspy writes the header, the `copc` info VLR (first, as COPC requires) and the LASzip VLR;
    lazrs compresses the points as one variable-size chunk; the info VLR and the hierarchy
    EVLR (root node 0-0-0-0 holding every point) are filled in by hand. laspy's CopcReader
    accepts the result.
    """
    import laspy
    import lazrs

    xyz, rgb, intensity = reference()
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.scales = np.full(3, 0.001)
    header.offsets = np.floor(xyz.min(axis=0))
    header.vlrs.append(laspy.VLR(user_id="copc", record_id=1, record_data=bytes(160)))
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.intensity = intensity
    rgb16 = rgb.astype(np.uint16) * 257
    las.red, las.green, las.blue = rgb16[:, 0], rgb16[:, 1], rgb16[:, 2]
    las.write(str(path))  # fixed-size chunks: the point data is replaced below
    data = bytearray(path.read_bytes())
    offset = struct.unpack_from("<I", data, 96)[0]
    vlr = lazrs.LazVlr.new_for_compression(7, 0, use_variable_size_chunks=True)
    payload = vlr.record_data()
    laszip_at = laszip_vlr_offset(path)
    data[laszip_at : laszip_at + len(payload)] = payload
    stream = io.BytesIO()
    compressor = lazrs.LasZipCompressor(stream, vlr)
    compressor.compress_many(las.points.array.tobytes())
    compressor.done()
    body = bytearray(stream.getvalue())
    table = struct.unpack_from("<q", body, 0)[0]  # relative to the start of the point data
    struct.pack_into("<q", body, 0, offset + table)
    evlr_start = offset + len(body)
    entry = struct.pack("<4iQii", 0, 0, 0, 0, offset + 8, table - 8, len(xyz))
    evlr = struct.pack("<H16sHQ32s", 0, b"copc", 1000, len(entry), b"hierarchy") + entry
    low, high = xyz.min(axis=0), xyz.max(axis=0)
    halfsize = float((high - low).max() / 2)
    info = struct.pack(
        "<3dddQQdd", *((low + high) / 2), halfsize, halfsize / 8, evlr_start + 60, len(entry),
        0.0, 0.0,
    ) + bytes(88)  # fmt: skip
    first_vlr = struct.unpack_from("<H", data, 94)[0]
    if data[first_vlr + 2 : first_vlr + 6] != b"copc":
        raise RuntimeError("laspy did not write the copc VLR first")
    data[first_vlr + 54 : first_vlr + 54 + len(info)] = info
    struct.pack_into("<QI", data, 235, evlr_start, 1)
    path.write_bytes(bytes(data[:offset]) + bytes(body) + evlr)
    return Fixture(path, "COPC (laspy + lazrs)", xyz, rgb, {"intensity": intensity}, 1e-6)


def _vertex_array(names: tuple[str, ...], kinds: tuple[str, ...]) -> np.ndarray:
    xyz, rgb, intensity = reference()
    rows = np.empty(N, dtype=list(zip(names, kinds, strict=True)))
    values = [xyz[:, 0], xyz[:, 1], xyz[:, 2], rgb[:, 0], rgb[:, 1], rgb[:, 2], intensity]
    for name, column in zip(names, values, strict=False):
        rows[name] = column
    return rows


def ply_files(directory: Path) -> list[Fixture]:
    """Write PLY with plyfile (ascii, both binaries, faces, upper-case names) and a `bool` PLY."""
    from plyfile import PlyData, PlyElement

    xyz, rgb, intensity = reference()
    names = ("x", "y", "z", "red", "green", "blue", "intensity")
    kinds = ("f8", "f8", "f8", "u1", "u1", "u1", "u2")
    out = []
    for text, order, name in ((True, "=", "ascii"), (False, "<", "le"), (False, ">", "be")):
        element = PlyElement.describe(_vertex_array(names, kinds), "vertex")
        path = directory / f"plyfile_{name}.ply"
        PlyData([element], text=text, byte_order=order).write(str(path))
        out.append(Fixture(path, f"plyfile {name}", xyz, rgb, {"intensity": intensity}, 1e-6))
    faces = np.empty(2, dtype=[("vertex_indices", "i4", (3,))])
    faces["vertex_indices"] = [[0, 1, 2], [2, 3, 4]]
    upper = ("X", "Y", "Z", "Red", "Green", "Blue", "Intensity")
    elements = [
        PlyElement.describe(_vertex_array(upper, kinds), "vertex"),
        PlyElement.describe(faces, "face"),
    ]
    path = directory / "plyfile_upper_mesh.ply"
    PlyData(elements).write(str(path))
    out.append(Fixture(path, "plyfile upper-case + faces", xyz, rgb, {"intensity": intensity}))
    flag = (intensity % 2).astype(np.uint8)
    rows = np.empty(N, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("flag", "u1")])
    rows["x"], rows["y"], rows["z"], rows["flag"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], flag
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment bool is not in the PLY spec\n"
        f"element vertex {N}\nproperty float x\nproperty float y\nproperty float z\n"
        "property bool flag\nend_header\n"
    )
    path = directory / "bool_property.ply"
    path.write_bytes(header.encode() + rows.tobytes())
    out.append(Fixture(path, "hand-made bool PLY", xyz, None, {"flag": flag}, atol=1e-3))
    return out


def pcd_files(directory: Path) -> list[Fixture]:
    """Write PCD with upper-case FIELDS (X Y Z RGB, as non-PCL tools write) in every encoding."""
    xyz, rgb, intensity = reference()
    cloud = mio.PointCloud(xyz=xyz, rgb=rgb, fields={"intensity": intensity})
    out = []
    for data in ("ascii", "binary", "binary_compressed"):
        path = directory / f"upper_{data}.pcd"
        pcd_module.write(path, cloud, data)
        text = path.read_bytes()
        path.write_bytes(text.replace(b"FIELDS x y z rgb intensity", b"FIELDS X Y Z RGB Intensity"))
        fields = {"intensity": intensity}
        out.append(Fixture(path, f"PCD {data}, upper-case FIELDS", xyz, rgb, fields, 1e-3))
    return out


def huge_extent_files(directory: Path) -> list[Fixture]:
    """Write a random cloud over +-2e9 m (as test suites do) with plyfile."""
    from plyfile import PlyData, PlyElement

    xyz = np.random.default_rng(5).uniform(-2e9, 2e9, (2000, 3))
    rows = np.empty(len(xyz), dtype=[("x", "f8"), ("y", "f8"), ("z", "f8")])
    rows["x"], rows["y"], rows["z"] = xyz.T
    path = directory / "huge_extent.ply"
    PlyData([PlyElement.describe(rows, "vertex")]).write(str(path))
    return [Fixture(path, "plyfile, +-2e9 m random cloud", xyz)]


def open3d_files(directory: Path) -> list[Fixture]:
    """Write ply (binary, ascii), pcd (ascii, binary, compressed), xyz, xyzrgb, pts with open3d."""
    import open3d as o3d

    xyz, rgb, _ = reference()
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(xyz)
    cloud.colors = o3d.utility.Vector3dVector(rgb.astype(np.float64) / 255.0)
    out = []
    variants = [
        ("o3d_binary.ply", {}, 1e-9, True),
        ("o3d_ascii.ply", {"write_ascii": True}, 1e-2, True),  # open3d writes 6 digits
        ("o3d_ascii.pcd", {"write_ascii": True}, 1e-3, True),
        ("o3d_binary.pcd", {}, 1e-3, True),
        ("o3d_compressed.pcd", {"compressed": True}, 1e-3, True),
        ("o3d.xyz", {}, 1e-6, False),
        ("o3d.xyzrgb", {}, 1e-6, True),
        ("o3d.pts", {}, 1e-6, True),
    ]
    for name, options, atol, colored in variants:
        path = directory / name
        if not o3d.io.write_point_cloud(str(path), cloud, **options):
            raise RuntimeError(f"open3d could not write {path}")
        out.append(Fixture(path, f"open3d {name}", xyz, rgb if colored else None, atol=atol))
    return out


def write_e57_raw(
    path: Path, fields: dict[str, np.ndarray], integers: dict[str, tuple[int, int]]
) -> None:
    """Write a one-scan E57 with libE57Format: `fields` in order, doubles unless in `integers`.

    `integers` maps a field to its (minimum, maximum); colour fields among them also get a
    `colorLimits` node (las2e57 writes 16-bit colour 0..65535 that way).
    """
    import pye57
    from pye57 import libe57

    e57 = pye57.E57(str(path), mode="w")
    imf = e57.image_file
    scan = libe57.StructureNode(imf)
    scan.set("guid", libe57.StringNode(imf, "{d2a4b6c8-0000-4000-8000-000000000001}"))
    colors = [name for name in integers if name.startswith("color")]
    if colors:
        limits = libe57.StructureNode(imf)
        for name in colors:
            low, high = integers[name]
            limits.set(f"{name}Minimum", libe57.IntegerNode(imf, low))
            limits.set(f"{name}Maximum", libe57.IntegerNode(imf, high))
        scan.set("colorLimits", limits)
    prototype = libe57.StructureNode(imf)
    for name in fields:
        if name in integers:
            low, high = integers[name]
            prototype.set(name, libe57.IntegerNode(imf, low, low, high))
        else:
            prototype.set(name, libe57.FloatNode(imf, 0.0, libe57.E57_DOUBLE))
    points = libe57.CompressedVectorNode(imf, prototype, libe57.VectorNode(imf, True))
    scan.set("points", points)
    e57.data3d.append(scan)
    n = len(next(iter(fields.values())))
    arrays = {name: np.ascontiguousarray(values) for name, values in fields.items()}
    buffers = libe57.VectorSourceDestBuffer()
    for name, values in arrays.items():
        buffers.append(libe57.SourceDestBuffer(imf, name, values, n, True, True))
    writer = points.writer(buffers)
    writer.write(n)
    writer.close()
    e57.close()


def write_e57_unreadable_colour(path: Path, xyz: np.ndarray) -> None:
    """Write an E57 whose colour fields are structures (no reader can decode them as values)."""
    import pye57
    from pye57 import libe57

    e57 = pye57.E57(str(path), mode="w")
    imf = e57.image_file
    scan = libe57.StructureNode(imf)
    scan.set("guid", libe57.StringNode(imf, "{d2a4b6c8-0000-4000-8000-000000000002}"))
    prototype = libe57.StructureNode(imf)
    arrays: dict[str, np.ndarray] = {}
    for axis, name in enumerate(("cartesianX", "cartesianY", "cartesianZ")):
        prototype.set(name, libe57.FloatNode(imf, 0.0, libe57.E57_DOUBLE))
        arrays[name] = np.ascontiguousarray(xyz[:, axis])
    for name in ("colorRed", "colorGreen", "colorBlue"):
        wrapped = libe57.StructureNode(imf)
        wrapped.set("value", libe57.IntegerNode(imf, 0, 0, 255))
        prototype.set(name, wrapped)
        arrays[f"{name}/value"] = np.full(len(xyz), 7, dtype=np.uint8)
    points = libe57.CompressedVectorNode(imf, prototype, libe57.VectorNode(imf, True))
    scan.set("points", points)
    e57.data3d.append(scan)
    buffers = libe57.VectorSourceDestBuffer()
    for name, values in arrays.items():
        buffers.append(libe57.SourceDestBuffer(imf, name, values, len(xyz), True, True))
    writer = points.writer(buffers)
    writer.write(len(xyz))
    writer.close()
    e57.close()


def e57_files(directory: Path) -> list[Fixture]:
    """Write E57 with pye57 (colour + intensity, two posed scans) and one with 16-bit colour."""
    import pye57

    xyz, rgb, intensity = reference()
    data = {
        "cartesianX": xyz[:, 0], "cartesianY": xyz[:, 1], "cartesianZ": xyz[:, 2],
        "colorRed": rgb[:, 0], "colorGreen": rgb[:, 1], "colorBlue": rgb[:, 2],
        "intensity": intensity.astype(np.float32),
    }  # fmt: skip
    out = []
    path = directory / "pye57.e57"
    e57 = pye57.E57(str(path), mode="w")
    e57.write_scan_raw(data)
    e57.close()
    # pye57 stores coordinates as float32.
    out.append(Fixture(path, "pye57", xyz, rgb, {"intensity": intensity.astype(np.float32)}, 1e-4))
    path = directory / "pye57_two_scans.e57"
    e57 = pye57.E57(str(path), mode="w")
    half = N // 2
    first = {k: v[:half] for k, v in data.items()}
    second = {k: v[half:] for k, v in data.items()}
    second["cartesianX"] = second["cartesianX"] - 5.0
    e57.write_scan_raw(first)
    e57.write_scan_raw(second, translation=np.array([5.0, 0.0, 0.0]))
    e57.close()
    out.append(Fixture(path, "pye57 two scans, posed", xyz, rgb, atol=1e-4))
    path = directory / "colour16.e57"
    rgb16 = rgb.astype(np.uint16) * 257
    xyz_fields = {f"cartesian{a}": xyz[:, k] for k, a in enumerate("XYZ")}
    colour16 = {f"color{c}": rgb16[:, k] for k, c in enumerate(("Red", "Green", "Blue"))}
    write_e57_raw(path, {**xyz_fields, **colour16}, dict.fromkeys(colour16, (0, 65535)))
    out.append(Fixture(path, "libE57 16-bit colour (las2e57-like)", xyz, rgb))
    path = directory / "spherical.e57"
    r = np.linalg.norm(xyz, axis=1)
    spherical = {
        "sphericalRange": r,
        "sphericalAzimuth": np.arctan2(xyz[:, 1], xyz[:, 0]),
        "sphericalElevation": np.arcsin(xyz[:, 2] / r),
    }
    write_e57_raw(path, spherical, {})
    out.append(Fixture(path, "libE57 spherical coordinates", xyz, atol=1e-6))
    path = directory / "partial_invalid.e57"
    invalid = (np.arange(N) % 10 == 0).astype(np.int8)  # buffer types pye57 binds: i1 u1 u2 f4 f8
    partial = {**xyz_fields, "colorRed": rgb[:, 0]}
    write_e57_raw(path, {**partial, "cartesianInvalidState": invalid},
                  {"colorRed": (0, 255), "cartesianInvalidState": (0, 2)})  # fmt: skip
    out.append(Fixture(path, "libE57 red only, invalid points", xyz[invalid == 0]))
    return out


def _text(path: Path, header: list[str], rows: np.ndarray, sep: str, fmt: str) -> Path:
    body = "\n".join(sep.join(fmt.format(v) for v in row) for row in rows.tolist())
    path.write_text("\n".join([*header, body]) + "\n")
    return path


def text_files(directory: Path) -> list[Fixture]:
    """Write text files with the headers PDAL, CloudCompare and Leica tools write."""
    xyz, rgb, intensity = reference()
    table = np.column_stack([xyz, rgb])
    pts = np.column_stack([xyz, intensity.astype(np.int64) - 2048, rgb])
    cc = np.column_stack([xyz, rgb, intensity / 7.0])
    variants = [
        ("pdal_quoted.csv", ['"X","Y","Z","Red","Green","Blue"'], table, ",", None),
        ("pdal_spaced.txt", ["X, Y, Z, Red, Green, Blue"], table, ", ", None),
        ("tabs.txt", ["X\tY\tZ\tR\tG\tB"], table, "\t", None),
        ("units_row.csv", ["x,y,z,r,g,b", "m,m,m,-,-,-"], table, ",", None),
        ("semicolon.csv", ["X;Y;Z;R;G;B"], table, ";", None),
        ("bom.csv", ["\ufeffX,Y,Z,R,G,B"], table, ",", None),  # spreadsheet exports
        ("leica.pts", [str(N)], pts, " ", {"intensity": intensity.astype(np.int64) - 2048}),
        ("cc_header.pts", ["//X Y Z R G B SF", str(N)], cc, " ", {"sf": intensity / 7.0}),
        ("cc_no_header.pts", [str(N)], cc, " ", {"scalar": intensity / 7.0}),
        ("plain.asc", [], table, " ", None),
    ]
    out = []
    for name, header, rows, sep, fields in variants:
        path = _text(directory / name, header, rows, sep, "{:.6f}")
        out.append(Fixture(path, f"text {name}", xyz, rgb, fields or {}, atol=1e-6))
    return out


def _cloudcompare(arguments: list[str], cwd: Path) -> None:
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen"}
    command = [CLOUDCOMPARE or "CloudCompare", "-SILENT", "-AUTO_SAVE", "OFF", *arguments]
    subprocess.run(command, cwd=cwd, env=env, check=True, capture_output=True, timeout=60)


def cloudcompare_export(source: Path, directory: Path, arguments: list[str]) -> Path:
    """Run CloudCompare headless on `source` with export `arguments`; return the file written."""
    directory.mkdir(parents=True, exist_ok=True)
    local = directory / source.name  # CloudCompare saves next to the file it opened
    shutil.copyfile(source, local)
    before = set(directory.iterdir())
    _cloudcompare(["-O", local.name, *arguments, "-SAVE_CLOUDS"], directory)
    written = sorted(set(directory.iterdir()) - before)
    if len(written) != 1:
        raise RuntimeError(f"CloudCompare wrote {written} for {arguments}")
    return written[0]


def cloudcompare_files(directory: Path) -> list[Fixture]:
    """Export a cloud with a scalar field from CloudCompare as ASC, PTS, TXT, CSV and PLY."""
    xyz, rgb, intensity = reference()
    work = directory / "cc_work"
    work.mkdir(parents=True, exist_ok=True)
    sf = intensity.astype(np.float64)
    source = _text(work / "source.txt", ["//X Y Z R G B SF"], np.column_stack([xyz, rgb, sf]),
                   " ", "{:.3f}")  # fmt: skip
    # CloudCompare renames the field "Scalar field": a text header says Scalar_field (read as
    # "field", scalar_ being CloudCompare's prefix), a PLY scalar_Scalar_field.
    exports = [
        ("cc.asc", ["-C_EXPORT_FMT", "ASC"], "label"),
        ("cc_header.txt", ["-C_EXPORT_FMT", "ASC", "-ADD_HEADER", "-EXT", "txt"], "field"),
        ("cc.pts", ["-C_EXPORT_FMT", "ASC", "-ADD_HEADER", "-ADD_PTS_COUNT", "-EXT", "pts"],
         "field"),
        ("cc_count.csv", ["-C_EXPORT_FMT", "ASC", "-SEP", "COMMA", "-ADD_HEADER",
                          "-ADD_PTS_COUNT", "-EXT", "csv"], "field"),
        ("cc_binary.ply", ["-C_EXPORT_FMT", "PLY", "-PLY_EXPORT_FMT", "BINARY_LE"],
         "scalar_field"),
        ("cc_ascii.ply", ["-C_EXPORT_FMT", "PLY", "-PLY_EXPORT_FMT", "ASCII"], "scalar_field"),
    ]  # fmt: skip
    out = []
    for name, arguments, sf_name in exports:
        written = cloudcompare_export(source, work / name.replace(".", "_"), arguments)
        path = directory / name
        written.replace(path)
        # CloudCompare stores coordinates as float32; its ascii PLY has 6 significant digits.
        atol = 1e-2 if name == "cc_ascii.ply" else 2e-3
        out.append(Fixture(path, f"CloudCompare {name}", xyz, rgb, {sf_name: sf}, atol))
    shutil.rmtree(work)
    return out


def own_files(directory: Path) -> list[Fixture]:
    """Write what `regiontx segment` writes (ply, las, laz, npz, csv) with labels."""
    xyz, rgb, intensity = reference()
    cloud = mio.PointCloud(xyz=xyz, rgb=rgb, fields={"intensity": intensity})
    labels = np.arange(N) % 7 - 1
    out = []
    for ext in ("ply", "las", "laz", "npz", "csv"):
        path = directory / f"regiontx.{ext}"
        mio.write_point_cloud(path, cloud, labels)
        colors = mio.instance_colors(labels) if ext == "ply" else rgb
        atol = 1e-6 if ext in ("las", "laz", "csv") else 1e-9
        fields = {} if ext in ("npz", "csv") else {"instance": labels}
        out.append(Fixture(path, f"regiontx {ext}", xyz, colors, fields, atol))
    return out


def _patched(source: Path, target: Path, offset: int, packed: bytes) -> Path:
    data = bytearray(source.read_bytes())
    data[offset : offset + len(packed)] = packed
    target.write_bytes(bytes(data))
    return target


def laszip_vlr_offset(path: Path) -> int:
    """Return the byte offset of the LASzip VLR's payload in a LAZ file."""
    data = path.read_bytes()
    header_size, _, n_vlrs = struct.unpack_from("<HII", data, 94)
    position = header_size
    for _ in range(n_vlrs):
        record_id, length = struct.unpack_from("<HH", data, position + 18)
        if data[position + 2 : position + 16] == b"laszip encoded" and record_id == 22204:
            return position + 54
        position += 54 + length
    raise ValueError(f"{path} has no LASzip VLR")


def malformed_files(directory: Path) -> list[Malformed]:
    """Write hand-made malformed files, each with the error and message it must be refused with."""
    import pye57

    corrupt, empty = mio.CorruptFileError, mio.EmptyCloudError
    xyz, rgb, _ = reference()
    cloud = mio.PointCloud(xyz=xyz, rgb=rgb)
    good_las, good_laz = directory / "good.las", directory / "good.laz"
    mio.write_point_cloud(good_las, cloud, None)
    mio.write_point_cloud(good_laz, cloud, None)
    bad = [
        Malformed(_patched(good_las, directory / "vlr_count.las", 100,
                           struct.pack("<I", 0xFFFFFF00)), corrupt, "VLR"),
        Malformed(_patched(good_laz, directory / "vlr_count.laz", 100,
                           struct.pack("<I", 0x7FFFFFFF)), corrupt, "VLR"),
        Malformed(_patched(good_las, directory / "points.las", 247,
                           struct.pack("<Q", 10**12)), corrupt, "declares"),
        Malformed(_patched(good_las, directory / "offset.las", 96,
                           struct.pack("<I", 0xFFFFFFF0)), corrupt, "offset"),
        Malformed(_patched(good_las, directory / "evlrs.las", 235,
                           struct.pack("<QI", 400, 10**9)), corrupt, "EVLR"),
        Malformed(_patched(good_las, directory / "format.las", 104, bytes([0x1F])), corrupt,
                  "point format"),
        Malformed(_patched(good_laz, directory / "compressor.laz",
                           laszip_vlr_offset(good_laz), struct.pack("<H", 99)), corrupt,
                  "LAZ"),
        Malformed(_patched(good_laz, directory / "items.laz",
                           laszip_vlr_offset(good_laz) + 34, b"\xff" * 6), corrupt, "LAZ"),
    ]  # fmt: skip
    pointwise = pointwise_laz(directory / "pointwise.laz").path  # no chunk table to check
    lying = _patched(pointwise, directory / "pointwise_count.laz", 107, b"\x00\x94\x35\x77")
    bad.append(Malformed(lying, corrupt, "declares"))  # 2,000,000,000 points
    pointwise.unlink()
    data = good_las.read_bytes()
    (directory / "truncated.las").write_bytes(data[: len(data) - 1000])
    bad.append(Malformed(directory / "truncated.las", corrupt, "truncated"))
    (directory / "header_only.las").write_bytes(data[:100])
    bad.append(Malformed(directory / "header_only.las", corrupt, "truncated"))
    data = good_laz.read_bytes()
    offset = struct.unpack_from("<I", data, 96)[0]
    (directory / "table.laz").write_bytes(
        data[:offset] + struct.pack("<q", len(data) * 4) + data[offset + 8 :]
    )
    bad.append(Malformed(directory / "table.laz", corrupt, "chunk table"))
    (directory / "cut.laz").write_bytes(data[: offset + (len(data) - offset) // 2])
    bad.append(Malformed(directory / "cut.laz", corrupt, "LAZ"))

    ply = directory / "good.ply"
    mio.write_point_cloud(ply, cloud, None)
    text = ply.read_bytes()
    bad.append(Malformed(_write(directory / "lying_vertices.ply",
                                text.replace(f"vertex {N}".encode(), b"vertex 999999999")),
                         corrupt, "999,999,999"))  # fmt: skip
    with_faces = text.replace(b"end_header", b"element face 2000000000\n"
                              b"property list uchar int vertex_indices\nend_header")  # fmt: skip
    bad.append(Malformed(_write(directory / "lying_faces.ply", with_faces), corrupt, "elements"))
    bad.append(Malformed(_write(directory / "truncated.ply", text[:-500]), corrupt, "truncated"))
    bad.append(Malformed(_write(directory / "no_end.ply", text[:120]), corrupt, "end_header"))
    bad.append(Malformed(_write(directory / "type.ply", text.replace(b"double x", b"quad x")),
                         corrupt, "malformed PLY header"))  # fmt: skip
    zero = b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nend_header\n"
    bad.append(Malformed(_write(directory / "zero.ply", zero), empty, "0 vertices"))

    pcd = directory / "good.pcd"
    pcd_module.write(pcd, cloud, "binary")
    text = pcd.read_bytes()
    bad.append(Malformed(_write(directory / "lying.pcd",
                                text.replace(f"POINTS {N}".encode(), b"POINTS 88888888")),
                         corrupt, "88,888,888"))  # fmt: skip
    pcd_module.write(pcd, cloud, "binary_compressed")
    bad.append(Malformed(_write(directory / "cut.pcd", pcd.read_bytes()[:-300]), corrupt,
                         "truncated"))  # fmt: skip

    bad.append(Malformed(_write(directory / "lying.pts", b"1000000000\n" + b"1 2 3\n" * 10),
                         corrupt, "1,000,000,000"))  # fmt: skip
    bad.append(Malformed(_write(directory / "garbage.txt", b"this is not\na point cloud\n"),
                         corrupt, "not a line of numbers"))  # fmt: skip
    bad.append(Malformed(_write(directory / "garbage.e57", b"ASTM-E57" + bytes(2000)), corrupt,
                         "E57"))  # fmt: skip
    e57 = directory / "good.e57"
    writer = pye57.E57(str(e57), mode="w")
    writer.write_scan_raw({"cartesianX": xyz[:, 0], "cartesianY": xyz[:, 1],
                           "cartesianZ": xyz[:, 2]})  # fmt: skip
    writer.close()
    bad.append(Malformed(_write(directory / "cut.e57", e57.read_bytes()[:2048]), corrupt, "E57"))
    bad.append(Malformed(_write(directory / "empty.las", b""), empty, "empty"))
    for good in (good_las, good_laz, ply, pcd, e57):
        good.unlink()
    return bad


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


VALID_BUILDERS = (
    las_files, ply_files, pcd_files, huge_extent_files, open3d_files, e57_files, text_files,
    own_files,
)  # fmt: skip


def build_corpus(directory: Path) -> tuple[list[Fixture], list[Malformed]]:
    """Write the whole corpus under directory/valid and directory/malformed; return both lists."""
    valid_dir, bad_dir = directory / "valid", directory / "malformed"
    valid_dir.mkdir(parents=True, exist_ok=True)
    bad_dir.mkdir(parents=True, exist_ok=True)
    valid = [f for builder in VALID_BUILDERS for f in builder(valid_dir)]
    if CLOUDCOMPARE:
        valid += cloudcompare_files(valid_dir)
    # Read with its colour dropped (and a warning), so not a Fixture that must keep colour.
    write_e57_unreadable_colour(valid_dir / "structured_colour.e57", reference()[0])
    return valid, malformed_files(bad_dir)


if __name__ == "__main__":
    target = Path(sys.argv[1] if len(sys.argv) > 1 else "corpus")
    valid, bad = build_corpus(target)
    print(f"{target}: {len(valid)} valid files, {len(bad)} malformed files")
