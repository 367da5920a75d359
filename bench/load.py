"""Load bench: status polls and /healthz from concurrent clients while a job runs.

Starts `regiontx serve --workers 1` (fresh data directory, embedded Redis, auth off),
submits one job (`--method`, default region-transformer) on a generated room of `--points`
points, which keeps the worker busy (the result says whether it still ran at the end), and
while it runs `--clients` clients on loopback alternate `GET /v1/jobs/{id}` and
`GET /healthz` for `--seconds`. Prints requests per second and latency percentiles.

    python bench/load.py --clients 20 --seconds 15 --points 1000000
    python bench/load.py --clients 20 --seconds 15 --points 1000000 --worker-nice 0
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from faults import Serve, free_port  # noqa: E402


def _client_loop(url: str, job_id: str, stop_at: float, latencies: list[float], errors: list[str],
                 lock: threading.Lock) -> None:  # fmt: skip
    mine: list[float] = []
    paths = (f"/v1/jobs/{job_id}", "/healthz")
    with httpx.Client(base_url=url, timeout=10) as client:
        index = 0
        while time.monotonic() < stop_at:
            started = time.perf_counter()
            try:
                response = client.get(paths[index % 2])
                if response.status_code != 200:
                    errors.append(str(response.status_code))
            except httpx.HTTPError as exc:
                errors.append(type(exc).__name__)
            mine.append(time.perf_counter() - started)
            index += 1
    with lock:
        latencies.extend(mine)


def run_load(
    clients: int,
    seconds: float,
    points: int,
    root: Path,
    worker_nice: int | None = None,
    method: str = "region-transformer",
) -> dict[str, float]:
    """Run the load against a fresh stack; returns rps and latency percentiles (ms)."""
    from model.data.synthetic import generate_scene
    from model.io import PointCloud, write_point_cloud

    scene = generate_scene("room", points, seed=0)
    cloud = root / "room.ply"
    write_point_cloud(cloud, PointCloud(scene.xyz, scene.rgb), None)
    serve = Serve(root / "data", free_port(), root / "serve.log")
    if worker_nice is not None:
        serve.extra_args = ["--worker-nice", str(worker_nice)]
    serve.start()
    try:
        with open(cloud, "rb") as handle:
            job = httpx.post(
                f"{serve.url}/v1/jobs",
                files={"file": (cloud.name, handle)},
                data={"params": json.dumps({"method": method})},
                timeout=120,
            ).json()
        deadline = time.monotonic() + 60
        while httpx.get(f"{serve.url}/v1/jobs/{job['id']}").json()["status"] != "running":
            assert time.monotonic() < deadline, "the job did not start"
            time.sleep(0.1)
        latencies: list[float] = []
        errors: list[str] = []
        lock = threading.Lock()
        stop_at = time.monotonic() + seconds
        threads = [
            threading.Thread(
                target=_client_loop,
                args=(serve.url, job["id"], stop_at, latencies, errors, lock),
            )
            for _ in range(clients)
        ]
        started = time.monotonic()
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        elapsed = time.monotonic() - started
        status = httpx.get(f"{serve.url}/v1/jobs/{job['id']}").json()["status"]
    finally:
        serve.stop()
    values = np.asarray(latencies) * 1000.0
    return {
        "clients": clients,
        "seconds": round(elapsed, 1),
        "requests": int(values.size),
        "errors": len(errors),
        "rps": round(values.size / elapsed, 1),
        "p50_ms": round(float(np.percentile(values, 50)), 1),
        "p99_ms": round(float(np.percentile(values, 99)), 1),
        "max_ms": round(float(values.max()), 1),
        "job_status_after": status,
        "worker_nice": "default" if worker_nice is None else worker_nice,
        "method": method,
        "points": points,
    }


def main() -> int:
    """Run the bench from the command line; prints one JSON line; returns 0."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--clients", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--worker-nice", type=int, default=None, help="regiontx serve option")
    parser.add_argument("--method", default="region-transformer", help="the busy job's method")
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="regiontx-load-"))
    try:
        result = run_load(
            args.clients, args.seconds, args.points, root, args.worker_nice, args.method
        )
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(json.dumps({**result, "machine": f"{platform.node()}, {os.cpu_count()} cores"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
