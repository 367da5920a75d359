"""Files written by real writers read back with the same points, colours and fields, and
hand-made malformed files are refused quickly with a one-line message (tests/fixture_corpus)."""

from __future__ import annotations

from functools import partial
from pathlib import Path

import fixture_corpus as corpus
import numpy as np
import pytest

import model.io as mio


def check_reads_back(fixture: corpus.Fixture) -> None:
    """Assert `fixture.path` reads, inspects and chunks to what its writer was given."""
    cloud = mio.read_point_cloud(fixture.path)
    where = f"{fixture.path.name} ({fixture.writer})"
    assert len(cloud) == len(fixture.xyz), where
    np.testing.assert_allclose(cloud.xyz, fixture.xyz, rtol=0, atol=fixture.atol, err_msg=where)
    if fixture.rgb is not None:
        assert cloud.rgb is not None, f"{where}: colours lost"
        np.testing.assert_array_equal(cloud.rgb, fixture.rgb, err_msg=where)
    for name, values in fixture.fields.items():
        assert name in cloud.fields, f"{where}: no field {name!r} in {list(cloud.fields)}"
        np.testing.assert_allclose(cloud.fields[name], values, atol=1e-3, err_msg=where)
    info = mio.inspect_point_cloud(fixture.path)
    assert info.points >= len(cloud), where
    assert info.has_rgb == (cloud.rgb is not None), where
    chunks = list(mio.iter_point_chunks(fixture.path, chunk_points=128))
    np.testing.assert_array_equal(np.concatenate([c.xyz for c in chunks]), cloud.xyz, where)


@pytest.mark.parametrize(
    "builder",
    corpus.VALID_BUILDERS,
    ids=lambda builder: builder.__name__,
)  # fmt: skip
def test_files_from_real_writers_read_back(tmp_path: Path, builder) -> None:
    fixtures = builder(tmp_path)
    assert fixtures
    for fixture in fixtures:
        check_reads_back(fixture)


@pytest.mark.skipif(corpus.CLOUDCOMPARE is None, reason="CloudCompare is not installed "
                    "(make setup installs Debian's cloudcompare)")  # fmt: skip
def test_cloudcompare_exports_read_back(tmp_path: Path) -> None:
    for fixture in corpus.cloudcompare_files(tmp_path):
        check_reads_back(fixture)


@pytest.mark.timeout(60)
def test_malformed_files_are_refused_with_one_line(tmp_path: Path) -> None:
    for bad in corpus.malformed_files(tmp_path):
        for action in (mio.inspect_point_cloud, mio.read_point_cloud):
            with pytest.raises(mio.PointCloudError) as caught:
                action(bad.path)
            message = str(caught.value)
            assert isinstance(caught.value, bad.error), f"{bad.path.name}: {message}"
            assert bad.match in message, f"{bad.path.name}: {message}"
            assert "\n" not in message, f"{bad.path.name}: {message}"


@pytest.mark.parametrize(
    ("build", "lazrs_error"),
    [
        (corpus.pointwise_laz, "chunk"),  # lazrs panics
        (partial(corpus.item_version4_laz, point_format=7), "version: 4"),
    ],
    ids=["laszip12-pointwise", "item-version-4"],
)
def test_laz_that_lazrs_cannot_decode_reads_through_laszip(
    tmp_path: Path, build, lazrs_error: str
) -> None:
    import laspy

    if laspy.LazBackend.Laszip not in laspy.LazBackend.detect_available():
        pytest.skip("the laszip package (the second LAZ backend) is not installed")
    fixture = build(tmp_path / "file.laz")
    with pytest.raises(BaseException, match=lazrs_error):
        laspy.read(str(fixture.path), laz_backend=laspy.LazBackend.Lazrs)
    check_reads_back(fixture)


@pytest.mark.skipif(corpus.CLOUDCOMPARE is None, reason="CloudCompare is not installed "
                    "(make setup installs Debian's cloudcompare)")  # fmt: skip
def test_cloudcompare_shows_our_ply_instance_field_and_colours(tmp_path: Path) -> None:
    xyz, rgb, _ = corpus.reference()
    labels = np.arange(len(xyz)) % 5 - 1
    ours = tmp_path / "segmented.ply"
    mio.write_point_cloud(ours, mio.PointCloud(xyz=xyz, rgb=rgb), labels)
    exported = corpus.cloudcompare_export(
        ours, tmp_path / "cc", ["-C_EXPORT_FMT", "ASC", "-ADD_HEADER", "-EXT", "txt"]
    )
    lines = exported.read_text().splitlines()
    assert lines[0].split() == ["//X", "Y", "Z", "R", "G", "B", "instance"]
    table = np.loadtxt(lines[1:])
    np.testing.assert_allclose(table[:, :3], xyz, atol=2e-3)
    np.testing.assert_array_equal(table[:, 3:6], mio.instance_colors(labels))
    np.testing.assert_array_equal(table[:, 6], labels)


@pytest.mark.parametrize("ext", ["las", "laz"])
def test_our_las_outputs_read_in_laspy_with_both_decoders(tmp_path: Path, ext: str) -> None:
    import laspy

    xyz, rgb, _ = corpus.reference()
    labels = np.arange(len(xyz)) % 5 - 1
    path = tmp_path / f"segmented.{ext}"
    mio.write_point_cloud(path, mio.PointCloud(xyz=xyz, rgb=rgb), labels)
    backends = [None] if ext == "las" else list(laspy.LazBackend.detect_available())
    assert ext == "las" or laspy.LazBackend.Laszip in backends, "laszip backend missing"
    for backend in backends:
        las = laspy.read(str(path), laz_backend=backend)
        assert las.header.point_format.dimension_by_name("instance").dtype == np.int32
        np.testing.assert_array_equal(np.asarray(las["instance"]), labels)
        np.testing.assert_allclose(np.column_stack([las.x, las.y, las.z]), xyz, atol=1e-6)
        np.testing.assert_array_equal(np.column_stack([las.red, las.green, las.blue]) // 257, rgb)


def test_read_corpus_bench_counts_segmented_and_refused(tmp_path: Path) -> None:
    import json
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    folder = tmp_path / "corpus"
    (folder / "valid").mkdir(parents=True)
    (folder / "malformed").mkdir()
    corpus.own_files(folder / "valid")[0].path.rename(folder / "valid" / "ours.ply")
    for extra in (folder / "valid").glob("regiontx.*"):
        extra.unlink()
    (folder / "malformed" / "garbage.txt").write_text("not\na cloud\n")
    (folder / "malformed" / "empty.ply").write_bytes(b"")
    done = subprocess.run(
        [sys.executable, str(root / "bench" / "read_corpus.py"), str(folder), "--timeout", "60"],
        capture_output=True, text=True, check=True, cwd=root,
    )  # fmt: skip
    summary = json.loads(done.stdout)
    assert summary["valid"] == {**dict.fromkeys(summary["valid"], 0), "files": 1, "segmented": 1}
    assert summary["malformed"]["refused"] == 1 and summary["malformed"]["empty"] == 1
    assert summary["all"]["traceback"] == 0 and summary["all"]["hang"] == 0


def test_copc_file_is_valid_copc_and_reads(tmp_path: Path) -> None:
    import laspy

    fixture = corpus.copc_laz(tmp_path / "scan.copc.laz")
    with laspy.CopcReader.open(str(fixture.path)) as reader:
        points = reader.query()
    np.testing.assert_allclose(np.column_stack([points.x, points.y, points.z]), fixture.xyz)
    check_reads_back(fixture)


def test_e57_colour_no_reader_can_decode_is_dropped_with_a_warning(tmp_path: Path) -> None:
    import subprocess
    import sys

    xyz = corpus.reference()[0]
    path = tmp_path / "structured_colour.e57"
    corpus.write_e57_unreadable_colour(path, xyz)
    with pytest.warns(mio.ReadWarning, match="colour of E57 scan 0 cannot be read"):
        cloud = mio.read_point_cloud(path)
    assert cloud.rgb is None
    np.testing.assert_array_equal(cloud.xyz, xyz)
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run(
        [sys.executable, "-m", "service.cli", "segment", str(path), "-o",
         str(tmp_path / "out.ply"), "--quiet"],
        capture_output=True, text=True, cwd=root, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert (
        [line for line in done.stderr.splitlines() if line.strip()]
        == [line for line in done.stderr.splitlines() if line.startswith("warning: ")]
        != []
    )
