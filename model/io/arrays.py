"""NPY and NPZ point arrays: (N, 3) xyz or (N, 6) xyz + rgb, extra columns as fields.

NPY layout: columns x y z [r g b] [label], or a structured array with fields x, y, z,
optional red/green/blue (or r/g/b) and any other scalar fields. NPZ: `xyz` or `points`
(which may be N x 6), optional `rgb`, and any other length-N 1-D arrays as fields.
"""

from __future__ import annotations

import zipfile

import numpy as np

from model.io.cloud import CloudInfo, PathLike, PointCloud
from model.io.common import checked_file, field_name, find_color_names, to_uint8_colors
from model.io.errors import CorruptFileError, EmptyCloudError

_POINT_KEYS = ("xyz", "points", "coord", "coords", "pos")


def _npy_header(f, where: str) -> tuple[tuple[int, ...], np.dtype, int]:
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
    except Exception as err:
        raise CorruptFileError(f"{where}: not a valid .npy array ({err})") from err
    return shape, dtype, f.tell()


def _layout(shape: tuple[int, ...], dtype: np.dtype, where: str) -> tuple[int, bool, list[str]]:
    """Return (points, has_rgb, field names) of an npy array shape/dtype, or raise."""
    if dtype.names:
        if len(shape) != 1 or not {"x", "y", "z"} <= set(dtype.names):
            raise CorruptFileError(f"{where}: structured array needs fields x, y, z")
        colors = find_color_names(list(dtype.names))
        skip = {"x", "y", "z", *(colors or ())}
        return shape[0], colors is not None, [field_name(n) for n in dtype.names if n not in skip]
    if len(shape) != 2 or shape[1] < 3 or dtype.kind not in "iuf":
        raise CorruptFileError(
            f"{where}: expected a numeric (N, 3) or (N, 6) point array, got shape {shape} "
            f"of {dtype}"
        )
    columns = shape[1]
    has_rgb = columns >= 6
    extra = columns - (6 if has_rgb else 3)
    if extra == 1:
        return shape[0], has_rgb, ["label"]
    return shape[0], has_rgb, [f"field_{k}" for k in range(extra)]


def inspect_npy(path: PathLike) -> CloudInfo:
    """Return the header summary of an .npy point array, checking data size against shape."""
    size = checked_file(path)
    with open(path, "rb") as f:
        shape, dtype, offset = _npy_header(f, str(path))
    points, has_rgb, fields = _layout(shape, dtype, str(path))
    if points == 0:
        raise EmptyCloudError(f"{path}: the array holds 0 points")
    needed = int(np.prod(shape)) * dtype.itemsize
    if size - offset < needed:
        raise CorruptFileError(
            f"{path}: the .npy header declares shape {shape} ({needed:,} bytes) but the file "
            f"has only {size - offset:,} bytes of data (truncated or lying header)"
        )
    return CloudInfo("npy", points, has_rgb, fields)


def cloud_from_array(array: np.ndarray, where: str) -> PointCloud:
    """Return a PointCloud from an (N, >=3) numeric or structured point array."""
    _, has_rgb, names = _layout(array.shape, array.dtype, where)
    if array.dtype.names:
        xyz = np.stack([array["x"], array["y"], array["z"]], axis=1)
        colors = find_color_names(list(array.dtype.names))
        rgb = None
        if colors is not None:
            rgb = to_uint8_colors(np.stack([array[c] for c in colors], axis=1))
        skip = {"x", "y", "z", *(colors or ())}
        fields = {field_name(n): np.array(array[n]) for n in array.dtype.names if n not in skip}
        return PointCloud(xyz=xyz, rgb=rgb, fields=fields)
    rgb = to_uint8_colors(array[:, 3:6]) if has_rgb else None
    start = 6 if has_rgb else 3
    fields = {name: np.array(array[:, start + k]) for k, name in enumerate(names)}
    if "label" in fields and np.all(fields["label"] == np.round(fields["label"])):
        fields["label"] = fields["label"].astype(np.int64)
    return PointCloud(xyz=array[:, :3], rgb=rgb, fields=fields)


def read_npy(path: PathLike) -> PointCloud:
    """Return the points of an .npy array (see module docstring for the layout)."""
    inspect_npy(path)
    try:
        array = np.load(path, mmap_mode="r", allow_pickle=False)
    except Exception as err:
        raise CorruptFileError(f"{path}: cannot read .npy array ({err})") from err
    return cloud_from_array(array, str(path))


def _npz_members(path: PathLike) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    try:
        with zipfile.ZipFile(path) as archive:
            members = {}
            for info in archive.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                with archive.open(info) as f:
                    shape, dtype, _ = _npy_header(f, f"{path}:{info.filename}")
                members[info.filename[: -len(".npy")]] = (shape, dtype)
    except (zipfile.BadZipFile, OSError, EOFError) as err:
        raise CorruptFileError(f"{path}: not a valid .npz archive ({err})") from err
    return members


def inspect_npz(path: PathLike) -> CloudInfo:
    """Return the header summary of an .npz archive of point arrays (reads member headers only)."""
    checked_file(path)
    members = _npz_members(path)
    key = next((k for k in _POINT_KEYS if k in members), None)
    if key is None:
        raise CorruptFileError(
            f"{path}: .npz archive has no point array (expected one of {', '.join(_POINT_KEYS)}; "
            f"found {', '.join(sorted(members)) or 'nothing'})"
        )
    shape, dtype = members[key]
    points, has_rgb, fields = _layout(shape, dtype, f"{path}:{key}")
    if points == 0:
        raise EmptyCloudError(f"{path}: the point array holds 0 points")
    has_rgb = has_rgb or "rgb" in members
    for name, (member_shape, _) in members.items():
        if name not in (key, "rgb") and member_shape == (points,):
            fields.append(field_name(name))
    return CloudInfo("npz", points, has_rgb, fields)


def read_npz(path: PathLike) -> PointCloud:
    """Return the points of an .npz archive (see module docstring for the keys)."""
    info = inspect_npz(path)
    try:
        with np.load(path, allow_pickle=False) as archive:
            key = next(k for k in _POINT_KEYS if k in archive.files)
            cloud = cloud_from_array(archive[key], f"{path}:{key}")
            if "rgb" in archive.files:
                rgb = archive["rgb"]
                if rgb.shape != (info.points, 3):
                    raise CorruptFileError(
                        f"{path}: rgb has shape {rgb.shape}, expected ({info.points}, 3)"
                    )
                cloud.rgb = to_uint8_colors(rgb)
            for name in archive.files:
                if name not in (key, "rgb"):
                    values = archive[name]
                    if values.shape == (info.points,):
                        cloud.fields[field_name(name)] = values
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as err:
        if isinstance(err, CorruptFileError):
            raise
        raise CorruptFileError(f"{path}: cannot read .npz archive ({err})") from err
    return cloud


def write_npy(path: PathLike, cloud: PointCloud, labels: np.ndarray | None) -> None:
    """Write a float64 (N, 3|4|6|7) array: x y z, r g b when the cloud has colour, label last."""
    columns = [cloud.xyz]
    if cloud.rgb is not None:
        columns.append(cloud.rgb.astype(np.float64))
    if labels is not None:
        columns.append(np.asarray(labels, dtype=np.float64)[:, None])
    np.save(path, np.concatenate(columns, axis=1))


def write_npz(path: PathLike, cloud: PointCloud, labels: np.ndarray | None) -> None:
    """Write an .npz with `xyz` float64, `rgb` uint8 if present, `labels` int32, and the fields."""
    arrays: dict[str, np.ndarray] = {"xyz": cloud.xyz}
    if cloud.rgb is not None:
        arrays["rgb"] = cloud.rgb
    for name, values in cloud.fields.items():
        if name not in ("xyz", "points", "rgb", "labels"):
            arrays[name] = values
    if labels is not None:
        arrays["labels"] = np.asarray(labels, dtype=np.int32)
    np.savez(path, **arrays)
