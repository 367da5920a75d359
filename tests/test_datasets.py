"""model.data.datasets: loaders on the real scans in ../shared (skipping when absent) and on
small files in each dataset's layout written by the test."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

import model.io as mio
from model.data.datasets import (
    DATASETS,
    SPLITS,
    DatasetError,
    kitti_instances,
    list_scenes,
    load_scene,
    mosd_instances,
    shared_data_dir,
)

SCANNET_SCENES = [
    "scene0000_00", "scene0000_01", "scene0000_02", "scene0001_00", "scene0001_01",
    "scene0002_00", "scene0002_01", "scene0003_00", "scene0003_01", "scene0003_02",
    "scene0004_00", "scene0005_00", "scene0005_01",
]  # fmt: skip
MOSD_SCENES = [f"test{k}" for k in [*range(24, 31), *range(43, 55)]]
# SOURCES.md section 2a: full-resolution point counts and instance counts.
SCANNET_ALL = {"scene0000_00": (81369, 67), "scene0000_01": (80583, 72),
               "scene0000_02": (86001, 71)}  # fmt: skip


# --- real scans ------------------------------------------------------------------------


def test_scannet_npy_exports_have_50000_points(scannet_dir: Path) -> None:
    names = list_scenes("scannet", scannet_dir)
    assert names == SCANNET_SCENES
    assert sorted(SPLITS["scannet"]["train"] + SPLITS["scannet"]["val"]) == names
    for name in names:
        scene = load_scene("scannet", scannet_dir, name)
        assert len(scene) == 50000 and scene.xyz.dtype == np.float64
        assert scene.rgb is not None and scene.rgb.dtype == np.uint8
        assert scene.instances.dtype == np.int64
        instances = len(np.unique(scene.instances[scene.instances > 0]))
        labelled = np.mean(scene.instances > 0)
        assert 14 <= instances <= 72 and 0.75 <= labelled <= 0.98, (name, instances, labelled)


def test_scannet_subsample_is_a_row_subset_of_the_full_scan(
    scannet_dir: Path, scannet_all_dir: Path
) -> None:
    sub = load_scene("scannet", scannet_dir, "scene0000_00")
    full = load_scene("scannet", scannet_all_dir, "scene0000_00")
    index = {tuple(row): k for k, row in enumerate(full.xyz[:, :3].round(5).tolist())}
    rows = [index[tuple(row)] for row in sub.xyz[:200].round(5).tolist()]
    np.testing.assert_array_equal(full.instances[rows], sub.instances[:200])


def test_scannet_full_resolution_all_naming(scannet_all_dir: Path) -> None:
    assert list_scenes("scannet", scannet_all_dir) == sorted(SCANNET_ALL)
    for name, (points, instances) in SCANNET_ALL.items():
        scene = load_scene("scannet", scannet_all_dir, name)
        assert len(scene) == points
        assert len(np.unique(scene.instances[scene.instances > 0])) == instances


def test_scannet_raw_release_files(scannet_raw_dir: Path) -> None:
    assert list_scenes("scannet-raw", scannet_raw_dir) == ["scene0000_00"]
    scene = load_scene("scannet-raw", scannet_raw_dir, "scene0000_00")
    assert len(scene) == 81369
    ids = np.unique(scene.instances[scene.instances > 0])
    assert len(ids) == 55  # SOURCES.md: 55 object instances, 77.5% of vertices
    assert abs(np.mean(scene.instances > 0) - 0.775) < 0.005
    aggregation = json.loads((scannet_raw_dir / "scene0000_00.aggregation.json").read_text())
    assert set(ids) == {g["objectId"] + 1 for g in aggregation["segGroups"]}


def test_mosd_scenes(mosd_dir: Path) -> None:
    names = list_scenes("mosd", mosd_dir)
    assert names == MOSD_SCENES
    assert sorted(SPLITS["mosd"]["train"] + SPLITS["mosd"]["val"]) == sorted(names)
    for name in ("test24", "test46", "test54"):
        info = mio.inspect_point_cloud(mosd_dir / f"{name}.pcd")
        scene = load_scene("mosd", mosd_dir, name)
        assert 0 < len(scene) < info.points  # NaN points dropped
        assert np.isfinite(scene.xyz).all()
        ids = np.unique(scene.instances)
        assert 1 in ids  # the table
        objects = len(ids[ids >= 2])
        assert objects == 2 if name == "test24" else 5 <= objects <= 7, (name, ids)


def test_s3dis_fixture(s3dis_dir: Path) -> None:
    assert list_scenes("s3dis", s3dis_dir) == ["Area_1_office_2"]
    scene = load_scene("s3dis", s3dis_dir, "Area_1_office_2")
    assert len(scene) == 100 and scene.rgb is not None
    assert scene.instances.min() >= 1


def test_shared_data_dir_layout_and_override(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    assert shared_data_dir("mosd").parts[-3:] == ("segmentation", "mOSD", "test")
    monkeypatch.setenv("REGIONTX_SHARED_DATA", str(tmp_path))
    assert shared_data_dir("scannet-raw") == tmp_path / "LouYJ__Matching"
    with pytest.raises(DatasetError, match="known"):
        shared_data_dir("kitti360")


# --- layouts written by the test ---------------------------------------------------------


def test_s3dis_annotation_layout(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    room = tmp_path / "Area_3" / "office_7" / "Annotations"
    room.mkdir(parents=True)
    sizes = {"chair_1": 30, "chair_2": 20, "wall_1": 50}
    for stem, n in sizes.items():
        values = np.hstack([rng.random((n, 3)), rng.integers(0, 256, (n, 3))])
        np.savetxt(room / f"{stem}.txt", values, fmt="%.6f %.6f %.6f %d %d %d")
    assert list_scenes("s3dis", tmp_path) == ["Area_3_office_7"]
    assert list_scenes("s3dis", tmp_path / "Area_3") == ["Area_3_office_7"]
    scene = load_scene("s3dis", tmp_path, "Area_3_office_7")
    assert len(scene) == 100
    np.testing.assert_array_equal(np.bincount(scene.instances), [0, 30, 20, 50])
    (room / "broken_1.txt").write_text("1 2 3 4 5\n")
    with pytest.raises(DatasetError, match="broken_1"):
        load_scene("s3dis", tmp_path, "Area_3_office_7")


def write_kitti_frame(folder: Path, frame: str, semantic: np.ndarray, instance: np.ndarray) -> None:
    (folder / "velodyne").mkdir(parents=True, exist_ok=True)
    (folder / "labels").mkdir(exist_ok=True)
    points = np.random.default_rng(1).random((len(semantic), 4)).astype("<f4")
    points.tofile(folder / "velodyne" / f"{frame}.bin")
    ((instance.astype(np.uint32) << 16) | semantic.astype(np.uint32)).astype("<u4").tofile(
        folder / "labels" / f"{frame}.label"
    )


def test_semantickitti_layout(tmp_path: Path) -> None:
    # road (40) never gets an instance; car 10 / person 30 / moving-car 252 do.
    semantic = np.array([40, 40, 10, 10, 10, 30, 30, 252, 10, 50])
    instance = np.array([0, 5, 1, 1, 2, 1, 1, 7, 0, 3])
    write_kitti_frame(tmp_path / "sequences" / "08", "000000", semantic, instance)
    write_kitti_frame(tmp_path / "sequences" / "08", "000001", semantic[:4], instance[:4])
    assert list_scenes("semantickitti", tmp_path) == ["08/000000", "08/000001"]
    scene = load_scene("semantickitti", tmp_path, "08/000000")
    assert len(scene) == 10 and scene.rgb is None
    inst = scene.instances
    assert inst[0] == inst[1] == inst[8] == inst[9] == 0
    assert inst[2] == inst[3] != inst[4]
    assert inst[5] == inst[6] and len({inst[2], inst[4], inst[5], inst[7]}) == 4
    assert set(inst[inst > 0]) == {1, 2, 3, 4}
    seq = tmp_path / "sequences" / "08"
    assert list_scenes("semantickitti", seq) == ["000000", "000001"]
    packed = (np.array([1], dtype=np.uint32) << 16) | np.uint32(40)
    assert kitti_instances(packed).tolist() == [0]


def test_mosd_label_rule() -> None:
    labels = np.array([0, 1, 5, 9, 12, 20, 29, 30, 31, 90])
    assert mosd_instances(labels).tolist() == [0, 1, 1, 1, 0, 2, 2, 3, 3, 9]


def test_scannet_export_with_nan_rows_is_cleaned(tmp_path: Path) -> None:
    vert = np.random.default_rng(2).random((20, 6)).astype(np.float32) * 100
    vert[3, 0] = np.nan
    np.save(tmp_path / "scene9999_00_vert.npy", vert)
    np.save(tmp_path / "scene9999_00_ins_label.npy", np.arange(20, dtype=np.uint32))
    scene = load_scene("scannet", tmp_path, "scene9999_00")
    assert len(scene) == 19 and 3 not in scene.instances
    np.save(tmp_path / "scene9999_01_vert.npy", vert)
    np.save(tmp_path / "scene9999_01_ins_label.npy", np.arange(19, dtype=np.uint32))
    with pytest.raises(DatasetError, match="19 instance labels for 20 points"):
        load_scene("scannet", tmp_path, "scene9999_01")


def test_bad_names_and_folders(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=re.escape(", ".join(DATASETS))):
        list_scenes("nuscenes", tmp_path)
    with pytest.raises(DatasetError, match="not found"):
        list_scenes("scannet", tmp_path / "missing")
    with pytest.raises(DatasetError, match=r"'scene0000_00' not found.*none"):
        load_scene("scannet", tmp_path, "scene0000_00")
    (tmp_path / "test99.pcd").write_text("not a pcd\n")
    with pytest.raises(DatasetError, match="test99"):
        load_scene("mosd", tmp_path, "test99")
