"""model.large.streaming: working sets and labels streamed chunk by chunk, and `regiontx segment`
on a LAZ file larger than the memory its process may use."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from model.data.synthetic import generate_scene
from model.geometry.features import voxelize
from model.io import PointCloud, read_labels, read_point_cloud, write_point_cloud
from model.large.streaming import (
    StreamingError,
    searchsorted_unordered,
    stream_labels,
    stream_point_labels,
    stream_working_set,
)
from model.large.tiling import segment_large, segment_tiled
from model.methods import Tiling, segment_cloud, tile_method

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def hall_files(tmp_path_factory: pytest.TempPathFactory) -> tuple[PointCloud, dict[str, Path]]:
    """A 60k-point generated hall (some points NaN, ground truth as a field) as PLY and LAZ."""
    scene = generate_scene("industrial", 60_000, seed=4)
    xyz = scene.xyz.copy()
    xyz[::501] = np.nan
    cloud = PointCloud(xyz, scene.rgb, {"gt": scene.instances.astype(np.int32)})
    folder = tmp_path_factory.mktemp("hall")
    paths = {fmt: folder / f"hall.{fmt}" for fmt in ("ply", "laz")}
    for path in paths.values():
        write_point_cloud(path, cloud, None)
    return cloud, paths


@pytest.mark.parametrize("fmt", ["ply", "laz"])
def test_working_set_is_the_voxelize_working_set(hall_files, fmt: str) -> None:
    _, paths = hall_files
    cloud = read_point_cloud(paths[fmt])  # LAZ stores NaN points as withheld corner points
    finite = cloud.finite_mask()
    working = stream_working_set(paths[fmt], 0.1, chunk_points=7_000)
    vox = voxelize(cloud.xyz[finite], 0.1)
    assert working.points == len(cloud)
    assert working.invalid_points == int((~finite).sum())
    np.testing.assert_array_equal(working.xyz, cloud.xyz[finite][vox.representative])
    np.testing.assert_array_equal(working.rgb, cloud.rgb[finite][vox.representative])
    np.testing.assert_array_equal(working.counts, np.bincount(vox.inverse))
    assert np.all(np.diff(working.keys) > 0)


def test_streamed_labels_equal_the_in_memory_tiled_path(hall_files, tmp_path: Path) -> None:
    cloud, paths = hall_files
    finite = cloud.finite_mask()
    working = stream_working_set(paths["ply"], 0.1, chunk_points=9_000)
    tiled = segment_tiled(
        working.xyz,
        working.rgb,
        tile_method("region-growing"),
        tile_size=12,
        overlap=1,
        voxel_size=0.1,
    )
    outputs = {fmt: tmp_path / f"out.{fmt}" for fmt in ("ply", "laz", "csv", "json")}
    written = stream_labels(
        paths["ply"],
        working,
        tiled.labels,
        tmp_path / "labels.npy",
        chunk_points=9_000,
        also=outputs,
        collect_field="gt",
    )
    expected = np.full(len(cloud), -1, dtype=np.int64)
    expected[finite] = segment_large(
        cloud.xyz[finite],
        cloud.rgb[finite],
        tile_method("region-growing"),
        voxel_size=0.1,
        tile_size=12,
    ).labels
    labels = read_labels(tmp_path / "labels.npy")
    np.testing.assert_array_equal(labels, expected)
    assert written.instances == len(np.unique(expected[expected >= 0]))
    np.testing.assert_array_equal(written.field, cloud.fields["gt"])
    np.testing.assert_array_equal(written.invalid_index, np.flatnonzero(~finite))
    for fmt in ("ply", "laz"):
        back = read_point_cloud(outputs[fmt])
        assert len(back) == len(cloud)
        np.testing.assert_array_equal(back.fields["instance"], expected)
    np.testing.assert_array_equal(read_labels(outputs["csv"]), expected)
    np.testing.assert_array_equal(read_labels(outputs["json"]), expected)


@pytest.mark.parametrize("fmt", ["ply", "laz"])
def test_clouds_written_from_stored_labels_are_the_one_pass_bytes(
    hall_files, tmp_path: Path, fmt: str
) -> None:
    # what a tiled service job's writer tasks do: labels.npy first, each cloud on its own
    _, paths = hall_files
    working = stream_working_set(paths[fmt], 0.1, chunk_points=9_000)
    working_labels = np.arange(len(working)) % 37 - 1  # some -1 too
    one_pass = {out: tmp_path / f"one.{out}" for out in ("ply", "las", "laz")}
    stream_labels(
        paths[fmt], working, working_labels, tmp_path / "l.npy", chunk_points=9_000, also=one_pass
    )
    labels = np.load(tmp_path / "l.npy", mmap_mode="r")
    for out, expected in one_pass.items():
        target = tmp_path / f"apart.{out}"
        # the same chunks (the LAS header takes a little from the first one), as in a job
        written = stream_point_labels(paths[fmt], working, labels, {out: target}, 9_000)
        assert written == len(labels)
        assert target.read_bytes() == expected.read_bytes(), out
    with pytest.raises(StreamingError, match="labels for a file"):
        stream_point_labels(paths[fmt], working, labels[:-1], {"ply": tmp_path / "x.ply"})


def test_streaming_rejects_what_it_cannot_do(hall_files, tmp_path: Path) -> None:
    _, paths = hall_files
    with pytest.raises(StreamingError, match="voxel size must be a positive"):
        stream_working_set(paths["ply"], 0.0)
    with pytest.raises(StreamingError, match="spans more than"):
        stream_working_set(paths["ply"], 1e-5)
    working = stream_working_set(paths["ply"], 0.5)
    with pytest.raises(StreamingError, match="working labels"):
        stream_labels(paths["ply"], working, np.zeros(3), tmp_path / "x.npy")
    with pytest.raises(StreamingError, match="cannot be written chunk by chunk"):
        stream_labels(paths["ply"], working, np.zeros(len(working)), tmp_path / "x.npz")
    all_nan = tmp_path / "nan.ply"
    write_point_cloud(all_nan, PointCloud(np.full((10, 3), np.nan)), None)
    with pytest.raises(StreamingError, match="finite"):
        stream_working_set(all_nan, 0.1)


def test_cli_streams_above_the_threshold_and_refuses_npz(hall_files, tmp_path: Path, capsys):
    from service.cli import main

    _, paths = hall_files
    args = ["segment", str(paths["laz"]), "--quiet", "--voxel", "0.1", "--tile-above", "1000"]
    code = main([*args, "-o", str(tmp_path / "o.ply"), "--ground-truth-field", "gt"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["streamed"] and summary["tiles"] > 1
    assert len(summary["tile_seconds"]) == summary["tiles"]
    assert summary["ari"] > 0.5
    assert len(read_point_cloud(tmp_path / "o.ply")) == 60_000
    code = main([*args, "-o", str(tmp_path / "o.npz")])
    assert code == 2
    assert "npz output needs the whole cloud" in capsys.readouterr().err


# The child imports everything first, then caps its address space at what it uses now plus
# HEADROOM: the streamed CLI must finish under the cap, the in-memory path must not.
LIMITED_CHILD = """
import resource, sys
import model.baselines.classic, model.cli.segment, model.large.streaming, model.large.tiling
import service.cli
from model.io import read_point_cloud
from model.methods import Tiling, segment_cloud

size = next(int(l.split()[1]) * 1024 for l in open("/proc/self/status") if l.startswith("VmSize"))
cap = size + int(sys.argv[1]) * 2**20
resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
if sys.argv[2] == "stream":
    sys.exit(service.cli.main(sys.argv[3:]))
cloud = read_point_cloud(sys.argv[3])
segment_cloud(cloud, "region-growing", tiling=Tiling(100_000, 20.0, 1.0), voxel_size=0.25)
"""
HEADROOM_MB = 250
BIG_POINTS = 2_000_000


def _limited(*args: str) -> subprocess.CompletedProcess:
    # one malloc arena: glibc reserves 64 MB of address space per thread arena otherwise
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MALLOC_ARENA_MAX": "1"}
    return subprocess.run(
        [sys.executable, "-c", LIMITED_CHILD, str(HEADROOM_MB), *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )


@pytest.mark.timeout(300)
def test_laz_larger_than_the_memory_limit_still_segments(tmp_path: Path) -> None:
    scene = generate_scene("industrial", BIG_POINTS, seed=3)
    src = tmp_path / "big.laz"
    write_point_cloud(src, PointCloud(scene.xyz, scene.rgb), None)
    del scene

    in_memory = _limited("memory", str(src))
    assert in_memory.returncode != 0, "the cap should be too small for the in-memory path"
    assert "MemoryError" in in_memory.stderr or "allocate" in in_memory.stderr

    out = tmp_path / "labels.npy"
    streamed = _limited(
        "stream", "segment", str(src), "-o", str(out), "--quiet", "--voxel", "0.25",
        "--tile-above", "100000", "--tile-size", "20", "--workers", "1",
        "--chunk-points", "100000",
    )  # fmt: skip
    assert streamed.returncode == 0, streamed.stderr[-2000:]
    summary = json.loads(streamed.stdout)
    assert summary["streamed"] and summary["points"] == BIG_POINTS

    reference = segment_cloud(
        read_point_cloud(src),
        "region-growing",
        tiling=Tiling(100_000, 20.0, 1.0),
        voxel_size=0.25,
    )
    np.testing.assert_array_equal(read_labels(out), reference.labels)


def test_the_lookup_of_unordered_codes_gives_numpys_searchsorted() -> None:
    rng = np.random.default_rng(3)
    table = np.unique(rng.integers(0, 1_000_000, 50_000))
    # table members, repeats, values between, below and above the table, and -1 (no voxel)
    values = np.concatenate([
        rng.choice(table, 20_000), rng.integers(-5, 1_000_005, 20_000), [-1, -1, 10**9]
    ])  # fmt: skip
    rng.shuffle(values)
    assert np.array_equal(searchsorted_unordered(table, values), np.searchsorted(table, values))
    assert len(searchsorted_unordered(table, values[:0])) == 0
