"""Where a learned-method run's time goes: features, units, network, inputs, bookkeeping.

Every scene runs `--repeats` times through `model.methods.segment_cloud` in this process
(the weights are loaded once, before the first timed run), with timers wrapped around the
functions `model.growth.grow` calls, and `region-growing` runs on the same scene in between, so
the ratio compares runs of the same minute. Per scene it prints the median seconds of:

- features: `compute_features` (voxel equalization, normals, the 13-D features);
- units: `surface_units` (region-growing segments and smooth surfaces);
- network: `NetworkPolicy.__call__` (tensors in, forward pass, sigmoid, arrays out);
- inputs: `normalized_batch` and `sample_fixed` (the network's input sets);
- growth bookkeeping: the rest of `grow` (neighbour sets, decisions, claims, seeds);
- snaps: `merge_small_regions`, `snap_to_units`, `follow_surfaces`, `join_detached_pieces`;
- rest: the rest of `segment_with_network` (options, propagation to every point) and of
  `segment_cloud` around it;

plus the network calls, evaluations and ms per call, and the labels' ARI. The timers cost
a few microseconds a call (thousands of calls per run).

    OMP_NUM_THREADS=1 .venv/bin/python bench/profile_growth.py --scenes scannet-val \\
        --repeats 5 --json runs/profile_growth.json
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench.grow import expand_scenes, load_bench_scene  # noqa: E402

GROW_FUNCTIONS = {
    "compute_features": "features",
    "surface_units": "units",
    "normalized_batch": "inputs",
    "sample_fixed": "inputs",
    "merge_small_regions": "snaps",
    "snap_to_units": "snaps",
    "follow_surfaces": "snaps",
    "join_detached_pieces": "snaps",
}
PARTS = ("features", "units", "network", "inputs", "growth bookkeeping", "snaps", "rest")


class Timers:
    """Seconds per part, counting only the outermost timed call (no double counting)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.depth = 0

    def wrap(self, fn: Callable, part: str) -> Callable:
        """Return `fn` timed into `part` when no other timed call encloses it."""

        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            if self.depth:
                return fn(*args, **kwargs)
            self.depth += 1
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[part] += time.perf_counter() - start
                self.depth -= 1

        return timed

    def wrap_total(self, fn: Callable, part: str) -> Callable:
        """Return `fn` timed into `part` whatever encloses it (for whole phases)."""

        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[part] += time.perf_counter() - start

        return timed


def install(timers: Timers) -> None:
    """Wrap the functions model.growth.grow calls (module globals and NetworkPolicy.__call__)."""
    import model.growth.grow as grow

    for name, part in GROW_FUNCTIONS.items():
        setattr(grow, name, timers.wrap(getattr(grow, name), part))
    grow.NetworkPolicy.__call__ = timers.wrap(grow.NetworkPolicy.__call__, "network")
    grow.grow = timers.wrap_total(grow.grow, "grow (all)")


def profile_scene(name: str, repeats: int, options: dict) -> dict:
    """Return the median seconds per part (and counts) of `repeats` runs on scene `name`."""
    import numpy as np

    from model.eval.metrics import evaluate
    from model.io import PointCloud
    from model.methods import segment_cloud

    scene = load_bench_scene(name)
    cloud = PointCloud(xyz=scene.xyz, rgb=scene.rgb)
    segment_cloud(cloud, "region-transformer", **options)  # weights and caches, untimed
    rows, baseline = [], []
    for _ in range(repeats):
        timers = Timers()
        install(timers)
        try:
            start = time.perf_counter()
            result = segment_cloud(cloud, "region-transformer", **options)
            wall = time.perf_counter() - start
        finally:
            _uninstall()
        s = timers.seconds
        # inputs and the network are called inside grow (and inside the merge pass, if on)
        bookkeeping = s["grow (all)"] - s["network"] - s["inputs"]
        rest = wall - s["features"] - s["units"] - s["grow (all)"] - s["snaps"]
        rows.append(
            {
                "seconds": wall,
                "features": s["features"],
                "units": s["units"],
                "network": s["network"],
                "inputs": s["inputs"],
                "growth bookkeeping": bookkeeping,
                "snaps": s["snaps"],
                "rest": rest,
                "network_calls": result.stats["network_calls"],
                "evaluations": result.stats["evaluations"],
                "ari": evaluate(result.labels, scene.instances)["ari"],
                "threads": result.stats.get("threads", {}),
            }
        )
        start = time.perf_counter()
        segment_cloud(cloud, "region-growing")
        baseline.append(time.perf_counter() - start)
    keys = [k for k in rows[0] if k not in ("network_calls", "evaluations", "ari", "threads")]
    med = {k: round(statistics.median(r[k] for r in rows), 3) for k in keys}
    calls = rows[0]["network_calls"]
    same = all(r["network_calls"] == calls for r in rows)
    return {
        "scene": name,
        "points": len(scene.xyz),
        "runs": repeats,
        **med,
        "all_seconds": [round(r["seconds"], 3) for r in rows],
        "network_calls": calls if same else [r["network_calls"] for r in rows],
        "evaluations": rows[0]["evaluations"],
        "ms_per_call": round(1000 * med["network"] / max(calls, 1), 1) if same else None,
        "ari": round(float(np.median([r["ari"] for r in rows])), 4),
        "threads": [r["threads"] for r in rows],  # network calls per torch thread count
        "region_growing_seconds": round(statistics.median(baseline), 3),
        "ratio": round(med["seconds"] / statistics.median(baseline), 1),
    }


_ORIGINALS: dict[str, Any] = {}


def _remember() -> None:
    """Keep the unwrapped functions so each run starts from clean timers."""
    import model.growth.grow as grow

    for name in (*GROW_FUNCTIONS, "grow"):
        _ORIGINALS[name] = getattr(grow, name)
    _ORIGINALS["__call__"] = grow.NetworkPolicy.__call__


def _uninstall() -> None:
    """Put the unwrapped functions back."""
    import model.growth.grow as grow

    for name, fn in _ORIGINALS.items():
        if name == "__call__":
            grow.NetworkPolicy.__call__ = fn
        else:
            setattr(grow, name, fn)


def main(argv: list[str] | None = None) -> int:
    """Profile every scene, print one JSON line each and a markdown table; returns 0."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default="scannet-val")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads set before the runs; without --option threads=N the growth's "
        "ThreadTuner then picks per network call",
    )
    parser.add_argument("--option", action="append", default=[], help="KEY=VALUE (JSON)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    options: dict[str, Any] = {"device": "cpu"}
    for item in args.option:
        key, _, value = item.partition("=")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    _remember()
    out = []
    for name in expand_scenes(args.scenes):
        row = profile_scene(name, args.repeats, options)
        print(json.dumps(row), flush=True)
        out.append(row)
    print(
        "| scene | seconds | " + " | ".join(PARTS) + " | calls | ms/call | threads (calls, "
        "last run) | RG s | ratio |"
    )
    print("|---|" + "---|" * (len(PARTS) + 6))
    for r in out:
        parts = " | ".join(f"{r[p]:.3f}" for p in PARTS)
        threads = ", ".join(f"{t}: {n}" for t, n in r["threads"][-1].items())
        print(
            f"| {r['scene']} | {r['seconds']:.3f} | {parts} | {r['network_calls']} "
            f"| {r['ms_per_call']} | {threads} | {r['region_growing_seconds']:.3f} | {r['ratio']} |"
        )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
