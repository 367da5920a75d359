"""Reading training shards (written by `regiontx simulate`) in shuffled batches.

A shard directory holds `shard-XXXXX.npz` files (`inliers` (S,Ni,13) float16, `neighbours`
(S,Nn,13) float16, `remove` (S,Ni) uint8, `add` (S,Nn) uint8) and a `meta.json`. Sample
counts are read from the npy headers inside each zip, so opening a directory costs nothing.
A directory that fits the cache budget is loaded once and shuffled globally; a larger one is
streamed a few shards at a time, shuffled within that buffer. No torch here.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FEATURES = 13
ARRAYS = ("inliers", "neighbours", "remove", "add")


class ShardError(ValueError):
    """A shard directory or file that cannot be used for training; the message says why."""


@dataclass
class Batch:
    """One batch of samples as numpy arrays (features float16, labels uint8)."""

    inliers: np.ndarray
    neighbours: np.ndarray
    remove: np.ndarray
    add: np.ndarray

    def __len__(self) -> int:
        return len(self.remove)


def _npz_shapes(path: Path) -> dict[str, tuple[int, ...]]:
    """Return the shape of each required array in an npz, read from headers only."""
    shapes: dict[str, tuple[int, ...]] = {}
    try:
        with zipfile.ZipFile(path) as zf:
            for name in ARRAYS:
                with zf.open(f"{name}.npy") as fh:
                    version = np.lib.format.read_magic(fh)
                    read_header = (
                        np.lib.format.read_array_header_1_0
                        if version == (1, 0)
                        else np.lib.format.read_array_header_2_0
                    )
                    shape, _, _ = read_header(fh)
                    shapes[name] = tuple(shape)
    except KeyError as exc:
        raise ShardError(
            f"{path}: missing array {exc}; a shard needs {', '.join(ARRAYS)}"
        ) from None
    except (zipfile.BadZipFile, ValueError, OSError) as exc:
        raise ShardError(f"{path}: not a readable shard ({exc})") from None
    return shapes


@dataclass
class ShardSet:
    """The shards of one directory with their sample counts and the directory meta."""

    directory: Path
    files: list[Path]
    counts: list[int]
    inlier_points: int
    neighbour_points: int
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def samples(self) -> int:
        """Return the total number of samples."""
        return int(sum(self.counts))

    @property
    def nbytes(self) -> int:
        """Return the bytes all samples take in memory (float16 features, uint8 labels)."""
        per_sample = (self.inlier_points + self.neighbour_points) * (2 * FEATURES + 1)
        return self.samples * per_sample

    def load(self, index: int) -> Batch:
        """Return every sample of shard `index`, checked against the directory's sizes."""
        path = self.files[index]
        try:
            with np.load(path) as data:
                arrays = {name: data[name] for name in ARRAYS}
        except (zipfile.BadZipFile, ValueError, OSError, KeyError, EOFError) as exc:
            raise ShardError(f"{path}: not a readable shard ({exc})") from None
        batch = Batch(
            inliers=arrays["inliers"].astype(np.float16, copy=False),
            neighbours=arrays["neighbours"].astype(np.float16, copy=False),
            remove=arrays["remove"].astype(np.uint8, copy=False),
            add=arrays["add"].astype(np.uint8, copy=False),
        )
        for name in ("inliers", "neighbours"):
            if not np.isfinite(getattr(batch, name)).all():
                raise ShardError(f"{path}: {name} holds non-finite values")
        return batch


def open_shards(directory: str | Path) -> ShardSet:
    """Return the ShardSet of a directory; ShardError when it is absent, empty or inconsistent."""
    directory = Path(directory)
    if not directory.is_dir():
        raise ShardError(f"shard directory not found: {directory}")
    files = sorted(directory.glob("shard-*.npz"))
    if not files:
        raise ShardError(f"{directory} holds no shard-*.npz files (run `regiontx simulate` first)")
    meta: dict[str, Any] = {}
    meta_path = directory / "meta.json"
    if meta_path.exists():
        try:
            meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as exc:
            raise ShardError(f"{meta_path}: not valid JSON ({exc})") from None
    counts: list[int] = []
    sizes: tuple[int, int] | None = None
    for path in files:
        shapes = _npz_shapes(path)
        s, ni, f_in = shapes["inliers"]
        s2, nn_, f_nb = shapes["neighbours"]
        if f_in != FEATURES or f_nb != FEATURES:
            raise ShardError(f"{path}: features have {f_in}/{f_nb} columns, expected {FEATURES}")
        if not s == s2 == shapes["remove"][0] == shapes["add"][0]:
            raise ShardError(f"{path}: arrays disagree on the number of samples")
        if shapes["remove"] != (s, ni) or shapes["add"] != (s, nn_):
            raise ShardError(f"{path}: label arrays do not match the point sets")
        if sizes is None:
            sizes = (ni, nn_)
        elif sizes != (ni, nn_):
            raise ShardError(f"{path}: set sizes {ni}+{nn_} differ from {sizes[0]}+{sizes[1]}")
        counts.append(s)
    assert sizes is not None
    for key, value in (("inlier_points", sizes[0]), ("neighbour_points", sizes[1])):
        if key in meta and int(meta[key]) != value:
            raise ShardError(f"{meta_path}: {key}={meta[key]} but the shards hold {value}")
    if sum(counts) == 0:
        raise ShardError(f"{directory}: the shards hold no samples")
    return ShardSet(directory, files, counts, sizes[0], sizes[1], meta)


def open_shard_dirs(directories: list[str | Path]) -> ShardSet:
    """Return one ShardSet over several shard directories of the same set sizes."""
    if not directories:
        raise ShardError("no shard directory given")
    sets = [open_shards(d) for d in directories]
    first = sets[0]
    if len(sets) == 1:
        return first
    for other in sets[1:]:
        if (other.inlier_points, other.neighbour_points) != (
            first.inlier_points,
            first.neighbour_points,
        ):
            raise ShardError(
                f"{other.directory} holds {other.inlier_points}+{other.neighbour_points}-point "
                f"sets, {first.directory} {first.inlier_points}+{first.neighbour_points}"
            )
    meta = {
        **first.meta,
        "sources": [src for s in sets for src in s.meta.get("sources", [])],
        "directories": [str(s.directory) for s in sets],
        "samples": sum(s.samples for s in sets),
    }
    return ShardSet(
        first.directory,
        [f for s in sets for f in s.files],
        [c for s in sets for c in s.counts],
        first.inlier_points,
        first.neighbour_points,
        meta,
    )


def _concat(batches: list[Batch]) -> Batch:
    return Batch(*(np.concatenate([getattr(b, n) for b in batches]) for n in ARRAYS))


def _take(batch: Batch, index: np.ndarray) -> Batch:
    return Batch(*(getattr(batch, n)[index] for n in ARRAYS))


class SampleSource:
    """Shuffled batches over a ShardSet, cached in RAM when it fits `cache_bytes`."""

    def __init__(self, shards: ShardSet, cache_bytes: int = 4 << 30, buffer_shards: int = 8):
        self.shards = shards
        self.buffer_shards = max(1, buffer_shards)
        self.cached: Batch | None = None
        if shards.nbytes <= cache_bytes:
            self.cached = _concat([shards.load(i) for i in range(len(shards.files))])

    def batches(
        self, batch_size: int, rng: np.random.Generator | None, limit: int = 0
    ) -> Iterator[Batch]:
        """Yield batches of at most `batch_size` samples, at most `limit` samples in all
        (0 = all). Shuffled with `rng`; when rng is None, in file order (cached: an evenly
        spaced subset of `limit` samples)."""
        total = self.shards.samples if limit <= 0 else min(limit, self.shards.samples)
        if self.cached is not None:
            n = len(self.cached)
            if rng is not None:
                order = rng.permutation(n)[:total]
            else:  # unshuffled: an evenly spread subset when limited, so it covers every shard
                order = np.linspace(0, n - 1, total).round().astype(np.int64)
            for start in range(0, total, batch_size):
                yield _take(self.cached, order[start : start + batch_size])
            return
        yield from self._streamed(batch_size, rng, total)

    def _streamed(
        self, batch_size: int, rng: np.random.Generator | None, total: int
    ) -> Iterator[Batch]:
        n_files = len(self.shards.files)
        file_order = rng.permutation(n_files) if rng is not None else np.arange(n_files)
        sent = 0
        for start in range(0, n_files, self.buffer_shards):
            buffer = _concat(
                [self.shards.load(i) for i in file_order[start : start + self.buffer_shards]]
            )
            order = rng.permutation(len(buffer)) if rng is not None else np.arange(len(buffer))
            for b_start in range(0, len(order), batch_size):
                take = min(batch_size, total - sent, len(order) - b_start)
                if take <= 0:
                    return
                yield _take(buffer, order[b_start : b_start + take])
                sent += take
