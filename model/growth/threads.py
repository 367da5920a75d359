"""How many CPU threads the growth network's forward passes use: one, or every usable core
when that is measured to be faster.

Two intra-op threads halve a forward pass on an idle two-core machine, and make it two to
ten times slower when another process holds one of the cores (OpenMP's threads wait for
each other at every operation). No fixed setting is right on both, so `ThreadTuner` times
the calls and keeps the faster choice, trying the other one again now and then so that a
core taken or freed by another process is noticed. The labels do not depend on it (the same
arithmetic in the same order per element; tests/test_grow.py checks it).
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


class ThreadTuner:
    """Chooses, call by call, the thread count whose forward passes cost least per region.

    The first calls try every choice in turn (the very first call of a run is not
    counted: it pays for allocations the later ones reuse); then the cheapest runs, and
    every `probe_every`-th call tries the next-best one again. Costs are exponential moving
    averages of seconds per evaluated region, weighting the newest call by `weight`.
    """

    def __init__(self, choices: tuple[int, ...], probe_every: int = 8, weight: float = 0.5) -> None:
        if not choices:
            raise ValueError("ThreadTuner needs at least one thread count")
        self.choices = tuple(choices)
        self.probe_every = probe_every
        self.weight = weight
        self.cost: dict[int, float] = {}
        self.calls: dict[int, int] = dict.fromkeys(self.choices, 0)
        self._call = 0

    def next_threads(self) -> int:
        """Return the thread count the next forward pass should use."""
        untried = [c for c in self.choices if c not in self.cost]
        if untried:
            # call 0 is the uncounted warm-up: run it with the first choice, measure after
            return self.choices[0] if self._call == 0 else untried[0]
        ranked = sorted(self.choices, key=lambda c: self.cost[c])
        if len(ranked) > 1 and self._call % self.probe_every == 0:
            return ranked[1]
        return ranked[0]

    def record(self, threads: int, seconds: float, regions: int) -> None:
        """Count one forward pass of `regions` regions that took `seconds` with `threads`."""
        first = self._call == 0
        self._call += 1
        self.calls[threads] = self.calls.get(threads, 0) + 1
        if first:
            return
        per_region = seconds / max(regions, 1)
        old = self.cost.get(threads)
        self.cost[threads] = (
            per_region if old is None else self.weight * per_region + (1 - self.weight) * old
        )

    def stats(self) -> dict[str, int]:
        """Return how many forward passes ran with each thread count (keys are counts)."""
        return {str(c): n for c, n in sorted(self.calls.items()) if n}
