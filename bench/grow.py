"""Benchmark growth inference: reference loop, batched growth at several K, and baselines.

Every (scene, configuration) runs in a fresh subprocess, so its peak memory (ru_maxrss) is
its own and one run's caches do not help the next. Per run: seconds (features + growth +
propagation, as `segment_cloud` reports them), network calls, growth steps, region-steps
evaluated, regions, instances, ARI against ground truth, peak memory.

    .venv/bin/python bench/grow.py --scenes scannet-val,synthetic-industrial-1000000 \
        --configs reference,batched:1,batched:8,batched:32,region-growing --out runs/bench_grow.json

Scene names: `scannet-val` (scene0005_00, scene0005_01), `scannet:<scene>`,
`mosd:<scene>`, `synthetic-room-<points>` / `synthetic-industrial-<points>` (seed 0).
Configurations: `reference`, `batched:<K>`, any registered method name (e.g.
`region-growing`); `+key=value` appends an option (`batched:8+voxel_size=0.15`).
`--arch oracle` grows with ground-truth decisions instead of a network (each region's
target is its inliers' majority instance): the ceiling of the growth loop itself.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def expand_scenes(spec: str) -> list[str]:
    """Return the scene names a comma-separated spec names (`scannet-val` expands)."""
    out: list[str] = []
    for item in (s.strip() for s in spec.split(",") if s.strip()):
        if item == "scannet-val":
            out += ["scannet:scene0005_00", "scannet:scene0005_01"]
        else:
            out.append(item)
    return out


def load_bench_scene(name: str):
    """Return the Scene a bench scene name refers to."""
    if name.startswith("synthetic-"):
        from model.data.synthetic import generate_scene

        kind, points = name[len("synthetic-") :].rsplit("-", 1)
        return generate_scene(kind, int(points), seed=0)
    from model.data import datasets

    dataset, scene = name.split(":", 1)
    return datasets.load_scene(dataset, datasets.shared_data_dir(dataset), scene)


def parse_config(config: str) -> tuple[str, dict]:
    """Return (method name, options) of a configuration string."""
    head, *extras = config.split("+")
    options: dict = {}
    if head == "reference":
        method, options["reference"] = "region-transformer", True
    elif head.startswith("batched:"):
        method, options["batch_regions"] = "region-transformer", int(head.split(":", 1)[1])
    else:
        method = head
    for extra in extras:
        key, value = extra.split("=", 1)
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value  # a plain word such as "none" or "smoothness"
    return method, options


def oracle_policy(xyz, instances, voxel_size: float):
    """Return a growth policy answering from ground truth on the working set of `xyz` at
    `voxel_size` (every voxel takes its points' majority instance)."""
    from model.geometry.features import voxelize
    from model.methods import own_frame
    from model.training.onpolicy import row_majority, voxel_majority

    vox = voxelize(own_frame(xyz), voxel_size)  # the grid the methods grow on
    truth = voxel_majority(vox.inverse, instances, len(vox))

    def policy(inliers, neighbours, inlier_index, neighbour_index):
        g_in, g_nb = truth[inlier_index], truth[neighbour_index]
        target = row_majority(g_in)
        remove = (g_in != target[:, None]).astype("float32")
        add = (g_nb == target[:, None]).astype("float32")
        return remove, add

    return policy


def run_one(scene_name: str, config: str, common: dict) -> dict:
    """Run one configuration on one scene in this process; returns its measurements."""
    import numpy as np
    import torch

    from model.eval.metrics import evaluate
    from model.io import PointCloud
    from model.methods import segment_cloud

    torch.set_num_threads(int(common.get("threads") or torch.get_num_threads()))
    scene = load_bench_scene(scene_name)
    method, options = parse_config(config)
    if method in ("region-transformer", "lrgnet"):
        options.setdefault("device", common.get("device", "cpu"))
        if common.get("weights"):
            options.setdefault("weights", common["weights"])
        method = common.get("arch", method) if method == "region-transformer" else method
        if method == "oracle":
            from model.geometry.features import auto_voxel_size
            from model.growth.grow import LEARNED_AUTO_VOXEL

            size = options.get("voxel_size") or auto_voxel_size(scene.xyz, LEARNED_AUTO_VOXEL)
            options["policy"] = oracle_policy(scene.xyz, scene.instances, float(size))
            # It answers by index into the whole working set, which tiles renumber.
            options.setdefault("tile_extent", 0)
            method = "region-transformer"  # the weights are not loaded with a policy
    cloud = PointCloud(xyz=scene.xyz, rgb=scene.rgb)
    started = time.perf_counter()
    result = segment_cloud(cloud, method, **options)
    wall = time.perf_counter() - started
    metrics = evaluate(result.labels.astype(np.int64), scene.instances)
    stats = result.stats
    return {
        "scene": scene_name,
        "config": config,
        "method": common.get("arch") if common.get("arch") == "oracle" else method,
        "points": len(scene.xyz),
        "seconds": round(wall, 3),
        "feature_seconds": round(stats.get("feature_seconds", float("nan")), 3),
        "unit_seconds": round(stats.get("unit_seconds", float("nan")), 3),
        "growth_seconds": round(stats.get("growth_seconds", float("nan")), 3),
        "units": stats.get("surface_units"),
        "working_points": stats.get("working_points"),
        "network_calls": stats.get("network_calls"),
        "steps": stats.get("steps"),
        "evaluations": stats.get("evaluations"),
        "regions": stats.get("regions"),
        "instances": stats.get("instances"),
        "ari": round(metrics["ari"], 4),
        "miou": round(metrics["miou"], 4),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "threads": torch.get_num_threads(),
    }


def _markdown(rows: list[dict]) -> str:
    cols = [
        "scene",
        "config",
        "seconds",
        "network_calls",
        "steps",
        "evaluations",
        "regions",
        "instances",
        "ari",
        "peak_rss_mb",
    ]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(str(r.get(c, "")) for c in cols) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; prints a markdown table and writes JSON rows to --out."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", default="scannet-val")
    parser.add_argument("--configs", default="reference,batched:1,batched:8,batched:32")
    parser.add_argument("--weights", help="weights file (default: model/weights/<arch>.pt)")
    parser.add_argument(
        "--arch", default="region-transformer", help="region-transformer, lrgnet or oracle"
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--timeout", type=int, default=1800, help="seconds per run")
    parser.add_argument("--out", help="JSON file for the rows")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    common = {
        "weights": args.weights,
        "arch": args.arch,
        "device": args.device,
        "threads": args.threads,
    }
    if args.one:
        scene_name, config = json.loads(args.one)
        print(json.dumps(run_one(scene_name, config, common)))
        return 0
    rows: list[dict] = []
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads or os.cpu_count() or 1)}
    for scene_name in expand_scenes(args.scenes):
        for config in (c.strip() for c in args.configs.split(",") if c.strip()):
            cmd = [
                sys.executable,
                __file__,
                "--one",
                json.dumps([scene_name, config]),
                "--arch",
                args.arch,
                "--device",
                args.device,
                "--threads",
                str(args.threads),
            ]
            if args.weights:
                cmd += ["--weights", args.weights]
            try:
                done = subprocess.run(
                    cmd, capture_output=True, text=True, env=env, timeout=args.timeout
                )
            except subprocess.TimeoutExpired:
                row = {"scene": scene_name, "config": config, "error": f"over {args.timeout} s"}
            else:
                if done.returncode == 0:
                    row = json.loads(done.stdout.strip().splitlines()[-1])
                else:
                    tail = (done.stderr.strip().splitlines() or ["failed"])[-1]
                    row = {"scene": scene_name, "config": config, "error": tail}
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
            if args.out:
                Path(args.out).write_text(
                    json.dumps(
                        {
                            "machine": f"{platform.processor() or platform.machine()}, "
                            f"{os.cpu_count()} CPUs",
                            "rows": rows,
                        },
                        indent=1,
                    )
                )
    print(_markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
