"""Benchmark `regiontx segment --ground-truth` on a building made of real labelled rooms.

The building: `--rooms` ScanNet scans from ../shared/data (the 13 there, in turn, each
turned by a multiple of 90 degrees after its first pass so repeats differ), laid side by
side on a grid with `--gap` metres between rooms, written as one binary PLY (xyz, rgb) and
its ground truth as an .npy of instance ids (each room's ids offset, 0 = unannotated).
Every (method, workers) configuration then runs `regiontx segment` in a fresh process;
per run: wall seconds (process start to exit: reading, segmentation, writing, metrics),
points per second, the method's own seconds, the peak resident memory of that process
(wait4 ru_maxrss), instances, tiles, and the metrics of the summary line (ARI...).
`--hall N` runs the same configurations on a generated industrial hall of N points
(`model.data.synthetic`, seed 0, the halls of bench/large.py) instead of the building.

    REGIONTX_SHARED_DATA=/work/shared/data/raw OMP_NUM_THREADS=1 .venv/bin/python \\
        bench/building.py --rooms 40 --runs region-growing:2,region-transformer:2 \\
        --json runs/bench_building_2m.json
    OMP_NUM_THREADS=1 .venv/bin/python bench/building.py --hall 8000000 \\
        --runs region-growing:1,region-growing:2 --json runs/bench_cli_hall_8m.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def build(
    rooms: int, gap: float, names: list[str] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (xyz float64, rgb uint8, gt int64) of `rooms` ScanNet scans on a grid (the
    scans `names`, default all of ../shared/data, in turn)."""
    from model.data import datasets

    data_dir = datasets.shared_data_dir("scannet")
    names = names or datasets.list_scenes("scannet", data_dir)
    if not names:
        raise SystemExit(f"no ScanNet scans under {data_dir}")
    scans = [datasets.load_scene("scannet", data_dir, name) for name in names]
    columns = int(np.ceil(np.sqrt(rooms)))
    cell = max(float(np.ptp(s.xyz[:, :2], axis=0).max()) for s in scans) + gap
    xyz_parts, rgb_parts, gt_parts = [], [], []
    offset = 0
    for i in range(rooms):
        scan = scans[i % len(scans)]
        turns = (i // len(scans)) % 4
        xy = scan.xyz[:, :2] - scan.xyz[:, :2].min(axis=0)
        for _ in range(turns):
            xy = np.stack([xy[:, 1], xy[:, 0].max() - xy[:, 0]], axis=1)
        row, col = divmod(i, columns)
        xyz = np.column_stack([xy + np.array([col * cell, row * cell]), scan.xyz[:, 2]])
        gt = np.where(scan.instances > 0, scan.instances + offset, 0)
        offset = int(gt.max()) + 1 if gt.max() > 0 else offset
        xyz_parts.append(xyz)
        rgb_parts.append(scan.rgb if scan.rgb is not None else np.zeros((len(xyz), 3), np.uint8))
        gt_parts.append(gt)
    return np.concatenate(xyz_parts), np.concatenate(rgb_parts), np.concatenate(gt_parts)


def run_cli(args: list[str]) -> tuple[float, int, dict]:
    """Run `regiontx ARGS` in a fresh process; returns (wall seconds, peak RSS KiB, summary)."""
    started = time.perf_counter()
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", *args], stdout=out, stderr=err, cwd=REPO
        )
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - started
        out.seek(0)
        err.seek(0)
        text = out.read().decode()
        if proc.returncode != 0:
            raise SystemExit(f"regiontx {' '.join(args)} failed:\n{err.read().decode()}")
    return wall, int(usage.ru_maxrss), json.loads(text.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    """Build the building, run every configuration, print JSON lines and a table; returns 0."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rooms", type=int, default=40)
    parser.add_argument("--gap", type=float, default=1.0)
    parser.add_argument(
        "--runs",
        default="region-growing:2,region-transformer:2",
        help="comma-separated METHOD:WORKERS[:KEY=VALUE[;KEY=VALUE...]] (method options)",
    )
    parser.add_argument(
        "--scans", default=None, help="comma-separated ScanNet scans (default: all of them)"
    )
    parser.add_argument(
        "--hall", type=int, default=None, help="a generated hall of this many points instead"
    )
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    from model.io import PointCloud, write_point_cloud

    if args.hall:
        from model.data.synthetic import generate_scene

        hall = generate_scene("industrial", args.hall, 0)
        xyz, rgb, gt = hall.xyz, hall.rgb, hall.instances
        del hall
    else:
        xyz, rgb, gt = build(args.rooms, args.gap, args.scans.split(",") if args.scans else None)
    rows = []
    with tempfile.TemporaryDirectory(prefix="regiontx-building-") as tmp:
        cloud_path, gt_path = Path(tmp) / "building.ply", Path(tmp) / "building_gt.npy"
        write_point_cloud(cloud_path, PointCloud(xyz=xyz, rgb=rgb), None, format="ply")
        np.save(gt_path, gt)
        print(
            json.dumps(
                {
                    "points": len(xyz),
                    "instances": len(np.unique(gt[gt > 0])),
                    "extent_m": [round(float(v), 1) for v in np.ptp(xyz, axis=0)],
                    "ply_mb": round(cloud_path.stat().st_size / 2**20, 1),
                }
            ),
            flush=True,
        )
        for spec in args.runs.split(","):
            method, _, rest = spec.partition(":")
            workers, _, given = rest.partition(":")
            options = [o for o in given.split(";") if o]
            out_path = Path(tmp) / f"{method}.npy"
            wall, rss_kib, summary = run_cli(
                ["segment", str(cloud_path), "-o", str(out_path), "--method", method,
                 "--ground-truth", str(gt_path), "--workers", workers or "1", "--quiet",
                 *(arg for o in options for arg in ("--option", o))]
            )  # fmt: skip
            row = {
                "method": method,
                "options": ";".join(options),
                "workers": int(workers or 1),
                "points": len(xyz),
                "wall_seconds": round(wall, 1),
                "points_per_second": round(len(xyz) / wall),
                "segment_seconds": summary.get("seconds"),
                "peak_rss_mib": round(rss_kib / 1024),
                **{k: summary.get(k) for k in ("instances", "tiles", "ari", "ami", "miou")},
                "tile_seconds": summary.get("tile_seconds"),
            }
            print(json.dumps(row), flush=True)
            rows.append(row)
    print(
        "| method | options | workers | wall s | points/s | segment s | peak MiB | tiles"
        " | tile s (sum / slowest) | ARI |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        spent = r["tile_seconds"] or []
        tile_time = f"{sum(spent):.1f} / {max(spent):.1f}" if spent else "-"
        print(
            f"| {r['method']} | {r['options'] or '-'} | {r['workers']} | {r['wall_seconds']}"
            f" | {r['points_per_second']:,} | {r['segment_seconds']} | {r['peak_rss_mib']}"
            f" | {r['tiles'] or '-'} | {tile_time} | {r['ari']} |"
        )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
