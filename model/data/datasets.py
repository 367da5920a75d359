"""Labelled scans: list and load scenes of ScanNet, mOSD, S3DIS and SemanticKITTI (no torch).

Every loader returns a `Scene` with float64 xyz, uint8 rgb (or None) and int64 instance ids
where 0 = unannotated; points with non-finite coordinates are dropped.

Layouts (`data_dir` is the folder given to `list_scenes` / `load_scene`):
- scannet: `<scene>_vert.npy` (N x 6 float32 x y z r g b) + `<scene>_ins_label.npy`, or the
  full-resolution `<scene>_vert_all.npy` + `<scene>_ins_label_all.npy` (`_vert` wins when a
  folder holds both for one scene).
- scannet-raw: `<scene>_vh_clean_2.ply` + `<scene>_vh_clean_2.*segs.json` +
  `<scene>[_vh_clean].aggregation.json`; instance = objectId + 1 of the group holding the
  vertex's segment, 0 for vertices in no group.
- mosd: `<scene>.pcd` with a `label` field: 0 = invalid (0), 1-9 = table parts (instance 1),
  >= 20 = object `label // 10` (instances 2, 3, ...); 10-19 are undefined and become 0.
- s3dis: `Area_N/<room>/Annotations/<class>_<k>.txt` (x y z r g b per line; instance = the
  1-based index of the annotation file in sorted order), or mmdetection3d's binaries
  `points/<scene>.bin` (float32 x y z r g b) + `instance_mask/<scene>.bin` (int64, used as
  is, negatives -> 0). Scene names are `Area_N_<room>` in both layouts.
- semantickitti: `[sequences/<seq>/]velodyne/<frame>.bin` (float32 x y z remission) +
  `labels/<frame>.label` (uint32: semantic id in the low 16 bits, instance in the high 16).
  Only "thing" classes (vehicles, persons, riders, their moving variants) get instances:
  each distinct (semantic, instance) pair with instance > 0 becomes one id 1..K; all other
  points get 0. Scene names are `<frame>` or `<seq>/<frame>`.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np

from model.data.scene import Scene
from model.io import PointCloudError, read_point_cloud

__all__ = [
    "DATASETS",
    "SHARED_DATA",
    "SPLITS",
    "DatasetError",
    "Scene",
    "list_scenes",
    "load_scene",
    "shared_data_dir",
]


class DatasetError(ValueError):
    """A dataset name, folder or scene that cannot be loaded; the message says why."""


DATASETS: tuple[str, ...] = ("scannet", "scannet-raw", "mosd", "s3dis", "semantickitti")

SHARED_DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "raw"
SHARED_DATA_ENV = "REGIONTX_SHARED_DATA"
_SHARED_SUBDIRS = {
    "scannet": "picwoon__votenet/scannet/scannet_train_detection_data",
    "scannet-raw": "LouYJ__Matching",
    "mosd": "PointCloudLibrary__data/segmentation/mOSD/test",
    "s3dis": "open-mmlab__mmdetection3d/tests/data/s3dis",
    "semantickitti": "semantickitti",  # not in ../shared: point REGIONTX_SHARED_DATA at a copy
}

_SCANNET_TRAIN = [
    "scene0000_00", "scene0000_01", "scene0000_02", "scene0001_00", "scene0001_01",
    "scene0002_00", "scene0002_01", "scene0003_00", "scene0003_01", "scene0003_02",
    "scene0004_00",
]  # fmt: skip
SPLITS: dict[str, dict[str, list[str]]] = {
    "scannet": {"train": _SCANNET_TRAIN, "val": ["scene0005_00", "scene0005_01"]},
    "mosd": {
        "train": [f"test{k}" for k in [*range(24, 31), *range(43, 51)]],
        "val": [f"test{k}" for k in range(51, 55)],
    },
}

# SemanticKITTI semantic ids of "thing" classes (semantic-kitti.yaml): car, bicycle, bus,
# motorcycle, on-rails, truck, other-vehicle, person, bicyclist, motorcyclist, and the
# moving-* variants 252-259.
KITTI_THING_CLASSES = np.array([10, 11, 13, 15, 16, 18, 20, 30, 31, 32, *range(252, 260)])


def shared_data_dir(dataset: str) -> Path:
    """Return the folder of `dataset` under ../shared/data/raw (or $REGIONTX_SHARED_DATA)."""
    _check_dataset(dataset)
    root = Path(os.environ.get(SHARED_DATA_ENV) or SHARED_DATA)
    return root / _SHARED_SUBDIRS[dataset]


def _check_dataset(dataset: str) -> None:
    if dataset not in DATASETS:
        raise DatasetError(f"unknown dataset {dataset!r}; known: {', '.join(DATASETS)}")


def _check_dir(data_dir: str | os.PathLike[str]) -> Path:
    path = Path(data_dir)
    if not path.is_dir():
        raise DatasetError(f"{path}: dataset folder not found")
    return path


def _finite_scene(name: str, xyz: np.ndarray, rgb: np.ndarray | None, inst: np.ndarray) -> Scene:
    if len(inst) != len(xyz):
        raise DatasetError(f"scene {name}: {len(inst):,} instance labels for {len(xyz):,} points")
    xyz = np.asarray(xyz, dtype=np.float64)
    keep = np.isfinite(xyz).all(axis=1)
    if not keep.all():
        xyz, inst = xyz[keep], inst[keep]
        rgb = None if rgb is None else rgb[keep]
    if len(xyz) == 0:
        raise DatasetError(f"scene {name}: no point with finite coordinates")
    rgb = None if rgb is None else np.clip(np.round(rgb), 0, 255).astype(np.uint8)
    return Scene(name=name, xyz=xyz, rgb=rgb, instances=np.asarray(inst).astype(np.int64))


# --- ScanNet npy exports -------------------------------------------------------------------


def _scannet_files(data_dir: Path) -> dict[str, tuple[Path, Path]]:
    files: dict[str, tuple[Path, Path]] = {}
    for suffix in ("_all", ""):  # plain `_vert` last, so it wins
        for vert in sorted(data_dir.glob(f"*_vert{suffix}.npy")):
            name = vert.name[: -len(f"_vert{suffix}.npy")]
            labels = data_dir / f"{name}_ins_label{suffix}.npy"
            if labels.exists():
                files[name] = (vert, labels)
    return files


def _load_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise DatasetError(f"{path}: cannot read .npy array ({err})") from err


def _load_scannet(data_dir: Path, name: str) -> Scene:
    vert_path, label_path = _scannet_files(data_dir)[name]
    vert = _load_npy(vert_path)
    if vert.ndim != 2 or vert.shape[1] < 6:
        raise DatasetError(f"{vert_path}: expected an N x 6 x y z r g b array, got {vert.shape}")
    inst = _load_npy(label_path).reshape(-1)
    return _finite_scene(name, vert[:, :3], vert[:, 3:6], inst)


# --- ScanNet raw release ---------------------------------------------------------------------


def _scannet_raw_files(data_dir: Path) -> dict[str, tuple[Path, Path, Path]]:
    files: dict[str, tuple[Path, Path, Path]] = {}
    for mesh in sorted(data_dir.glob("*_vh_clean_2.ply")):
        name = mesh.name[: -len("_vh_clean_2.ply")]
        segs = sorted(data_dir.glob(f"{name}_vh_clean_2*segs.json"))
        aggs = [
            p
            for p in (
                data_dir / f"{name}.aggregation.json",
                data_dir / f"{name}_vh_clean.aggregation.json",
            )
            if p.exists()
        ]
        if segs and aggs:
            files[name] = (mesh, segs[0], aggs[0])
    return files


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise DatasetError(f"{path}: cannot read JSON ({err})") from err


def _load_scannet_raw(data_dir: Path, name: str) -> Scene:
    mesh, segs_path, agg_path = _scannet_raw_files(data_dir)[name]
    cloud = read_point_cloud(mesh)
    try:
        seg_of_vertex = np.asarray(_read_json(segs_path)["segIndices"], dtype=np.int64)
        groups = _read_json(agg_path)["segGroups"]
        group_segments = [np.asarray(g["segments"], dtype=np.int64) for g in groups]
        group_ids = np.asarray([int(g["objectId"]) + 1 for g in groups], dtype=np.int64)
    except (KeyError, TypeError, ValueError) as err:
        raise DatasetError(f"scene {name}: unexpected segs/aggregation JSON ({err})") from err
    if len(seg_of_vertex) != len(cloud):
        raise DatasetError(
            f"scene {name}: {len(seg_of_vertex):,} segment ids for {len(cloud):,} vertices"
        )
    inst = np.zeros(len(cloud), dtype=np.int64)
    if group_segments:
        segments = np.concatenate(group_segments)
        owner = np.repeat(group_ids, [len(s) for s in group_segments])
        order = np.argsort(segments, kind="stable")
        segments, owner = segments[order], owner[order]
        pos = np.clip(np.searchsorted(segments, seg_of_vertex), 0, len(segments) - 1)
        found = segments[pos] == seg_of_vertex
        inst[found] = owner[pos[found]]
    return _finite_scene(name, cloud.xyz, cloud.rgb, inst)


# --- mOSD ------------------------------------------------------------------------------------


def mosd_instances(label: np.ndarray) -> np.ndarray:
    """Return int64 instance ids from mOSD `label` values (rule in the module docstring)."""
    label = np.asarray(label).astype(np.int64)
    inst = np.zeros(len(label), dtype=np.int64)
    inst[(label >= 1) & (label <= 9)] = 1
    objects = label >= 20
    inst[objects] = label[objects] // 10
    return inst


def _load_mosd(data_dir: Path, name: str) -> Scene:
    path = data_dir / f"{name}.pcd"
    try:
        cloud = read_point_cloud(path)
    except PointCloudError as err:
        raise DatasetError(f"scene {name}: {err}") from err
    if "label" not in cloud.fields:
        raise DatasetError(f"{path}: the PCD file has no 'label' field")
    return _finite_scene(name, cloud.xyz, cloud.rgb, mosd_instances(cloud.fields["label"]))


# --- S3DIS -----------------------------------------------------------------------------------

_AREA = re.compile(r"^Area_\d+$")


def _s3dis_scenes(data_dir: Path) -> dict[str, Path]:
    scenes: dict[str, Path] = {}
    for points in sorted((data_dir / "points").glob("*.bin")):
        if (data_dir / "instance_mask" / points.name).exists():
            scenes[points.stem] = points
    areas = [data_dir] if _AREA.match(data_dir.name) else sorted(data_dir.glob("Area_*"))
    for area in areas:
        if not _AREA.match(area.name):
            continue
        for room in sorted(p for p in area.iterdir() if (p / "Annotations").is_dir()):
            scenes[f"{area.name}_{room.name}"] = room
    return scenes


def _load_s3dis(data_dir: Path, name: str) -> Scene:
    where = _s3dis_scenes(data_dir)[name]
    if where.suffix == ".bin":
        raw = np.fromfile(where, dtype="<f4")
        if raw.size % 6:
            raise DatasetError(f"{where}: size is not a multiple of 6 float32 values")
        points = raw.reshape(-1, 6)
        inst = np.fromfile(data_dir / "instance_mask" / where.name, dtype="<i8")
        return _finite_scene(name, points[:, :3], points[:, 3:6], np.maximum(inst, 0))
    annotations = sorted((where / "Annotations").glob("*.txt"))
    if not annotations:
        raise DatasetError(f"{where}/Annotations: no annotation .txt files")
    parts = []
    for path in annotations:  # one file per object instance, not per point
        try:
            values = np.loadtxt(path, dtype=np.float64, ndmin=2, usecols=range(6))
        except ValueError as err:
            raise DatasetError(f"{path}: malformed S3DIS annotation ({err})") from err
        parts.append(values)
    counts = [len(p) for p in parts]
    points = np.concatenate(parts)
    inst = np.repeat(np.arange(1, len(parts) + 1, dtype=np.int64), counts)
    return _finite_scene(name, points[:, :3], points[:, 3:6], inst)


# --- SemanticKITTI ---------------------------------------------------------------------------


def _kitti_scenes(data_dir: Path) -> dict[str, tuple[Path, Path]]:
    scenes: dict[str, tuple[Path, Path]] = {}
    velodyne_dirs = [data_dir / "velodyne"] if (data_dir / "velodyne").is_dir() else []
    velodyne_dirs += sorted(data_dir.glob("*/velodyne")) + sorted(data_dir.glob("*/*/velodyne"))
    for velodyne in velodyne_dirs:
        labels_dir = velodyne.parent / "labels"
        prefix = velodyne.parent.relative_to(data_dir).as_posix()
        for scan in sorted(velodyne.glob("*.bin")):
            label = labels_dir / f"{scan.stem}.label"
            if label.exists():
                name = scan.stem if prefix == "." else f"{velodyne.parent.name}/{scan.stem}"
                scenes[name] = (scan, label)
    return scenes


def kitti_instances(packed: np.ndarray) -> np.ndarray:
    """Return int64 instance ids 1..K for thing points of SemanticKITTI labels, 0 elsewhere."""
    packed = np.asarray(packed, dtype=np.uint32)
    semantic = (packed & 0xFFFF).astype(np.int64)
    instance = (packed >> 16).astype(np.int64)
    thing = np.isin(semantic, KITTI_THING_CLASSES) & (instance > 0)
    inst = np.zeros(len(packed), dtype=np.int64)
    if thing.any():
        _, ids = np.unique(semantic[thing] * 65536 + instance[thing], return_inverse=True)
        inst[thing] = ids + 1
    return inst


def _load_kitti(data_dir: Path, name: str) -> Scene:
    scan, label = _kitti_scenes(data_dir)[name]
    raw = np.fromfile(scan, dtype="<f4")
    if raw.size % 4:
        raise DatasetError(f"{scan}: size is not a multiple of 4 float32 values")
    points = raw.reshape(-1, 4)
    packed = np.fromfile(label, dtype="<u4")
    if len(packed) != len(points):
        raise DatasetError(f"scene {name}: {len(packed):,} labels for {len(points):,} points")
    return _finite_scene(name, points[:, :3], None, kitti_instances(packed))


# --- dispatch --------------------------------------------------------------------------------

_LISTERS: dict[str, Callable[[Path], list[str]]] = {
    "scannet": lambda d: sorted(_scannet_files(d)),
    "scannet-raw": lambda d: sorted(_scannet_raw_files(d)),
    "mosd": lambda d: sorted((p.stem for p in d.glob("*.pcd")), key=lambda s: (len(s), s)),
    "s3dis": lambda d: sorted(_s3dis_scenes(d)),
    "semantickitti": lambda d: sorted(_kitti_scenes(d)),
}
_LOADERS: dict[str, Callable[[Path, str], Scene]] = {
    "scannet": _load_scannet,
    "scannet-raw": _load_scannet_raw,
    "mosd": _load_mosd,
    "s3dis": _load_s3dis,
    "semantickitti": _load_kitti,
}


def list_scenes(dataset: str, data_dir: str | os.PathLike[str]) -> list[str]:
    """Return the names of the scenes of `dataset` found in `data_dir`, sorted."""
    _check_dataset(dataset)
    return _LISTERS[dataset](_check_dir(data_dir))


def load_scene(dataset: str, data_dir: str | os.PathLike[str], name: str) -> Scene:
    """Return scene `name` of `dataset` from `data_dir` (non-finite points dropped)."""
    _check_dataset(dataset)
    folder = _check_dir(data_dir)
    names = _LISTERS[dataset](folder)
    if name not in names:
        shown = ", ".join(names[:8]) + (", ..." if len(names) > 8 else "")
        raise DatasetError(
            f"{dataset} scene {name!r} not found in {folder}; available: {shown or 'none'}"
        )
    try:
        return _LOADERS[dataset](folder, name)
    except PointCloudError as err:
        raise DatasetError(f"{dataset} scene {name}: {err}") from err
