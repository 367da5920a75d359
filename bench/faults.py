"""Fault bench: SIGKILL parts of a real `regiontx serve` while jobs are queued and running.

One `regiontx serve --workers 1 --no-beat --restart-backoff 0` runs in a fresh data
directory (embedded Redis, auth off, the test plugin methods of tests/worker_plugins.py).
Each round submits `--jobs` jobs of `test-slow` (a few seconds each, with a webhook to a
loopback receiver), waits until one runs and the others are queued, then SIGKILLs by PID:

- `worker-child`: the pool process running the job (like the OOM killer);
- `worker-main`: the `regiontx worker` process (its pool process goes with its group);
- `api`: uvicorn;
- `redis`: the embedded redis-server;
- `stack`: `regiontx serve` and every process under it (a power cut), then starts it again
  on the same data directory.

Tiled rounds (`--tiled`, fault names `split-redis`, `tiles-redis`, `merge-redis`) submit
jobs on a cloud above the stack's tiling threshold, so each runs as a chord (split, one task
per tile, a merge callback), and SIGKILL the embedded redis-server while a job is split
(`split-redis`), while the tile tasks run (`tiles-redis`) or while the merge task writes the
results (`merge-redis`).

A round passes when, within `--timeout` seconds, every job of it ended `succeeded`, its
webhook was delivered under exactly one delivery id, and `data/tmp` holds no job leftovers.

    python bench/faults.py --rounds 20                 # the numbers in docs/reliability.md
    python bench/faults.py --rounds 1 --faults api,redis
    python bench/faults.py --rounds 20 --tiled         # the tiled rounds only
"""

from __future__ import annotations

import argparse
import contextlib
import http.server
import json
import os
import platform
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

FAULTS = ("worker-child", "worker-main", "api", "redis", "stack")
# Redis killed while a tiled job is split (its segment task streams the input and sends the
# chord), while its tile tasks run, or while its merge task runs.
TILED_FAULTS = ("split-redis", "tiles-redis", "merge-redis")
FINAL = ("succeeded", "failed", "canceled")
JOB_SECONDS = 2.0
# The stack tiles inputs above TILE_ABOVE points into TILE_SIZE m tiles: the whole-job
# rounds' cloud stays below it, the tiled rounds' room (6.6 x 5.1 m) makes 6 tiles.
WHOLE_POINTS = 2_000
TILED_POINTS = 20_000
SPLIT_POINTS = 400_000  # the split-redis rounds' room: streaming it takes long enough to hit
TILE_ABOVE = 10_000
TILE_SIZE = 3.0
TILE_OVERLAP = 0.5
# test-slow seconds per tile (each tile of a tiled job runs the method once).
TILE_SECONDS = 0.5
# Redis writes its append-only file every second: let a submission reach the disk first.
FSYNC_WAIT_S = 1.5


def free_port() -> int:
    """Return a loopback TCP port nothing listens on right now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _parents() -> dict[int, int]:
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if fields[0] != "Z":
                parents[int(entry.name)] = int(fields[1])
    return parents


def descendants(pid: int) -> list[int]:
    """Return every living descendant pid of `pid`."""
    parents = _parents()
    found, frontier = [], [pid]
    while frontier:
        current = frontier.pop()
        children = [child for child, parent in parents.items() if parent == current]
        found += children
        frontier += children
    return found


class Receiver(http.server.BaseHTTPRequestHandler):
    """Webhook receiver: records (job id, delivery id, event) of every POST; answers 204."""

    seen: list[tuple[str, str, str]] = []  # noqa: RUF012 - shared on purpose
    lock = threading.Lock()

    def do_POST(self) -> None:
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        with self.lock:
            self.seen.append(
                (body["id"], self.headers["X-Regiontx-Delivery"], self.headers["X-Regiontx-Event"])
            )
        self.send_response(204)
        self.end_headers()

    def log_message(self, *args: Any) -> None:
        return


@dataclass
class Serve:
    """One `regiontx serve` child of the bench."""

    data: Path
    port: int
    log: Path
    process: subprocess.Popen[bytes] | None = None
    starts: int = 0
    extra_args: list[str] = field(default_factory=list)

    @property
    def url(self) -> str:
        """Return the API base URL."""
        return f"http://127.0.0.1:{self.port}"

    def env(self) -> dict[str, str]:
        """Return the environment of the stack (test plugins, loopback webhooks allowed)."""
        env = {k: v for k, v in os.environ.items() if not k.startswith("REGIONTX_")}
        env.pop("REDIS_URL", None)
        env.update(
            {
                "REGIONTX_DATA_DIR": str(self.data),
                "REGIONTX_WORKER_PLUGINS": "worker_plugins",
                "REGIONTX_EXTRA_METHODS": "test-slow",
                "REGIONTX_WEBHOOK_ALLOWED_HOSTS": "127.0.0.1",
                "REGIONTX_TILE_ABOVE_POINTS": str(TILE_ABOVE),
                "REGIONTX_TILE_SIZE": str(TILE_SIZE),
                "REGIONTX_TILE_OVERLAP": str(TILE_OVERLAP),
                "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests")]),
                "OMP_NUM_THREADS": "1",
                "PYTHONUNBUFFERED": "1",
            }
        )
        return env

    def start(self, timeout_s: float = 120.0) -> None:
        """Start the stack and wait until /readyz answers 200."""
        argv = [sys.executable, "-m", "service.cli", "serve", "--port", str(self.port)]
        argv += ["--workers", "1", "--no-beat", "--restart-backoff", "0"]
        argv += ["--max-restarts", "100000", "--log-level", "warning", *self.extra_args]
        with open(self.log, "a") as out:
            self.process = subprocess.Popen(
                argv, cwd=REPO, env=self.env(), stdout=out, stderr=subprocess.STDOUT
            )
        self.starts += 1
        self.wait_ready(timeout_s)

    def wait_ready(self, timeout_s: float) -> None:
        """Wait until /readyz answers 200; raises TimeoutError."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            assert self.process is not None
            if self.process.poll() is not None:
                raise RuntimeError(f"regiontx serve exited: {self.log.read_text()[-2000:]}")
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200:
                    return
            time.sleep(0.2)
        raise TimeoutError("the stack did not become ready")

    def pids(self) -> dict[str, list[int]]:
        """Return the stack's processes by role."""
        assert self.process is not None
        roles: dict[str, list[int]] = defaultdict(list)
        all_pids = descendants(self.process.pid)
        parents = _parents()
        mains = [
            p
            for p in all_pids
            if "service.cli worker" in _cmdline(p) and "webhooks" not in _cmdline(p)
        ]
        roles["worker-main"] = mains
        roles["worker-child"] = [p for p in all_pids if parents.get(p) in mains]
        roles["api"] = [p for p in all_pids if "uvicorn" in _cmdline(p)]
        roles["redis"] = [p for p in all_pids if "redis-server" in _cmdline(p)]
        return roles

    def kill_all(self) -> None:
        """SIGKILL the supervisor and everything under it (a power cut)."""
        assert self.process is not None
        for pid in [self.process.pid, *descendants(self.process.pid)]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        self.process.wait(timeout=30)

    def stop(self) -> None:
        """Stop the stack with SIGTERM (SIGKILL after 60 s)."""
        if self.process is None or self.process.poll() is not None:
            return
        self.process.send_signal(signal.SIGTERM)
        try:
            self.process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.kill_all()


@dataclass
class Round:
    """What one fault round did and found."""

    fault: str
    index: int
    jobs: list[str] = field(default_factory=list)
    killed: list[int] = field(default_factory=list)
    recovered_s: float | None = None
    statuses: dict[str, str] = field(default_factory=dict)
    attempts: dict[str, int] = field(default_factory=dict)
    deliveries: dict[str, int] = field(default_factory=dict)
    tmp_left: list[str] = field(default_factory=list)
    killed_during: str | None = None  # the stage a job was in at the kill (tiled rounds)
    lost_redis_logged: int = 0  # tasks that logged "lost Redis" after the kill
    error: str | None = None

    @property
    def ok(self) -> bool:
        """Return whether every job succeeded once, announced once, with nothing left."""
        return (
            self.error is None
            and all(self.statuses.get(j) == "succeeded" for j in self.jobs)
            and all(self.deliveries.get(j) == 1 for j in self.jobs)
            and not self.tmp_left
        )


def _get(url: str, timeout_s: float = 5.0) -> dict[str, Any] | None:
    with contextlib.suppress(httpx.HTTPError, ValueError):
        response = httpx.get(url, timeout=timeout_s)
        if response.status_code == 200:
            return response.json()
    return None


def submit(serve: Serve, cloud: Path, hook: str, seconds: float = JOB_SECONDS) -> str:
    """Submit one test-slow job of `seconds` with a webhook; returns its id."""
    params = {"method": "test-slow", "options": {"seconds": seconds}, "webhook_url": hook}
    with open(cloud, "rb") as handle:
        response = httpx.post(
            f"{serve.url}/v1/jobs",
            files={"file": (cloud.name, handle)},
            data={"params": json.dumps(params)},
            timeout=60,
        )
    response.raise_for_status()
    return str(response.json()["id"])


def wait_running(serve: Serve, jobs: list[str], timeout_s: float = 60.0) -> None:
    """Wait until one of `jobs` runs (the others then wait in the queue)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for job_id in jobs:
            job = _get(f"{serve.url}/v1/jobs/{job_id}")
            if job is not None and job["status"] == "running" and job["progress"] > 0:
                return
        time.sleep(0.1)
    raise TimeoutError("no job started")


def wait_stage(
    serve: Serve, jobs: list[str], stage: str, above: float, timeout_s: float = 60.0
) -> str:
    """Wait until one of `jobs` runs in `stage` with progress above `above`; returns its id.

    Polls as fast as the API answers, so a short stage (a tiled job's merge) is caught.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for job_id in jobs:
            job = _get(f"{serve.url}/v1/jobs/{job_id}")
            if job is None or job["status"] != "running":
                continue
            if job["stage"] == stage and job["progress"] > above:
                return job_id
        time.sleep(0.02)
    raise TimeoutError(f"no job reached stage {stage!r}")


def _wait_for_fault(serve: Serve, fault: str, jobs: list[str]) -> str | None:
    """Wait until the moment of `fault` (after FSYNC_WAIT_S for the submissions to reach
    Redis's append-only file); returns the stage a tiled job was in, None for whole jobs."""
    if fault not in TILED_FAULTS:
        wait_running(serve, jobs)
        time.sleep(FSYNC_WAIT_S)
        return None
    if fault == "split-redis":  # the first job's split starts at once: no time to wait
        wait_stage(serve, jobs, "reading", -1.0)
        return "reading"
    # progress passes SPLIT_END (0.10) once a tile reported: the chord is running
    wait_stage(serve, jobs, "segmenting", 0.1)
    time.sleep(FSYNC_WAIT_S)
    if fault == "tiles-redis":
        wait_stage(serve, jobs, "segmenting", 0.1)
        return "segmenting"
    wait_stage(serve, jobs, "writing", 0.0)
    return "writing"


def kill(serve: Serve, fault: str, redis_down_s: float = 0.0) -> list[int]:
    """SIGKILL the process(es) of `fault`; returns the pids killed.

    `redis_down_s` > 0 keeps Redis down that long after a Redis kill (an external Redis that
    takes a while to restart, longer than redis-py's own reconnect retries): the supervisor
    is stopped (SIGSTOP) meanwhile, so it restarts Redis only when continued.
    """
    if fault == "stack":
        killed = [serve.process.pid] if serve.process else []
        serve.kill_all()
        serve.start()
        return killed
    target = "redis" if fault in TILED_FAULTS else fault
    targets = serve.pids()[target]
    if not targets:
        raise RuntimeError(f"no {target} process found")
    hold = target == "redis" and redis_down_s > 0 and serve.process is not None
    if hold:
        os.kill(serve.process.pid, signal.SIGSTOP)
    try:
        os.kill(targets[0], signal.SIGKILL)
        if hold:
            time.sleep(redis_down_s)
    finally:
        if hold:
            os.kill(serve.process.pid, signal.SIGCONT)
    return targets[:1]


def run_round(serve: Serve, fault: str, index: int, cloud: Path, hook: str, n_jobs: int,
              timeout_s: float, job_seconds: float = JOB_SECONDS,
              redis_down_s: float = 0.0) -> Round:  # fmt: skip
    """Run one fault round; returns what it found."""
    result = Round(fault, index)
    try:
        result.jobs = [submit(serve, cloud, hook, job_seconds) for _ in range(n_jobs)]
        result.killed_during = _wait_for_fault(serve, fault, result.jobs)
        log_start = serve.log.stat().st_size
        killed_at = time.monotonic()
        result.killed = kill(serve, fault, redis_down_s)
        deadline = killed_at + timeout_s
        pending = set(result.jobs)
        while pending and time.monotonic() < deadline:
            for job_id in sorted(pending):
                job = _get(f"{serve.url}/v1/jobs/{job_id}")
                if job is not None and job["status"] in FINAL:
                    result.statuses[job_id] = job["status"]
                    result.attempts[job_id] = int(job["attempts"])
                    pending.discard(job_id)
            time.sleep(0.2)
        result.recovered_s = None if pending else round(time.monotonic() - killed_at, 2)
        for job_id in pending:
            job = _get(f"{serve.url}/v1/jobs/{job_id}")
            result.statuses[job_id] = "stuck:" + (job["status"] if job else "unreachable")
        hooks_deadline = time.monotonic() + 30
        while time.monotonic() < hooks_deadline:
            with Receiver.lock:
                ids = {(j, d) for j, d, _ in Receiver.seen if j in result.jobs}
            if {j for j, _ in ids} >= set(result.jobs):
                break
            time.sleep(0.2)
        time.sleep(1.0)  # a duplicate would arrive about now
        with Receiver.lock:
            for job_id in result.jobs:
                result.deliveries[job_id] = len({d for j, d, _ in Receiver.seen if j == job_id})
        with open(serve.log, "rb") as log:
            log.seek(log_start)
            result.lost_redis_logged = log.read().count(b"lost Redis")
        tmp = serve.data / "tmp"
        result.tmp_left = sorted(p.name for p in tmp.iterdir()) if tmp.is_dir() else []
    except Exception as exc:  # a bench records what went wrong and goes on
        result.error = f"{type(exc).__name__}: {exc}"
    return result


def _room(root: Path, points: int) -> Path:
    """Write a generated room of `points` points as PLY under `root`; returns its path."""
    from model.data.synthetic import generate_scene
    from model.io import PointCloud, write_point_cloud

    scene = generate_scene("room", points, seed=0)
    cloud = root / f"room-{points}.ply"
    write_point_cloud(cloud, PointCloud(scene.xyz, scene.rgb), None)
    return cloud


def run_bench(
    rounds: int,
    faults: tuple[str, ...] = FAULTS,
    n_jobs: int = 3,
    timeout_s: float = 120.0,
    root: Path | None = None,
    progress: bool = True,
    job_seconds: float = JOB_SECONDS,
    tile_seconds: float = TILE_SECONDS,
    redis_down_s: float = 0.0,
) -> list[Round]:
    """Run `rounds` rounds of every fault in `faults`; returns all rounds.

    Whole-job faults submit `test-slow` jobs of `job_seconds` on a cloud below the tiling
    threshold; tiled faults (TILED_FAULTS) submit jobs above it, `tile_seconds` per tile.
    """
    own_root = root is None
    root = Path(tempfile.mkdtemp(prefix="regiontx-faults-")) if root is None else root
    whole = _room(root, WHOLE_POINTS) if set(faults) - set(TILED_FAULTS) else None
    tiled = _room(root, TILED_POINTS) if set(faults) & set(TILED_FAULTS) else None
    large = _room(root, SPLIT_POINTS) if "split-redis" in faults else None
    receiver = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Receiver)
    threading.Thread(target=receiver.serve_forever, daemon=True).start()
    hook = f"http://127.0.0.1:{receiver.server_address[1]}/hook"
    serve = Serve(root / "data", free_port(), root / "serve.log")
    results: list[Round] = []
    try:
        serve.start()
        for fault in faults:
            is_tiled = fault in TILED_FAULTS
            cloud = large if fault == "split-redis" else tiled if is_tiled else whole
            seconds = tile_seconds if is_tiled else job_seconds
            assert cloud is not None
            for index in range(rounds):
                result = run_round(
                    serve, fault, index, cloud, hook, n_jobs, timeout_s, seconds, redis_down_s
                )
                results.append(result)
                if progress:
                    print(json.dumps({**result.__dict__, "ok": result.ok}), flush=True)
                if result.error is not None:
                    with contextlib.suppress(Exception):
                        serve.wait_ready(60)
    finally:
        serve.stop()
        receiver.shutdown()
        if own_root and all(r.ok for r in results):
            shutil.rmtree(root, ignore_errors=True)
        elif own_root:
            print(f"kept {root} (serve.log) for a look", file=sys.stderr)
    return results


def summary(results: list[Round]) -> str:
    """Return a markdown table: per fault, rounds passed, jobs, extra attempts, recovery."""
    lines = [
        "| fault | rounds ok | jobs succeeded once | re-run attempts | recovery median / max (s) |",
        "|---|---|---|---|---|",
    ]
    for fault in dict.fromkeys(r.fault for r in results):
        mine = [r for r in results if r.fault == fault]
        jobs = sum(len(r.jobs) for r in mine)
        once = sum(
            1
            for r in mine
            for j in r.jobs
            if r.statuses.get(j) == "succeeded" and r.deliveries.get(j) == 1
        )
        extra = sum(max(0, a - 1) for r in mine for a in r.attempts.values())
        times = sorted(r.recovered_s for r in mine if r.recovered_s is not None)
        timing = f"{times[len(times) // 2]:.1f} / {times[-1]:.1f}" if times else "-"
        ok = sum(r.ok for r in mine)
        lines.append(f"| {fault} | {ok}/{len(mine)} | {once}/{jobs} | {extra} | {timing} |")
    return "\n".join(lines)


def main() -> int:
    """Run the bench from the command line; returns 0 when every round passed."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--faults", default=None, help=f"default: {','.join(FAULTS)}")
    parser.add_argument(
        "--tiled", action="store_true", help=f"the tiled-job faults ({','.join(TILED_FAULTS)})"
    )
    parser.add_argument("--jobs", type=int, default=3, help="jobs per round")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds per round")
    parser.add_argument(
        "--redis-down",
        type=float,
        default=0.0,
        help="seconds Redis stays down after a Redis kill (default: restarted at once)",
    )
    args = parser.parse_args()
    names = args.faults or ",".join(TILED_FAULTS if args.tiled else FAULTS)
    faults = tuple(f.strip() for f in names.split(",") if f.strip())
    known = (*FAULTS, *TILED_FAULTS)
    unknown = sorted(set(faults) - set(known))
    if unknown:
        print(f"unknown fault(s): {', '.join(unknown)}; choose from {', '.join(known)}")
        return 2
    started = time.monotonic()
    results = run_bench(args.rounds, faults, args.jobs, args.timeout, redis_down_s=args.redis_down)
    print(f"\n{platform.node()}, {os.cpu_count()} cores, {time.monotonic() - started:.0f} s")
    print(summary(results))
    return 0 if all(r.ok for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
