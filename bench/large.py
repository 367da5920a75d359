"""Benchmark large scenes: tiling in-process, and whole jobs through the service API.

In-process (default): for every (tile size, overlap) it reports the wall time, the metrics
against ground truth and the agreement (ARI) with the untiled labels of the same method,
so the tiling defaults in model/large/tiling.py can be chosen from numbers:

    OMP_NUM_THREADS=1 .venv/bin/python bench/large.py --points 1000000 --workers 2 \\
        --tile-sizes 10 20 30 --overlaps 0.5 1 2 --json runs/bench-large.json

Through the API (`--api`): generated industrial scenes of each `--sizes` point count
(ground truth as the `gt` field) written as binary PLY and LAZ, each submitted to a fresh
`regiontx serve --workers N` for every N of `--serve-workers`; it reports the end-to-end
wall time (submit to final state, upload included), points per second, the peak resident
memory (VmHWM) of the API process and of each worker's pool process, and the ARI against
ground truth; `--ari-points` also runs that size untiled (REGIONTX_TILE_ABOVE_POINTS=0)
and tiled (threshold below it), and reports the ARI between the two labellings:

    nice -n 10 .venv/bin/python bench/large.py --api --sizes 2000000 8000000 \\
        --serve-workers 1 2 --ari-points 2000000 --json runs/bench-large-api.json

`--method` picks the method of the jobs (default region-growing) and `--tile-above` the
stack's REGIONTX_TILE_ABOVE_POINTS (default: the service's own).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sklearn.metrics import adjusted_rand_score

from model.data.synthetic import SCENE_KINDS, generate_scene
from model.eval.metrics import evaluate
from model.large.tiling import segment_large, segment_tiled
from model.methods import get_method, tile_method


def _agreement(a: np.ndarray, b: np.ndarray, rng: np.random.Generator) -> float:
    """ARI of two labellings on at most 500k random points (sklearn is O(n) but slow)."""
    pick = rng.choice(len(a), size=min(len(a), 500_000), replace=False)
    return float(adjusted_rand_score(a[pick], b[pick]))


def _row(
    name: str,
    labels: np.ndarray,
    gt: np.ndarray,
    seconds: float,
    ref: np.ndarray | None,
    rng: np.random.Generator,
) -> dict:
    """Return one table row: time, instance count, agreement with `ref`, metrics vs gt."""
    metrics = evaluate(labels, gt)
    return {
        "run": name,
        "seconds": round(seconds, 2),
        "instances": len(np.unique(labels)),
        "ari_vs_untiled": None if ref is None else round(_agreement(labels, ref, rng), 4),
        **{k: round(float(v), 4) for k, v in metrics.items()},
    }


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print a markdown table; returns the exit code."""
    if argv is None:
        argv = sys.argv[1:]
    if "--api" in argv:
        from bench.large_api import main as api_main

        return api_main([a for a in argv if a != "--api"])
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kind", choices=SCENE_KINDS, default="industrial")
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--method", default="region-growing")
    parser.add_argument("--voxel-size", type=float, default=0.1)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--tile-sizes", type=float, nargs="+", default=[10.0, 20.0, 30.0])
    parser.add_argument("--overlaps", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    parser.add_argument("--working-set", action="store_true", help="also run segment_large")
    parser.add_argument("--skip-untiled", action="store_true")
    parser.add_argument("--json", type=Path, default=None, help="write the rows here")
    args = parser.parse_args(argv)

    rng = np.random.default_rng(0)
    started = time.perf_counter()
    scene = generate_scene(args.kind, args.points, args.seed)
    print(
        f"generated {scene.name}: {len(scene):,} points, {scene.instances.max()} instances "
        f"in {time.perf_counter() - started:.1f} s",
        flush=True,
    )
    fn = get_method(args.method)
    rows: list[dict] = []
    ref = None
    if not args.skip_untiled:
        started = time.perf_counter()
        ref = fn(scene.xyz, scene.rgb, voxel_size=args.voxel_size).labels
        rows.append(_row("untiled", ref, scene.instances, time.perf_counter() - started, None, rng))
        print(rows[-1], flush=True)
    for tile_size in args.tile_sizes:
        for overlap in args.overlaps:
            started = time.perf_counter()
            result = segment_tiled(
                scene.xyz,
                scene.rgb,
                tile_method(args.method),
                tile_size=tile_size,
                overlap=overlap,
                workers=args.workers,
                voxel_size=args.voxel_size,
            )
            name = f"tiles {tile_size:g} m, overlap {overlap:g} m ({result.stats['tiles']} tiles)"
            rows.append(
                _row(name, result.labels, scene.instances, time.perf_counter() - started, ref, rng)
            )
            print(rows[-1], flush=True)
            if args.working_set:
                started = time.perf_counter()
                result = segment_large(
                    scene.xyz,
                    scene.rgb,
                    tile_method(args.method),
                    voxel_size=args.voxel_size,
                    tile_size=tile_size,
                    overlap=overlap,
                    workers=args.workers,
                )
                rows.append(
                    _row(
                        f"working set, {name}",
                        result.labels,
                        scene.instances,
                        time.perf_counter() - started,
                        ref,
                        rng,
                    )
                )
                print(rows[-1], flush=True)

    keys = [
        "run",
        "seconds",
        "instances",
        "ari_vs_untiled",
        "ari",
        "ami",
        "miou",
        "precision",
        "recall",
    ]
    print("\n| " + " | ".join(keys) + " |\n|" + "---|" * len(keys))
    for row in rows:
        print("| " + " | ".join(str(row[k]) for k in keys) + " |")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps({"args": vars(args) | {"json": str(args.json)}, "rows": rows}, indent=2)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
