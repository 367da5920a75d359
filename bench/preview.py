"""Benchmark the pictures a job gets when it finishes (worker.previews): the display sample,
its encoding and the two preview PNGs, on generated rooms of each size:

    OMP_NUM_THREADS=1 .venv/bin/python bench/preview.py --sizes 2500 50000 1000000 5000000

The labels are the rooms' ground truth (0..K-1); one line of JSON per size with seconds per
step, the display sample's points and bytes, and the PNG bytes of each view.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.data.synthetic import generate_scene
from model.results.display import encode_sample, sample_cloud
from model.results.preview import VIEWS, render_preview


def measure(points: int, seed: int) -> dict:
    """Return the timings and sizes of the pictures of a generated room of `points` points."""
    scene = generate_scene("room", points, seed=seed)
    labels = (scene.instances - 1).astype(np.int32)
    row: dict = {"points": points}
    started = time.perf_counter()
    sample = sample_cloud(scene.xyz, scene.rgb, labels)
    row["sample_s"] = round(time.perf_counter() - started, 3)
    started = time.perf_counter()
    data = encode_sample(sample)
    row["encode_s"] = round(time.perf_counter() - started, 3)
    row["display_points"], row["display_bytes"] = len(sample), len(data)
    for view in VIEWS:
        started = time.perf_counter()
        png = render_preview(sample, view)
        row[f"{view}_s"] = round(time.perf_counter() - started, 3)
        row[f"{view}_png_bytes"] = len(png)
    row["total_s"] = round(row["sample_s"] + row["encode_s"] + sum(row[f"{v}_s"] for v in VIEWS), 3)
    return row


def main() -> int:
    """Print one JSON line per size; returns 0."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[2500, 50_000, 1_000_000])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    for points in args.sizes:
        print(json.dumps(measure(points, args.seed)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
