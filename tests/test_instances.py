"""Per-instance geometry (model/results/instances.py) on generated shapes with known answers."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest

from model.io import PointCloud, write_point_cloud
from model.results.instances import (
    CSV_COLUMNS,
    FACE_TOLERANCE,
    SHAPES,
    InstanceError,
    InstanceTable,
    instance_table,
    instance_table_from_file,
    write_instances,
)

N = 6000
UTM = np.array([500_123.25, 4_100_456.75, 312.5])
ANGLE = np.radians(30.0)
ROTATION = np.array(
    [[np.cos(ANGLE), -np.sin(ANGLE), 0.0], [np.sin(ANGLE), np.cos(ANGLE), 0.0], [0.0, 0.0, 1.0]]
)


def box_surface(rng: np.random.Generator, size: tuple[float, float, float], n: int, top=True):
    """Return n points on the faces of a box of `size` centred at 0 (no top face if not top),
    each face sampled in proportion to its area."""
    sx, sy, sz = size
    faces = [(0, sy * sz), (0, sy * sz), (1, sx * sz), (1, sx * sz), (2, sx * sy)]
    if top:
        faces.append((2, sx * sy))
    area = np.array([a for _, a in faces])
    which = rng.choice(len(faces), n, p=area / area.sum())
    points = rng.uniform(-0.5, 0.5, (n, 3)) * size
    sides = np.array([-0.5, 0.5, -0.5, 0.5, -0.5, 0.5])[which]
    axis = np.array([a for a, _ in faces])[which]
    points[np.arange(n), axis] = sides * np.asarray(size)[axis]
    return points


def scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A rotated closed box, a floor plane, a pipe along x and an open-topped crate."""
    box = box_surface(rng, (2.0, 1.0, 0.5), N) @ ROTATION.T + [5.0, 3.0, 1.0]
    floor = np.c_[rng.uniform(0, 8, N), rng.uniform(-1, 5, N), rng.normal(0, 0.002, N)]
    t = rng.uniform(0, 2 * np.pi, N)
    pipe = np.c_[rng.uniform(0, 3, N), 0.05 * np.cos(t) + 1.0, 0.05 * np.sin(t) + 2.0]
    crate = box_surface(rng, (1.0, 0.8, 0.6), N, top=False) + np.array([1.0, 4.0, 0.3])
    xyz = np.concatenate([box, floor, pipe, crate])
    labels = np.repeat(np.arange(4, dtype=np.int32), N)
    rgb = np.zeros((4 * N, 3), dtype=np.uint8)
    rgb[labels == 0] = [200, 10, 10]
    rgb[labels == 2] = [0, 0, 255]
    rgb[labels == 1] = rng.integers(0, 256, (N, 3))
    return xyz, labels, rgb


@pytest.fixture(scope="module")
def generated() -> tuple[np.ndarray, np.ndarray, np.ndarray, InstanceTable]:
    xyz, labels, rgb = scene(np.random.default_rng(3))
    return xyz, labels, rgb, instance_table(xyz, labels, rgb)


def test_boxes_planes_and_pipes_have_the_right_geometry_and_shape(generated) -> None:
    xyz, labels, rgb, table = generated
    assert table.ids.tolist() == [0, 1, 2, 3] and table.points.tolist() == [N] * 4
    np.testing.assert_allclose(table.centroid, [xyz[labels == i].mean(0) for i in range(4)])
    assert [SHAPES[s] for s in table.shape] == ["compact", "planar", "linear", "compact"]
    box, floor, pipe = 0, 1, 2
    # The rotated box: oriented box centre, extents and its long axis at 30 degrees.
    np.testing.assert_allclose(table.obb_center[box], [5.0, 3.0, 1.0], atol=0.02)
    np.testing.assert_allclose(table.obb_extents[box], [2.0, 1.0, 0.5], atol=0.03)
    assert abs(table.obb_axes[box, 0] @ ROTATION[:, 0]) > 0.999
    assert table.volume[box] == pytest.approx(1.0, rel=0.1)  # PCA boxes: a bit loose
    np.testing.assert_allclose(np.linalg.det(table.obb_axes), 1.0)  # right-handed frames
    # The floor: planar, normal up, at height 0 above the floor level.
    np.testing.assert_allclose(table.normal[floor], [0, 0, 1], atol=1e-3)
    assert table.planarity[floor] > 0.99
    assert table.floor_z == pytest.approx(np.percentile(xyz[:, 2], 1.0), abs=1e-3)
    # The pipe: linear along x, 3 m long, 0.1 m across.
    assert abs(table.obb_axes[pipe, 0, 0]) > 0.999 and table.linearity[pipe] > 0.9
    np.testing.assert_allclose(table.obb_extents[pipe], [3.0, 0.1, 0.1], atol=0.01)
    np.testing.assert_allclose(table.aabb_min[pipe], xyz[labels == pipe].min(0))
    np.testing.assert_allclose(table.aabb_max[pipe], xyz[labels == pipe].max(0))
    assert table.height_above_floor[pipe] == pytest.approx(1.95 - table.floor_z)
    # Mean colours.
    np.testing.assert_allclose(table.color[box], [200, 10, 10])
    np.testing.assert_allclose(table.color[floor], rgb[labels == floor].mean(0))


def test_face_fractions_tell_closed_from_open_boxes(generated) -> None:
    _, _, _, table = generated
    closed, crate = table.face_fractions[0], table.face_fractions[3]
    assert closed.min() > 0.1  # every face of the closed box holds points
    vertical = int(np.argmax(np.abs(table.obb_axes[3, :, 2])))
    up = 2 * vertical + (1 if table.obb_axes[3, vertical, 2] > 0 else 0)
    down = 2 * vertical + (0 if table.obb_axes[3, vertical, 2] > 0 else 1)
    assert crate[down] > 0.2 and crate[up] < 0.1  # its open top: only the walls' rims
    # A flat floor is all faces along its thin axis.
    np.testing.assert_allclose(table.face_fractions[1, 4:], 1.0)
    assert FACE_TOLERANCE * table.obb_extents[1, 0] > table.obb_extents[1, 2]


def test_translated_utm_input_gives_the_same_records_shifted(generated) -> None:
    xyz, labels, rgb, table = generated
    moved_xyz = xyz + UTM
    moved = instance_table(moved_xyz, labels, rgb)
    np.testing.assert_array_equal(moved.ids, table.ids)
    np.testing.assert_array_equal(moved.shape, table.shape)
    for name in ("centroid", "obb_center"):
        np.testing.assert_allclose(getattr(moved, name) - UTM, getattr(table, name), atol=1e-8)
    for i in range(len(table)):  # boxes are the input coordinates themselves: exact
        np.testing.assert_array_equal(moved.aabb_min[i], moved_xyz[labels == i].min(0))
        np.testing.assert_array_equal(moved.aabb_max[i], moved_xyz[labels == i].max(0))
    np.testing.assert_allclose(moved.footprint - UTM[:2], table.footprint, atol=1e-8)
    for name in ("obb_axes", "obb_extents", "normal", "linearity", "planarity", "color"):
        np.testing.assert_allclose(getattr(moved, name), getattr(table, name), atol=1e-8)
    np.testing.assert_allclose(moved.height_above_floor, table.height_above_floor, atol=1e-8)
    assert moved.floor_z - UTM[2] == pytest.approx(table.floor_z, abs=1e-8)
    np.testing.assert_allclose(moved.face_fractions, table.face_fractions, atol=1e-3)


def test_unprocessed_and_non_finite_points_are_no_instance_and_chunks_agree(generated) -> None:
    xyz, labels, rgb, _ = generated
    xyz, labels = xyz.copy(), labels.copy()
    labels[:100] = -1
    xyz[100:110] = np.nan
    whole = instance_table(xyz, labels, rgb)
    assert whole.points[0] == N - 110 and -1 not in whole.ids
    chunked = instance_table(xyz, labels, rgb, chunk_points=777)
    for name in ("points", "centroid", "aabb_min", "obb_axes", "obb_extents", "face_fractions"):
        np.testing.assert_allclose(getattr(chunked, name), getattr(whole, name), atol=1e-9)
    assert chunked.floor_z == pytest.approx(whole.floor_z, abs=1e-9)
    empty = instance_table(xyz, np.full(len(xyz), -1, dtype=np.int32))
    assert len(empty) == 0 and empty.summary()["count"] == 0
    with pytest.raises(InstanceError, match="labels for"):
        instance_table(xyz, labels[:-1])


def test_order_and_summary(generated) -> None:
    xyz, labels, rgb, _ = generated
    keep = np.concatenate([np.arange(0, N), np.arange(N, N + 100), np.arange(2 * N, 4 * N)])
    table = instance_table(xyz[keep], labels[keep], rgb[keep])
    assert table.ids[table.order("points")].tolist() == [0, 2, 3, 1]
    by_volume = table.ids[table.order("volume")].tolist()
    assert by_volume[0] == 0 and by_volume[-1] == 2  # the 2 x 1 x 0.5 box first, the pipe last
    assert table.ids[table.order("height")][0] == 2  # the pipe hangs highest
    summary = table.summary(largest=2)
    assert summary["count"] == 4 and summary["shapes"] == {"planar": 1, "linear": 1, "compact": 2}
    assert [r["id"] for r in summary["largest"]] == [0, 2]
    with pytest.raises(InstanceError, match="sort must be"):
        table.order("colour")


def test_files_round_trip_exactly(generated, tmp_path: Path) -> None:
    xyz, labels, _, table = generated
    assert write_instances(tmp_path / "i.json", table) == "json"
    document = json.loads((tmp_path / "i.json").read_text())
    assert document["count"] == 4 and len(document["instances"]) == 4
    first = document["instances"][0]
    assert first["centroid"] == table.centroid[0].tolist()  # float64 exactly
    assert first["obb"]["axes"] == table.obb_axes[0].tolist() and first["shape"] == "compact"
    write_instances(tmp_path / "i.geojson", table)
    collection = json.loads((tmp_path / "i.geojson").read_text())
    assert collection["type"] == "FeatureCollection" and len(collection["features"]) == 4
    ring = np.asarray(collection["features"][0]["geometry"]["coordinates"][0])
    assert ring.shape == (5, 2) and (ring[0] == ring[-1]).all()
    box_xy = xyz[labels == 0, :2] @ ROTATION[:2, :2]  # in the box's own frame
    corners = ring[:4] @ ROTATION[:2, :2]
    assert corners.min(0) == pytest.approx(box_xy.min(0), abs=0.02)
    assert corners.max(0) == pytest.approx(box_xy.max(0), abs=0.02)
    write_instances(tmp_path / "i.csv", table)
    rows = list(csv.reader(io.StringIO((tmp_path / "i.csv").read_text())))
    assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == 5
    assert float(rows[1][CSV_COLUMNS.index("centroid_x")]) == table.centroid[0, 0]
    no_colour = instance_table(xyz, labels)
    write_instances(tmp_path / "n.csv", no_colour)
    no_colour_rows = list(csv.reader(io.StringIO((tmp_path / "n.csv").read_text())))
    assert no_colour_rows[1][CSV_COLUMNS.index("color_r")] == ""
    with pytest.raises(InstanceError, match="cannot tell"):
        write_instances(tmp_path / "i.txt", table)


def test_from_a_file_read_chunk_by_chunk(generated, tmp_path: Path) -> None:
    xyz, labels, rgb, table = generated
    path = tmp_path / "scene.ply"
    write_point_cloud(path, PointCloud(xyz + UTM, rgb), None)
    from_file = instance_table_from_file(path, labels, chunk_points=5000)
    np.testing.assert_array_equal(from_file.points, table.points)
    np.testing.assert_allclose(from_file.centroid - UTM, table.centroid, atol=1e-8)
    np.testing.assert_allclose(from_file.obb_extents, table.obb_extents, atol=1e-8)
    with pytest.raises(InstanceError, match="points for"):
        instance_table_from_file(path, np.zeros(len(xyz) + 1, dtype=np.int32))


@pytest.mark.parametrize("tile_above", ["0", "5000"])  # in memory, and streamed in tiles
def test_segment_command_writes_the_instances(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], tile_above: str
) -> None:
    from model.data.synthetic import generate_scene
    from service.cli import main

    room = generate_scene("room", 12_000, seed=4)
    path = tmp_path / "room.ply"
    write_point_cloud(path, PointCloud(room.xyz + UTM, room.rgb), None)
    out, records = tmp_path / "labels.npy", tmp_path / "objects.json"
    argv = ["segment", str(path), "-o", str(out), "--instances", str(records), "--quiet"]
    assert main([*argv, "--tile-above", tile_above, "--workers", "1"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary.get("streamed", False) == (tile_above != "0")
    labels = np.load(out)
    document = json.loads(records.read_text())
    assert summary["instances_file"] == str(records) and document["count"] == summary["instances"]
    assert [r["points"] for r in document["instances"]] == np.bincount(labels).tolist()
    expected = instance_table(room.xyz + UTM, labels, room.rgb)
    centroids = np.array([r["centroid"] for r in document["instances"]])
    np.testing.assert_allclose(centroids, expected.centroid, rtol=0, atol=1e-9)
    assert summary["shapes"] == document["summary"]["shapes"]
    assert main([*argv[:-3], "--instances", str(tmp_path / "objects.xml")]) == 2
    assert "use .json, .geojson or .csv" in capsys.readouterr().err
