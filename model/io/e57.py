"""E57 (ASTM) scans via pye57: every scan in the file, transformed to the file's frame.

Colours (colorRed/Green/Blue) and intensity are kept when present; scans are concatenated
in file order. pye57 drops points flagged invalid (cartesianInvalidState != 0) while
reading, so the cloud can hold fewer points than `inspect` counts from the scan headers;
outputs are aligned with the points read.
"""

from __future__ import annotations

import numpy as np

from model.io.cloud import CloudInfo, PathLike, PointCloud
from model.io.common import checked_file, to_uint8_colors
from model.io.errors import CorruptFileError, EmptyCloudError, PointCloudError


def _open(path: PathLike):
    try:
        import pye57
    except ImportError as err:
        raise PointCloudError(
            f"{path}: reading E57 needs the pye57 package (pip install pye57), "
            "which is not installed"
        ) from err
    try:
        return pye57.E57(str(path))
    except Exception as err:
        reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CorruptFileError(f"{path}: not a valid E57 file ({reason})") from err


def inspect(path: PathLike) -> CloudInfo:
    """Return the summary of an E57 file from its XML section (no point data is read)."""
    checked_file(path)
    e57 = _open(path)
    try:
        points = 0
        has_rgb = False
        has_intensity = False
        for index in range(e57.scan_count):
            header = e57.get_header(index)
            points += int(header.point_count)
            names = set(header.point_fields)
            has_rgb = has_rgb or "colorRed" in names
            has_intensity = has_intensity or "intensity" in names
    except Exception as err:
        raise CorruptFileError(f"{path}: cannot read E57 scan headers ({err})") from err
    finally:
        e57.close()
    if points == 0:
        raise EmptyCloudError(f"{path}: the E57 file holds no points")
    return CloudInfo("e57", points, has_rgb, ["intensity"] if has_intensity else [])


def read(path: PathLike) -> PointCloud:
    """Return the points of all scans in an E57 file as one PointCloud."""
    info = inspect(path)
    e57 = _open(path)
    parts_xyz, parts_rgb, parts_intensity = [], [], []
    try:
        for index in range(e57.scan_count):
            header = e57.get_header(index)
            names = set(header.point_fields)
            data = e57.read_scan(
                index,
                colors="colorRed" in names,
                intensity="intensity" in names,
                row_column=False,
                transform=True,
                ignore_missing_fields=True,
            )
            xyz = np.stack([data["cartesianX"], data["cartesianY"], data["cartesianZ"]], axis=1)
            xyz = xyz.astype(np.float64)
            parts_xyz.append(xyz)
            if info.has_rgb:
                if "colorRed" in data:
                    rgb = np.stack([data["colorRed"], data["colorGreen"], data["colorBlue"]], 1)
                    parts_rgb.append(to_uint8_colors(rgb))
                else:
                    parts_rgb.append(np.zeros((len(xyz), 3), dtype=np.uint8))
            if "intensity" in info.fields:
                values = data.get("intensity")
                parts_intensity.append(
                    np.asarray(values, dtype=np.float32)
                    if values is not None
                    else np.full(len(xyz), np.nan, dtype=np.float32)
                )
    except PointCloudError:
        raise
    except Exception as err:
        raise CorruptFileError(f"{path}: cannot read E57 point data ({err})") from err
    finally:
        e57.close()
    fields = {"intensity": np.concatenate(parts_intensity)} if parts_intensity else {}
    return PointCloud(
        xyz=np.concatenate(parts_xyz),
        rgb=np.concatenate(parts_rgb) if parts_rgb else None,
        fields=fields,
    )
