"""Range reads (model.io.iter_point_chunks start/stop) and the working set in parts
(model.large.streaming: pass 1 and pass 2 per point range, merged), against the whole read
and the whole stream, on files written by the project's writers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model.data.datasets import shared_data_dir
from model.data.synthetic import generate_scene
from model.io import (
    PointCloud,
    iter_point_chunks,
    read_point_cloud,
    reads_ranges,
    write_point_cloud,
)
from model.large.streaming import (
    StreamingError,
    VoxelCentroids,
    VoxelPicks,
    VoxelSums,
    WorkingSet,
    file_sample,
    merge_voxel_sums,
    nearest_of_range,
    nearest_per_voxel,
    sample_of_range,
    stream_origin,
    stream_working_set,
    voxel_sums_of_range,
    working_set_from_parts,
)

N_POINTS = 12_000
CHUNK = 1_000
REAL_SCAN = "scene0000_00_vh_clean_2.labels.ply"


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A generated 12k-point scene (colours, an intensity field, a few NaN points) written as
    binary PLY, ascii-free LAS, LAZ and CSV by write_point_cloud."""
    scene = generate_scene("industrial", N_POINTS, seed=11)
    xyz = scene.xyz.copy()
    xyz[[5, 1500, 7001]] = np.nan
    intensity = (np.arange(N_POINTS) % 977).astype(np.uint16)
    cloud = PointCloud(xyz, scene.rgb, {"intensity": intensity})
    out = tmp_path_factory.mktemp("scene")
    paths = {}
    for fmt in ("ply", "las", "laz", "csv"):
        paths[fmt] = out / f"scene.{fmt}"
        write_point_cloud(paths[fmt], cloud, None)
    return paths


def _joined(chunks: list[PointCloud]) -> PointCloud:
    """Return the chunks as one cloud (fields of the first chunk)."""
    rgb = None if chunks[0].rgb is None else np.concatenate([c.rgb for c in chunks])
    fields = {k: np.concatenate([c.fields[k] for c in chunks]) for k in chunks[0].fields}
    return PointCloud(np.concatenate([c.xyz for c in chunks]), rgb, fields)


RANGES = [(0, None), (0, 1000), (1000, 3000), (250, 4321), (999, 1001), (11_500, None), (7, 8)]


@pytest.mark.parametrize("fmt", ["ply", "las", "laz", "csv"])
@pytest.mark.parametrize(("start", "stop"), RANGES)
def test_a_range_read_is_the_slice_of_the_whole_read(
    scene_files: dict[str, Path], fmt: str, start: int, stop: int | None
) -> None:
    path = scene_files[fmt]
    whole = read_point_cloud(path)
    chunks = list(iter_point_chunks(path, CHUNK, start=start, stop=stop))
    end = len(whole) if stop is None else stop
    # chunks end on the whole file's chunk boundaries (multiples of CHUNK), or at the range's
    edges = np.cumsum([start] + [len(c) for c in chunks])
    assert edges[-1] == end
    assert all(e % CHUNK == 0 for e in edges[1:-1])
    got = _joined(chunks)
    np.testing.assert_array_equal(got.xyz, whole.xyz[start:end])
    if whole.rgb is not None:
        np.testing.assert_array_equal(got.rgb, whole.rgb[start:end])
    for name in ("intensity",):
        np.testing.assert_array_equal(got.fields[name], whole.fields[name][start:end])


def test_an_ascii_ply_range_read_is_the_slice_of_the_whole_read(tmp_path: Path) -> None:
    from plyfile import PlyData, PlyElement

    rng = np.random.default_rng(3)
    rows = np.empty(2_500, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("intensity", "u2")])
    for axis in "xyz":
        rows[axis] = rng.random(len(rows)) * 10
    rows["intensity"] = np.arange(len(rows))
    path = tmp_path / "ascii.ply"
    PlyData([PlyElement.describe(rows, "vertex")], text=True).write(str(path))
    assert reads_ranges(path)
    whole = read_point_cloud(path)
    for start, stop in [(0, 1000), (999, 2001), (1500, None)]:
        got = _joined(list(iter_point_chunks(path, CHUNK, start=start, stop=stop)))
        np.testing.assert_array_equal(got.xyz, whole.xyz[start:stop])
        np.testing.assert_array_equal(
            got.fields["intensity"], whole.fields["intensity"][start:stop]
        )


def test_which_files_read_ranges(scene_files: dict[str, Path]) -> None:
    assert reads_ranges(scene_files["las"]) and reads_ranges(scene_files["laz"])
    assert reads_ranges(scene_files["ply"])
    assert not reads_ranges(scene_files["csv"])


def test_an_empty_range_and_a_bad_range(scene_files: dict[str, Path]) -> None:
    assert list(iter_point_chunks(scene_files["las"], CHUNK, start=N_POINTS)) == []
    assert list(iter_point_chunks(scene_files["ply"], CHUNK, start=40, stop=40)) == []
    with pytest.raises(ValueError):
        list(iter_point_chunks(scene_files["ply"], CHUNK, start=50, stop=40))


def _stored(value: object) -> object:
    """Return a part as it comes back from np.savez / np.load (its arrays() round trip)."""
    return type(value).from_arrays(dict(value.arrays()))  # type: ignore[attr-defined]


def working_set_in_parts(
    path: Path, voxel_size: float, cuts: list[int], chunk_points: int, keep_intensity: bool
) -> WorkingSet:
    """Return the working set of `path` from parts [cuts[i], cuts[i + 1]) (the last to the
    end), each pass's parts stored and loaded; the sums merged from a generator in file
    order, the picks in a shuffled order."""
    origin = stream_origin(path, voxel_size, chunk_points)
    ranges = list(zip(cuts, [*cuts[1:], None], strict=True))
    sums = [
        _stored(
            voxel_sums_of_range(
                path, voxel_size, origin, a, b, chunk_points, keep_intensity=keep_intensity
            )
        )
        for a, b in ranges
    ]
    grid = _stored(merge_voxel_sums(iter(sums), voxel_size, origin))
    assert isinstance(grid, VoxelCentroids)
    picks = [_stored(nearest_of_range(path, grid, a, b, chunk_points)) for a, b in ranges]
    assert all(isinstance(p, VoxelPicks) for p in picks)
    return working_set_from_parts(grid, picks[1:] + picks[:1])


def assert_same_working_set(got: WorkingSet, expected: WorkingSet) -> None:
    """Assert two working sets are equal field by field (arrays exactly, dtypes too)."""
    assert got.voxel_size == expected.voxel_size
    assert got.points == expected.points and got.invalid_points == expected.invalid_points
    for name in ("origin", "keys", "xyz", "rgb", "counts", "source_index", "low", "high"):
        a, b = getattr(got, name), getattr(expected, name)
        if b is None:
            assert a is None, name
            continue
        assert a.dtype == b.dtype and a.shape == b.shape, name
        np.testing.assert_array_equal(a, b, err_msg=name)
    if expected.intensity is None:
        assert got.intensity is None
    else:
        np.testing.assert_array_equal(got.intensity, expected.intensity)


CUTS = [
    [0],
    [0, 3000, 6000, 9000],  # on chunk boundaries
    [0, 2500, 2700, 8111],  # not: chunks cut between parts
    [0, 100, 200, 300, 400, 11_999],  # several parts inside one chunk
]


@pytest.mark.parametrize("fmt", ["ply", "las", "laz"])
@pytest.mark.parametrize("cuts", CUTS)
def test_the_working_set_from_parts_equals_the_streamed_one(
    scene_files: dict[str, Path], fmt: str, cuts: list[int]
) -> None:
    path = scene_files[fmt]
    expected = stream_working_set(path, 0.07, CHUNK, keep_intensity=True)
    assert expected.intensity is not None and expected.rgb is not None
    got = working_set_in_parts(path, 0.07, cuts, CHUNK, keep_intensity=True)
    assert_same_working_set(got, expected)


def test_a_real_scan_from_parts_as_las_laz_and_ply(tmp_path: Path) -> None:
    source = shared_data_dir("scannet-raw") / REAL_SCAN
    if not source.is_file():
        pytest.skip(f"real scan {REAL_SCAN} not available ($REGIONTX_SHARED_DATA)")
    cloud = read_point_cloud(source)
    n = len(cloud.xyz)
    chunk = 20_000  # the scan has about 81k points
    cuts = [[0, n // 3, 2 * n // 3], [0, chunk, 3 * chunk], [0, 12_345, chunk + 7, 2 * chunk]]
    for fmt in ("ply", "las", "laz"):
        path = tmp_path / f"scan.{fmt}"
        write_point_cloud(path, PointCloud(cloud.xyz, cloud.rgb, {}), None)
        expected = stream_working_set(path, 0.02, chunk)
        for parts in cuts:
            assert_same_working_set(working_set_in_parts(path, 0.02, parts, chunk, False), expected)


def test_parts_with_a_gap_are_refused(scene_files: dict[str, Path]) -> None:
    path = scene_files["ply"]
    origin = stream_origin(path, 0.07, CHUNK)
    sums = [voxel_sums_of_range(path, 0.07, origin, a, b, CHUNK) for a, b in [(0, 10), (20, None)]]
    assert isinstance(sums[0], VoxelSums)
    with pytest.raises(StreamingError, match="do not cover"):
        merge_voxel_sums(sums, 0.07, origin)
    sums = [voxel_sums_of_range(path, 0.07, origin, a, b, CHUNK) for a, b in [(0, 10), (10, None)]]
    with pytest.raises(StreamingError, match="in order"):
        merge_voxel_sums(sums[::-1], 0.07, origin)


@pytest.mark.parametrize("fmt", ["ply", "laz"])
def test_the_samples_of_ranges_joined_are_the_file_sample(
    scene_files: dict[str, Path], fmt: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    import model.large.streaming as streaming

    monkeypatch.setattr(streaming, "AUTO_SAMPLE_POINTS", 1000)  # a stride of 12
    path = scene_files[fmt]
    expected, total = file_sample(path, CHUNK)
    assert total == N_POINTS and len(expected) < N_POINTS // 10
    for cuts in CUTS:
        ranges = zip(cuts, [*cuts[1:], None], strict=True)
        got = np.concatenate([sample_of_range(path, 12, a, b, CHUNK) for a, b in ranges])
        np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("m", [50, 3_000, 1_000_000])  # dense tables, and distinct voxels
def test_nearest_per_voxel_is_the_sorted_pick(m: int) -> None:
    rng = np.random.default_rng(m)
    voxel = rng.integers(0, m, 20_000)
    dist = rng.integers(0, 40, 20_000) / 8.0  # many ties
    order = np.lexsort((np.arange(len(voxel)), dist, voxel))  # what the stream did before
    first = np.ones(len(order), dtype=bool)
    first[1:] = voxel[order[1:]] != voxel[order[:-1]]
    v, pick = nearest_per_voxel(voxel, dist, m)
    np.testing.assert_array_equal(v, voxel[order[first]])
    np.testing.assert_array_equal(pick, order[first])
