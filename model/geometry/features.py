"""Working set (voxel equalization) and the 13-D per-point features of the networks.

The features are listed in model/weights/README.md, "Architecture". Everything here is
vectorized over points and voxels: per-voxel sums are accumulated with `np.bincount`, the
3x3x3 neighbourhood of every voxel is found by binary search in the sorted voxel codes, and
the PCA is one batched `eigh`.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import product

import numpy as np

FEATURE_NAMES = (
    "x",
    "y",
    "z",
    "room_x",
    "room_y",
    "room_z",
    "r",
    "g",
    "b",
    "nx",
    "ny",
    "nz",
    "curvature",
)
N_FEATURES = len(FEATURE_NAMES)
# Columns that region normalization re-centres on the inlier median (x, y, rgb, normal, curv).
NORMALIZED_COLUMNS = np.array([0, 1, 6, 7, 8, 9, 10, 11, 12])

# Voxels whose 3x3x3 block holds fewer points than this have no defined surface; they get
# the highest possible raw curvature (1/3) so that they are never picked as seeds first.
_MIN_PCA_POINTS = 3
_MAX_RAW_CURVATURE = 1.0 / 3.0
_UPPER_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


class FeatureError(ValueError):
    """Raised for inputs the feature computation cannot use; str(e) is a user message."""


@dataclass
class Voxelization:
    """Occupied voxels of a cloud and the maps between voxels and input points.

    `keys` are the integer voxel coordinates floor(xyz / voxel_size), sorted
    lexicographically; `representative[v]` is the input point closest to the centroid of
    voxel v's points (ties: the earliest in input order); `inverse[i]` is the voxel of input
    point i, so `labels_working[inverse]` propagates working-set labels to every point.
    """

    voxel_size: float
    keys: np.ndarray
    representative: np.ndarray
    inverse: np.ndarray

    def __len__(self) -> int:
        return len(self.keys)

    def counts(self) -> np.ndarray:
        """Return the number of input points in every voxel, (M,) int64."""
        return np.bincount(self.inverse, minlength=len(self.keys)).astype(np.int64)


def _check_xyz(xyz: np.ndarray) -> np.ndarray:
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise FeatureError(f"expected xyz of shape (N, 3), got {xyz.shape}")
    if len(xyz) == 0:
        raise FeatureError("the point cloud is empty")
    if not np.isfinite(xyz).all():
        raise FeatureError("xyz contains non-finite coordinates; drop them first")
    return xyz


def _check_voxel_size(voxel_size: float) -> float:
    voxel_size = float(voxel_size)
    if not np.isfinite(voxel_size) or voxel_size <= 0:
        raise FeatureError(f"voxel size must be a positive number of metres, got {voxel_size}")
    return voxel_size


class _VoxelCodes:
    """Packs integer voxel keys into one sortable int64 code, with room for a +-1 offset.

    Codes are linear: (x, y, z) -> x * sy * sz + y * sz + z over the keys' extent. When that
    extent does not fit int64 (a cloud spanning +-2e9 m at mm voxels), each axis is first
    compressed: its occupied key values keep their order and every gap wider than 2 shrinks
    to 2, so codes still sort like the keys and key + 1 is a neighbour exactly when it was.
    """

    def __init__(self, keys: np.ndarray) -> None:
        self.axes: list[tuple[np.ndarray, np.ndarray]] | None = None
        if self._too_wide(keys):
            self.axes = []
            for axis in range(3):
                values = np.unique(keys[:, axis])
                steps = np.minimum(np.diff(values), 2)
                self.axes.append((values, np.concatenate(([0], np.cumsum(steps)))))
            keys = self._compress(keys)
        self.origin = keys.min(axis=0) - 1
        extent = keys.max(axis=0) - self.origin + 2
        if float(np.prod(extent.astype(np.float64))) >= 2.0**62:
            raise FeatureError(
                "the voxel size is too small for the extent of this cloud "
                f"({' x '.join(str(int(e)) for e in extent)} voxels); use a larger voxel size"
            )
        self.stride = np.array([extent[1] * extent[2], extent[2], 1], dtype=np.int64)

    @staticmethod
    def _too_wide(keys: np.ndarray) -> bool:
        extent = keys.max(axis=0).astype(np.float64) - keys.min(axis=0) + 3
        return float(np.prod(extent)) >= 2.0**62

    def _compress(self, keys: np.ndarray) -> np.ndarray:
        assert self.axes is not None
        columns = [
            ranks[np.searchsorted(values, keys[:, axis])]
            for axis, (values, ranks) in enumerate(self.axes)
        ]
        return np.stack(columns, axis=1)

    def encode(self, keys: np.ndarray) -> np.ndarray:
        if self.axes is not None:
            keys = self._compress(keys)
        return (keys - self.origin) @ self.stride


def voxelize(xyz: np.ndarray, voxel_size: float) -> Voxelization:
    """Return the voxel equalization of `xyz` at `voxel_size` metres (one point per voxel).

    The representative of a voxel is its input point nearest to the voxel's centroid, so
    the working point is a real measured point (with its real colour).
    """
    xyz = _check_xyz(xyz)
    voxel_size = _check_voxel_size(voxel_size)
    scaled = xyz / voxel_size
    if np.abs(scaled).max() >= 2.0**62:
        raise FeatureError(
            f"the voxel size {voxel_size:g} is too small for the coordinates of this cloud "
            "(voxel indices overflow 64 bits); use a larger voxel size"
        )
    point_keys = np.floor(scaled).astype(np.int64)
    point_codes = _VoxelCodes(point_keys).encode(point_keys)
    order = np.argsort(point_codes)  # ties inside a voxel are broken below, by index
    sorted_codes = point_codes[order]
    is_start = np.empty(len(order), dtype=bool)
    is_start[0] = True
    np.not_equal(sorted_codes[1:], sorted_codes[:-1], out=is_start[1:])
    starts = np.flatnonzero(is_start)
    group = np.cumsum(is_start) - 1  # voxel index of every sorted point
    inverse = np.empty(len(order), dtype=np.int64)
    inverse[order] = group
    keys = point_keys[order[starts]]
    m = len(starts)
    counts = np.diff(np.append(starts, len(order))).astype(np.float64)
    # Centroid in voxel-local coordinates keeps precision for large absolute coordinates.
    # Per-point work indexes the small per-voxel tables by `inverse` instead of gathering
    # all points into sorted order, which is what dominates on multi-million-point clouds.
    local = xyz - keys[inverse] * voxel_size
    centroid = np.stack(
        [np.bincount(inverse, weights=local[:, a], minlength=m) for a in range(3)], axis=1
    )
    centroid /= counts[:, None]
    local -= centroid[inverse]
    dist = np.einsum("ij,ij->i", local, local)
    nearest = dist == np.minimum.reduceat(dist[order], starts)[inverse]
    # Among the points nearest to the centroid, the earliest in input order.
    candidates = np.where(nearest, np.arange(len(order)), len(order))
    representative = np.minimum.reduceat(candidates[order], starts).astype(np.int64)
    return Voxelization(
        voxel_size=voxel_size, keys=keys, representative=representative, inverse=inverse
    )


def _block_moments(xyz: np.ndarray, vox: Voxelization) -> np.ndarray:
    """Return (M,10) moments of the points in every voxel's 3x3x3 block.

    Columns: count, sum of x, y, z, and sums of xx, xy, xz, yy, yz, zz. Coordinates are
    taken relative to the scene centre so that E[xx] - E[x]^2 keeps its precision even for
    georeferenced clouds (the error is ~1e-16 * extent^2, far below a voxel's variance).
    """
    m = len(vox.keys)
    p = xyz - 0.5 * (xyz.min(axis=0) + xyz.max(axis=0))
    columns = [np.ones(len(p)), p[:, 0], p[:, 1], p[:, 2]]
    columns += [p[:, a] * p[:, b] for a, b in _UPPER_PAIRS]
    own = np.stack([np.bincount(vox.inverse, weights=c, minlength=m) for c in columns], axis=1)

    codes = _VoxelCodes(vox.keys)
    voxel_codes = codes.encode(vox.keys)
    # voxelize() returns keys in code order; a hand-built Voxelization may not be sorted.
    order = np.argsort(voxel_codes, kind="stable")
    sorted_codes = voxel_codes[order]
    n_cols = own.shape[1]
    # windows[c - 1, i] = sum of the c sorted entries starting at i (c = 1..3); the last
    # row of `flat` is the empty sum (c = 0). Rows past the end read as zeros.
    windows = np.zeros((3, m + 3, n_cols))
    windows[0, :m] = own[order]
    np.add(windows[0, : m + 1], windows[0, 1 : m + 2], out=windows[1, : m + 1])
    np.add(windows[1, : m + 1], windows[0, 2 : m + 3], out=windows[2, : m + 1])
    flat = windows.reshape(-1, n_cols)
    empty = len(flat) - 1  # windows[2, m + 2]: always zero
    block = np.zeros((m, n_cols))
    # z has stride 1 and a free margin, so the voxels (x+dx, y+dy, z-1..z+1) are the codes
    # t-1..t+1: at most three consecutive sorted entries, summed by one window lookup.
    # Codes padded with a sentinel above every t + 1, so first + 2 is always a valid index.
    padded_codes = np.append(sorted_codes, np.full(3, np.iinfo(np.int64).max))
    for dx, dy in product((-1, 0, 1), repeat=2):
        t = sorted_codes + (dx * codes.stride[0] + dy * codes.stride[1] - 1)  # t - 1
        first = np.searchsorted(sorted_codes, t, side="left")
        t += 2  # t + 1: the last code of the run
        count = (padded_codes[first] <= t).astype(np.int64)
        count += padded_codes[first + 1] <= t
        count += padded_codes[first + 2] <= t
        index = np.where(count > 0, (count - 1) * (m + 3) + first, empty)
        block += np.take(flat, index, axis=0)
    result = np.empty_like(block)
    result[order] = block
    return result


def symmetric_eig3(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return ascending eigenvalues (M,3) and the smallest one's unit eigenvector (M,3).

    Closed form for batches of symmetric 3x3 matrices (trigonometric solution of the
    characteristic cubic), ~3x faster than a batched LAPACK `eigh`. The eigenvector
    is the largest cross product of two rows of (A - l_min I), which is well conditioned
    whenever the smallest eigenvalue is separated from the middle one (a surface normal).
    """
    a00, a11, a22 = cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2]
    a01, a02, a12 = cov[:, 0, 1], cov[:, 0, 2], cov[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    off = a01 * a01 + a02 * a02 + a12 * a12
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * off) / 6.0)
    safe_p = np.where(p > 0, p, 1.0)
    det = (
        b00 * (b11 * b22 - a12 * a12)
        - a01 * (a01 * b22 - a12 * a02)
        + a02 * (a01 * a12 - b11 * a02)
    )
    r = np.clip(det / (2.0 * safe_p**3), -1.0, 1.0)
    phi = np.arccos(r) / 3.0
    largest = q + 2.0 * p * np.cos(phi)
    smallest = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    middle = 3.0 * q - largest - smallest
    eigenvalues = np.stack([smallest, middle, largest], axis=1)

    shifted = cov - smallest[:, None, None] * np.eye(3)[None]
    r0, r1, r2 = shifted[:, 0], shifted[:, 1], shifted[:, 2]
    candidates = np.stack([np.cross(r0, r1), np.cross(r0, r2), np.cross(r1, r2)], axis=1)
    norms = np.einsum("mkj,mkj->mk", candidates, candidates)
    best = np.argmax(norms, axis=1)
    vector = candidates[np.arange(len(cov)), best]
    length = np.sqrt(norms[np.arange(len(cov)), best])
    ok = length > 0
    vector[ok] /= length[ok, None]
    vector[~ok] = (0.0, 0.0, 1.0)
    return eigenvalues, vector


@dataclass
class LocalShape:
    """PCA of the 3x3x3 voxel block around every voxel.

    `eigenvalues` (M,3) ascending, in m^2 (variances); `normal` (M,3) signed unit eigenvector
    of the smallest eigenvalue; `points` (M,) number of input points in the block;
    `degenerate` (M,) True where the block has fewer than 3 points or no spread.
    """

    eigenvalues: np.ndarray
    normal: np.ndarray
    points: np.ndarray
    degenerate: np.ndarray


def local_shape(xyz: np.ndarray, vox: Voxelization) -> LocalShape:
    """Return the LocalShape (block PCA) of every voxel of `vox` over the input points `xyz`."""
    xyz = _check_xyz(xyz)
    if len(vox.inverse) != len(xyz):
        raise FeatureError(
            f"voxelization is of {len(vox.inverse)} points but xyz has {len(xyz)} points"
        )
    moments = _block_moments(xyz, vox)
    n = moments[:, 0]
    mean = moments[:, 1:4] / n[:, None]
    cov = np.empty((len(n), 3, 3))
    for column, (a, b) in enumerate(_UPPER_PAIRS, start=4):
        cov[:, a, b] = moments[:, column] / n - mean[:, a] * mean[:, b]
        cov[:, b, a] = cov[:, a, b]
    eigval, normal = symmetric_eig3(cov)
    eigval = np.clip(eigval, 0.0, None)
    degenerate = (n < _MIN_PCA_POINTS) | (eigval.sum(axis=1) <= 1e-12 * vox.voxel_size**2)
    normal[degenerate] = (0.0, 0.0, 1.0)
    return LocalShape(eigenvalues=eigval, normal=normal, points=n, degenerate=degenerate)


def raw_curvature(shape: LocalShape) -> np.ndarray:
    """Return l_min / (l0 + l1 + l2) per voxel (0..1/3); degenerate blocks get 1/3."""
    curvature = np.full(len(shape.points), _MAX_RAW_CURVATURE)
    ok = ~shape.degenerate
    curvature[ok] = shape.eigenvalues[ok, 0] / shape.eigenvalues[ok].sum(axis=1)
    return curvature


def normals_and_curvature(xyz: np.ndarray, vox: Voxelization) -> tuple[np.ndarray, np.ndarray]:
    """Return per-voxel |normal| (M,3) float64 and curvature (M,) in [0, 1].

    PCA over all input points in the 3x3x3 voxel block around each voxel; the normal is the
    absolute value of the smallest-eigenvalue eigenvector, curvature is
    l_min / (l0 + l1 + l2) divided by its maximum over the scene. Blocks with fewer than 3
    points (no surface) get normal (0, 0, 1) and the highest raw curvature.
    """
    shape = local_shape(xyz, vox)
    curvature = raw_curvature(shape)
    top = curvature.max()
    if top > 0:
        curvature = curvature / top
    return np.abs(shape.normal), curvature


def room_coordinates(xyz: np.ndarray) -> np.ndarray:
    """Return (xyz - min) / (max - min) per axis over the given points; 0 on a flat axis."""
    lo = xyz.min(axis=0)
    span = xyz.max(axis=0) - lo
    safe = np.where(span > 0, span, 1.0)
    return np.where(span > 0, (xyz - lo) / safe, 0.0)


def compute_features(
    xyz: np.ndarray, rgb: np.ndarray | None, voxel_size: float
) -> tuple[np.ndarray, Voxelization]:
    """Return the (M,13) float32 features of the working set and its Voxelization.

    Columns are FEATURE_NAMES: the representative's xyz relative to the working set's
    minimum (so float32 keeps mm precision in georeferenced scans, and z is the height above
    the cloud's lowest point, never an absolute elevation), room coordinates
    of the working set, rgb/255 - 0.5 (zeros without colour), |normal| and normalized
    curvature.
    """
    xyz = _check_xyz(xyz)
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != xyz.shape:
            raise FeatureError(f"rgb has shape {rgb.shape} but xyz has shape {xyz.shape}")
    vox = voxelize(xyz, voxel_size)
    normals, curvature = normals_and_curvature(xyz, vox)
    work = xyz[vox.representative]
    features = np.empty((len(vox), N_FEATURES), dtype=np.float32)
    # Coordinates are taken relative to the working set's minimum before the float32 cast:
    # georeferenced scans (x, y ~ 1e5-1e7 m) would otherwise lose 1-50 cm of precision, and an
    # absolute z (an elevation of 300 m) would be a height the network never saw. Region
    # normalization also subtracts the inlier median from x and y; z stays a height feature.
    features[:, 0:3] = work - work.min(axis=0)
    features[:, 3:6] = room_coordinates(work)
    if rgb is None:
        features[:, 6:9] = 0.0
    else:
        features[:, 6:9] = rgb[vox.representative].astype(np.float32) / 255.0 - 0.5
    features[:, 9:12] = normals
    features[:, 12] = curvature
    return features, vox


def normalize_region(inliers: np.ndarray, neighbours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return copies of inlier and neighbour features re-centred on the inlier median.

    The median of the inliers over the point axis (axis -2, so (N,13) and batched (B,N,13)
    both work) is subtracted from columns 0, 1 and 6..12 of both sets; columns 2..5 are kept.
    """
    inliers = np.asarray(inliers)
    neighbours = np.asarray(neighbours)
    if inliers.shape[-1] != N_FEATURES or neighbours.shape[-1] != N_FEATURES:
        raise FeatureError(
            f"expected {N_FEATURES} feature columns, got {inliers.shape} and {neighbours.shape}"
        )
    if inliers.shape[-2] == 0:
        raise FeatureError("the inlier set is empty")
    centre = np.median(inliers[..., NORMALIZED_COLUMNS], axis=-2, keepdims=True)
    out_in = inliers.copy()
    out_nb = neighbours.copy()
    out_in[..., NORMALIZED_COLUMNS] -= centre.astype(out_in.dtype)
    out_nb[..., NORMALIZED_COLUMNS] -= centre.astype(out_nb.dtype)
    return out_in, out_nb


def voxel_neighbour_pairs(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (i, j) int64 index pairs of occupied voxels that touch (26-neighbourhood).

    Each unordered pair appears once (i != j); `keys` are (M,3) integer voxel coordinates.
    """
    keys = np.asarray(keys, dtype=np.int64)
    m = len(keys)
    if m < 2:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    codes = _VoxelCodes(keys)
    voxel_codes = codes.encode(keys)
    order = np.argsort(voxel_codes, kind="stable")
    sorted_codes = voxel_codes[order]
    offsets = np.array(list(product((-1, 0, 1), repeat=3)), dtype=np.int64)
    shifts = offsets @ codes.stride
    firsts, seconds = [], []
    for shift in shifts[shifts > 0]:  # one of each +-offset pair
        target = sorted_codes + shift
        pos = np.minimum(np.searchsorted(sorted_codes, target), m - 1)
        hit = np.flatnonzero(sorted_codes[pos] == target)
        firsts.append(order[hit])
        seconds.append(order[pos[hit]])
    return np.concatenate(firsts), np.concatenate(seconds)


AUTO_VOXEL_FRACTION = 0.01  # auto voxel = 1% of the largest extent of the cloud...
AUTO_VOXEL_RANGE = (0.005, 0.1)  # ...clamped to 5 mm .. 10 cm (LRGNet's room resolution)


@dataclass(frozen=True)
class AutoVoxel:
    """How a method picks its working voxel from a cloud: `fraction` of the cloud's largest
    extent, clamped to [low, high] metres."""

    fraction: float = AUTO_VOXEL_FRACTION
    low: float = AUTO_VOXEL_RANGE[0]
    high: float = AUTO_VOXEL_RANGE[1]

    def describe(self) -> str:
        """Return the rule in words, for help texts and error messages."""
        return (
            f"{self.fraction:g} x the cloud's largest extent, "
            f"clamped to {self.low:g}..{self.high:g} m"
        )


BASELINE_AUTO_VOXEL = AutoVoxel()


def has_colour(rgb: np.ndarray | None) -> bool:
    """Return whether `rgb` carries colour: present and not one constant value."""
    if rgb is None or len(rgb) == 0:
        return False
    values = np.asarray(rgb)
    return bool((values.max(axis=0) != values.min(axis=0)).any())


def auto_voxel_size(xyz: np.ndarray, rule: AutoVoxel = BASELINE_AUTO_VOXEL) -> float:
    """Return a working voxel size for `xyz` by `rule` (default: 1% of its largest extent,
    within 5 mm..10 cm).

    The extent is taken between the 1st and 99th percentile of each axis, so a few stray
    points do not change it. Measured on the validation scans (docs/accuracy.md): with the
    default rule rooms of 4-5 m get ~5 cm, tabletop scenes of ~1 m get ~1 cm.
    """
    xyz = _check_xyz(xyz)
    lo, hi = np.percentile(xyz, [1.0, 99.0], axis=0)
    size = rule.fraction * float(np.max(hi - lo))
    return round(float(np.clip(size, rule.low, rule.high)), 4)
