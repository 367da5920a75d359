"""A labelled cloud subsampled for display: the preview pictures and the web console's viewer.

The sample is a random subset of the finite points in random order, so any prefix of it is
itself a uniform subsample: the API serves the first N points of the stored sample for a
point budget of N without touching the labels (`labels.npy` and the result files keep every
point). Numpy only; no torch, no matplotlib.

Binary layout (`encode_sample`, little endian), what `GET /v1/jobs/{id}/points` serves:

    header  56 bytes  b"RTXD", u32 version, u32 count, u32 flags (1 = input colours),
                      u64 total points, u32 instances K, u32 0, f64 origin x y z
    sizes   4*K bytes u32 points per instance 0..K-1 over the whole labelled cloud
    records 24*count  f32 x y z (relative to origin), i32 label, u8 r g b (input colour,
                      grey without), u8 r g b (instance colour, `model.io.instance_colors`),
                      2 bytes padding
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from model.io import PointCloud, instance_colors

MAGIC = b"RTXD"
VERSION = 1
HEADER = struct.Struct("<4sIIIQII3d")
HEADER_BYTES = HEADER.size  # 56
RECORD_BYTES = 24
FLAG_RGB = 1
DISPLAY_POINTS = 2_000_000  # points kept for the browser viewer's largest budget
INPUT_GREY = 160
RECORD = np.dtype(
    [
        ("xyz", "<f4", (3,)),
        ("label", "<i4"),
        ("rgb", "u1", (3,)),
        ("instance_rgb", "u1", (3,)),
        ("pad", "u1", (2,)),
    ]
)
assert RECORD.itemsize == RECORD_BYTES


class DisplayError(ValueError):
    """A display sample that cannot be built or decoded (message for a user)."""


@dataclass
class DisplaySample:
    """Points for display: xyz float32 relative to `origin`, their labels and colours."""

    xyz: np.ndarray  # (n, 3) float32, relative to origin
    origin: np.ndarray  # (3,) float64
    labels: np.ndarray  # (n,) int32, -1 = not processed
    rgb: np.ndarray | None  # (n, 3) uint8 input colours, None when the cloud has none
    total_points: int  # points of the whole labelled cloud
    instance_sizes: np.ndarray  # (K,) int64, points per instance 0..K-1 of the whole cloud

    def __len__(self) -> int:
        return len(self.xyz)

    def head(self, count: int) -> DisplaySample:
        """Return the first `count` points (a uniform subsample, the order being random)."""
        return DisplaySample(
            xyz=self.xyz[:count],
            origin=self.origin,
            labels=self.labels[:count],
            rgb=None if self.rgb is None else self.rgb[:count],
            total_points=self.total_points,
            instance_sizes=self.instance_sizes,
        )

    def world_xyz(self) -> np.ndarray:
        """Return the sample's coordinates as float64 in the cloud's own frame."""
        return self.xyz.astype(np.float64) + self.origin


def instance_sizes(labels: np.ndarray) -> np.ndarray:
    """Return int64 points per instance 0..K-1 (K = max label + 1); -1 labels are not counted."""
    labels = np.asarray(labels).reshape(-1)
    valid = labels[labels >= 0]
    if valid.size == 0:
        return np.zeros(0, dtype=np.int64)
    return np.bincount(valid.astype(np.int64)).astype(np.int64)


def _build(
    xyz: np.ndarray, rgb: np.ndarray | None, labels: np.ndarray, total: int, sizes: np.ndarray
) -> DisplaySample:
    if len(xyz) == 0:
        raise DisplayError("the cloud has no finite point to show")
    origin = np.floor(np.median(xyz, axis=0))
    return DisplaySample(
        xyz=(xyz - origin).astype(np.float32),
        origin=origin.astype(np.float64),
        labels=np.asarray(labels, dtype=np.int32),
        rgb=None if rgb is None else np.asarray(rgb, dtype=np.uint8),
        total_points=int(total),
        instance_sizes=sizes,
    )


def sample_cloud(
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    labels: np.ndarray,
    budget: int = DISPLAY_POINTS,
    seed: int = 0,
) -> DisplaySample:
    """Return at most `budget` finite points of a labelled cloud, in random order.

    `labels` is aligned with `xyz` (-1 allowed); it is only read, never changed.
    """
    xyz = np.asarray(xyz)
    labels = np.asarray(labels).reshape(-1)
    if labels.shape[0] != xyz.shape[0]:
        raise DisplayError(f"{labels.shape[0]} labels for {xyz.shape[0]} points")
    if budget < 1:
        raise DisplayError(f"the display budget must be at least 1, got {budget}")
    finite = np.flatnonzero(np.isfinite(xyz).all(axis=1))
    rng = np.random.default_rng(seed)
    if finite.size > budget:
        chosen = finite[rng.choice(finite.size, size=budget, replace=False)]
    else:
        chosen = finite[rng.permutation(finite.size)]
    return _build(
        xyz[chosen],
        None if rgb is None else np.asarray(rgb)[chosen],
        labels[chosen],
        xyz.shape[0],
        instance_sizes(labels),
    )


class ChunkSampler:
    """Collect a display sample from a cloud seen chunk by chunk (`add`), then `sample`.

    `total` is the cloud's point count: each point is kept with probability
    1.02 * budget / total, and `sample` shuffles the kept points and cuts them to `budget`.
    Memory: the kept points only.
    """

    def __init__(self, total: int, budget: int = DISPLAY_POINTS, seed: int = 0) -> None:
        if budget < 1:
            raise DisplayError(f"the display budget must be at least 1, got {budget}")
        self.total, self.budget, self.seen = int(total), int(budget), 0
        self.rng = np.random.default_rng(seed)
        self.keep = min(1.0, 1.02 * budget / max(self.total, 1))
        self.has_rgb = True
        self.parts: list[tuple[np.ndarray, np.ndarray | None, np.ndarray]] = []

    def add(self, chunk: PointCloud, labels: np.ndarray) -> None:
        """Keep a random share of the chunk's finite points with their labels."""
        n = len(chunk)
        if len(labels) != n:
            raise DisplayError(f"{len(labels)} labels for a chunk of {n} points")
        self.seen += n
        if self.seen > self.total:
            raise DisplayError(f"the cloud has more points than the {self.total} expected")
        mask = chunk.finite_mask() & (self.rng.random(n) < self.keep)
        self.has_rgb = self.has_rgb and chunk.rgb is not None
        rgb = chunk.rgb[mask] if chunk.rgb is not None else None
        self.parts.append((chunk.xyz[mask], rgb, np.asarray(labels)[mask].astype(np.int32)))

    def sample(self, sizes: np.ndarray) -> DisplaySample:
        """Return the sample; `sizes` = points per instance 0..K-1 of the whole cloud."""
        if self.seen != self.total:
            raise DisplayError(f"saw {self.seen} points of the {self.total} expected")
        xyz = np.concatenate([p[0] for p in self.parts]) if self.parts else np.zeros((0, 3))
        labels = np.concatenate([p[2] for p in self.parts]) if self.parts else np.zeros(0)
        rgb = np.concatenate([p[1] for p in self.parts]) if self.has_rgb and self.parts else None
        order = self.rng.permutation(len(xyz))[: self.budget]
        return _build(
            xyz[order],
            None if rgb is None else rgb[order],
            labels[order],
            self.total,
            np.asarray(sizes, dtype=np.int64),
        )


def sample_chunks(
    chunks: Iterable[PointCloud],
    labels: np.ndarray,
    budget: int = DISPLAY_POINTS,
    seed: int = 0,
) -> DisplaySample:
    """Return at most `budget` random finite points of a cloud read chunk by chunk.

    `chunks` yields the cloud in order (`model.io.iter_point_chunks`), `labels` is aligned
    with the whole cloud (a memory map is fine); see ChunkSampler.
    """
    labels = np.asarray(labels).reshape(-1)
    sampler = ChunkSampler(len(labels), budget, seed)
    start = 0
    for chunk in chunks:
        if start + len(chunk) > len(labels):
            raise DisplayError(f"the cloud has more points than its {len(labels)} labels")
        sampler.add(chunk, labels[start : start + len(chunk)])
        start += len(chunk)
    if start != len(labels):
        raise DisplayError(f"the cloud has {start} points but {len(labels)} labels")
    return sampler.sample(instance_sizes(labels))


def encode_sample(sample: DisplaySample) -> bytes:
    """Return the sample in the binary layout of the module docstring."""
    n = len(sample)
    records = np.zeros(n, dtype=RECORD)
    records["xyz"] = sample.xyz
    records["label"] = sample.labels
    records["rgb"] = INPUT_GREY if sample.rgb is None else sample.rgb
    records["instance_rgb"] = instance_colors(sample.labels)
    sizes = np.asarray(sample.instance_sizes)
    if sizes.size and sizes.max() > np.iinfo(np.uint32).max:
        raise DisplayError("an instance has more points than a u32 counts")
    header = HEADER.pack(
        MAGIC,
        VERSION,
        n,
        FLAG_RGB if sample.rgb is not None else 0,
        sample.total_points,
        sizes.size,
        0,
        *(float(v) for v in sample.origin),
    )
    return header + sizes.astype("<u4").tobytes() + records.tobytes()


@dataclass(frozen=True)
class SampleHeader:
    """The fixed-size header of an encoded sample."""

    count: int
    has_rgb: bool
    total_points: int
    instances: int
    origin: tuple[float, float, float]

    @property
    def records_offset(self) -> int:
        """Return the byte offset of the first point record."""
        return HEADER_BYTES + 4 * self.instances

    def byte_length(self, count: int | None = None) -> int:
        """Return the bytes of an encoding with `count` points (default: all of them)."""
        return self.records_offset + RECORD_BYTES * (self.count if count is None else count)

    def pack(self, count: int | None = None) -> bytes:
        """Return this header with `count` points (default: unchanged) as bytes."""
        return HEADER.pack(
            MAGIC,
            VERSION,
            self.count if count is None else count,
            FLAG_RGB if self.has_rgb else 0,
            self.total_points,
            self.instances,
            0,
            *self.origin,
        )


def read_header(data: bytes) -> SampleHeader:
    """Return the header of an encoded sample; DisplayError when it is not one."""
    if len(data) < HEADER_BYTES:
        raise DisplayError("not a display sample: too short")
    magic, version, count, flags, total, instances, _, ox, oy, oz = HEADER.unpack_from(data)
    if magic != MAGIC or version != VERSION:
        raise DisplayError("not a display sample (bad magic or version)")
    return SampleHeader(
        int(count), bool(flags & FLAG_RGB), int(total), int(instances), (ox, oy, oz)
    )


def decode_sample(data: bytes) -> DisplaySample:
    """Return the DisplaySample encoded in `data` (what `encode_sample` wrote)."""
    header = read_header(data)
    if len(data) != header.byte_length():
        raise DisplayError(
            f"display sample of {header.count} points should be {header.byte_length()} bytes, "
            f"got {len(data)}"
        )
    sizes = np.frombuffer(data, dtype="<u4", count=header.instances, offset=HEADER_BYTES)
    records = np.frombuffer(data, dtype=RECORD, count=header.count, offset=header.records_offset)
    return DisplaySample(
        xyz=records["xyz"].copy(),
        origin=np.array(header.origin, dtype=np.float64),
        labels=records["label"].astype(np.int32),
        rgb=records["rgb"].copy() if header.has_rgb else None,
        total_points=header.total_points,
        instance_sizes=sizes.astype(np.int64),
    )
