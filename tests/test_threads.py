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
    picked = _drive(tuner, {1: 0.02, 2: 0.01}, 24)
    assert picked[:3] == [1, 1, 2]  # warm-up (not counted), then one timed call each
    assert picked[3:8] == [2] * 5
    assert [i for i, t in enumerate(picked) if t == 1 and i > 2] == [8, 16]  # the probes
    assert tuner.stats() == {"1": 4, "2": 20}


def test_the_tuner_moves_to_one_thread_when_the_other_core_gets_busy() -> None:
    tuner = ThreadTuner((1, 2), probe_every=4)
    _drive(tuner, {1: 0.02, 2: 0.01}, 10)
    assert tuner.next_threads() == 2
    picked = _drive(tuner, {1: 0.02, 2: 0.06}, 12)  # another process took a core
    assert picked[-4:].count(1) >= 3
    picked = _drive(tuner, {1: 0.02, 2: 0.01}, 20)  # and left it again
    assert picked[-4:].count(2) >= 3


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
