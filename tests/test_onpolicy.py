"""On-policy training states (model/training/onpolicy.py) and `regiontx simulate --policy`."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from stack import run_cli

from model.data.synthetic import generate_scene
from model.training.onpolicy import (
    RecordingPolicy,
    load_network_policy,
    onpolicy_scene,
    row_majority,
    voxel_majority,
)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return run_cli("simulate", *args)


def test_voxel_majority_takes_the_most_frequent_instance_and_breaks_ties_low() -> None:
    inverse = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2])
    instances = np.array([5, 3, 5, 7, 2, 0, 0, 4, 4])
    assert voxel_majority(inverse, instances, 4).tolist() == [5, 2, 0, 0]


def test_row_majority_matches_bincount_argmax() -> None:
    rng = np.random.default_rng(0)
    values = rng.integers(0, 6, size=(50, 17))
    expected = [np.bincount(row).argmax() for row in values]
    assert row_majority(values).tolist() == expected


def test_recording_policy_labels_states_from_ground_truth() -> None:
    truth = np.array([0, 1, 1, 1, 2, 2, 0, 1])
    answers = (np.full((2, 4), 0.25, np.float32), np.full((2, 3), 0.75, np.float32))
    seen: list[np.ndarray] = []

    def inner(inl, nb, ii, ni):
        seen.append(ii)
        return answers

    recorder = RecordingPolicy(inner, truth)
    inl_index = np.array([[1, 2, 4, 1], [0, 6, 0, 5]])  # majorities: instance 1, unannotated
    nb_index = np.array([[3, 5, 7], [1, 2, 3]])
    inliers = np.arange(2 * 4 * 13, dtype=np.float32).reshape(2, 4, 13)
    neighbours = np.ones((2, 3, 13), np.float32)
    out = recorder(inliers, neighbours, inl_index, nb_index)
    assert out is answers and len(seen) == 1  # answers come from the wrapped policy
    inl, nb, remove, add = recorder.samples()
    np.testing.assert_array_equal(nb[0], neighbours[0])
    assert recorder.skipped == 1 and len(inl) == 1  # the unannotated state has no answer
    np.testing.assert_array_equal(inl[0], inliers[0])
    assert remove[0].tolist() == [0, 0, 1, 0]
    assert add[0].tolist() == [1, 0, 1]
    with pytest.raises(ValueError, match="no labelled state"):
        RecordingPolicy(inner, truth).samples()


def test_onpolicy_states_are_the_network_growth_labelled_exactly() -> None:
    scene = generate_scene("room", 6000, seed=3)
    policy, meta = load_network_policy("region-transformer", None)
    items = list(
        onpolicy_scene(scene, 0.1, 2, np.random.default_rng(0), policy, meta, rotate=False)
    )
    assert len(items) == 2
    (inl, nb, remove, add, regions), second = items
    assert regions > 3 and len(inl) > 20
    assert inl.shape[1:] == (128, 13) and nb.shape[1:] == (128, 13)
    assert inl.dtype == np.float32 and remove.dtype == np.uint8 and add.dtype == np.uint8
    assert np.isfinite(inl).all() and np.isfinite(nb).all()
    # Labels keep the instance the inliers hold most of: every state keeps some inliers.
    assert (remove.min(axis=1) == 0).all() and remove.mean() < 0.5
    assert 0 < add.mean() < 1
    # The same input, weights and seed give the same states.
    again = next(
        onpolicy_scene(scene, 0.1, 1, np.random.default_rng(0), policy, meta, rotate=False)
    )
    np.testing.assert_array_equal(again[0], inl)
    np.testing.assert_array_equal(again[3], add)
    # Copy 1 is flipped: a different trajectory over the same instances.
    assert len(second[0]) > 0 and not np.array_equal(second[0][:1], inl[:1])


@pytest.mark.parametrize(
    ("units", "unit_options"),
    [("auto", {}), ("none", {}), ("auto", {"color_threshold": "0.1"})],
    ids=["units", "no-units", "colour-units"],
)
def test_onpolicy_growth_votes_over_units_as_inference_does(units: str, unit_options) -> None:
    # One recorded state per evaluation of the batched loop run with the same units: with
    # units on (the default) the recorded trajectory is the unit-voting one.
    from model.geometry.features import compute_features
    from model.growth.grow import grow, growth_config, learned_options
    from model.growth.units import surface_units
    from model.methods import own_frame
    from model.training.samples import augment_xyz

    scene = generate_scene("room", 6000, seed=3)
    policy, meta = load_network_policy("region-transformer", None)
    [(inl, _nb, _remove, _add, regions)] = list(
        onpolicy_scene(
            scene, 0.1, 1, np.random.default_rng(0), policy, meta, rotate=False,
            options={"units": units, **{f"unit.{k}": v for k, v in unit_options.items()}},
        )
    )  # fmt: skip
    xyz = own_frame(augment_xyz(scene.xyz, 0, 0.0))  # the frame inference grows it in
    features, vox = compute_features(xyz, scene.rgb, 0.1)
    unit_ids = surfaces = None
    if units == "auto":
        found = surface_units(xyz, scene.rgb, vox, "region-growing", unit_options, surfaces=True)
        unit_ids, surfaces = found.working, found.surfaces
    # the network's defaults: unit seeds, with the small units of the seed's smooth surface
    options = learned_options("region-transformer", {})
    config = growth_config(meta, meta["network_config"], options, False, 8, 0.1)
    seed = int(np.random.default_rng(0).integers(2**31))
    direct = grow(features, vox.keys, policy, config, seed=seed, units=unit_ids, surfaces=surfaces)
    assert len(inl) == direct.evaluations and regions == direct.regions


def test_cli_on_policy_writes_shards_with_the_policy_recorded(tmp_path: Path) -> None:
    out = tmp_path / "op"
    done = _cli(
        "--dataset", "synthetic-room", "--scenes", "1", "--scene-points", "6000",
        "--augment", "1", "--policy", "lrgnet", "--out", str(out), "--no-progress",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    meta = json.loads((out / "meta.json").read_text())
    [source] = meta["sources"]
    assert source["policy"] == "lrgnet" and source["weights"].endswith("lrgnet.pt")
    assert source["units"] == "auto"
    assert "mistake_probabilities" not in meta  # no noisy ground truth was used
    shards = sorted(out.glob("shard-*.npz"))
    with np.load(shards[0]) as z:
        assert z["inliers"].shape[1:] == (128, 13) and len(z["add"]) == source["samples"] > 0


def test_cli_on_policy_unit_options_reach_the_units(tmp_path: Path) -> None:
    common = ["--dataset", "synthetic-room", "--scenes", "1", "--scene-points", "6000",
              "--augment", "1", "--policy", "lrgnet", "--no-progress"]  # fmt: skip
    out = tmp_path / "colour"
    done = _cli(*common, "--unit-option", "color_threshold=0.1", "--out", str(out))
    assert done.returncode == 0, done.stderr
    [source] = json.loads((out / "meta.json").read_text())["sources"]
    assert source["unit_options"] == {"color_threshold": "0.1"}
    for bad in (["--unit-option", "color_threshold"], ["--unit-option", "=0.1"]):
        done = _cli(*common, *bad, "--out", str(tmp_path / "bad"))
        assert done.returncode == 2 and "NAME=VALUE" in done.stderr, done.stderr
    done = _cli(*common, "--unit-option", "color_threshold=-1", "--out", str(tmp_path / "neg"))
    assert done.returncode == 2 and "color_threshold" in done.stderr
    assert "Traceback" not in done.stderr
    done = _cli(*common, "--units", "none", "--unit-option", "color_threshold=0.1",
                "--out", str(tmp_path / "none"))  # fmt: skip
    assert done.returncode == 2 and "--unit-option" in done.stderr


def test_cli_on_policy_bad_input_is_a_clear_error(tmp_path: Path) -> None:
    common = ["--dataset", "synthetic-room", "--scenes", "1", "--scene-points", "4000"]
    done = _cli(*common, "--policy", "lrgnet", "--points", "64", "--out", str(tmp_path / "a"))
    assert done.returncode == 2 and "--points" in done.stderr and "Traceback" not in done.stderr
    done = _cli(
        *common, "--policy", "region-transformer", "--weights", str(tmp_path / "none.pt"),
        "--out", str(tmp_path / "b"),
    )  # fmt: skip
    assert done.returncode == 2 and "not found" in done.stderr and "Traceback" not in done.stderr
    done = _cli(*common, "--policy", "oracle", "--out", str(tmp_path / "c"))
    assert done.returncode == 2 and "--policy" in done.stderr


def test_cli_on_policy_grow_options_reach_the_growth(tmp_path: Path) -> None:
    common = ["--dataset", "synthetic-room", "--scenes", "1", "--scene-points", "6000",
              "--augment", "1", "--policy", "lrgnet", "--no-progress"]  # fmt: skip
    samples = {}
    for name, extra in (("default", []), ("units", ["--grow-option", "unit_seeds=true"])):
        out = tmp_path / name
        done = _cli(*common, *extra, "--out", str(out))
        assert done.returncode == 0, done.stderr
        [source] = json.loads((out / "meta.json").read_text())["sources"]
        samples[name] = source["samples"]
        assert source.get("grow_options", {}) == ({"unit_seeds": "true"} if extra else {})
    assert samples["units"] < samples["default"]  # unit seeds need fewer evaluations
    for bad, message in (
        (["--grow-option", "unit_seeds"], "NAME=VALUE"),
        (["--grow-option", "no_such_option=1"], "no_such_option"),
        (["--grow-option", "step_cap=3"], "step_cap"),  # simulate's own --step-cap
        (["--grow-option", "unit_snap=true"], "unit_snap"),  # a post rule, after growth
        (["--grow-option", "unit_seeds=maybe"], "unit_seeds"),
    ):
        done = _cli(*common, *bad, "--out", str(tmp_path / "bad"))
        assert done.returncode == 2 and message in done.stderr, done.stderr
        assert "Traceback" not in done.stderr
    done = _cli(*common[:6], "--grow-option", "unit_seeds=true", "--out", str(tmp_path / "gt"))
    assert done.returncode == 2 and "--grow-option" in done.stderr


class _AddAll:
    """Adds every neighbour (probability 0.9) and never removes: growth does not depend on
    which points are sampled, so runs with other seeds grow the same regions."""

    def __call__(self, inl, nb, inlier_index, neighbour_index):
        return np.zeros(inl.shape[:2], np.float32), np.full(nb.shape[:2], 0.9, np.float32)


def test_onpolicy_recording_tiles_a_wide_cloud_as_inference_does() -> None:
    from model.growth.grow import segment_with_network
    from model.training.samples import augment_xyz

    scene = generate_scene("industrial", 20_000, seed=0)
    assert np.ptp(scene.xyz[:, :2], axis=0).max() > 15  # wider than 1.5 tiles of 10 m
    meta = {"arch": "region-transformer", "inlier_points": 32, "neighbour_points": 32}
    sets = {"inlier_points": 32, "neighbour_points": 32}
    recorded = {}
    inferred = {}
    for name, options in (("tiled", {}), ("whole", {"tile_extent": 0})):
        [(inl, _nb, _remove, _add, regions)] = list(
            onpolicy_scene(
                scene, 0.1, 1, np.random.default_rng(0), _AddAll(), meta, rotate=False,
                options=options,
            )
        )  # fmt: skip
        assert len(inl) > 0
        recorded[name] = regions
        result = segment_with_network(
            "region-transformer", augment_xyz(scene.xyz, 0, 0.0), scene.rgb, voxel_size=0.1,
            policy=_AddAll(), **sets, **options,
        )  # fmt: skip
        inferred[name] = result.stats
    assert inferred["tiled"]["tiles"] > 1 and "tiles" not in inferred["whole"]
    # The recorded growth is the one inference runs: region for region, tiles included.
    assert recorded["tiled"] == inferred["tiled"]["regions"]
    assert recorded["whole"] == inferred["whole"]["regions"]
    assert recorded["tiled"] != recorded["whole"]
