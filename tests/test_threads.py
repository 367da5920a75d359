"""CPU threads of the growth network: the ThreadTuner's choices, and labels that do not
depend on them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.data.synthetic import generate_scene
from model.growth import grow as grow_module
from model.growth import threads
from model.growth.threads import ThreadTuner, thread_choices
from model.methods import get_method


def _drive(tuner: ThreadTuner, cost: dict[int, float], calls: int) -> list[int]:
    """Return the thread counts `tuner` picks over `calls` calls of 4 regions each costing
    cost[threads] seconds per region."""
    picked = []
    for _ in range(calls):
        t = tuner.next_threads()
        picked.append(t)
        tuner.record(t, 4 * cost[t], 4)
    return picked


def test_the_tuner_tries_each_choice_then_keeps_the_cheaper_and_probes_the_other() -> None:
    tuner = ThreadTuner((1, 2), probe_every=8)
    picked = _drive(tuner, {1: 0.02, 2: 0.01}, 40)
    assert picked[:3] == [1, 1, 2]  # warm-up (not counted), one timed call each
    assert picked[3:11] == [2] * 8
    probes = [i for i, t in enumerate(picked) if t == 1 and i > 2]
    assert probes == [11, 28]  # after 8 calls, then (the probe lost) after 16
    assert tuner.stats() == {"1": 4, "2": 36}


def test_a_losing_probe_doubles_the_wait_and_a_winning_one_resets_it() -> None:
    tuner = ThreadTuner((1, 2), probe_every=4, max_probe_every=16)
    picked = _drive(tuner, {1: 0.01, 2: 0.05}, 60)  # two threads stay worse
    probes = [i for i, t in enumerate(picked) if t == 2]
    assert probes[:4] == [2, 11, 28, 45]  # waits of 8, 16, then capped at 16
    assert tuner.next_threads() == 1


def test_the_tuner_follows_a_core_taken_and_freed_by_another_process() -> None:
    tuner = ThreadTuner((1, 2), probe_every=4)
    _drive(tuner, {1: 0.02, 2: 0.01}, 10)
    assert tuner.next_threads() == 2
    picked = _drive(tuner, {1: 0.02, 2: 0.06}, 12)  # another process took a core
    assert picked[-4:] == [1] * 4
    picked = _drive(tuner, {1: 0.02, 2: 0.01}, 40)  # and left it again
    assert picked[-4:] == [2] * 4


def test_small_batches_neither_set_a_cost_nor_serve_as_a_probe() -> None:
    """The last calls of a scan hold one or two regions, whose fixed cost per call weighs
    more per region: timed, such a call made two threads look slower than one."""
    tuner = ThreadTuner((1, 2), probe_every=4)
    cost = {1: 0.02, 2: 0.01}
    _drive(tuner, cost, 10)
    assert tuner.next_threads(8) == 2
    for _ in range(20):  # 1-region calls that cost 5x per region on two threads
        t = tuner.next_threads(1)
        assert t == 2  # never probed on a call this small
        tuner.record(t, 0.05, 1)
    assert tuner.cost[2] == pytest.approx(0.01)  # and not timed either
    # the probe that came due during the small calls runs on the next full-sized one
    assert tuner.next_threads(4) == 1
    tuner.record(1, 4 * cost[1], 4)
    assert tuner.next_threads(4) == 2


def test_a_tuner_made_on_a_busy_machine_waits_before_timing_more_threads() -> None:
    tuner = ThreadTuner((1, 2), probe_every=8, busy=True)
    picked = _drive(tuner, {1: 0.02, 2: 0.01}, 12)
    assert picked.index(2) == 9 and picked[-2:] == [2, 2]


def test_thread_choices_are_one_thread_in_tile_processes_and_on_one_core(monkeypatch) -> None:
    monkeypatch.setattr(threads, "usable_cores", lambda: 4)
    assert thread_choices() == (1, 4)
    monkeypatch.setenv(threads.TILE_PROCESS_ENV, "1")
    assert thread_choices() == (1,)
    monkeypatch.delenv(threads.TILE_PROCESS_ENV)
    monkeypatch.setattr(threads, "usable_cores", lambda: 1)
    assert thread_choices() == (1,)
    with pytest.raises(ValueError, match="at least one"):
        ThreadTuner(())


def test_labels_do_not_depend_on_the_thread_count(monkeypatch) -> None:
    """The shipped file on a generated room: tuned threads (1 and 2, whatever the cores
    here) give exactly the labels of one fixed thread, and the stats say what ran."""
    before = torch.get_num_threads()
    monkeypatch.setattr(grow_module, "thread_choices", lambda: (1, 2))
    # a fresh tuner that probes often, whatever the load of the machine running the tests
    monkeypatch.setattr(grow_module, "process_tuner", lambda c: ThreadTuner(c, probe_every=2))
    scene = generate_scene("room", 20_000, seed=3)
    method = get_method("region-transformer")
    try:
        fixed = method(scene.xyz, scene.rgb, device="cpu", threads=1)
        tuned = method(scene.xyz, scene.rgb, device="cpu")
    finally:
        torch.set_num_threads(before)
    np.testing.assert_array_equal(tuned.labels, fixed.labels)
    assert fixed.stats["threads"] == {"1": fixed.stats["network_calls"]}
    assert set(tuned.stats["threads"]) == {"1", "2"}
    assert sum(tuned.stats["threads"].values()) == tuned.stats["network_calls"]
