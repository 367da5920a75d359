"""`regiontx worker`: run a Celery worker of an existing deployment (e.g. on a GPU machine).

One worker process per GPU (`--device cuda:N` pins it with CUDA_VISIBLE_DEVICES and runs one
pool process); CPU workers run `--concurrency` pool processes (REGIONTX_WORKER_CONCURRENCY).
The worker needs the deployment's REDIS_URL and the same storage settings as the API.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import uuid
from pathlib import Path

from pydantic import ValidationError

from worker.queues import DEFAULT_QUEUES

_CUDA_INDEX = re.compile(r"^cuda:(\d+)$")
_DEVICE = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")
POOLS = ("prefork", "solo", "threads")


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Add the `regiontx worker` options to `parser`."""
    parser.add_argument(
        "--concurrency",
        type=int,
        default=None,
        help="pool processes (default: 1 on a GPU, REGIONTX_WORKER_CONCURRENCY on CPU)",
    )
    parser.add_argument(
        "--device", default=None, help="auto | cpu | cuda | cuda:N (default REGIONTX_DEVICE)"
    )
    parser.add_argument(
        "--queues",
        default=",".join(DEFAULT_QUEUES),
        help="comma-separated queues to consume (default: %(default)s)",
    )
    parser.add_argument("--name", default=None, help="worker node name (default: random@host)")
    parser.add_argument(
        "--beat",
        action="store_true",
        help="also run the beat scheduler (expiry sweep); exactly one worker should",
    )
    parser.add_argument("--pool", choices=POOLS, default="prefork", help="Celery pool")
    parser.add_argument("--loglevel", default="INFO", help="Celery log level")


def device_environment(device: str) -> dict[str, str]:
    """Return the environment variables that pin this worker to `device`.

    `cuda:N` becomes CUDA_VISIBLE_DEVICES=N plus REGIONTX_DEVICE=cuda, so the job code only
    ever sees its own GPU (as cuda:0).
    """
    match = _CUDA_INDEX.match(device)
    if match:
        return {"CUDA_VISIBLE_DEVICES": match.group(1), "REGIONTX_DEVICE": "cuda"}
    return {"REGIONTX_DEVICE": device}


def _fail(message: str) -> int:
    print(f"regiontx worker: {message}", file=sys.stderr)
    return 2


def celery_argv(args: argparse.Namespace, concurrency: int, data_dir: Path) -> list[str]:
    """Return the `celery worker` argument list for these options."""
    name = args.name or f"regiontx-{uuid.uuid4().hex[:8]}@%h"
    argv = [
        "worker",
        "-Q",
        args.queues,
        "--pool",
        args.pool,
        "-c",
        str(concurrency),
        "-n",
        name,
        "-l",
        args.loglevel,
        # Mingle and gossip sync revoked ids and clocks between workers; jobs are canceled
        # through their records instead, so skip the start-up round trip and the chatter.
        "--without-mingle",
        "--without-gossip",
    ]
    if args.beat:
        argv += ["-B", "-s", str(data_dir / "celerybeat-schedule")]
    return argv


def main(args: argparse.Namespace) -> int:
    """Start the worker in this process; returns its exit code (2 on bad configuration)."""
    if args.device is not None:
        if not _DEVICE.match(args.device):
            return _fail(f"--device must be auto, cpu, cuda or cuda:N, got {args.device!r}")
        os.environ.update(device_environment(args.device))
    if args.concurrency is not None and args.concurrency < 1:
        return _fail("--concurrency must be at least 1")
    queues = [q.strip() for q in args.queues.split(",") if q.strip()]
    if not queues:
        return _fail("--queues names no queue")
    args.queues = ",".join(queues)

    from service.settings import get_settings

    get_settings.cache_clear()
    try:
        settings = get_settings()
    except ValidationError as exc:
        reasons = "; ".join(
            f"{'.'.join(map(str, error['loc'])) or 'settings'}: {error['msg']}"
            for error in exc.errors()
        )
        return _fail(f"invalid configuration: {reasons}")
    if not settings.redis_url:
        return _fail(
            "REDIS_URL is not set; a standalone worker joins an existing deployment "
            "(on one machine, `regiontx serve` starts Redis, the API and workers together)"
        )
    import redis

    try:
        redis.Redis.from_url(settings.redis_url, socket_connect_timeout=5).ping()
    except (redis.RedisError, ValueError) as exc:
        return _fail(f"cannot reach Redis at {settings.redis_url}: {exc}")
    on_gpu = settings.device.startswith("cuda")
    concurrency = args.concurrency or (1 if on_gpu else settings.worker_concurrency)
    Path(settings.data_dir).mkdir(parents=True, exist_ok=True)

    from worker.celery_app import app

    app.worker_main(celery_argv(args, concurrency, Path(settings.data_dir)))
    return 0
