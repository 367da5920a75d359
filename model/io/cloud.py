"""The in-memory point cloud every reader returns, and its header-level summary."""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from model.io.errors import PointCloudError

PathLike = str | os.PathLike[str]


@dataclass
class PointCloud:
    """Points `xyz` float64 (N, 3), optional colours `rgb` uint8 (N, 3), named per-point fields.

    `fields` holds every other per-point scalar a file carried ("label", "instance",
    "intensity", ...), each an (N,) array in the file's own dtype. Non-finite points are
    kept (so outputs stay aligned with the input); `finite_mask` says which ones are usable.
    """

    xyz: np.ndarray
    rgb: np.ndarray | None = None
    fields: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        xyz = np.asarray(self.xyz)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise PointCloudError(f"point coordinates must have shape (N, 3), got {xyz.shape}")
        if not np.issubdtype(xyz.dtype, np.number):
            raise PointCloudError(f"point coordinates must be numbers, got dtype {xyz.dtype}")
        self.xyz = np.ascontiguousarray(xyz, dtype=np.float64)
        n = len(self.xyz)
        if self.rgb is not None:
            rgb = np.asarray(self.rgb)
            if rgb.shape != (n, 3):
                raise PointCloudError(f"colours must have shape ({n}, 3), got {rgb.shape}")
            self.rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        for name, values in list(self.fields.items()):
            values = np.asarray(values)
            if values.shape != (n,):
                raise PointCloudError(
                    f"field {name!r} must have one value per point ({n}), got shape {values.shape}"
                )
            self.fields[name] = values

    def __len__(self) -> int:
        return len(self.xyz)

    def finite_mask(self) -> np.ndarray:
        """Return an (N,) bool array, True where all three coordinates are finite."""
        return np.isfinite(self.xyz).all(axis=1)

    def invalid_count(self) -> int:
        """Return how many points have a NaN or infinite coordinate."""
        return int(len(self) - np.count_nonzero(self.finite_mask()))

    def subset(self, mask_or_index: np.ndarray) -> PointCloud:
        """Return a new PointCloud with only the points selected by a bool mask or an index."""
        sel = np.asarray(mask_or_index)
        if sel.dtype == bool and sel.shape != (len(self),):
            raise PointCloudError(f"mask has shape {sel.shape}, expected ({len(self)},)")
        return PointCloud(
            xyz=self.xyz[sel],
            rgb=None if self.rgb is None else self.rgb[sel],
            fields={name: values[sel] for name, values in self.fields.items()},
        )


@dataclass
class CloudInfo:
    """What a file's header says: its format, point count, whether it has colour, field names."""

    format: str
    points: int
    has_rgb: bool
    fields: list[str] = field(default_factory=list)
    # (min xyz, max xyz) when the header records a bounding box (LAS/LAZ), else None
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
