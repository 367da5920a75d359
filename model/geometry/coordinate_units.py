"""Coordinate units: the factor that turns coordinates into metres (numpy, scipy; no torch).

Every method, its voxel sizes and its thresholds work in metres. PLY, PCD and text files
carry no unit, so a scan exported in millimetres reaches the methods 1000 times too large.
`resolve_units` returns the factor for an explicit unit (`UNIT_FACTORS`) or, for "auto",
decides between metres and millimetres from the point spacing (`detect_units`):

- the median nearest-neighbour distance of `SPACING_QUERIES` random points (fixed seed),
  searched among a random subset of at most `SPACING_TREE_POINTS` points and scaled by
  sqrt(subset / points) (spacing on a surface grows as one over the square root of the
  density), so it estimates the whole cloud's spacing at a bounded cost;
- scans in metres have spacings of about 0.5 mm to 0.3 m (0.0005 to 0.3 units), the same
  scans in millimetres 0.5 to 300 units: a spacing above `MM_SPACING_THRESHOLD` (0.4 units)
  is read as millimetres. Centimetres, feet and inches are never guessed: name them.

The LAS/LAZ coordinate reference system is not read (model/io/las.py does not expose it),
so "auto" decides from the spacing for every format.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

UNIT_FACTORS: dict[str, float] = {
    "m": 1.0,
    "cm": 0.01,
    "mm": 0.001,
    "ft": 0.3048,
    "us-ft": 1200.0 / 3937.0,
    "in": 0.0254,
}
UNIT_CHOICES: tuple[str, ...] = ("auto", *UNIT_FACTORS)
DEFAULT_UNITS = "auto"
MM_SPACING_THRESHOLD = 0.4
SPACING_QUERIES = 20_000
SPACING_TREE_POINTS = 200_000
SPACING_SEED = 0


class CoordinateUnitsError(ValueError):
    """Raised for a unit that is not one of UNIT_CHOICES; str(e) is a user message."""


@dataclass(frozen=True)
class CoordinateUnits:
    """The units a cloud's coordinates were read in: `name` (a UNIT_FACTORS key), `factor`
    (metres per unit) and `source`: "given" (named by the caller) or "spacing" (auto)."""

    name: str
    factor: float
    source: str = "given"

    def stats(self) -> dict[str, object]:
        """Return the result-stats entries that record these units."""
        return {"units": self.name, "unit_factor": self.factor, "units_source": self.source}


def check_units(value: object) -> str:
    """Return `value` as a unit name of UNIT_CHOICES (case-insensitive; None: the default; a
    CoordinateUnits: its name); CoordinateUnitsError otherwise."""
    if value is None:
        return DEFAULT_UNITS
    if isinstance(value, CoordinateUnits):
        return value.name
    name = str(value).strip().lower() if isinstance(value, str) else None
    if name not in UNIT_CHOICES:
        raise CoordinateUnitsError(f"units must be one of {', '.join(UNIT_CHOICES)}, got {value!r}")
    return name


def unit_factor(name: str) -> float:
    """Return the metres per unit of explicit unit `name`; CoordinateUnitsError for "auto" or
    an unknown name."""
    unit = check_units(name)
    if unit == "auto":
        raise CoordinateUnitsError('"auto" units have no fixed factor: resolve them on a cloud')
    return UNIT_FACTORS[unit]


def is_finite_cloud(xyz: object) -> bool:
    """Return whether `xyz` is a non-empty numeric (N, 3) array of finite coordinates."""
    array = np.asarray(xyz)
    return (
        array.ndim == 2
        and array.shape[1] == 3
        and len(array) > 0
        and np.issubdtype(array.dtype, np.number)
        and bool(np.isfinite(array).all())
    )


def in_metres(xyz: np.ndarray, units: CoordinateUnits) -> np.ndarray:
    """Return `xyz` scaled by `units.factor` into metres (float64); `xyz` itself for metres,
    or when it is not a finite cloud (the method then refuses it with its own message)."""
    if units.factor == 1.0 or not is_finite_cloud(xyz):
        return xyz
    per_metre = 1.0 / units.factor
    if per_metre == round(per_metre):
        # mm, cm: dividing by the exact 1000 or 100 gives x back from x * 1000 in most cases
        # where multiplying by the inexact 0.001 does not
        return np.asarray(xyz, dtype=np.float64) / round(per_metre)
    return np.asarray(xyz, dtype=np.float64) * units.factor


def median_spacing(
    xyz: np.ndarray, points_in_cloud: int | None = None, seed: int = SPACING_SEED
) -> float:
    """Return the estimated median nearest-neighbour distance of the cloud of finite points
    `xyz` (N, 3), in their own units (0.0 for fewer than two distinct points).

    `points_in_cloud`: the cloud's point count when `xyz` is an even sample of it (a
    streamed file's strided sample); None: `xyz` is the whole cloud."""
    from scipy.spatial import cKDTree

    points = np.asarray(xyz, dtype=np.float64)
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) < 2:
        return 0.0
    rng = np.random.default_rng(seed)
    tree_points = points
    if len(points) > SPACING_TREE_POINTS:
        tree_points = points[rng.choice(len(points), SPACING_TREE_POINTS, replace=False)]
    queries = tree_points
    if len(tree_points) > SPACING_QUERIES:
        queries = tree_points[rng.choice(len(tree_points), SPACING_QUERIES, replace=False)]
    # k=2: the first neighbour is the query point itself; duplicates give distance 0 and
    # are skipped so a scan stored with repeated points still has a spacing.
    distances, _ = cKDTree(tree_points).query(queries, k=2, workers=-1)
    nearest = distances[:, 1]
    nearest = nearest[nearest > 0]
    if not len(nearest):
        return 0.0
    total = max(len(points), points_in_cloud or 0)
    return float(np.median(nearest) * np.sqrt(len(tree_points) / total))


def detect_units(xyz: np.ndarray, points_in_cloud: int | None = None) -> str:
    """Return "mm" when the median spacing of `xyz` (`median_spacing`) is above
    MM_SPACING_THRESHOLD units, else "m"."""
    return "mm" if median_spacing(xyz, points_in_cloud) > MM_SPACING_THRESHOLD else "m"


def resolve_units(
    units: object, xyz: np.ndarray, points_in_cloud: int | None = None
) -> CoordinateUnits:
    """Return the CoordinateUnits of cloud `xyz` (or of the cloud of `points_in_cloud` points
    it evenly samples) for `units`: a UNIT_CHOICES name, "auto" detecting m or mm on `xyz`.
    CoordinateUnitsError for an unknown name."""
    if isinstance(units, CoordinateUnits):
        return units
    name = check_units(units)
    if name != "auto":
        return CoordinateUnits(name, UNIT_FACTORS[name], "given")
    detected = detect_units(xyz, points_in_cloud)
    return CoordinateUnits(detected, UNIT_FACTORS[detected], "spacing")
