"""Benchmark model.eval.metrics.evaluate on large labellings, optionally against scikit-learn.

Ground truth: `--points` points in `--instances` instances whose sizes follow a log-normal
law (sigma 1.5: a few walls and floors of tens of thousands of points, many objects of a few
hundred), plus 5% unannotated points. Prediction: every instance is kept, split in two or
merged with the next one at random, and `--noise` of the points get a random segment
label; 1% are -1 (unprocessed). Reports the seconds of `evaluate` (median of `--repeats`),
the table size, and with `--sklearn` the seconds of scikit-learn's ARI + AMI + NMI on the
same annotated points and the largest difference of the three scores:

    OMP_NUM_THREADS=1 .venv/bin/python bench/metrics.py --points 2000000 --instances 2000 \\
        --sklearn
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.eval.metrics import contingency, evaluate


def synthetic_labels(
    points: int, instances: int, noise: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Return (pred, gt) int64 (points,) labellings as the module docstring describes."""
    rng = np.random.default_rng(seed)
    weights = rng.lognormal(0.0, 1.5, size=instances)
    gt = rng.choice(np.arange(1, instances + 1), size=points, p=weights / weights.sum())
    gt[rng.random(points) < 0.05] = 0
    fate = rng.integers(0, 3, size=instances + 1)  # 0 keep, 1 split, 2 merge with next
    pred = gt.copy()
    split = (fate[gt] == 1) & (rng.random(points) < 0.5)
    pred[split] += instances + 1
    merge = fate[gt] == 2
    pred[merge] = np.minimum(gt[merge] + 1, instances)
    noisy = rng.random(points) < noise
    pred[noisy] = rng.integers(0, 2 * instances, size=int(noisy.sum()))
    pred[rng.random(points) < 0.01] = -1
    return pred, gt


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print a markdown row (and JSON with --json); returns the exit code."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=2_000_000)
    parser.add_argument("--instances", type=int, default=2_000)
    parser.add_argument("--noise", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sklearn", action="store_true", help="also time scikit-learn")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    pred, gt = synthetic_labels(args.points, args.instances, args.noise, args.seed)
    keep = gt != 0
    table = contingency(pred[keep], gt[keep])
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        metrics = evaluate(pred, gt)
        times.append(time.perf_counter() - start)
    row = {
        "points": args.points,
        "annotated": int(keep.sum()),
        "instances_true": len(table.gt_ids),
        "segments_pred": len(table.pred_ids),
        "cells": len(table.counts),
        "distinct_sizes": [len(np.unique(table.gt_sizes)), len(np.unique(table.pred_sizes))],
        "seconds": round(statistics.median(times), 3),
        **{k: round(float(v), 6) for k, v in metrics.items() if k in ("ari", "ami", "nmi")},
        "machine": f"{platform.node()} ({platform.processor() or platform.machine()})",
    }
    if args.sklearn:
        from sklearn.metrics import (
            adjusted_mutual_info_score,
            adjusted_rand_score,
            normalized_mutual_info_score,
        )

        start = time.perf_counter()
        ref = {
            "ari": adjusted_rand_score(gt[keep], pred[keep]),
            "ami": adjusted_mutual_info_score(gt[keep], pred[keep]),
            "nmi": normalized_mutual_info_score(gt[keep], pred[keep]),
        }
        row["sklearn_seconds"] = round(time.perf_counter() - start, 2)
        row["max_abs_difference"] = float(max(abs(metrics[k] - v) for k, v in ref.items()))
    print(json.dumps(row))
    print(
        f"| {row['points']:,} | {row['instances_true']:,} | {row['segments_pred']:,} "
        f"| {row['cells']:,} | {row['seconds']:.2f} | {row.get('sklearn_seconds', '-')} "
        f"| {row.get('max_abs_difference', '-')} |"
    )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(row, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
