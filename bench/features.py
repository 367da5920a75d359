"""Benchmark: voxel equalization + 13-D features of a 1M-point scene (target: <= 5 s).

Run: `OMP_NUM_THREADS=1 .venv/bin/python -m bench.features [--points N] [--repeat R]`.
Prints a markdown table (docs/benchmarks.md, section "Features") with the median time of
`compute_features` (voxelize + block PCA + feature assembly) per voxel size.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np

from model.data.synthetic import generate_scene
from model.geometry.features import auto_voxel_size, compute_features


def time_features(xyz: np.ndarray, rgb: np.ndarray | None, voxel: float, repeat: int) -> tuple:
    """Return (median seconds, working points) of compute_features over `repeat` runs."""
    times, working = [], 0
    for _ in range(repeat):
        started = time.perf_counter()
        features, _ = compute_features(xyz, rgb, voxel)
        times.append(time.perf_counter() - started)
        working = len(features)
    return statistics.median(times), working


def main() -> None:
    """Generate the scene, time the features at several voxel sizes, print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    scene = generate_scene("room", args.points, seed=0)
    auto = auto_voxel_size(scene.xyz)
    extent = scene.xyz.max(axis=0) - scene.xyz.min(axis=0)
    print(
        f"scene: synthetic room, {len(scene):,} points, extent "
        f"{' x '.join(f'{e:.1f}' for e in extent)} m; {os.cpu_count()} CPUs "
        f"({platform.processor() or platform.machine()}), "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}"
    )
    print(f"\n| voxel (m) | working points | seconds (median of {args.repeat}) |")
    print("|---|---|---|")
    for voxel in sorted({0.1, 0.05, 0.02, auto}, reverse=True):
        seconds, working = time_features(scene.xyz, scene.rgb, voxel, args.repeat)
        label = f"{voxel:g}" + (" (auto)" if voxel == auto else "")
        print(f"| {label} | {working:,} | {seconds:.2f} |")


if __name__ == "__main__":
    main()
