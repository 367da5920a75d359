"""Training-data simulation on generated and real scenes, and the `regiontx simulate` CLI."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
from stack import run_cli

from model.data.scene import Scene
from model.data.synthetic import generate_scene
from model.geometry.features import compute_features
from model.training.samples import augment_xyz
from model.training.simulate import simulate_scene, simulate_trajectories


def _cli(*args: str) -> subprocess.CompletedProcess:
    return run_cli("simulate", *args)


def test_augment_gives_eight_distinct_rigid_transforms() -> None:
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(50, 3))
    outs = [augment_xyz(xyz, code, 0.0) for code in range(8)]
    for out in outs:
        d0 = np.linalg.norm(xyz[1:] - xyz[:-1], axis=1)
        np.testing.assert_allclose(np.linalg.norm(out[1:] - out[:-1], axis=1), d0)
        np.testing.assert_array_equal(out[:, 2], xyz[:, 2])
    flat = np.stack([o.ravel() for o in outs])
    assert len(np.unique(flat.round(9), axis=0)) == 8
    rotated = augment_xyz(xyz, 0, np.pi / 2)
    centre = (xyz[:, :2].min(0) + xyz[:, :2].max(0)) / 2
    np.testing.assert_allclose(rotated[:, 0] - centre[0], -(xyz[:, 1] - centre[1]), atol=1e-12)


def test_trajectory_labels_are_exact_ground_truth() -> None:
    scene = generate_scene("room", 20_000, seed=1)
    feats, vox = compute_features(scene.xyz, scene.rgb, 0.1)
    gt = scene.instances[vox.representative]
    traj = simulate_trajectories(
        vox.keys, feats[:, :3].astype(np.float64), gt, np.random.default_rng(0)
    )
    assert len(traj.target) > 100
    assert traj.regions >= len(np.unique(gt)) // 2
    # The first sample of every region starts at its seed: an inlier of the target instance.
    first = np.r_[True, traj.target[1:] != traj.target[:-1]]
    assert np.all(gt[traj.inlier_index[first, 0]] == traj.target[first])
    add = gt[traj.neighbour_index] == traj.target[:, None]
    assert 0.05 < add.mean() < 0.95


def test_simulate_scene_is_deterministic_and_normalized() -> None:
    scene = generate_scene("room", 8_000, seed=2)
    a = list(simulate_scene(scene, 0.1, 2, np.random.default_rng(5)))
    b = list(simulate_scene(scene, 0.1, 2, np.random.default_rng(5)))
    assert len(a) == 2
    for (ia, na, ra, aa, _), (ib, nb, rb, ab, _) in zip(a, b, strict=True):
        np.testing.assert_array_equal(ia, ib)
        np.testing.assert_array_equal(na, nb)
        np.testing.assert_array_equal(ra, rb)
        np.testing.assert_array_equal(aa, ab)
    inl = a[0][0]
    assert inl.shape[1:] == (128, 13)
    # x, y and cols 6.. are re-centred on the inlier median; z and room coords are not.
    np.testing.assert_allclose(np.median(inl[:, :, [0, 1, 12]], axis=1), 0.0, atol=1e-4)
    assert np.abs(np.median(inl[:, :, 2], axis=1)).max() > 0.1


def test_an_unannotated_copy_yields_empty_samples_in_the_shard_layout() -> None:
    scene = generate_scene("room", 3_000, seed=4)
    labelled = next(simulate_scene(scene, 0.1, 1, np.random.default_rng(0), inlier_points=32))
    bare = Scene("bare", scene.xyz, scene.rgb, np.zeros(len(scene), np.int64))
    *empty, regions = next(simulate_scene(bare, 0.1, 1, np.random.default_rng(0)))
    assert regions == 0
    assert [a.shape for a in empty] == [(0, 128, 13), (0, 128, 13), (0, 128), (0, 128)]
    assert [a.dtype for a in empty] == [a.dtype for a in labelled[:4]]
    assert [a.shape[2:] for a in empty[:2]] == [a.shape[2:] for a in labelled[:2]]


def test_cli_writes_shards_and_meta(tmp_path: Path) -> None:
    out = tmp_path / "shards"
    args = [
        "--dataset",
        "synthetic-room",
        "--scenes",
        "1",
        "--scene-points",
        "8000",
        "--augment",
        "2",
        "--points",
        "64",
        "--shard-samples",
        "200",
        "--out",
        str(out),
        "--no-progress",
    ]
    done = _cli(*args)
    assert done.returncode == 0, done.stderr
    meta = json.loads((out / "meta.json").read_text())
    shards = sorted(out.glob("shard-*.npz"))
    assert meta["inlier_points"] == meta["neighbour_points"] == 64
    assert meta["voxel_size"] == 0.1
    assert len(shards) == meta["shards"] >= 1
    total = 0
    for path in shards:
        with np.load(path) as z:
            assert z["inliers"].dtype == np.float16 and z["inliers"].shape[1:] == (64, 13)
            assert z["neighbours"].shape[1:] == (64, 13)
            assert z["remove"].dtype == np.uint8 and z["add"].dtype == np.uint8
            assert len(z["add"]) == len(z["inliers"]) == len(z["remove"])
            total += len(z["add"])
    assert total == meta["samples"] > 0
    # A second run into the same directory is refused, then appended with --append.
    again = _cli(*args)
    assert again.returncode != 0 and "--append" in again.stderr
    appended = _cli(*args, "--append", "--seed", "1")
    assert appended.returncode == 0, appended.stderr
    meta2 = json.loads((out / "meta.json").read_text())
    assert len(meta2["sources"]) == 2 and meta2["samples"] > meta["samples"]


def test_cli_bad_input_is_a_clear_error(tmp_path: Path) -> None:
    done = _cli("--dataset", "no-such-set", "--out", str(tmp_path / "x"), "--no-progress")
    assert done.returncode != 0
    assert "unknown dataset" in done.stderr and "Traceback" not in done.stderr
    done = _cli(
        "--dataset",
        "synthetic-room",
        "--scenes",
        "1",
        "--augment",
        "0",
        "--out",
        str(tmp_path / "y"),
        "--no-progress",
    )
    assert done.returncode != 0 and "--augment" in done.stderr


def test_real_scan_simulation(scannet_dir: Path) -> None:
    vert = np.load(scannet_dir / "scene0005_00_vert.npy")
    ins = np.load(scannet_dir / "scene0005_00_ins_label.npy").astype(np.int64)
    scene = Scene(
        "scene0005_00", vert[:, :3].astype(np.float64), vert[:, 3:6].astype(np.uint8), ins
    )
    [(inl, nb, remove, add, regions)] = list(
        simulate_scene(scene, 0.1, 1, np.random.default_rng(0))
    )
    assert regions > 20 and len(inl) > 500
    assert np.isfinite(inl).all() and np.isfinite(nb).all()
    assert 0.02 < remove.mean() < 0.6 and 0.05 < add.mean() < 0.95
