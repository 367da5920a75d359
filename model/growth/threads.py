"""How many CPU threads the growth network's forward passes use: one, or every usable core
when that is measured to be faster.

Two intra-op threads halve a forward pass on an idle two-core machine, and make it two to
ten times slower when another process holds one of the cores (OpenMP's threads wait for
each other at every operation). No fixed setting is right on both, so `ThreadTuner` times
the calls and keeps the faster choice, trying the other one again now and then so that a
core taken or freed by another process is noticed. The labels do not depend on it (the same
arithmetic in the same order per element; tests/test_threads.py checks it).
"""

from __future__ import annotations

import os

# Set in the tile processes of model.large.tiling: their pool already holds the cores.
TILE_PROCESS_ENV = "REGIONTX_TILE_PROCESS"


def usable_cores() -> int:
    """Return the number of cores this process may run on (at least 1)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def in_tile_process() -> bool:
    """Return True inside a tile process of a local tile pool."""
    return bool(os.environ.get(TILE_PROCESS_ENV))


def thread_choices() -> tuple[int, ...]:
    """Return the thread counts worth timing here: (1,) in a tile process or on one core,
    else (1, usable cores)."""
    cores = usable_cores()
    if cores == 1 or in_tile_process():
        return (1,)
    return (1, cores)


def cores_look_busy(cores: int) -> bool:
    """Return True when the last minute's load average says other processes kept more than
    half a core of this machine's `cores` busy besides this one."""
    try:
        return os.getloadavg()[0] > cores - 0.5
    except OSError:  # no load average on this platform: let the timings decide
        return False


class ThreadTuner:
    """Chooses, call by call, the thread count whose forward passes cost least per region.

    Costs are seconds per evaluated region: an exponential moving average (the newest call
    weighted by `weight`) for the choice in use, the probe's own time for a probed one. The
    first call uses one thread and is not counted (it pays for allocations later calls
    reuse); the second times one thread. The other counts are timed next, unless the
    machine looked busy when the tuner was made: then they wait for the first probe. After
    that the cheapest choice runs and the runner-up is probed again after `probe_every`
    calls; each probe that loses doubles that wait (up to `max_probe_every`), so a choice
    that stays worse costs little, and a probe that wins resets it.

    Only calls of at least half the largest batch seen are timed and probed: a call's fixed
    cost weighs more per region in a small batch (the last regions of a scan), and such a
    call once set the two-thread cost above the one-thread cost for the rest of the scan.
    """

    def __init__(
        self,
        choices: tuple[int, ...],
        probe_every: int = 8,
        max_probe_every: int = 256,
        weight: float = 0.5,
        busy: bool = False,
    ) -> None:
        if not choices:
            raise ValueError("ThreadTuner needs at least one thread count")
        self.choices = tuple(choices)
        self.probe_every = probe_every
        self.max_probe_every = max_probe_every
        self.weight = weight
        self.cost: dict[int, float] = {}
        self.calls: dict[int, int] = dict.fromkeys(self.choices, 0)
        self._calls = 0
        self._largest = 0  # the most regions of any call so far
        self._wait = probe_every
        self._until_probe = probe_every if busy else 0

    def _ranked(self) -> list[int]:
        """Return the timed choices, cheapest first."""
        return sorted(self.cost, key=self.cost.__getitem__)

    def _timed(self, regions: int) -> bool:
        """Return True when a call of `regions` regions is big enough to be timed."""
        return 2 * regions >= self._largest

    def next_threads(self, regions: int | None = None) -> int:
        """Return the thread count the next forward pass (of `regions` regions, when known)
        should use."""
        if self._calls < 2:
            return self.choices[0]
        untried = [c for c in self.choices if c not in self.cost]
        ranked = self._ranked()
        if self._until_probe > 0 or len(self.choices) == 1 or not ranked:
            return ranked[0] if ranked else self.choices[0]
        if regions is not None and not self._timed(regions):
            return ranked[0]  # probe on the next call big enough to compare
        return untried[0] if untried else ranked[1]

    def record(self, threads: int, seconds: float, regions: int) -> None:
        """Count one forward pass of `regions` regions that took `seconds` with `threads`."""
        self._calls += 1
        self.calls[threads] = self.calls.get(threads, 0) + 1
        self._largest = max(self._largest, regions)
        if self._calls == 1:
            return  # the warm-up call
        if not self._timed(regions):
            if not self.cost or threads == self._ranked()[0]:
                self._until_probe -= 1  # a call of the pick still counts towards the probe
            return
        probed = bool(self.cost) and threads != self._ranked()[0]
        per_region = seconds / max(regions, 1)
        old = self.cost.get(threads)
        # a probe's cost is its own (the old one is stale); a wrong pick it causes is
        # corrected by the very next call, which updates the pick's own average
        self.cost[threads] = (
            per_region
            if old is None or probed
            else self.weight * per_region + (1 - self.weight) * old
        )
        if not probed:
            self._until_probe -= 1
            return
        won = self._ranked()[0] == threads
        self._wait = self.probe_every if won else min(2 * self._wait, self.max_probe_every)
        self._until_probe = self._wait

    def stats(self) -> dict[str, int]:
        """Return how many forward passes ran with each thread count (keys are counts)."""
        return {str(c): n for c, n in sorted(self.calls.items()) if n}


_TUNERS: dict[tuple[int, ...], ThreadTuner] = {}


def process_tuner(choices: tuple[int, ...]) -> ThreadTuner:
    """Return this process's ThreadTuner for `choices`, made on first use (so what one run
    learned, a worker's next job or the next tile starts from)."""
    tuner = _TUNERS.get(choices)
    if tuner is None:
        tuner = _TUNERS[choices] = ThreadTuner(choices, busy=cores_look_busy(max(choices)))
    return tuner
