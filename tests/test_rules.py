"""Rule selection (model/eval/rules.py, scripts/rule_selection.py): rooms and folds, the
keep/remove criterion on made-up suite rows, how a rule is toggled, and one tiny real run of
the script on a generated scene."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from model.eval import robust, rules
from model.eval.rules import (
    RuleError,
    assess,
    compare,
    default_rules,
    make_folds,
    passes,
    plan_toggle,
    room_of,
    rooms_of_rows,
)

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

import rule_selection  # noqa: E402

# --- rooms and folds ---------------------------------------------------------------------


def test_scans_of_one_scannet_room_are_one_room_and_mosd_scenes_are_rooms() -> None:
    assert room_of("scannet-50k", "scene0005_00") == room_of("scannet-50k", "scene0005_01")
    assert room_of("scannet-50k", "scene0005_00") == room_of("scannet-full", "scene0005_02")
    assert room_of("scannet-50k", "scene0005_00") != room_of("scannet-50k", "scene0004_00")
    assert room_of("mosd", "test51") != room_of("mosd", "test52")
    assert room_of("generated-room", "room-9001") != room_of("generated-room", "room-9002")


def _rows(scans: list[tuple[str, str]]) -> list[dict]:
    return [{"source": s, "scan": n, "variant": "as-is", "seed": 0, "ari": 0.5, "miou": 0.5}
            for s, n in scans]  # fmt: skip


VAL_SCANS = [
    ("scannet-50k", "scene0005_00"),
    ("scannet-50k", "scene0005_01"),
    *[("mosd", f"test{i}") for i in (51, 52, 53, 54)],
    ("generated-room", "room-9001"),
    ("generated-room", "room-9002"),
    ("generated-hall", "industrial-9001"),
    ("generated-hall", "industrial-9002"),
]


def test_folds_partition_the_rooms_and_keep_a_room_together() -> None:
    rooms = rooms_of_rows(_rows(VAL_SCANS))
    assert len(rooms) == 9  # ScanNet 0005 (two scans), four mOSD scenes, four generated
    folds = make_folds(rooms, 3)
    assert sorted(r for f in folds for r in f) == sorted(rooms)
    assert [len(f) for f in folds] == [3, 3, 3]
    scannet = [i for i, f in enumerate(folds) if "scannet:scene0005" in f]
    assert len(scannet) == 1
    mosd_folds = {i for i, f in enumerate(folds) for r in f if r.startswith("mosd:")}
    assert len(mosd_folds) == 3  # four mOSD scenes spread over the three folds


def test_too_few_rooms_for_the_folds_is_an_error() -> None:
    with pytest.raises(RuleError, match="room"):
        make_folds(["mosd:test51", "mosd:test52"], 3)
    with pytest.raises(RuleError):
        make_folds(["a", "b", "c"], 1)


# --- the criterion ---------------------------------------------------------------------------


def _suite(scores: dict[tuple[str, str], dict[str, float]]) -> list[dict]:
    """Rows for {(source, scan): {variant: ari}} (mIoU = ARI)."""
    return [
        {"source": s, "scan": n, "variant": v, "seed": 0, "ari": a, "miou": a}
        for (s, n), by_variant in scores.items()
        for v, a in by_variant.items()
    ]


def _shifted(base: dict, change: dict[str, float]) -> dict:
    return {scan: {v: a + change.get(v, 0.0) for v, a in vs.items()} for scan, vs in base.items()}


BASE = {
    ("mosd", "test51"): {"as-is": 0.8, "rotated": 0.7, "noise-5mm": 0.4},
    ("mosd", "test52"): {"as-is": 0.9, "rotated": 0.6, "noise-5mm": 0.5},
    ("generated-room", "room-9001"): {"as-is": 0.7, "rotated": 0.7, "noise-5mm": 0.3},
}


def test_passes_needs_a_higher_mean_and_no_family_down_past_the_tolerance() -> None:
    assert passes(0.01, {"a": 0.02, "b": -0.004}, 0.005)
    assert not passes(0.0, {"a": 0.0}, 0.005)  # no effect: not kept
    assert not passes(-0.01, {"a": -0.01}, 0.005)
    assert not passes(0.05, {"a": 0.2, "b": -0.006}, 0.005)  # family veto


def test_compare_keeps_a_rule_that_helps_every_family() -> None:
    found = compare(_suite(_shifted(BASE, {"as-is": 0.03, "rotated": 0.01})), _suite(BASE))
    assert found["keep"]
    assert found["mean"] == pytest.approx((0.03 + 0.01) / 3)
    assert found["worst_family"] == "noise-5mm" and found["worst"] == pytest.approx(0.0)


def test_compare_removes_a_rule_that_lowers_the_mean() -> None:
    found = compare(_suite(_shifted(BASE, {"as-is": 0.01, "rotated": -0.04})), _suite(BASE))
    assert not found["keep"] and found["mean"] < 0


def test_compare_vetoes_a_rule_that_drops_one_family_too_far() -> None:
    found = compare(_suite(_shifted(BASE, {"as-is": 0.06, "noise-5mm": -0.01})), _suite(BASE))
    assert found["mean"] > 0
    assert not found["keep"]
    assert found["worst_family"] == "noise-5mm" and found["worst"] == pytest.approx(-0.01)


def test_assess_takes_each_fold_decision_on_the_other_folds() -> None:
    # The rule helps on both mOSD scenes and hurts the generated room as much: a fold that
    # holds out one mOSD scene sees no gain and removes it; the fold that holds out the room
    # keeps it, and so do all rooms together (every family +0.02/3).
    scores = _shifted(BASE, {})
    scores[("mosd", "test51")] = {v: a + 0.02 for v, a in BASE[("mosd", "test51")].items()}
    scores[("mosd", "test52")] = {v: a + 0.02 for v, a in BASE[("mosd", "test52")].items()}
    scores[("generated-room", "room-9001")] = {
        v: a - 0.02 for v, a in BASE[("generated-room", "room-9001")].items()
    }
    folds = [["mosd:test51"], ["mosd:test52"], ["generated-room:room-9001"]]
    found = assess(_suite(scores), _suite(BASE), True, folds)
    assert [f["keep"] for f in found["folds"]] == [False, False, True]
    assert found["folds"][2]["held_out"]["mean"] == pytest.approx(-0.02)
    assert found["keep"] is True
    assert found["all"]["worst"] == pytest.approx(0.02 / 3)
    assert found["agree"] is False
    # A rule off by default: the toggled run is the one with the rule.
    flipped = assess(_suite(BASE), _suite(scores), False, folds)
    assert flipped["all"]["mean"] == pytest.approx(found["all"]["mean"])


def test_assess_refuses_runs_over_different_scans() -> None:
    fewer = {k: v for k, v in BASE.items() if k[1] != "test52"}
    with pytest.raises(RuleError, match="different"):
        assess(_suite(BASE), _suite(fewer), True, [["mosd:test51"], ["mosd:test52"]])


# --- toggles ---------------------------------------------------------------------------------


def test_toggling_a_prerequisite_off_turns_its_dependants_off() -> None:
    toggle = plan_toggle("lrgnet", "surface_snap")  # on by default there
    assert toggle.options == {"surface_snap": False, "guest_surfaces": False}
    assert toggle.implied == ("guest_surfaces",) and toggle.on_by_default
    # off by default for the region-transformer: the toggle turns it on, nothing implied
    toggle = plan_toggle("region-transformer", "surface_snap")
    assert toggle.options == {"surface_snap": True} and not toggle.on_by_default
    votes = plan_toggle("region-transformer", "unit_votes")
    assert {"unit_seeds", "skip_declined", "join_shared_units"} <= set(votes.implied)
    assert "unit_settle" not in votes.implied  # off by default: nothing to turn off
    settle = plan_toggle("region-transformer", "unit_settle")  # the toggle turns it on
    assert settle.options == {"unit_settle": True} and not settle.on_by_default


def test_derived_options_that_follow_a_rule_are_held_at_their_defaults() -> None:
    toggle = plan_toggle("region-transformer", "unit_seeds")
    assert toggle.options == {
        "unit_seeds": False,
        "single_seed_inliers": False,
        "stall_on_best": True,
        "join_shared_units": True,
    }
    assert toggle.pinned == ("single_seed_inliers", "stall_on_best", "join_shared_units")


def test_rules_that_cannot_be_toggled_are_errors() -> None:
    with pytest.raises(RuleError, match="no option"):
        plan_toggle("region-transformer", "no_such_rule")
    with pytest.raises(RuleError, match="not a bool"):
        plan_toggle("region-transformer", "seed_fragments")
    with pytest.raises(RuleError, match="already the default"):
        plan_toggle("region-transformer", "seed_fragments=0")
    # A rule that is off by default is toggled on by its value: the default run is the one
    # without it.
    toggle = plan_toggle("region-transformer", "seed_fragments=100")
    assert toggle.options == {"seed_fragments": 100} and not toggle.on_by_default


def test_a_rule_without_effect_under_the_defaults_is_not_a_rule() -> None:
    # surface_snap is off for the region-transformer, so guest_surfaces (which needs it)
    # does nothing: toggling it would only run the defaults again under another name.
    assert "guest_surfaces" not in default_rules("region-transformer")
    assert "guest_surfaces" in default_rules("lrgnet")
    with pytest.raises(RuleError, match=r"no effect under the defaults.*surface_snap true"):
        plan_toggle("region-transformer", "guest_surfaces")
    assert plan_toggle("lrgnet", "guest_surfaces").options == {"guest_surfaces": False}


# --- the script, end to end --------------------------------------------------------------


def test_script_runs_resumes_and_writes_the_table(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.setitem(robust.GENERATED_POINTS, "room", 600)
    out, table = tmp_path / "rules.json", tmp_path / "rules.md"
    argv = ["--method", "region-transformer", "--rules", "detached_snap", "--folds", "2"]
    argv += ["--sources", "generated-room", "--variants", "as-is", "--option", "threads=1"]
    argv += ["--json", str(out), "--markdown", str(table)]
    assert rule_selection.main(argv) == 0
    stored = json.loads(out.read_text())
    assert set(stored["runs"]) == {"default", "detached_snap"}
    toggled = stored["runs"]["detached_snap"]
    assert toggled["options"] == {"threads": 1, "detached_snap": False, "small_guests": False}
    assert {(r["scan"], r["variant"]) for r in toggled["rows"]} == {
        ("room-9001", "as-is"),
        ("room-9002", "as-is"),
    }
    assert all(0.0 <= r["miou"] <= 1.0 for r in toggled["rows"])
    text = table.read_text()
    assert "`detached_snap`" in text and "small_guests off (needs it)" in text
    assert "Fold 1: generated-room:room-9001" in text
    decided = stored["selection"]["rules"]["detached_snap"]
    assert len(decided["folds"]) == 2 and isinstance(decided["keep"], bool)

    def no_more_runs(*args, **kwargs):
        raise AssertionError("a stored run was run again")

    monkeypatch.setattr(rules, "suite_rows", no_more_runs)
    capsys.readouterr()
    assert rule_selection.main(argv) == 0  # resumed: nothing left to run
    assert capsys.readouterr().out.strip() == text.strip()
    more = [a if a != "detached_snap" else "detached_snap,unit_snap" for a in argv]
    assert rule_selection.main([*more, "--no-run"]) == 0
    assert "| `unit_snap` | | not run |" in capsys.readouterr().out


def test_runs_of_one_seed_each_are_joined_into_one_selection(
    tmp_path: Path, monkeypatch, capsys
) -> None:
    monkeypatch.setitem(robust.GENERATED_POINTS, "room", 600)
    base = ["--method", "region-transformer", "--rules", "detached_snap", "--folds", "2"]
    base += ["--sources", "generated-room", "--variants", "as-is", "--option", "threads=1"]
    per_seed = [tmp_path / "s0.json", tmp_path / "s1.json"]
    for seed, path in enumerate(per_seed):
        assert rule_selection.main([*base, "--seeds", str(seed), "--json", str(path)]) == 0

    def no_more_runs(*args, **kwargs):
        raise AssertionError("a joined run was run again")

    monkeypatch.setattr(rules, "suite_rows", no_more_runs)
    both = tmp_path / "both.json"
    argv = [*base, "--seeds", "0,1", "--json", str(both), "--join", *map(str, per_seed)]
    capsys.readouterr()
    assert rule_selection.main(argv) == 0
    assert "joined default, detached_snap over seeds 0,1" in capsys.readouterr().err
    stored = json.loads(both.read_text())
    for name in ("default", "detached_snap"):
        rows = stored["runs"][name]["rows"]
        assert sorted({r["seed"] for r in rows}) == [0, 1] and len(rows) == 4
        singles = [json.loads(p.read_text())["runs"][name]["rows"] for p in per_seed]
        assert rows == singles[0] + singles[1]
    assert stored["selection"]["rules"]["detached_snap"] is not None
    # Seeds that overlap, or do not make up --seeds, are a message and exit 2.
    overlap = [*base, "--seeds", "0,1", "--json", str(both), "--join", str(per_seed[0])]
    assert rule_selection.main([*overlap, str(per_seed[0])]) == 2
    assert "each seed once" in capsys.readouterr().err
    assert rule_selection.main([*base, "--seeds", "0,1,2", "--json", str(both), "--join",
                                *map(str, per_seed)]) == 2  # fmt: skip
    assert rule_selection.main([*argv[:-2], str(tmp_path / "absent.json")]) == 2
    assert "absent.json" in capsys.readouterr().err


def test_script_bad_input_is_a_message_and_exit_2(tmp_path: Path, capsys) -> None:
    out = str(tmp_path / "x.json")
    assert rule_selection.main(["--method", "region-transformer", "--rules", "nope",
                                "--json", out]) == 2  # fmt: skip
    assert "no option 'nope'" in capsys.readouterr().err
    assert rule_selection.main(["--method", "bogus", "--json", out]) == 2
    assert "unknown method" in capsys.readouterr().err
