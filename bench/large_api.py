"""Large scenes end to end through the service: `python bench/large.py --api ...` runs this.

Each run starts a fresh `regiontx serve --workers N` (own data directory, embedded Redis,
auth off), submits one file with the Python client (streamed upload), waits for the job
and reads every child's peak resident memory (VmHWM in /proc) before stopping the stack,
so each run's peaks are its own. See bench/large.py for the command lines.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from model.data.synthetic import generate_scene  # noqa: E402
from model.io import PointCloud, write_point_cloud  # noqa: E402
from service.client import RegionTxClient  # noqa: E402

MIB = 1024 * 1024


def free_port() -> int:
    """Return a loopback TCP port nothing listens on right now."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _hwm_bytes(pid: int) -> int:
    """Return the peak resident set (VmHWM) of process `pid` in bytes (0 if it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def _role(cmdline: list[str]) -> str | None:
    """Return what a child of `regiontx serve` is ("api", "worker") from its command line."""
    text = " ".join(cmdline)
    if "serve" in cmdline:
        return "serve"
    if "uvicorn" in text or "service.app" in text:
        return "api"
    if "worker" in cmdline:
        return "worker"
    return None


class PeakWatcher(threading.Thread):
    """Samples the VmHWM of every descendant of a process until stopped."""

    def __init__(self, root_pid: int, interval_s: float = 0.5) -> None:
        super().__init__(daemon=True)
        self.root_pid = root_pid
        self.interval_s = interval_s
        self.peaks: dict[int, tuple[str, str, int]] = {}  # pid -> (role, name, bytes)
        self._stop_event = threading.Event()

    def sample(self) -> None:
        """Record the current VmHWM of every live descendant."""
        import psutil

        try:
            children = psutil.Process(self.root_pid).children(recursive=True)
        except psutil.Error:
            return
        for child in children:
            try:
                cmdline = child.cmdline()
                parent = child.parent()
                parent_cmd = parent.cmdline() if parent is not None else []
            except psutil.Error:
                continue
            role = _role(cmdline)
            name = "pool" if role == "worker" and _role(parent_cmd) == "worker" else "main"
            if role not in ("api", "worker"):
                continue
            hwm = _hwm_bytes(child.pid)
            old = self.peaks.get(child.pid, (role, name, 0))
            self.peaks[child.pid] = (role, name, max(old[2], hwm))

    def run(self) -> None:
        """Sample until `stop()`."""
        while not self._stop_event.is_set():
            self.sample()
            self._stop_event.wait(self.interval_s)

    def stop(self) -> dict[str, Any]:
        """Stop sampling; returns peak MiB of the API and of each worker process (sorted)."""
        self.sample()
        self._stop_event.set()
        self.join(timeout=5)
        api = [b for role, _, b in self.peaks.values() if role == "api"]
        workers = sorted(
            (b for role, name, b in self.peaks.values() if role == "worker" and name == "pool"),
            reverse=True,
        )
        parents = [
            b for role, name, b in self.peaks.values() if role == "worker" and name == "main"
        ]
        return {
            "api_peak_mib": round(max(api, default=0) / MIB),
            "worker_pool_peak_mib": [round(b / MIB) for b in workers],
            "worker_parent_peak_mib": round(max(parents, default=0) / MIB),
        }


def start_serve(
    data_dir: Path, workers: int, tile_above: int | None, method: str = "region-growing"
) -> tuple[subprocess.Popen, str]:
    """Start `regiontx serve` with its own data dir; returns (process, API URL)."""
    import httpx

    if data_dir.exists():
        shutil.rmtree(data_dir)
    data_dir.mkdir(parents=True)
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("REGIONTX_")}
    env.pop("REDIS_URL", None)
    env.update({"REGIONTX_DATA_DIR": str(data_dir), "REGIONTX_DEFAULT_METHOD": method})
    if tile_above is not None:
        env["REGIONTX_TILE_ABOVE_POINTS"] = str(tile_above)
    argv = [sys.executable, "-m", "service.cli", "serve", "--port", str(port)]
    argv += ["--workers", str(workers), "--no-beat", "--log-level", "warning"]
    log = open(data_dir.parent / f"{data_dir.name}.log", "wb")  # noqa: SIM115 (child keeps it)
    process = subprocess.Popen(
        argv, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"regiontx serve exited; see {log.name}")
        try:
            if httpx.get(f"{url}/healthz", timeout=1.0).status_code == 200:
                time.sleep(3.0)  # the workers connect after the API answers
                return process, url
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    raise RuntimeError("regiontx serve did not answer within 120 s")


def stop_serve(process: subprocess.Popen) -> None:
    """SIGTERM `regiontx serve` and wait for it (SIGKILL of its group after 60 s)."""
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()


def run_job(
    path: Path,
    workers: int,
    work: Path,
    tile_above: int | None,
    labels_out: Path | None,
    method: str = "region-growing",
) -> dict[str, Any]:
    """Submit `path` to a fresh stack, wait for the job; returns the row of measurements."""
    process, url = start_serve(work / f"serve-{workers}w", workers, tile_above, method)
    watcher = PeakWatcher(process.pid)
    watcher.start()
    try:
        client = RegionTxClient(url)
        started = time.perf_counter()
        job = client.submit(path, method=method, ground_truth_field="gt", stream=True)
        job = client.wait(job["id"], max_interval_s=1.0)
        seconds = time.perf_counter() - started
        if labels_out is not None and job["status"] == "succeeded":
            client.download_labels(job["id"], labels_out)
        record = client.job(job["id"])
        metrics = client.metrics(job["id"]) if record["status"] == "succeeded" else {}
    finally:
        peaks = watcher.stop()
        stop_serve(process)
    points = int(record.get("points") or record["input"]["points"])
    row = {
        "file": path.name,
        "method": method,
        "points": points,
        "workers": workers,
        "status": record["status"],
        "seconds": round(seconds, 1),
        "points_per_s": round(points / seconds),
        **peaks,
        "ari": None if "ari" not in metrics else round(float(metrics["ari"]), 4),
        "instances": record.get("instances"),
        "tiles": (metrics.get("stats") or {}).get("tiles"),
        "working_points": (metrics.get("stats") or {}).get("working_points"),
        "error": (record.get("error") or {}).get("detail"),
    }
    print(json.dumps(row), flush=True)
    return row


def write_scene(n_points: int, seed: int, folder: Path, formats: list[str]) -> dict[str, Path]:
    """Generate an industrial scene and write it in each format (gt as a field)."""
    started = time.perf_counter()
    scene = generate_scene("industrial", n_points, seed)
    cloud = PointCloud(scene.xyz, scene.rgb, {"gt": scene.instances.astype(np.int32)})
    del scene
    paths = {}
    for fmt in formats:
        paths[fmt] = folder / f"industrial-{n_points}.{fmt}"
        if not paths[fmt].exists():
            write_point_cloud(paths[fmt], cloud, None)
    print(
        f"scene of {n_points:,} points written in {time.perf_counter() - started:.0f} s",
        flush=True,
    )
    return paths


def main(argv: list[str] | None = None) -> int:
    """Run the API benchmark and print a markdown table; returns the exit code."""
    parser = argparse.ArgumentParser(description="large scenes through the service API")
    parser.add_argument("--sizes", type=int, nargs="+", default=[2_000_000, 8_000_000])
    parser.add_argument("--formats", nargs="+", default=["ply", "laz"])
    parser.add_argument("--serve-workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--ari-points", type=int, default=None, help="size to run untiled too")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--work", type=Path, default=Path("/tmp/regiontx-bench-large"))
    parser.add_argument("--method", default="region-growing")
    parser.add_argument(
        "--tile-above", type=int, default=None, help="REGIONTX_TILE_ABOVE_POINTS of the stack"
    )
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    agreement: dict[str, Any] = {}
    for size in args.sizes:
        paths = write_scene(size, args.seed, args.work, args.formats)
        tile_above = size // 2 if size == args.ari_points else args.tile_above
        for fmt in args.formats:
            for workers in args.serve_workers:
                labels = args.work / f"labels-{size}-{fmt}-{workers}.npy"
                rows.append(
                    run_job(paths[fmt], workers, args.work, tile_above, labels, args.method)
                )
        if size == args.ari_points:
            from sklearn.metrics import adjusted_rand_score

            untiled_labels = args.work / f"labels-{size}-untiled.npy"
            row = run_job(paths[args.formats[0]], 1, args.work, 0, untiled_labels, args.method)
            row["file"] += " (untiled)"
            rows.append(row)
            tiled = np.load(args.work / f"labels-{size}-{args.formats[0]}-1.npy")
            untiled = np.load(untiled_labels)
            agreement = {
                "points": size,
                "ari_tiled_vs_untiled": round(float(adjusted_rand_score(untiled, tiled)), 4),
                "ari_tiled_vs_truth": next(r["ari"] for r in rows if r["points"] == size),
                "ari_untiled_vs_truth": row["ari"],
            }
            print(json.dumps(agreement), flush=True)
    keys = [
        "file",
        "method",
        "points",
        "workers",
        "status",
        "seconds",
        "points_per_s",
        "api_peak_mib",
        "worker_pool_peak_mib",
        "ari",
        "tiles",
        "working_points",
    ]
    print(f"\nmachine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores")
    print("| " + " | ".join(keys) + " |\n|" + "---|" * len(keys))
    for row in rows:
        print("| " + " | ".join(str(row.get(k)) for k in keys) + " |")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        payload = {"args": {k: str(v) for k, v in vars(args).items()}, "rows": rows}
        args.json.write_text(json.dumps({**payload, "agreement": agreement}, indent=2))
    return 0
