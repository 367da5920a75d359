"""model.io: round trips of every format, header-only validation, every malformed case."""

from __future__ import annotations

import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import model.io as mio
from model.io import pcd
from model.io.errors import (
    CorruptFileError,
    EmptyCloudError,
    LabelLengthError,
    PointCloudError,
    UnsupportedFormatError,
)

REPO = Path(__file__).resolve().parents[1]
N = 2000


def make_cloud(n: int = N, seed: int = 0, nan_rows: tuple[int, ...] = (7, 11)) -> mio.PointCloud:
    """A random cloud with colours, an intensity field and a few NaN/Inf points."""
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3)) * 5.0 + np.array([100.0, -20.0, 3.0])
    for row in (r for r in nan_rows if r < n):
        xyz[row, row % 3] = np.nan if row % 2 else np.inf
    rgb = rng.integers(0, 256, size=(n, 3)).astype(np.uint8)
    fields = {"intensity": rng.integers(0, 4000, size=n).astype(np.uint16)}
    return mio.PointCloud(xyz=xyz, rgb=rgb, fields=fields)


def make_labels(n: int = N, seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).integers(-1, 40, size=n).astype(np.int32)


def expected_labels(cloud: mio.PointCloud, labels: np.ndarray) -> np.ndarray:
    out = labels.astype(np.int64)
    out[~cloud.finite_mask()] = -1
    return out


def assert_xyz_equal(read: mio.PointCloud, cloud: mio.PointCloud, atol: float = 0.0) -> None:
    finite = cloud.finite_mask()
    np.testing.assert_array_equal(read.finite_mask(), finite)
    np.testing.assert_allclose(read.xyz[finite], cloud.xyz[finite], rtol=0, atol=atol)


# --- round trips -------------------------------------------------------------------------


def test_ply_round_trip_keeps_xyz_labels_and_instance_colours(tmp_path: Path) -> None:
    cloud, labels = make_cloud(), make_labels()
    path = tmp_path / "out.ply"
    mio.write_point_cloud(path, cloud, labels)
    head = path.read_bytes()[:400]
    assert b"format binary_little_endian" in head and b"property int scalar_instance" in head
    read = mio.read_point_cloud(path)
    assert len(read) == N
    assert_xyz_equal(read, cloud)
    np.testing.assert_array_equal(read.fields["instance"], expected_labels(cloud, labels))
    np.testing.assert_array_equal(read.rgb, mio.instance_colors(expected_labels(cloud, labels)))
    np.testing.assert_array_equal(read.fields["intensity"], cloud.fields["intensity"])
    info = mio.inspect_point_cloud(path)
    assert (info.format, info.points, info.has_rgb) == ("ply", N, True)
    assert "instance" in info.fields


def test_ply_without_labels_writes_the_cloud_colours(tmp_path: Path) -> None:
    cloud = make_cloud()
    mio.write_point_cloud(tmp_path / "c.ply", cloud, None)
    read = mio.read_point_cloud(tmp_path / "c.ply")
    np.testing.assert_array_equal(read.rgb, cloud.rgb)
    assert "instance" not in read.fields


def test_ascii_ply_and_mesh_ply_are_read(tmp_path: Path) -> None:
    from plyfile import PlyData, PlyElement

    cloud = make_cloud(200, nan_rows=())
    names = [("x", "f8"), ("y", "f8"), ("z", "f8"), ("red", "u1"), ("green", "u1")]
    vertex = np.empty(200, dtype=[*names, ("blue", "u1"), ("scalar_label", "i4")])
    for k, axis in enumerate("xyz"):
        vertex[axis] = cloud.xyz[:, k]
    vertex["red"], vertex["green"], vertex["blue"] = cloud.rgb.T
    vertex["scalar_label"] = np.arange(200)
    faces = np.empty(3, dtype=[("vertex_indices", "i4", (3,))])
    faces["vertex_indices"] = [[0, 1, 2], [2, 3, 4], [5, 6, 7]]
    elements = [PlyElement.describe(vertex, "vertex"), PlyElement.describe(faces, "face")]
    for text, order, name in ((True, "=", "ascii.ply"), (False, "<", "mesh.ply"),
                              (False, ">", "big_endian.ply")):  # fmt: skip
        PlyData(elements, text=text, byte_order=order).write(str(tmp_path / name))
        read = mio.read_point_cloud(tmp_path / name)
        np.testing.assert_allclose(read.xyz, cloud.xyz, rtol=1e-15)
        np.testing.assert_array_equal(read.rgb, cloud.rgb)
        np.testing.assert_array_equal(read.fields["label"], np.arange(200))


@pytest.mark.parametrize("ext", ["las", "laz"])
def test_las_round_trip_mm_precision_instance_extra_dim(tmp_path: Path, ext: str) -> None:
    cloud, labels = make_cloud(), make_labels()
    path = tmp_path / f"out.{ext}"
    mio.write_point_cloud(path, cloud, labels)
    read = mio.read_point_cloud(path)
    finite = cloud.finite_mask()
    np.testing.assert_allclose(read.xyz[finite], cloud.xyz[finite], rtol=0, atol=0.0005 + 1e-9)
    np.testing.assert_array_equal(read.fields["instance"], expected_labels(cloud, labels))
    np.testing.assert_array_equal(read.rgb, cloud.rgb)
    np.testing.assert_array_equal(read.fields["intensity"], cloud.fields["intensity"])
    np.testing.assert_array_equal(read.fields["withheld"], ~finite)
    assert mio.inspect_point_cloud(path).format == ext

    import laspy

    las = laspy.read(str(path))
    assert las.header.point_format.dimension_by_name("instance").dtype == np.int32
    assert int(np.asarray(las["instance"])[7]) == -1  # the NaN point


def test_old_uint32_instance_files_still_read_minus_one(tmp_path: Path) -> None:
    import laspy

    header = laspy.LasHeader(point_format=6, version="1.4")
    header.add_extra_dim(laspy.ExtraBytesParams(name="instance", type=np.uint32))
    las = laspy.LasData(header)
    las.x, las.y, las.z = np.arange(3.0), np.zeros(3), np.zeros(3)
    las["instance"] = np.array([0xFFFFFFFF, 0, 5], dtype=np.uint32)
    las.write(str(tmp_path / "old.las"))
    read = mio.read_point_cloud(tmp_path / "old.las")
    np.testing.assert_array_equal(read.fields["instance"], [-1, 0, 5])


def test_las_reader_decodes_in_chunks(tmp_path: Path) -> None:
    from model.io import las

    cloud, labels = make_cloud(5000), make_labels(5000)
    path = tmp_path / "c.laz"
    mio.write_point_cloud(path, cloud, labels)
    whole = las.read(path, chunk_points=333)
    np.testing.assert_array_equal(whole.fields["instance"], expected_labels(cloud, labels))
    chunks = list(mio.iter_point_chunks(path, chunk_points=1000))
    assert [len(c) for c in chunks] == [1000] * 5
    np.testing.assert_array_equal(np.concatenate([c.xyz for c in chunks]), whole.xyz)


def test_laz_read_peak_memory_stays_under_twice_the_output(tmp_path: Path) -> None:
    import tracemalloc

    from model.io import las

    n = 400_000
    rng = np.random.default_rng(9)
    cloud = mio.PointCloud(rng.random((n, 3)) * 50, rng.integers(0, 256, (n, 3)).astype(np.uint8))
    mio.write_point_cloud(tmp_path / "m.laz", cloud, rng.integers(0, 500, n))
    tracemalloc.start()
    try:
        read = las.read(tmp_path / "m.laz", chunk_points=50_000)
        current, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    output = read.xyz.nbytes + read.rgb.nbytes + sum(v.nbytes for v in read.fields.values())
    assert current >= output
    assert peak < 2 * output, (peak, output)


def test_las_8bit_colours_stored_unscaled_are_kept(tmp_path: Path) -> None:
    import laspy

    header = laspy.LasHeader(point_format=3, version="1.2")
    las = laspy.LasData(header)
    las.x, las.y, las.z = np.arange(10.0), np.zeros(10), np.ones(10)
    las.red = las.green = las.blue = np.arange(10, dtype=np.uint16) * 20
    las.write(str(tmp_path / "eight.las"))
    read = mio.read_point_cloud(tmp_path / "eight.las")
    np.testing.assert_array_equal(read.rgb[:, 0], np.arange(10) * 20)


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_pcd_round_trip_keeps_label_field(tmp_path: Path, data: str) -> None:
    cloud = make_cloud()
    labels = make_labels().astype(np.uint32)
    with_label = mio.PointCloud(cloud.xyz, cloud.rgb, {"label": labels})
    path = tmp_path / f"{data}.pcd"
    pcd.write(path, with_label, data=data)
    info = mio.inspect_point_cloud(path)
    assert (info.points, info.has_rgb, info.fields) == (N, True, ["label"])
    read = mio.read_point_cloud(path)
    assert_xyz_equal(read, mio.PointCloud(cloud.xyz.astype(np.float32)))
    np.testing.assert_array_equal(read.rgb, cloud.rgb)
    np.testing.assert_array_equal(read.fields["label"], labels)


@pytest.mark.parametrize("data", ["binary", "binary_compressed"])
def test_pcd_rgba_field_like_mosd(tmp_path: Path, data: str) -> None:
    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 256, (500, 3)).astype(np.uint32)
    rgba = (np.uint32(255) << 24) | (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]
    label = rng.integers(0, 60, 500).astype(np.uint32)
    cloud = mio.PointCloud(rng.random((500, 3)), fields={"label": label, "rgba": rgba})
    pcd.write(tmp_path / "m.pcd", cloud, data=data)
    read = mio.read_point_cloud(tmp_path / "m.pcd")
    np.testing.assert_array_equal(read.rgb, rgb)
    np.testing.assert_array_equal(read.fields["label"], label)
    assert "rgba" not in read.fields


def test_pcd_float_packed_rgb_is_decoded(tmp_path: Path) -> None:
    rgb = np.array([[255, 0, 0], [0, 128, 0], [1, 2, 3]], dtype=np.uint32)
    packed = ((rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]).view(np.float32)
    rows = np.empty(3, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4")])
    rows["x"], rows["y"], rows["z"], rows["rgb"] = 1.0, 2.0, np.arange(3), packed
    header = ("VERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
              "WIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA binary\n")  # fmt: skip
    (tmp_path / "f.pcd").write_bytes(header.encode() + rows.tobytes())
    np.testing.assert_array_equal(mio.read_point_cloud(tmp_path / "f.pcd").rgb, rgb)


def test_npy_npz_csv_round_trips(tmp_path: Path) -> None:
    cloud, labels = make_cloud(), make_labels()
    expected = expected_labels(cloud, labels)
    for name, label_key in (("o.npy", "label"), ("o.npz", "labels"), ("o.csv", "label"),
                            ("o.txt", "label")):  # fmt: skip
        mio.write_point_cloud(tmp_path / name, cloud, labels)
        read = mio.read_point_cloud(tmp_path / name)
        text = name.endswith((".csv", ".txt"))
        assert_xyz_equal(read, cloud, atol=5e-7 + 1e-12 if text else 0.0)
        np.testing.assert_array_equal(read.rgb, cloud.rgb)
        np.testing.assert_array_equal(read.fields[label_key], expected)
        if not name.endswith(".npy"):  # npy holds x y z r g b label only
            np.testing.assert_array_equal(read.fields["intensity"], cloud.fields["intensity"])
    assert (tmp_path / "o.csv").read_text().splitlines()[0] == "x,y,z,r,g,b,label,intensity"


def test_plain_npy_arrays(tmp_path: Path) -> None:
    xyz = np.random.default_rng(3).random((50, 3)).astype(np.float32)
    np.save(tmp_path / "p3.npy", xyz)
    read = mio.read_point_cloud(tmp_path / "p3.npy")
    assert read.rgb is None and read.xyz.dtype == np.float64
    np.testing.assert_array_equal(read.xyz, xyz)
    np.save(tmp_path / "p6.npy", np.hstack([xyz, np.full((50, 3), 200, np.float32)]))
    assert (mio.read_point_cloud(tmp_path / "p6.npy").rgb == 200).all()
    np.savez(tmp_path / "pts.npz", points=xyz, instance=np.arange(50))
    read = mio.read_point_cloud(tmp_path / "pts.npz")
    np.testing.assert_array_equal(read.fields["instance"], np.arange(50))


def test_text_layouts(tmp_path: Path) -> None:
    (tmp_path / "cc.txt").write_text("//X,Y,Z,R,G,B\n1,2,3,10,20,30\n4,5,6,40,50,60\n")
    read = mio.read_point_cloud(tmp_path / "cc.txt")
    np.testing.assert_array_equal(read.xyz, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(read.rgb, [[10, 20, 30], [40, 50, 60]])
    (tmp_path / "plain.xyz").write_text("1 2 3\n4 5 6\n\n7 8 9\n")
    assert len(mio.read_point_cloud(tmp_path / "plain.xyz")) == 3
    (tmp_path / "scan.pts").write_text("2\n1 2 3 -50 10 20 30\n4 5 6 7 40 50 60\n")
    read = mio.read_point_cloud(tmp_path / "scan.pts")
    np.testing.assert_array_equal(read.fields["intensity"], [-50, 7])
    np.testing.assert_array_equal(read.rgb[1], [40, 50, 60])
    (tmp_path / "unit.csv").write_text("x,y,z,red,green,blue\n0,0,0,0.5,1.0,0.0\n1,1,1,0,0,1\n")
    np.testing.assert_array_equal(mio.read_point_cloud(tmp_path / "unit.csv").rgb[0], [128, 255, 0])


def test_csv_number_formatting(tmp_path: Path) -> None:
    xyz = np.array([[0.0, -0.0, 1.5], [-0.25, 1234567.1234564, -1e-9], [np.nan, np.inf, -np.inf]])
    cloud = mio.PointCloud(xyz, fields={"big": np.array([0, -(2**62), 2**62], dtype=np.int64)})
    mio.write_point_cloud(tmp_path / "n.csv", cloud, np.array([4294967295, -1, 7]))
    lines = (tmp_path / "n.csv").read_text().splitlines()
    assert lines == [
        "x,y,z,label,big",
        "0,0,1.5,4294967295,0",
        f"-0.25,1234567.123456,0,-1,{-(2**62)}",
        f"nan,inf,-inf,-1,{2**62}",
    ]


def test_text_chunks_equal_whole_read(tmp_path: Path) -> None:
    cloud = make_cloud(1000, nan_rows=())
    mio.write_point_cloud(tmp_path / "c.csv", cloud, make_labels(1000))
    chunks = list(mio.iter_point_chunks(tmp_path / "c.csv", chunk_points=300))
    assert [len(c) for c in chunks] == [300, 300, 300, 100]
    whole = mio.read_point_cloud(tmp_path / "c.csv")
    np.testing.assert_array_equal(np.concatenate([c.xyz for c in chunks]), whole.xyz)
    np.testing.assert_allclose(whole.xyz, cloud.xyz, rtol=0, atol=5e-7 + 1e-12)
    mio.write_point_cloud(tmp_path / "c.ply", cloud, None)
    chunks = list(mio.iter_point_chunks(tmp_path / "c.ply", chunk_points=400))
    np.testing.assert_array_equal(np.concatenate([c.rgb for c in chunks]), cloud.rgb)


def test_e57_round_trip(tmp_path: Path) -> None:
    pye57 = pytest.importorskip("pye57", reason="pye57 is not installed")
    rng = np.random.default_rng(5)
    xyz = rng.random((300, 3)) * 10
    rgb = rng.integers(0, 256, (300, 3)).astype(np.uint8)
    e57 = pye57.E57(str(tmp_path / "s.e57"), mode="w")
    e57.write_scan_raw({
        "cartesianX": xyz[:, 0], "cartesianY": xyz[:, 1], "cartesianZ": xyz[:, 2],
        "colorRed": rgb[:, 0], "colorGreen": rgb[:, 1], "colorBlue": rgb[:, 2],
        "intensity": rng.random(300).astype(np.float32),
    })  # fmt: skip
    e57.close()
    info = mio.inspect_point_cloud(tmp_path / "s.e57")
    assert (info.format, info.points, info.has_rgb) == ("e57", 300, True)
    read = mio.read_point_cloud(tmp_path / "s.e57")
    np.testing.assert_allclose(read.xyz, xyz, atol=1e-9)
    np.testing.assert_array_equal(read.rgb, rgb)


def test_labels_files_round_trip(tmp_path: Path) -> None:
    labels = make_labels(100)
    for name in ("l.npy", "l.csv", "l.txt", "l.json", "l.label"):
        mio.write_labels(tmp_path / name, labels)
        np.testing.assert_array_equal(mio.read_labels(tmp_path / name, n_points=100), labels)
    assert np.load(tmp_path / "l.npy").dtype == np.int32
    with pytest.raises(LabelLengthError, match="101"):
        mio.read_labels(tmp_path / "l.npy", n_points=101)
    (tmp_path / "bad.csv").write_text("1\n2.5\n")
    with pytest.raises(CorruptFileError, match="whole numbers"):
        mio.read_labels(tmp_path / "bad.csv")
    with pytest.raises(UnsupportedFormatError):
        mio.read_labels(tmp_path / "l.xyz")


def test_instance_colors_deterministic_and_distinct() -> None:
    labels = np.array([-1, 0, 1, 2, 3, 0, 1])
    colors = mio.instance_colors(labels)
    assert colors.dtype == np.uint8 and colors.shape == (7, 3)
    np.testing.assert_array_equal(colors[0], [128, 128, 128])
    np.testing.assert_array_equal(colors[1], colors[5])
    assert len({tuple(c) for c in mio.instance_colors(np.arange(50))}) == 50
    sparse = np.array([5, 10**12, -1, 5])  # far-apart labels take the np.unique path
    dense = mio.instance_colors(np.array([5, -1, 5]))
    np.testing.assert_array_equal(mio.instance_colors(sparse)[[0, 2, 3]], dense)
    assert mio.instance_colors(np.zeros(0, dtype=int)).shape == (0, 3)


def test_format_argument_overrides_extension(tmp_path: Path) -> None:
    cloud = make_cloud(100, nan_rows=())
    mio.write_point_cloud(tmp_path / "cloud.bin", cloud, None, format="ply")
    assert mio.detect_format(tmp_path / "cloud.bin", "PLY") == "ply"
    assert len(mio.read_point_cloud(tmp_path / "cloud.bin", format="ply")) == 100
    assert mio.detect_format("a.PTS") == "xyz"


# --- bad input -----------------------------------------------------------------------------


def write_ply_cloud(path: Path, n: int = 10) -> None:
    mio.write_point_cloud(path, make_cloud(n, nan_rows=()), None)


def test_unknown_extension(tmp_path: Path) -> None:
    (tmp_path / "scan.foo").write_text("1 2 3\n")
    for call in (mio.read_point_cloud, mio.inspect_point_cloud):
        with pytest.raises(UnsupportedFormatError, match=r"'\.foo'.*\.ply"):
            call(tmp_path / "scan.foo")
    with pytest.raises(UnsupportedFormatError):
        mio.write_point_cloud(tmp_path / "out.pcd", make_cloud(10), None)
    with pytest.raises(UnsupportedFormatError, match="supported"):
        mio.read_point_cloud(tmp_path / "scan.foo", format="obj")


@pytest.mark.parametrize("ext", ["ply", "las", "laz", "pcd", "xyz", "csv", "npy", "npz", "e57"])
def test_empty_file(tmp_path: Path, ext: str) -> None:
    (tmp_path / f"empty.{ext}").write_bytes(b"")
    with pytest.raises(EmptyCloudError, match="empty"):
        mio.inspect_point_cloud(tmp_path / f"empty.{ext}")


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(PointCloudError, match="not found"):
        mio.read_point_cloud(tmp_path / "nope.ply")


def test_truncated_binary_ply(tmp_path: Path) -> None:
    path = tmp_path / "t.ply"
    write_ply_cloud(path, 1000)
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(CorruptFileError, match="1,000 vertices"):
        mio.inspect_point_cloud(path)
    with pytest.raises(CorruptFileError):
        mio.read_point_cloud(path)


def test_lying_ply_header(tmp_path: Path) -> None:
    path = tmp_path / "lie.ply"
    write_ply_cloud(path, 10)
    path.write_bytes(
        path.read_bytes().replace(b"element vertex 10\n", b"element vertex 1000000000\n")
    )
    with pytest.raises(CorruptFileError, match="1,000,000,000 vertices"):
        mio.read_point_cloud(path)
    ascii_lie = "ply\nformat ascii 1.0\nelement vertex 1000000000\nproperty float x\n" \
        "property float y\nproperty float z\nend_header\n" + "1 2 3\n" * 10  # fmt: skip
    (tmp_path / "lie_ascii.ply").write_text(ascii_lie)
    with pytest.raises(CorruptFileError, match="lying"):
        mio.inspect_point_cloud(tmp_path / "lie_ascii.ply")


def test_ascii_ply_with_fewer_lines_than_declared(tmp_path: Path) -> None:
    body = "1.000000000001 2.000000000001 3.000000000001\n" * 5
    head = "ply\nformat ascii 1.0\nelement vertex 10\nproperty double x\nproperty double y\n"
    (tmp_path / "short.ply").write_text(head + "property double z\nend_header\n" + body)
    assert mio.inspect_point_cloud(tmp_path / "short.ply").points == 10  # size looks plausible
    with pytest.raises(CorruptFileError, match="expected 10 vertex lines, found 5"):
        mio.read_point_cloud(tmp_path / "short.ply")


def test_malformed_ply_headers(tmp_path: Path) -> None:
    cases = {
        "notply.ply": b"hello world\n",
        "noend.ply": b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n",
        "badtype.ply": b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n1\n",
        "noxyz.ply": b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float q\nend_header\n1\n",
        "novertex.ply": b"ply\nformat ascii 1.0\nelement face 0\nend_header\n",
    }
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(CorruptFileError):
            mio.inspect_point_cloud(tmp_path / name)
    zero = b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nend_header\n"
    (tmp_path / "zero.ply").write_bytes(zero)
    with pytest.raises(EmptyCloudError, match="0 vertices"):
        mio.inspect_point_cloud(tmp_path / "zero.ply")


def test_lying_pcd_headers(tmp_path: Path) -> None:
    cloud = mio.PointCloud(make_cloud(10, nan_rows=()).xyz)
    for data in ("binary", "binary_compressed", "ascii"):
        path = tmp_path / f"{data}.pcd"
        pcd.write(path, cloud, data=data)
        raw = path.read_bytes().replace(b"POINTS 10\n", b"POINTS 1000000000\n")
        path.write_bytes(raw)
        with pytest.raises(CorruptFileError, match="1,000,000,000 points"):
            mio.inspect_point_cloud(path)
    path = tmp_path / "cut.pcd"
    pcd.write(path, cloud, data="binary_compressed")
    path.write_bytes(path.read_bytes()[:-5])
    with pytest.raises(CorruptFileError, match="truncated"):
        mio.read_point_cloud(path)
    (tmp_path / "junk.pcd").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    with pytest.raises(CorruptFileError, match="not a PCD"):
        mio.read_point_cloud(tmp_path / "junk.pcd")


def test_lying_and_truncated_las(tmp_path: Path) -> None:
    cloud = make_cloud(1000, nan_rows=())
    for ext in ("las", "laz"):
        path = tmp_path / f"lie.{ext}"
        mio.write_point_cloud(path, cloud, make_labels(1000))
        raw = bytearray(path.read_bytes())
        raw[247:255] = struct.pack("<Q", 1_000_000_000)  # LAS 1.4 number of point records
        path.write_bytes(bytes(raw))
        with pytest.raises(CorruptFileError, match="1,000,000,000 points"):
            mio.inspect_point_cloud(path)
    path = tmp_path / "cut.las"
    mio.write_point_cloud(path, cloud, None)
    path.write_bytes(path.read_bytes()[:-500])
    with pytest.raises(CorruptFileError, match="truncated"):
        mio.read_point_cloud(path)
    (tmp_path / "junk.las").write_bytes(b"LASF" + bytes(50))
    with pytest.raises(CorruptFileError):
        mio.read_point_cloud(tmp_path / "junk.las")


def test_highly_compressible_laz_is_not_mistaken_for_a_lying_header(tmp_path: Path) -> None:
    path = tmp_path / "flat.laz"
    mio.write_point_cloud(path, mio.PointCloud(np.zeros((120_000, 3))), np.zeros(120_000, int))
    assert path.stat().st_size < 120_000  # under one byte per point
    assert mio.inspect_point_cloud(path).points == 120_000
    assert (mio.read_point_cloud(path).fields["instance"] == 0).all()


def test_truncated_laz_body_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "cut.laz"
    mio.write_point_cloud(path, make_cloud(20000, nan_rows=()), None)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(CorruptFileError):
        mio.read_point_cloud(path)


def test_lying_npy_header(tmp_path: Path) -> None:
    np.save(tmp_path / "a.npy", np.zeros((10, 3)))
    raw = (tmp_path / "a.npy").read_bytes().replace(b"(10, 3)", b"(10000000, 3)")
    (tmp_path / "a.npy").write_bytes(raw)
    with pytest.raises(CorruptFileError, match="lying"):
        mio.inspect_point_cloud(tmp_path / "a.npy")
    np.save(tmp_path / "b.npy", np.zeros((10, 2)))
    with pytest.raises(CorruptFileError, match=r"\(N, 3\)"):
        mio.read_point_cloud(tmp_path / "b.npy")
    (tmp_path / "c.npy").write_bytes(b"not numpy at all")
    with pytest.raises(CorruptFileError):
        mio.read_point_cloud(tmp_path / "c.npy")
    np.savez(tmp_path / "d.npz", foo=np.zeros(3))
    with pytest.raises(CorruptFileError, match="no point array"):
        mio.read_point_cloud(tmp_path / "d.npz")


def test_garbage_and_lying_text(tmp_path: Path) -> None:
    (tmp_path / "garbage.txt").write_text("this is not\na point cloud\nat all\n")
    with pytest.raises(CorruptFileError, match="not a line of numbers"):
        mio.inspect_point_cloud(tmp_path / "garbage.txt")
    (tmp_path / "mid.xyz").write_text("1 2 3\n4 5 6\n7 eight 9\n")
    with pytest.raises(CorruptFileError, match="malformed"):
        mio.read_point_cloud(tmp_path / "mid.xyz")
    (tmp_path / "ragged.csv").write_text("1,2,3\n4,5,6,7\n")
    with pytest.raises(CorruptFileError):
        mio.read_point_cloud(tmp_path / "ragged.csv")
    (tmp_path / "two.xyz").write_text("1 2\n3 4\n")
    with pytest.raises(CorruptFileError, match="x y z"):
        mio.read_point_cloud(tmp_path / "two.xyz")
    (tmp_path / "lie.pts").write_text("1000000000\n" + "1 2 3\n" * 10)
    with pytest.raises(CorruptFileError, match="1,000,000,000"):
        mio.inspect_point_cloud(tmp_path / "lie.pts")
    (tmp_path / "binary.txt").write_bytes(bytes(range(256)))
    with pytest.raises(CorruptFileError, match="binary"):
        mio.read_point_cloud(tmp_path / "binary.txt")
    (tmp_path / "blank.txt").write_text("\n\n  \n")
    with pytest.raises(EmptyCloudError):
        mio.read_point_cloud(tmp_path / "blank.txt")


def test_nan_rows_are_kept_flagged_and_written_as_minus_one(tmp_path: Path) -> None:
    (tmp_path / "nan.xyz").write_text("1 2 3\nnan 0 0\n4 5 inf\n7 8 9\n")
    cloud = mio.read_point_cloud(tmp_path / "nan.xyz")
    assert len(cloud) == 4 and cloud.invalid_count() == 2
    np.testing.assert_array_equal(cloud.finite_mask(), [True, False, False, True])
    for ext in ("ply", "las", "npy", "csv"):
        out = tmp_path / f"out.{ext}"
        mio.write_point_cloud(out, cloud, np.array([0, 1, 2, 3]))
        read = mio.read_point_cloud(out)
        labels = read.fields.get("instance", read.fields.get("label"))
        np.testing.assert_array_equal(labels, [0, -1, -1, 3])
    (tmp_path / "allnan.xyz").write_text("nan nan nan\nnan 1 1\n")
    with pytest.raises(EmptyCloudError, match="NaN"):
        mio.read_point_cloud(tmp_path / "allnan.xyz")


def test_wrong_label_length(tmp_path: Path) -> None:
    cloud = make_cloud(100)
    for ext in ("ply", "las", "npy", "csv"):
        with pytest.raises(LabelLengthError, match="99 labels for 100 points"):
            mio.write_point_cloud(tmp_path / f"o.{ext}", cloud, np.zeros(99, dtype=np.int32))
    with pytest.raises(PointCloudError, match="integers"):
        mio.write_point_cloud(tmp_path / "o.ply", cloud, np.full(100, 0.5))


def test_bad_point_cloud_arrays() -> None:
    with pytest.raises(PointCloudError, match=r"\(N, 3\)"):
        mio.PointCloud(np.zeros((5, 2)))
    with pytest.raises(PointCloudError, match="colours"):
        mio.PointCloud(np.zeros((5, 3)), rgb=np.zeros((4, 3)))
    with pytest.raises(PointCloudError, match="one value per point"):
        mio.PointCloud(np.zeros((5, 3)), fields={"label": np.zeros(3)})


def test_e57_garbage_is_a_clear_error(tmp_path: Path) -> None:
    pytest.importorskip("pye57", reason="pye57 is not installed")
    (tmp_path / "bad.e57").write_bytes(b"ASTM-E57" + bytes(2000))
    with pytest.raises(CorruptFileError, match="E57"):
        mio.inspect_point_cloud(tmp_path / "bad.e57")


def test_e57_without_pye57_says_what_to_install(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "pye57", None)  # makes `import pye57` fail
    (tmp_path / "scan.e57").write_bytes(b"ASTM-E57" + bytes(100))
    with pytest.raises(PointCloudError, match="pip install pye57"):
        mio.read_point_cloud(tmp_path / "scan.e57")


def test_io_imports_neither_torch_nor_open3d() -> None:
    code = (
        "import sys, model.io, model.data.datasets; "
        "bad = [m for m in ('torch', 'open3d', 'laspy', 'pye57') if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


# --- real scans ------------------------------------------------------------------------


def test_mosd_pcd_keeps_label_and_nan_points(mosd_dir: Path) -> None:
    path = mosd_dir / "test24.pcd"
    info = mio.inspect_point_cloud(path)
    assert (info.format, info.points, info.has_rgb, info.fields) == ("pcd", 307200, True, ["label"])
    cloud = mio.read_point_cloud(path)
    assert len(cloud) == 307200 and cloud.fields["label"].dtype == np.uint32
    assert 0 < cloud.invalid_count() < len(cloud)
    assert set(np.unique(cloud.fields["label"])) >= {0, 1, 20, 30}


def test_scannet_mesh_ply_vertices(scannet_raw_dir: Path) -> None:
    path = scannet_raw_dir / "scene0000_00_vh_clean_2.ply"
    info = mio.inspect_point_cloud(path)
    assert info.points == 81369 and info.has_rgb and info.fields == []
    cloud = mio.read_point_cloud(path)
    assert len(cloud) == 81369 and cloud.invalid_count() == 0 and cloud.fields == {}
    labelled = mio.read_point_cloud(scannet_raw_dir / "scene0000_00_vh_clean_2.labels.ply")
    np.testing.assert_array_equal(labelled.xyz, cloud.xyz)
    assert labelled.fields["label"].dtype == np.uint16
