"""One generated scene, a learned method, several tile carries: the ARI of each, and why.

For every `--carries` value (a `tile_carry` fraction, or `default`) the scene is segmented
in-process through `model.methods.segment_cloud` (the method's own tiles, `--workers` at a
time) and scored against its ground truth; `--explain N` also prints, for the N largest
predicted regions, the true instances they hold (share of each instance's points), so a
swing in ARI can be traced to the merge behind it:

    .venv/bin/python bench/carry.py --points 2000000 8000000 --carries 1,0.5,0.2 --explain 3

Runs share the machine's cores; seconds are wall time of the segmentation alone.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.data.synthetic import SCENE_KINDS, generate_scene
from model.eval.metrics import evaluate
from model.io.cloud import PointCloud
from model.methods import Tiling, segment_cloud


def largest_regions(pred: np.ndarray, truth: np.ndarray, count: int) -> list[dict]:
    """Return the `count` largest predicted regions, each with its points and its four
    largest true instances as (instance, points, share of that instance's points)."""
    sizes = np.bincount(truth)
    labels, points = np.unique(pred, return_counts=True)
    rows = []
    for label in labels[np.argsort(-points, kind="stable")][:count]:
        held, held_points = np.unique(truth[pred == label], return_counts=True)
        top = np.argsort(-held_points, kind="stable")[:4]
        rows.append(
            {
                "region": int(label),
                "points": int(held_points.sum()),
                "instances": [
                    (int(held[i]), int(held_points[i]), round(held_points[i] / sizes[held[i]], 3))
                    for i in top
                ],
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print one line per (size, carry); returns the exit code."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kind", choices=SCENE_KINDS, default="industrial")
    parser.add_argument("--points", type=int, nargs="+", default=[2_000_000])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--method", default="region-transformer")
    parser.add_argument("--carries", default="1,0.5,0.2", help="comma-separated; 'default'")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--explain", type=int, default=0, help="largest regions to describe")
    parser.add_argument("--json", type=Path, default=None, help="write the rows here")
    args = parser.parse_args(argv)

    rows = []
    for points in args.points:
        scene = generate_scene(args.kind, points, args.seed)
        cloud = PointCloud(xyz=scene.xyz, rgb=scene.rgb)
        for carry in args.carries.split(","):
            options = {} if carry == "default" else {"tile_carry": float(carry)}
            started = time.perf_counter()
            result = segment_cloud(
                cloud, args.method, tiling=Tiling(workers=args.workers), **options
            )
            seconds = time.perf_counter() - started
            metrics = evaluate(result.labels, scene.instances)
            row = {
                "scene": scene.name,
                "points": points,
                "carry": carry,
                "ari": round(metrics["ari"], 4),
                "miou": round(metrics["miou"], 4),
                "seconds": round(seconds, 1),
                "largest": largest_regions(result.labels, scene.instances, args.explain),
            }
            rows.append(row)
            print(
                f"{scene.name} {points:,} points, carry {carry}: ARI {row['ari']}, "
                f"mIoU {row['miou']}, {row['seconds']} s",
                flush=True,
            )
            for region in row["largest"]:
                print(
                    f"  region {region['region']}: {region['points']:,} points, "
                    f"(instance, points, share) {region['instances']}",
                    flush=True,
                )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
