"""`regiontx segment` and `regiontx eval` as real processes, on generated files and real scans."""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from model.data.synthetic import generate_scene
from model.io import PointCloud, read_point_cloud, write_point_cloud

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}


def regiontx(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """Run `regiontx ARGS` in a fresh interpreter; returns the finished process."""
    return subprocess.run(
        [sys.executable, "-m", "service.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=ENV,
        cwd=REPO,
    )


def assert_clean_failure(proc: subprocess.CompletedProcess, message: str) -> None:
    assert proc.returncode != 0
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr


def in_process(capsys, *args: str) -> subprocess.CompletedProcess:
    """Run `regiontx ARGS` through service.cli.main in this process (fast bad-input checks)."""
    from service.cli import main

    code = main(list(args))
    out = capsys.readouterr()
    return subprocess.CompletedProcess(list(args), code, out.out, out.err)


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> tuple[Path, Path, np.ndarray]:
    """A generated room as PLY with a ground-truth file, a few points made NaN."""
    folder = tmp_path_factory.mktemp("room")
    scene = generate_scene("room", 30_000, seed=3)
    xyz = scene.xyz.copy()
    xyz[:50] = np.nan
    cloud_path, gt_path = folder / "room.ply", folder / "gt.npy"
    write_point_cloud(cloud_path, PointCloud(xyz=xyz, rgb=scene.rgb), None)
    np.save(gt_path, scene.instances)
    return cloud_path, gt_path, scene.instances


def test_segment_writes_a_labelled_ply_and_a_json_summary(room, tmp_path) -> None:
    cloud_path, gt_path, gt = room
    out = tmp_path / "out.ply"
    proc = regiontx("segment", str(cloud_path), "-o", str(out), "--ground-truth", str(gt_path))
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1
    summary = json.loads(lines[0])
    assert summary["points"] == len(gt) and summary["invalid_points"] == 50
    assert summary["method"] == "region-growing" and summary["instances"] > 1
    assert summary["seconds"] > 0 and 0.3 < summary["ari"] <= 1
    for key in ("ami", "nmi", "precision", "recall", "miou"):
        assert 0 <= summary[key] <= 1
    written = read_point_cloud(out)
    labels = written.fields["instance"]
    assert len(written) == len(gt)
    assert np.all(labels[:50] == -1) and np.all(labels[50:] >= 0)
    assert len(np.unique(labels[50:])) == summary["instances"]
    # The summary's scores are scikit-learn's on the annotated finite points (4 decimals).
    from sklearn.metrics import (
        adjusted_mutual_info_score,
        adjusted_rand_score,
        normalized_mutual_info_score,
    )

    scored = (gt > 0) & (np.arange(len(gt)) >= 50)
    truth, pred = gt[scored], labels[scored]
    assert summary["ari"] == pytest.approx(adjusted_rand_score(truth, pred), abs=6e-5)
    assert summary["ami"] == pytest.approx(adjusted_mutual_info_score(truth, pred), abs=6e-5)
    assert summary["nmi"] == pytest.approx(normalized_mutual_info_score(truth, pred), abs=6e-5)


@pytest.mark.parametrize(("method", "suffix"), [("dbscan", ".npy"), ("smoothness", ".csv")])
def test_segment_label_only_outputs(room, tmp_path, method: str, suffix: str) -> None:
    cloud_path, _, gt = room
    out = tmp_path / f"labels{suffix}"
    proc = regiontx(
        "segment", str(cloud_path), "-o", str(out), "--method", method, "--voxel", "0.08"
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["voxel_size"] == 0.08
    labels = np.load(out) if suffix == ".npy" else np.loadtxt(out, dtype=np.int64)
    assert labels.shape == (len(gt),)
    assert labels[:50].max() == -1 and labels[50:].min() == 0
    if suffix == ".npy":
        assert labels.dtype == np.int32


def test_segment_options_change_the_result(room, tmp_path) -> None:
    cloud_path, _, _ = room
    counts: list[int] = []
    for threshold in ("0.9", "0.995"):
        out = tmp_path / f"t{threshold}.npy"
        proc = regiontx(
            "segment", str(cloud_path), "-o", str(out), "--option", f"normal_threshold={threshold}"
        )
        assert proc.returncode == 0, proc.stderr
        counts.append(json.loads(proc.stdout)["instances"])
    assert counts[0] != counts[1]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--method", "no-such-method"], "unknown method"),
        (["--option", "no_such_option=1"], "unknown option"),
        (["--option", "novalue"], "KEY=VALUE"),
        (["--voxel", "zero"], "--voxel"),
        (["--ground-truth-field", "instance_id"], "no field"),
    ],
)
def test_segment_bad_arguments(room, tmp_path, capsys, extra: list[str], message: str) -> None:
    cloud_path, _, _ = room
    proc = in_process(capsys, "segment", str(cloud_path), "-o", str(tmp_path / "o.npy"), *extra)
    assert_clean_failure(proc, message)


def test_segment_bad_files(room, tmp_path, capsys) -> None:
    cloud_path, _, _ = room
    # One real process: the exit code and stderr as a user sees them.
    assert_clean_failure(
        regiontx("segment", str(tmp_path / "missing.ply"), "-o", str(tmp_path / "o.npy")),
        "not found",
    )

    def run(*args: str) -> subprocess.CompletedProcess:
        return in_process(capsys, *args)

    assert_clean_failure(
        run("segment", str(cloud_path), "-o", str(tmp_path / "o.unknown")),
        "output format",
    )
    short = tmp_path / "short.npy"
    np.save(short, np.ones(10, dtype=np.int64))
    assert_clean_failure(
        run(
            "segment", str(cloud_path), "-o", str(tmp_path / "o.npy"), "--ground-truth", str(short)
        ),
        "10 labels",
    )
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99999\nend_header\n")
    assert_clean_failure(run("segment", str(garbage), "-o", str(tmp_path / "o.npy")), "garbage.ply")


def test_eval_scannet_validation_json(scannet_dir, tmp_path) -> None:
    out = tmp_path / "eval.json"
    proc = regiontx(
        "eval", "--method", "region-growing", "--dataset", "scannet", "--data-dir",
        str(scannet_dir), "--split", "val", "--json", str(out),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    result = json.loads(out.read_text())
    assert result["method"] == "region-growing" and result["dataset"] == "scannet"
    assert [s["scene"] for s in result["scenes"]] == ["scene0005_00", "scene0005_01"]
    keys = {"scene", "points", "instances_true", "instances_pred", "ari", "ami", "nmi",
            "precision", "recall", "miou", "seconds"}  # fmt: skip
    for row in result["scenes"]:
        assert set(row) == keys and row["points"] == 50_000
    assert result["mean"]["ari"] == pytest.approx(np.mean([s["ari"] for s in result["scenes"]]))
    table = proc.stdout.splitlines()
    assert table[0].split()[:2] == ["scene", "points"]
    assert table[-1].startswith("mean") and any(r.startswith("scene0005_01") for r in table)
    assert "[2/2] scene0005_01" in proc.stderr  # progress lines when stderr is not a terminal


def test_eval_selected_mosd_scene(mosd_dir) -> None:
    proc = regiontx(
        "eval", "--method", "dbscan", "--dataset", "mosd", "--data-dir", str(mosd_dir),
        "--scenes", "test52", "--quiet",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "test52" in proc.stdout and proc.stderr == ""


def test_eval_bad_input(tmp_path, scannet_dir, capsys) -> None:
    assert_clean_failure(regiontx("eval", "--dataset", "nope"), "unknown dataset")

    def run(*args: str) -> subprocess.CompletedProcess:
        return in_process(capsys, *args)

    assert_clean_failure(run("eval", "--dataset", "scannet", "--method", "nope"), "unknown method")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert_clean_failure(
        run("eval", "--dataset", "mosd", "--data-dir", str(empty)), "no mosd scenes"
    )
    assert_clean_failure(
        run("eval", "--dataset", "scannet", "--data-dir", str(tmp_path / "absent")),
        "does not exist",
    )
    assert_clean_failure(
        run(
            "eval",
            "--dataset",
            "scannet",
            "--data-dir",
            str(scannet_dir),
            "--scenes",
            "scene9999_00",
        ),
        "not found",
    )
    # A scan without its label file is not a scene.
    only_points = tmp_path / "only_points"
    only_points.mkdir()
    (only_points / "scene0005_00_vert.npy").symlink_to(scannet_dir / "scene0005_00_vert.npy")
    assert_clean_failure(
        run("eval", "--dataset", "scannet", "--data-dir", str(only_points)), "no scannet"
    )


def test_segment_a_real_pcd_scan_to_laz(mosd_dir, tmp_path) -> None:
    """A Kinect PCD with NaN points in, a LAZ with an instance dimension out."""
    out = tmp_path / "test51.laz"
    proc = regiontx("segment", str(mosd_dir / "test51.pcd"), "-o", str(out), "--quiet")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["points"] == 640 * 480 and summary["invalid_points"] > 0
    assert 0.005 <= summary["voxel_size"] <= 0.02
    written = read_point_cloud(out)
    labels = written.fields["instance"]
    # LAS keeps every point (invalid ones withheld at the offset corner) with instance -1.
    assert len(labels) == 640 * 480
    assert int((labels < 0).sum()) == summary["invalid_points"]
    assert len(np.unique(labels[labels >= 0])) == summary["instances"]


def test_eval_robust_suite_reports_families_and_translation_agreement(tmp_path) -> None:
    out = tmp_path / "suite.json"
    proc = regiontx(
        "eval", "--suite", "robust", "--method", "region-growing", "--sources", "generated-room",
        "--max-scans", "1", "--variants", "as-is,no-colour,ecef,density-0.25", "--seeds", "0,1",
        "--json", str(out), "--quiet",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    result = json.loads(out.read_text())
    rows = result["rows"]
    assert {r["variant"] for r in rows} == {"as-is", "no-colour", "ecef", "density-0.25"}
    assert {r["seed"] for r in rows} == {0, 1} and {r["source"] for r in rows} == {"generated-room"}
    quarter = next(r for r in rows if r["variant"] == "density-0.25")
    assert quarter["points"] == 25_000
    moved = [r for r in rows if r["variant"] == "ecef"]
    assert all(r["identical"] and r["agreement"] == 1.0 for r in moved)
    ecef = result["summary"]["variants"]["ecef"]
    assert ecef["identical"] == [2, 2] and ecef["ari"][2] == 1  # one scan, seeds averaged
    assert 0.3 < result["summary"]["mean"]["ari"] <= 1.0
    assert "ecef" in proc.stdout and "(2/2 identical)" in proc.stdout


def test_eval_robust_suite_bad_input(capsys) -> None:
    run = functools.partial(in_process, capsys)
    assert_clean_failure(
        run("eval", "--suite", "robust", "--variants", "as-is,upside-down"), "unknown variant"
    )
    assert_clean_failure(run("eval", "--suite", "robust", "--sources", "lidar"), "unknown source")
    assert_clean_failure(run("eval", "--suite", "robust", "--seeds", "0,x"), "--seeds")
    assert_clean_failure(run("eval", "--suite", "robust", "--max-scans", "0"), "--max-scans")
    assert_clean_failure(run("eval", "--method", "dbscan"), "give --dataset")
