"""The `intensity` common parameter: intensity as a grey value for a cloud without colour
(model.io.intensity), through segment_cloud, the streamed path and `regiontx segment`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_cli_segment_eval import regiontx

from model.io import PointCloud, intensity_grey, read_point_cloud, write_point_cloud
from model.io.intensity import grey_from_intensity
from model.large.streaming import segment_file, stream_working_set
from model.methods import segment_cloud

# Region growing that also needs neighbours' voxel colours (0..1) to be close.
COLOUR_TEST = {"voxel_size": 0.05, "color_threshold": 0.3}


def test_grey_is_the_1st_to_99th_percentile_stretched_and_clipped() -> None:
    values = np.arange(1001, dtype=np.float64)  # percentiles 1 and 99 are 10 and 990
    grey = intensity_grey(values)
    assert grey.shape == (1001, 3) and grey.dtype == np.uint8
    assert np.all(grey[:, 0] == grey[:, 1]) and np.all(grey[:, 1] == grey[:, 2])
    assert np.all(grey[:11, 0] == 0) and np.all(grey[990:, 0] == 255)
    assert grey[500, 0] == 128  # (500 - 10) / 980 * 255 = 127.5 -> 128
    assert np.all(np.diff(grey[:, 0].astype(int)) >= 0)
    # one huge return does not darken the rest: the stretch ignores the top 1 %
    spiky = np.concatenate([values, [1e9]])
    moved = intensity_grey(spiky)[:1001, 0].astype(int) - grey[:, 0]
    assert np.abs(moved).max() <= 1  # a min-max stretch would make them all black


def test_constant_and_non_finite_intensities_give_defined_greys() -> None:
    constant = intensity_grey(np.full(50, 7.0, dtype=np.float32))
    assert np.all(constant == 128)
    mixed = intensity_grey(np.array([np.nan, 1.0, 2.0, np.inf, 3.0, -np.inf]))
    assert mixed.dtype == np.uint8 and mixed.shape == (6, 3)
    assert mixed[0, 0] == 0 and mixed[3, 0] == 0 and mixed[5, 0] == 0  # non-finite: black
    assert mixed[1, 0] == 0 and mixed[4, 0] == 255
    assert np.all(intensity_grey(np.full(4, np.nan)) == 128)
    assert intensity_grey(np.empty(0)).shape == (0, 3)


def test_only_a_cloud_with_intensity_and_no_colour_gets_grey() -> None:
    fields = {"intensity": np.array([0, 10, 20], dtype=np.uint16)}
    colour = np.zeros((3, 3), dtype=np.uint8)
    assert grey_from_intensity(colour, fields, "grey") is colour
    assert grey_from_intensity(None, {}, "grey") is None
    assert grey_from_intensity(None, fields, "ignore") is None
    assert grey_from_intensity(None, fields, None) is None
    assert grey_from_intensity(None, fields, "grey")[:, 0].tolist() == [0, 128, 255]
    with pytest.raises(ValueError, match="intensity must be one of ignore, grey"):
        grey_from_intensity(None, fields, "gray")


def two_tone_plane() -> PointCloud:
    """A flat 4 x 2 m plane whose halves differ only in intensity (no colour)."""
    x, y = np.meshgrid(np.arange(0, 4, 0.02), np.arange(0, 2, 0.02), indexing="ij")
    xyz = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)]) + 1000.0
    intensity = np.where(xyz[:, 0] < 1002.0, 200, 3000).astype(np.uint16)
    return PointCloud(xyz, None, {"intensity": intensity})


def halves_split(cloud: PointCloud, labels: np.ndarray) -> bool:
    """Return whether the two halves of `two_tone_plane` got different majority labels."""
    left = cloud.xyz[:, 0] < 1001.5
    right = cloud.xyz[:, 0] > 1002.5
    return np.bincount(labels[left]).argmax() != np.bincount(labels[right]).argmax()


def test_segment_cloud_gives_the_method_the_grey_of_the_intensity() -> None:
    cloud = two_tone_plane()
    ignored = segment_cloud(cloud, "region-growing", **COLOUR_TEST)
    assert ignored.stats["instances"] == 1 and "intensity_as_grey" not in ignored.stats
    grey = segment_cloud(cloud, "region-growing", intensity="grey", **COLOUR_TEST)
    assert grey.stats["intensity_as_grey"] is True and halves_split(cloud, grey.labels)
    assert cloud.rgb is None  # the caller's cloud is not changed
    coloured = PointCloud(cloud.xyz, np.full((len(cloud), 3), 90, np.uint8), cloud.fields)
    kept = segment_cloud(coloured, "region-growing", intensity="grey", **COLOUR_TEST)
    assert kept.stats["instances"] == 1 and "intensity_as_grey" not in kept.stats
    with pytest.raises(ValueError, match="intensity must be one of"):
        segment_cloud(cloud, "region-growing", intensity="bright")


def test_intensity_travels_into_the_streamed_working_set(tmp_path: Path) -> None:
    cloud = two_tone_plane()
    path = tmp_path / "plane.las"
    write_point_cloud(path, cloud, None)
    working = stream_working_set(path, 0.05, chunk_points=3_000, keep_intensity=True)
    assert working.intensity is not None and set(np.unique(working.intensity)) == {200, 3000}
    assert stream_working_set(path, 0.05, chunk_points=3_000).intensity is None
    out = tmp_path / "labels.npy"
    options = {"tile_size": 2.5, "overlap": 0.2, "chunk_points": 3_000, **COLOUR_TEST}
    stats, _ = segment_file(path, "region-growing", out, "npy", intensity="grey", **options)
    assert stats["intensity_as_grey"] is True and stats["tiles"] > 1
    assert halves_split(cloud, np.load(out))
    stats, _ = segment_file(path, "region-growing", out, "npy", **options)
    assert "intensity_as_grey" not in stats and stats["instances"] == 1


def test_regiontx_segment_intensity_grey_on_a_las_file(tmp_path: Path) -> None:
    cloud = two_tone_plane()
    path = tmp_path / "plane.las"
    write_point_cloud(path, cloud, None)
    read = read_point_cloud(path)
    assert read.rgb is None and "intensity" in read.fields  # what the test is about
    out = tmp_path / "labels.npy"
    args = ["segment", str(path), "-o", str(out), "--method", "region-growing", "--voxel", "0.05"]
    args += ["--option", "color_threshold=0.3"]
    proc = regiontx(*args, "--intensity", "grey")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["intensity_as_grey"] is True and summary["instances"] > 1
    assert halves_split(cloud, np.load(out))
    # above --tile-above the file is streamed: the intensity goes with the working set
    proc = regiontx(*args, "--intensity", "grey", "--tile-above", "1000", "--tile-size", "2.5")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["streamed"] is True and summary["tiles"] > 1
    assert summary["intensity_as_grey"] is True and halves_split(cloud, np.load(out))
    proc = regiontx(*args)  # the default is ignore
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert "intensity_as_grey" not in summary and summary["instances"] == 1


def test_regiontx_segment_refuses_a_bad_intensity(capsys, tmp_path: Path) -> None:
    from service.cli import main

    with pytest.raises(SystemExit) as exit_info:  # argparse's exit for a bad choice
        main(["segment", "in.las", "-o", str(tmp_path / "x.npy"), "--intensity", "gray"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "argument --intensity: invalid choice: 'gray'" in err and "Traceback" not in err
