"""Leftovers in `$REGIONTX_DATA_DIR/tmp` of processes killed mid-way, and their removal.

A worker killed while writing results leaves its `job-<id>-*` directory, an API killed
during an upload leaves its `form-*` / `upload-*` spool. Three moments clean them up:
- `remove_job_tmp` when a job (re)starts: its earlier attempt's directory is stale;
- `sweep_tmp` in the expiry sweep: directories of jobs that are final or gone, and spools
  older than SPOOL_MAX_AGE_S;
- `clear_tmp` when `regiontx serve` starts its own Redis: nothing of this stack runs yet.
Light: no torch, no Celery.
"""

from __future__ import annotations

import contextlib
import shutil
import time
from collections.abc import Callable
from pathlib import Path

JOB_PREFIX = "job-"
SPOOL_PREFIXES = ("form-", "upload-")
SPOOL_MAX_AGE_S = 24 * 3600
_JOB_ID_LENGTH = 32


def _remove(path: Path) -> bool:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
    return not path.exists()


def job_of(name: str) -> str | None:
    """Return the job id of a `job-<id>-<random>` directory name, or None."""
    if not name.startswith(JOB_PREFIX):
        return None
    job_id = name[len(JOB_PREFIX) : len(JOB_PREFIX) + _JOB_ID_LENGTH]
    return job_id if len(job_id) == _JOB_ID_LENGTH else None


def remove_job_tmp(tmp_dir: Path, job_id: str) -> int:
    """Remove the temp directories earlier attempts of job `job_id` left; returns how many."""
    if not tmp_dir.is_dir():
        return 0
    return sum(_remove(path) for path in tmp_dir.glob(f"{JOB_PREFIX}{job_id}-*"))


def sweep_tmp(
    tmp_dir: Path,
    job_is_live: Callable[[str], bool],
    spool_max_age_s: float = SPOOL_MAX_AGE_S,
    now: float | None = None,
) -> int:
    """Remove stale temp entries; returns how many went.

    A `job-<id>-*` directory goes when `job_is_live(id)` is False (the job is final or gone);
    a spool goes once it is older than `spool_max_age_s` (by modification time).
    """
    if not tmp_dir.is_dir():
        return 0
    moment = time.time() if now is None else now
    removed = 0
    for path in tmp_dir.iterdir():
        job_id = job_of(path.name)
        if job_id is not None:
            if not job_is_live(job_id):
                removed += _remove(path)
        elif path.name.startswith(SPOOL_PREFIXES):
            with contextlib.suppress(FileNotFoundError):
                if moment - path.stat().st_mtime > spool_max_age_s:
                    removed += _remove(path)
    return removed


def clear_tmp(tmp_dir: Path) -> int:
    """Remove every job directory and spool in `tmp_dir`; returns how many went."""
    if not tmp_dir.is_dir():
        return 0
    return sum(
        _remove(path)
        for path in tmp_dir.iterdir()
        if job_of(path.name) is not None or path.name.startswith(SPOOL_PREFIXES)
    )
