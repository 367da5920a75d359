"""A worker that loses Redis puts back the tasks it had received and not started.

Celery's consumer forgets the tasks it holds but has not started (prefetched, or waiting for
their countdown) when the broker connection drops, and Redis redelivers an unacknowledged
task only after the visibility timeout (12 hours): a tile task caught like that left its
tiled job `running` (seen in tests/test_faults.py). Here a real worker (the arguments of
`regiontx worker`, one pool process) loses a real Redis, SIGKILLed and restarted on its
append-only file: once while it runs a task (that task must run once and be acknowledged),
once while it holds a task waiting for its countdown (that task must run once after Redis
is back), and once more while a task runs. worker/redelivery.py.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from service.embedded_redis import EmbeddedRedis
from service.settings import Settings
from tests.stack import stop_process, wait_until
from worker.celery_app import make_celery
from worker.main import celery_argv

REPO = Path(__file__).resolve().parents[1]
QUEUE = "redelivery-test"
PUT_BACK = "put back on their queues"


def _lines(path: Path) -> list[str]:
    return path.read_text().split() if path.exists() else []


def _restart_redis(server: EmbeddedRedis, down_s: float) -> EmbeddedRedis:
    """SIGKILL `server` (after its append-only file caught up), start it again after
    `down_s`; returns the new server."""
    time.sleep(1.5)  # the append-only file is written every second
    assert server.process is not None
    server.process.kill()
    server.process.wait()
    time.sleep(down_s)
    return EmbeddedRedis(server.directory).start()


def _lose_redis_while_it_runs(
    app: Any, server: EmbeddedRedis, path: Path, seconds: float
) -> EmbeddedRedis:
    """Send a task that marks `path` over `seconds`, restart Redis while it runs, wait until
    it ended and was acknowledged; returns the new server."""
    app.send_task("regiontx-test.mark", args=[str(path), seconds], queue=QUEUE)
    wait_until(lambda: _lines(path) == ["start"], 30, f"{path.stem} to start")
    server = _restart_redis(server, 2.0)
    wait_until(lambda: _lines(path) == ["start", "end"], 30, f"{path.stem} to end")
    client = server.client()
    wait_until(lambda: client.hlen("unacked") == 0, 20, f"{path.stem}'s acknowledgement")
    return server


def test_a_worker_that_lost_redis_runs_each_task_it_held_once(tmp_path: Path) -> None:
    server = EmbeddedRedis(tmp_path / "redis").start()
    app = make_celery(Settings(redis_url=server.url, data_dir=str(tmp_path / "data")))
    env = {
        **os.environ,
        "REDIS_URL": server.url,
        "REGIONTX_DATA_DIR": str(tmp_path / "data"),
        "REGIONTX_WORKER_PLUGINS": "tests.worker_plugins",
        "PYTHONPATH": str(REPO),
    }
    options = argparse.Namespace(queues=QUEUE, pool="prefork", name="redelivery@%h",
                                 loglevel="INFO", beat=False)  # fmt: skip
    argv = [sys.executable, "-m", "celery", "-A", "worker.celery_app"]
    argv += celery_argv(options, 1, tmp_path / "data")
    worker_log = tmp_path / "worker.log"
    log = worker_log.open("wb")
    worker = subprocess.Popen(argv, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT,
                              start_new_session=True)  # fmt: skip
    running, waiting = tmp_path / "running.txt", tmp_path / "waiting.txt"
    again = tmp_path / "again.txt"
    try:
        wait_until(lambda: bool(app.control.ping(timeout=0.5)), 60, "the worker to answer")
        # 1. Redis lost while the task runs: it ends once and is acknowledged
        server = _lose_redis_while_it_runs(app, server, running, 5.0)
        client = server.client()
        assert worker.poll() is None, worker_log.read_text()[-3000:]
        assert PUT_BACK not in worker_log.read_text()
        # 2. Redis lost while the worker holds a task waiting for its countdown
        app.send_task("regiontx-test.mark", args=[str(waiting), 0.0], queue=QUEUE, countdown=6)
        wait_until(lambda: client.hlen("unacked") == 1, 10, "the worker to receive the task")
        server = _restart_redis(server, 2.0)
        wait_until(lambda: _lines(waiting) == ["start", "end"], 40, "the held task to run")
        client = server.client()
        wait_until(lambda: client.hlen("unacked") == 0, 20, "the held task's acknowledgement")
        assert f"{PUT_BACK} 1 task(s)" in worker_log.read_text()
        # 3. once more while a task runs: after the first loss, the old channel's own
        # acknowledgement fails (kombu), so the running task's message moved to the new one
        server = _lose_redis_while_it_runs(app, server, again, 4.0)
        time.sleep(2.0)  # a second run of any would start about now
        for path in (running, waiting, again):
            assert _lines(path) == ["start", "end"], path.name
        assert worker_log.read_text().count(PUT_BACK) == 1
        assert worker.poll() is None
    finally:
        stop_process(worker)
        log.close()
        if server.process is not None:
            server.process.kill()
