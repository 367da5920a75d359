"""E57 (ASTM) scans via pye57's libE57Format bindings: every scan, in the file's frame.

Each scan's points are read through double-precision buffers, so colour and intensity
stored in any representation (8-bit integers as pye57 writes, 16-bit integers or floats as
las2e57 and others do) are converted by libE57Format; colours are scaled to 0-255 by the
scan's `colorLimits` (or by their values when it has none). A scan whose colour still cannot
be read is read without it and a ReadWarning says colour was dropped. Cartesian or spherical
coordinates, poses applied, points flagged invalid (cartesianInvalidState != 0) dropped, so
the cloud can hold fewer points than `inspect` counts; outputs align with the points read.
"""

from __future__ import annotations

import warnings

import numpy as np

from model.io.cloud import CloudInfo, PathLike, PointCloud
from model.io.common import checked_file, library_errors, to_uint8_colors
from model.io.errors import CorruptFileError, EmptyCloudError, PointCloudError, ReadWarning

_COLORS = ("colorRed", "colorGreen", "colorBlue")
_CARTESIAN = ("cartesianX", "cartesianY", "cartesianZ")
_SPHERICAL = ("sphericalRange", "sphericalAzimuth", "sphericalElevation")
# A compressed point costs at least one bit: more points than 8 per byte is a lying header.
_MAX_POINTS_PER_BYTE = 8


def _open(path: PathLike):
    try:
        import pye57
    except ImportError as err:
        raise PointCloudError(
            f"{path}: reading E57 needs the pye57 package (pip install pye57), "
            "which is not installed"
        ) from err
    with library_errors(path, "not a valid E57 file"):
        return pye57.E57(str(path))


def inspect(path: PathLike) -> CloudInfo:
    """Return the summary of an E57 file from its XML section (no point data is read)."""
    size = checked_file(path)
    e57 = _open(path)
    try:
        with library_errors(path, "cannot read E57 scan headers"):
            points = 0
            has_rgb = False
            has_intensity = False
            for index in range(e57.scan_count):
                header = e57.get_header(index)
                points += int(header.point_count)
                names = set(header.point_fields)
                has_rgb = has_rgb or set(_COLORS) <= names
                has_intensity = has_intensity or "intensity" in names
    finally:
        e57.close()
    if points == 0:
        raise EmptyCloudError(f"{path}: the E57 file holds no points")
    if points > size * _MAX_POINTS_PER_BYTE:
        raise CorruptFileError(
            f"{path}: the E57 scan headers declare {points:,} points, more than a "
            f"{size:,}-byte file can hold (lying header)"
        )
    return CloudInfo("e57", points, has_rgb, ["intensity"] if has_intensity else [])


def _limits(header, channel: str) -> tuple[float, float] | None:
    """Return the (minimum, maximum) of a colour channel from `colorLimits`, None if absent."""
    try:
        limits = header["colorLimits"]
        low = float(limits[f"{channel}Minimum"].value())
        high = float(limits[f"{channel}Maximum"].value())
    except Exception:  # an absent or odd colorLimits node: scale by the values instead
        return None
    return (low, high) if high > low else None


def _scaled_colors(header, data: dict[str, np.ndarray]) -> np.ndarray:
    """Return uint8 (N, 3) colours from double channels scaled by the scan's colour limits."""
    channels = []
    for channel in _COLORS:
        values = data[channel]
        limits = _limits(header, channel)
        if limits is not None and limits != (0.0, 255.0):
            low, high = limits
            values = (values - low) * (255.0 / (high - low))
        channels.append(values)
    rgb = np.stack(channels, axis=1)
    if all(_limits(header, c) is not None for c in _COLORS):
        return np.clip(np.round(rgb), 0, 255).astype(np.uint8)
    return to_uint8_colors(rgb)


def _read_fields(e57, header, fields: list[str]) -> dict[str, np.ndarray]:
    """Return every field of one scan as a float64 array, read through libE57Format."""
    from pye57 import libe57

    n = int(header.point_count)
    data = {name: np.empty(n, dtype=np.float64) for name in fields}
    buffers = libe57.VectorSourceDestBuffer()
    for name in fields:
        buffers.append(libe57.SourceDestBuffer(e57.image_file, name, data[name], n, True, True))
    reader = header.points.reader(buffers)
    try:
        reader.read()
    finally:
        reader.close()
    return data


def _scan(
    e57, path: PathLike, index: int
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Return (xyz, rgb or None, intensity or None) of scan `index`, poses applied."""
    header = e57.get_header(index)
    names = set(header.point_fields)
    if set(_CARTESIAN) <= names:
        coords, invalid = list(_CARTESIAN), "cartesianInvalidState"
    elif set(_SPHERICAL) <= names:
        coords, invalid = list(_SPHERICAL), "sphericalInvalidState"
    else:
        raise CorruptFileError(f"{path}: E57 scan {index} has no cartesian or spherical points")
    base = coords + [name for name in ("intensity", invalid) if name in names]
    colors = set(_COLORS) <= names
    try:
        data = _read_fields(e57, header, base + (list(_COLORS) if colors else []))
    except Exception as err:
        if not colors:
            raise
        with library_errors(path, "cannot read E57 point data"):
            data = _read_fields(e57, header, base)
        warnings.warn(
            f"{path}: the colour of E57 scan {index} cannot be read and was dropped "
            f"({str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__})",
            ReadWarning,
            stacklevel=3,
        )
        colors = False
    keep = data[invalid] == 0 if invalid in data else np.ones(len(data[coords[0]]), dtype=bool)
    values = np.stack([data[c][keep] for c in coords], axis=1)
    if coords == list(_SPHERICAL):
        r, azimuth, elevation = values[:, 0], values[:, 1], values[:, 2]
        values = np.stack(
            [
                r * np.cos(elevation) * np.cos(azimuth),
                r * np.cos(elevation) * np.sin(azimuth),
                r * np.sin(elevation),
            ],
            axis=1,
        )
    if header.has_pose():
        values = values @ header.rotation_matrix.T + np.asarray(header.translation)[None, :]
    rgb = _scaled_colors(header, {c: data[c][keep] for c in _COLORS}) if colors else None
    intensity = data["intensity"][keep].astype(np.float32) if "intensity" in data else None
    return values, rgb, intensity


def read(path: PathLike) -> PointCloud:
    """Return the points of all scans in an E57 file as one PointCloud."""
    info = inspect(path)
    e57 = _open(path)
    parts = []
    try:
        with library_errors(path, "cannot read E57 point data"):
            for index in range(e57.scan_count):
                parts.append(_scan(e57, path, index))
    finally:
        e57.close()
    xyz = np.concatenate([p[0] for p in parts])
    rgb = None
    if any(p[1] is not None for p in parts):
        rgb = np.concatenate(
            [p[1] if p[1] is not None else np.zeros((len(p[0]), 3), np.uint8) for p in parts]
        )
    fields = {}
    if "intensity" in info.fields:
        fields["intensity"] = np.concatenate(
            [p[2] if p[2] is not None else np.full(len(p[0]), np.nan, np.float32) for p in parts]
        )
    return PointCloud(xyz=xyz, rgb=rgb, fields=fields)
