"""Display samples and preview pictures (model/results/display.py, model/results/preview.py), and
`regiontx segment --preview`: real generated rooms, real PNG decoding (matplotlib's reader)."""

from __future__ import annotations

import io
import json
from typing import Any

import numpy as np
import pytest
from matplotlib.image import imread
from scipy.spatial import cKDTree
from stack import run_cli

import model.io as mio
from model.data.synthetic import generate_scene
from model.io import instance_colors
from model.results.display import (
    DisplayError,
    decode_sample,
    encode_sample,
    read_header,
    sample_chunks,
    sample_cloud,
)
from model.results.preview import PreviewError, overhead_mask, render_preview


@pytest.fixture(scope="module")
def room():
    """A generated room of 20,000 points, labels 0..K-1 from its ground truth."""
    scene = generate_scene("room", 20_000, seed=2)
    return scene, (scene.instances - 1).astype(np.int32)


def _pixels(png: bytes) -> np.ndarray:
    """Return the PNG's (H, W, 3) uint8 pixels."""
    image = imread(io.BytesIO(png), format="png")
    return np.round(image[..., :3] * 255).astype(np.uint8)


def _distinct(pixels: np.ndarray) -> set[tuple[int, int, int]]:
    return {tuple(int(v) for v in p) for p in pixels.reshape(-1, 3)}


def test_sample_cloud_keeps_budget_and_true_labels(room) -> None:
    scene, labels = room
    xyz = scene.xyz.copy()
    xyz[:50] = np.nan  # non-finite points are never shown
    before = labels.copy()
    sample = sample_cloud(xyz, scene.rgb, labels, budget=5000, seed=1)
    assert len(sample) == 5000
    assert np.array_equal(labels, before)  # the labels are only read
    assert sample.total_points == len(xyz)
    assert np.array_equal(sample.instance_sizes, np.bincount(labels))
    # every sampled point is an input point (float32 offsets from the origin) with its label
    distance, index = cKDTree(xyz[50:]).query(sample.world_xyz())
    assert distance.max() < 1e-3
    assert np.array_equal(sample.labels, labels[50:][index])
    assert np.array_equal(sample.rgb, scene.rgb[50:][index])
    assert len(np.unique(index)) == 5000  # no point twice


def test_sample_order_is_random_so_a_prefix_is_a_subsample(room) -> None:
    scene, labels = room
    sample = sample_cloud(scene.xyz, None, labels, budget=len(labels))
    head = sample.head(2000)
    # the prefix covers the room's extent and its instances in proportion
    assert np.allclose(head.xyz.min(0), sample.xyz.min(0), atol=0.3)
    assert np.allclose(head.xyz.max(0), sample.xyz.max(0), atol=0.3)
    share = np.bincount(head.labels, minlength=labels.max() + 1) / 2000
    assert np.abs(share - np.bincount(labels) / len(labels)).max() < 0.05


def test_sample_chunks_matches_the_cloud(room, tmp_path) -> None:
    scene, labels = room
    path = tmp_path / "room.ply"
    mio.write_point_cloud(path, mio.PointCloud(xyz=scene.xyz, rgb=scene.rgb), None)
    sample = sample_chunks(mio.iter_point_chunks(path, 3000), labels, budget=4000, seed=3)
    assert 3500 <= len(sample) <= 4000
    distance, index = cKDTree(scene.xyz).query(sample.world_xyz())
    assert distance.max() < 1e-3
    assert np.array_equal(sample.labels, labels[index])
    assert sample.rgb is not None and np.array_equal(sample.rgb, scene.rgb[index])
    assert np.array_equal(sample.instance_sizes, np.bincount(labels))
    with pytest.raises(DisplayError, match="labels"):
        sample_chunks(mio.iter_point_chunks(path, 3000), labels[:-1], budget=10)


def test_encoding_round_trips_with_instance_colours(room) -> None:
    scene, labels = room
    sample = sample_cloud(scene.xyz, scene.rgb, labels, budget=3000)
    data = encode_sample(sample)
    header = read_header(data)
    assert (header.count, header.total_points, header.has_rgb) == (3000, len(labels), True)
    assert len(data) == header.byte_length() == 56 + 4 * header.instances + 24 * 3000
    back = decode_sample(data)
    assert np.array_equal(back.xyz, sample.xyz)
    assert np.array_equal(back.labels, sample.labels)
    assert np.array_equal(back.rgb, sample.rgb)
    assert np.array_equal(back.instance_sizes, sample.instance_sizes)
    assert np.allclose(back.origin, sample.origin)
    records = np.frombuffer(data, np.uint8, offset=header.records_offset).reshape(-1, 24)
    assert np.array_equal(records[:, 19:22], instance_colors(sample.labels))
    prefix = header.pack(100) + data[56 : header.byte_length(100)]
    assert np.array_equal(decode_sample(prefix).labels, sample.labels[:100])
    with pytest.raises(DisplayError):
        decode_sample(data[:-1])
    with pytest.raises(DisplayError):
        read_header(b"PNG" + data[3:60])


@pytest.mark.parametrize("view", ["top", "perspective"])
def test_preview_draws_instances_and_legend(room, view: str) -> None:
    scene, labels = room
    sample = sample_cloud(scene.xyz, None, labels)
    pixels = _pixels(render_preview(sample, view, 640, 480))
    assert pixels.shape == (480, 640, 3)
    plot = pixels[:, : int(640 * 0.72)]
    palette = {tuple(int(v) for v in c) for c in instance_colors(np.unique(labels))}
    drawn = _distinct(plot) & palette
    assert len(drawn) >= 0.6 * len(palette)  # most instances show in their own colour
    legend = _distinct(pixels[:, int(640 * 0.74) :])
    largest = int(np.argmax(np.bincount(labels)))
    assert tuple(int(v) for v in instance_colors(np.array([largest]))[0]) in legend


def test_views_differ_and_sizes_follow(room) -> None:
    scene, labels = room
    sample = sample_cloud(scene.xyz, None, labels)
    top = _pixels(render_preview(sample, "top", 300, 200))
    persp = _pixels(render_preview(sample, "perspective", 300, 200))
    assert top.shape == persp.shape == (200, 300, 3)
    assert np.mean(np.any(top != persp, axis=2)) > 0.1


def test_preview_subsamples_large_clouds_only_for_the_picture() -> None:
    scene = generate_scene("room", 120_000, seed=4)
    labels = (scene.instances - 1).astype(np.int32)
    sample = sample_cloud(scene.xyz, None, labels)
    png = render_preview(sample, "top", 200, 150, max_points=10_000)
    assert _pixels(png).shape == (150, 200, 3)
    assert len(sample) == 120_000 and sample.total_points == 120_000


@pytest.mark.parametrize(
    ("view", "width", "height"), [("side", 300, 200), ("top", 10, 200), ("top", 300, 5000)]
)
def test_preview_refuses_bad_requests(room, view: str, width: int, height: int) -> None:
    scene, labels = room
    sample = sample_cloud(scene.xyz, None, labels, budget=100)
    with pytest.raises(PreviewError):
        render_preview(sample, view, width, height)


def test_segment_cli_writes_a_preview(room, tmp_path) -> None:
    scene, _ = room
    source = tmp_path / "room.ply"
    mio.write_point_cloud(source, mio.PointCloud(xyz=scene.xyz, rgb=scene.rgb), None)
    out, picture = tmp_path / "labels.npy", tmp_path / "room.png"
    args = ["--method", "region-growing", "--quiet", "--preview", str(picture)]
    done = run_cli("segment", str(source), "-o", str(out), *args, "--preview-view", "perspective")
    assert done.returncode == 0, done.stderr
    labels = np.load(out)
    assert len(labels) == len(scene.xyz)
    assert json.loads(done.stdout)["instances"] == len(np.unique(labels[labels >= 0]))
    pixels = _pixels(picture.read_bytes())
    assert pixels.shape == (720, 960, 3)
    palette = {tuple(int(v) for v in c) for c in instance_colors(np.unique(labels))}
    assert len(_distinct(pixels) & palette) >= min(5, len(palette))


def test_segment_cli_preview_of_a_streamed_cloud(room, tmp_path) -> None:
    scene, _ = room
    source = tmp_path / "room.ply"
    mio.write_point_cloud(source, mio.PointCloud(xyz=scene.xyz, rgb=scene.rgb), None)
    out, picture = tmp_path / "labels.csv", tmp_path / "streamed.png"
    args = ["--method", "region-growing", "--quiet", "--tile-above", "1000", "--workers", "1"]
    done = run_cli(
        "segment", str(source), "-o", str(out), *args, "--preview", str(picture),
        "--preview-width", "400", "--preview-height", "300",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["streamed"] is True
    assert _pixels(picture.read_bytes()).shape == (300, 400, 3)


def test_segment_cli_refuses_bad_preview_arguments(room, tmp_path) -> None:
    scene, _ = room
    source = tmp_path / "room.ply"
    mio.write_point_cloud(source, mio.PointCloud(xyz=scene.xyz), None)
    out = tmp_path / "labels.npy"
    done = run_cli("segment", str(source), "-o", str(out), "--preview", str(tmp_path / "p.jpg"))
    assert done.returncode != 0 and ".png" in done.stderr and "Traceback" not in done.stderr
    done = run_cli(
        "segment", str(source), "-o", str(out), "--preview", str(tmp_path / "p.png"),
        "--preview-width", "9",
    )  # fmt: skip
    assert done.returncode != 0 and "width" in done.stderr and "Traceback" not in done.stderr
    assert not out.exists()


def test_ceilings_are_left_out_of_the_pictures() -> None:
    covered = generate_scene("room", 20_000, seed=1, ceiling=True)
    labels = (covered.instances - 1).astype(np.int32)
    means = np.bincount(labels, weights=covered.xyz[:, 2]) / np.bincount(labels)
    ceiling = int(np.argmax(means))
    mask = overhead_mask(covered.xyz, labels)
    assert np.array_equal(mask, labels == ceiling)
    open_room = generate_scene("room", 20_000, seed=1, ceiling=False)
    assert not overhead_mask(open_room.xyz, (open_room.instances - 1).astype(np.int32)).any()
    hall = generate_scene("industrial", 20_000, seed=1)
    hall_labels = (hall.instances - 1).astype(np.int32)
    hidden = np.unique(hall_labels[overhead_mask(hall.xyz, hall_labels)])
    assert hidden.size <= 1  # at most a roof, never the racks and pipes under it
    # the top view shows the floor and furniture, not the ceiling's colour
    pixels = _pixels(render_preview(sample_cloud(covered.xyz, None, labels), "top", 640, 480))
    plot = _distinct(pixels[:, : int(640 * 0.72)])
    floor = int(np.argmin(means))
    assert tuple(int(v) for v in instance_colors(np.array([floor]))[0]) in plot
    assert tuple(int(v) for v in instance_colors(np.array([ceiling]))[0]) not in plot


def test_worker_stores_the_pictures_or_nothing(room, tmp_path, caplog) -> None:
    from service.storage import LocalStorage
    from worker.previews import SampleTap, store_previews

    scene, labels = room
    storage = LocalStorage(tmp_path / "storage")
    keys = store_previews(
        storage, "j1", lambda: sample_cloud(scene.xyz, scene.rgb, labels), tmp_path / "tmp"
    )
    assert set(keys) == {"display", "preview_top", "preview_perspective"}
    assert decode_sample(storage.path(keys["display"]).read_bytes()).total_points == len(labels)
    assert _pixels(storage.path(keys["preview_top"]).read_bytes()).shape == (720, 960, 3)

    def broken() -> Any:
        raise DisplayError("the cloud has no finite point to show")

    assert store_previews(storage, "j2", broken, tmp_path / "tmp") == {}
    assert storage.list_keys("jobs/j2") == []
    assert "preview pictures could not be made" in caplog.text

    # the tiled jobs' tap: a chunk it cannot take switches it off, the stream goes on
    tap = SampleTap("j3", 100)
    cloud = mio.PointCloud(xyz=scene.xyz[:150])
    tap(cloud, labels[:150])  # more points than the 100 announced
    tap(cloud.subset(np.arange(10)), labels[:10])
    assert isinstance(tap.error, DisplayError)
    assert store_previews(storage, "j3", lambda: tap.sample(np.ones(3)), tmp_path / "t") == {}
    good = SampleTap("j4", 150)
    good(cloud.subset(np.arange(100)), labels[:100])
    good(cloud.subset(np.arange(100, 150)), labels[100:150])
    sample = good.sample(np.bincount(labels[:150]))
    assert len(sample) == 150 and sample.total_points == 150
