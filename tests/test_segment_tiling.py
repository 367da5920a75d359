"""`regiontx segment` and `segment_cloud` on clouds above the tiling threshold."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from policies import framed

from model.data.synthetic import generate_scene
from model.eval.metrics import evaluate
from model.io import PointCloud, read_labels, write_point_cloud
from model.methods import Tiling, segment_cloud


@pytest.fixture(scope="module")
def hall():
    """A generated 60k-point industrial hall (20-60 m across: several 10 m tiles)."""
    return generate_scene("industrial", 60_000, seed=2)


def test_tiled_and_untiled_runs_agree(hall) -> None:
    # In its own frame, the tiled run's origin-anchored grid is the whole-cloud run's grid.
    hall = framed(hall)
    cloud = PointCloud(xyz=hall.xyz, rgb=hall.rgb)
    untiled = segment_cloud(cloud, "region-growing", tiling=Tiling(above_points=None))
    tiled = segment_cloud(
        cloud, "region-growing", tiling=Tiling(above_points=10_000, tile_size=10.0, overlap=1.0)
    )
    assert "tiles" not in untiled.stats
    assert tiled.stats["tiles"] > 1
    assert len(tiled.labels) == len(cloud)
    agreement = evaluate(tiled.labels, untiled.labels + 1)["ari"]
    assert agreement > 0.9  # 0.93-0.96, by where the voxel grid falls on the hall


def test_non_finite_points_keep_minus_one_when_tiled(hall) -> None:
    xyz = hall.xyz.copy()
    xyz[::97] = np.inf
    result = segment_cloud(
        PointCloud(xyz=xyz), "dbscan", tiling=Tiling(above_points=1_000, tile_size=10.0)
    )
    assert np.all(result.labels[::97] == -1)
    assert result.stats["invalid_points"] == len(xyz[::97])
    assert np.all(np.delete(result.labels, np.arange(0, len(xyz), 97)) >= 0)


def test_cli_segments_in_tiles_over_local_workers(hall, tmp_path: Path, capsys) -> None:
    from service.cli import main

    src, out = tmp_path / "hall.ply", tmp_path / "labels.npy"
    write_point_cloud(src, PointCloud(xyz=hall.xyz, rgb=hall.rgb), None)
    np.save(tmp_path / "gt.npy", hall.instances)
    code = main(
        [
            "segment", str(src), "-o", str(out), "--method", "region-growing", "--quiet",
            "--tile-above", "10000", "--tile-size", "12", "--workers", "2",
            "--ground-truth", str(tmp_path / "gt.npy"),
        ]
    )  # fmt: skip
    summary = json.loads(capsys.readouterr().out)
    assert code == 0
    assert summary["tiles"] > 1
    assert len(summary["tile_seconds"]) == summary["tiles"]  # the slowest bounds the pool
    assert summary["ari"] > 0.5
    assert len(read_labels(out)) == len(hall.xyz)


def test_cli_rejects_bad_tiling_arguments(tmp_path: Path, capsys) -> None:
    from service.cli import main

    src = tmp_path / "a.npy"
    np.save(src, np.random.default_rng(0).random((100, 3)))
    code = main(["segment", str(src), "-o", str(tmp_path / "o.npy"), "--workers", "0"])
    assert code == 2
    assert "--workers must be at least 1" in capsys.readouterr().err
