"""A wall-clock limit on reading one job's input, so a file no reader check caught cannot hold
a worker for the whole task time limit.

`read_time_limit(seconds)` arms SIGALRM (an interval timer) around the read; when it fires,
`ReadTimeLimitError` (a PointCloudError, so the job fails as `invalid-input`) is raised in
the reading code. Celery's prefork children run tasks on their main thread, where signals
are delivered; elsewhere (a thread pool) the limit is not armed and the task time limit is
what remains. A read stuck inside one C call is interrupted when that call returns.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

from model.io import PointCloudError


class ReadTimeLimitError(PointCloudError):
    """Reading the input took longer than REGIONTX_READ_TIME_LIMIT seconds."""


@contextmanager
def read_time_limit(seconds: float) -> Iterator[bool]:
    """Run the block under a `seconds` wall-clock limit; yields whether the limit is armed."""
    if seconds <= 0 or threading.current_thread() is not threading.main_thread():
        yield False
        return

    def expired(signum: int, frame: FrameType | None) -> None:
        raise ReadTimeLimitError(
            f"reading the input took longer than {seconds:g} s (REGIONTX_READ_TIME_LIMIT); "
            "the file is too large for this worker or malformed"
        )

    previous = signal.signal(signal.SIGALRM, expired)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield True
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
