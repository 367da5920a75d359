"""Benchmark: per-instance geometry (model.results.instances) of 10,000 instances over many points.

Run: `OMP_NUM_THREADS=1 .venv/bin/python -m bench.instances [--points N] [--instances K]`.
Generates K random objects (planes, pipes, closed boxes; random size and orientation) in a
site at UTM coordinates, the points split unevenly among them, then times `instance_table`
(three chunked passes), the three file writers, and reports peak memory and how many
instances got the shape class of the primitive they were drawn from. Prints the markdown
rows of docs/benchmarks.md, section "Instances".
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from model.io import PointCloud, write_point_cloud
from model.results.instances import (
    SHAPES,
    instance_table,
    instance_table_from_file,
    write_instances,
)

UTM = np.array([500_000.0, 4_100_000.0, 200.0])
KINDS = ("planar", "linear", "compact")


def random_rotations(rng: np.random.Generator, k: int) -> np.ndarray:
    """Return (k,3,3) uniformly random rotation matrices (QR of Gaussian matrices)."""
    q, r = np.linalg.qr(rng.normal(size=(k, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[np.linalg.det(q) < 0, :, 0] *= -1
    return q


def generated_site(
    n_points: int, n_instances: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return xyz (N,3), labels (N,) int32, rgb (N,3) uint8 and each instance's kind index.

    Planes are 0.5-5 m patches 1 cm thick, pipes 1-6 m long and 2-15 cm across, boxes
    0.3-2 m closed box surfaces; each gets a random rotation and a place in a 1 km site.
    """
    rng = np.random.default_rng(seed)
    kinds = rng.integers(0, 3, n_instances)
    share = rng.gamma(2.0, size=n_instances)
    counts = np.maximum(rng.multinomial(n_points - 20 * n_instances, share / share.sum()), 0) + 20
    labels = np.repeat(np.arange(n_instances, dtype=np.int32), counts)
    kind = kinds[labels]
    size = np.empty((n_instances, 3))
    plane, pipe, box = kinds == 0, kinds == 1, kinds == 2
    size[plane] = np.c_[rng.uniform(0.5, 5, (plane.sum(), 2)), np.full(plane.sum(), 0.01)]
    across = rng.uniform(0.02, 0.15, pipe.sum())
    size[pipe] = np.c_[rng.uniform(1, 6, pipe.sum()), across, across]
    size[box] = rng.uniform(0.3, 2.0, (box.sum(), 3))
    local = rng.uniform(-0.5, 0.5, (labels.size, 3))
    theta = rng.uniform(0, 2 * np.pi, labels.size)
    is_pipe = kind == 1
    local[is_pipe, 1] = 0.5 * np.cos(theta[is_pipe])
    local[is_pipe, 2] = 0.5 * np.sin(theta[is_pipe])
    is_box = np.flatnonzero(kind == 2)
    face = rng.integers(0, 3, is_box.size)
    local[is_box, face] = rng.choice([-0.5, 0.5], is_box.size)
    local *= size[labels]
    rotation = random_rotations(rng, n_instances)
    centre = rng.uniform([0, 0, 0], [1000, 1000, 30], (n_instances, 3))
    xyz = np.einsum("nij,nj->ni", rotation[labels], local) + centre[labels] + UTM
    rgb = rng.integers(0, 256, (n_instances, 3), dtype=np.uint8)[labels]
    order = rng.permutation(labels.size)  # a scan's points are not grouped by instance
    return xyz[order], labels[order], rgb[order], kinds


def main() -> None:
    """Generate the site, time the geometry and the writers, print the table rows."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=30_000_000)
    parser.add_argument("--instances", type=int, default=10_000)
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument(
        "--file", action="store_true", help="also time instance_table_from_file on a PLY"
    )
    args = parser.parse_args()
    started = time.perf_counter()
    xyz, labels, rgb, kinds = generated_site(args.points, args.instances)
    generated_s = time.perf_counter() - started
    times = []
    tracemalloc.start()  # numpy reports its buffers: the computation's own peak
    for _ in range(args.repeat):
        started = time.perf_counter()
        table = instance_table(xyz, labels, rgb)
        times.append(time.perf_counter() - started)
    extra_gb = tracemalloc.get_traced_memory()[1] / 1e9
    tracemalloc.stop()
    file_s = None
    if args.file:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "site.ply"
            write_point_cloud(path, PointCloud(xyz, rgb), None)
            started = time.perf_counter()
            from_file = instance_table_from_file(path, labels)
            file_s = time.perf_counter() - started
            assert np.array_equal(from_file.points, table.points)
    writes = {}
    with tempfile.TemporaryDirectory() as tmp:
        for fmt in ("json", "geojson", "csv"):
            started = time.perf_counter()
            write_instances(Path(tmp) / f"instances.{fmt}", table)
            writes[fmt] = (time.perf_counter() - started, (Path(tmp) / f"instances.{fmt}").stat())
    peak_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    right = float(np.mean(np.array(SHAPES)[table.shape] == np.array(KINDS)[kinds]))
    print(
        f"{len(xyz):,} points, {len(table):,} instances (generated in {generated_s:.1f} s); "
        f"{os.cpu_count()} CPUs ({platform.processor() or platform.machine()}), "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    print(
        "\n| points | instances | instance_table s | its own peak GB | from PLY file s "
        "| json s / MB | geojson s / MB | csv s / MB | process peak RSS GB | shape = primitive |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    files = " | ".join(f"{s:.2f} / {st.st_size / 1e6:.1f}" for s, st in writes.values())
    from_ply = "-" if file_s is None else f"{file_s:.1f}"
    print(
        f"| {len(xyz):,} | {len(table):,} | {statistics.median(times):.2f} | {extra_gb:.2f} "
        f"| {from_ply} | {files} | {peak_gb:.2f} | {100 * right:.1f} % |"
    )


if __name__ == "__main__":
    main()
