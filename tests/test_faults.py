"""The fault bench (bench/faults.py) in small: one SIGKILL of each part of a real
`regiontx serve` (worker pool process, worker main, API, Redis, the whole stack) with jobs
queued and running; every job must succeed, be announced once, and leave nothing in tmp.
Then the same for tiled jobs (a chord of tile tasks and a merge task) with Redis killed and
held down while their tiles run and while their merge runs.
The full runs (20 rounds each) are `python bench/faults.py` and `python bench/faults.py
--tiled --redis-down 10`, results in docs/reliability.md.
"""

from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))

import faults  # noqa: E402


def test_every_job_survives_one_kill_of_each_part(tmp_path: Path) -> None:
    results = faults.run_bench(
        1, faults.FAULTS, n_jobs=2, timeout_s=90, root=tmp_path, progress=False, job_seconds=1.0
    )
    assert [r.fault for r in results] == list(faults.FAULTS)
    failed = [r.__dict__ for r in results if not r.ok]
    assert not failed, (
        f"{faults.summary(results)}\n{failed}\n" + ((tmp_path / "serve.log").read_text()[-3000:])
    )
    for result in results:
        assert result.killed and result.recovered_s is not None
        assert len(result.jobs) == 2 and set(result.statuses.values()) == {"succeeded"}


def test_every_tiled_job_survives_redis_down_during_its_tiles_and_its_merge(
    tmp_path: Path,
) -> None:
    # Redis held down 10 s, mostly longer than redis-py's own reconnect retries (3, with
    # random backoff), so the tile and merge tasks see it gone; with the supervisor's
    # immediate restart they mostly would not.
    chord_faults = ("tiles-redis", "merge-redis")  # split-redis needs a large cloud: bench only
    results = faults.run_bench(
        1,
        chord_faults,
        n_jobs=2,
        timeout_s=90,
        root=tmp_path,
        progress=False,
        tile_seconds=0.3,
        redis_down_s=10.0,
    )
    assert [r.fault for r in results] == list(chord_faults)
    failed = [r.__dict__ for r in results if not r.ok]
    assert not failed, (
        f"{faults.summary(results)}\n{failed}\n" + ((tmp_path / "serve.log").read_text()[-3000:])
    )
    assert [r.killed_during for r in results] == ["segmenting", "writing"]
    for result in results:
        assert len(result.jobs) == 2 and set(result.statuses.values()) == {"succeeded"}
