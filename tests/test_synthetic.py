"""Generated scenes: exact sizes, labels, scale, noise, density, gaps, determinism, the CLI."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from model.data.scene import Scene
from model.data.synthetic import (
    SCENE_KINDS,
    SceneParameterError,
    _keep_mask,
    _room_layout,
    generate_scene,
)

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("kind", SCENE_KINDS)
def test_scene_has_exact_size_types_and_consecutive_instances(kind: str) -> None:
    scene = generate_scene(kind, 20_000, seed=3)
    assert isinstance(scene, Scene)
    assert len(scene) == 20_000
    assert scene.xyz.dtype == np.float64 and scene.xyz.shape == (20_000, 3)
    assert scene.rgb is not None and scene.rgb.dtype == np.uint8
    assert scene.instances.dtype == np.int64
    assert np.isfinite(scene.xyz).all()
    ids = np.unique(scene.instances)
    assert ids[0] == 1 and np.array_equal(ids, np.arange(1, len(ids) + 1))


def test_room_scale_and_object_count() -> None:
    for seed in range(4):
        scene = generate_scene("room", 30_000, seed=seed)
        extent = np.ptp(scene.xyz, axis=0)
        assert 3.9 < extent[0] < 8.1 and 3.9 < extent[1] < 8.1
        assert 2.3 < extent[2] < 3.3
        # floor + 4 walls + furniture
        assert scene.instances.max() >= 9


def test_industrial_scale_and_object_count() -> None:
    for seed in range(3):
        scene = generate_scene("industrial", 60_000, seed=seed)
        extent = np.ptp(scene.xyz, axis=0)
        assert 19.9 < extent[0] < 60.1 and 19.9 < extent[1] < 60.1
        assert 6.5 < extent[2] < 12.5
        assert scene.instances.max() >= 20


def test_deterministic_for_a_seed_and_different_across_seeds() -> None:
    a = generate_scene("industrial", 8_000, seed=11)
    b = generate_scene("industrial", 8_000, seed=11)
    c = generate_scene("industrial", 8_000, seed=12)
    assert np.array_equal(a.xyz, b.xyz)
    assert np.array_equal(a.rgb, b.rgb)
    assert np.array_equal(a.instances, b.instances)
    assert not np.allclose(np.ptp(a.xyz, axis=0), np.ptp(c.xyz, axis=0))


def test_layout_does_not_depend_on_point_count() -> None:
    small = generate_scene("room", 5_000, seed=5)
    large = generate_scene("room", 50_000, seed=5)
    np.testing.assert_allclose(np.ptp(small.xyz, axis=0), np.ptp(large.xyz, axis=0), atol=0.05)


def test_floor_noise_is_a_few_millimetres() -> None:
    scene = generate_scene("room", 40_000, seed=0)
    floor_z = scene.xyz[scene.instances == 1, 2]  # the floor is instance 1, at z = 0
    assert 0.0025 < floor_z.std() < 0.0055
    assert abs(np.median(floor_z)) < 0.001


def test_density_is_uneven() -> None:
    # a uniform sampler gives floor cells of near-equal counts; scanners make them uneven
    scene = generate_scene("room", 200_000, seed=1, ceiling=False)
    floor = scene.xyz[scene.instances == 1, :2]
    counts, _, _ = np.histogram2d(floor[:, 0], floor[:, 1], bins=6)
    inner = counts[1:-1, 1:-1]  # away from walls and objects at the border
    assert inner.max() > 2.0 * np.median(counts[counts > 0])


def test_occlusion_gaps_drop_points_inside_occluders() -> None:
    layout = _room_layout(np.random.default_rng(0), 0, None)
    cx, cy, cz, r = layout.spheres[0]
    xyz = (np.array([cx, cy, cz]) + np.random.default_rng(1).normal(0, r / 3, (5000, 3))).astype(
        np.float32
    )
    keep = _keep_mask(layout, xyz, np.random.default_rng(2))
    inside = np.linalg.norm(xyz - np.array([cx, cy, cz], np.float32), axis=1) < r
    assert inside.sum() > 1000
    assert not keep[inside].any()


def test_ceiling_can_be_forced_on_and_off() -> None:
    with_ceiling = generate_scene("room", 20_000, seed=2, ceiling=True)
    without = generate_scene("room", 20_000, seed=2, ceiling=False)
    top = with_ceiling.xyz[:, 2].max()
    near_top = np.abs(with_ceiling.xyz[:, 2] - top) < 0.02
    assert near_top.mean() > 0.05  # a ceiling is a big plane
    assert (np.abs(without.xyz[:, 2] - top) < 0.02).mean() < 0.01


def test_colours_are_per_instance_with_jitter() -> None:
    scene = generate_scene("room", 30_000, seed=4)
    rgb = scene.rgb.astype(np.float64)
    means = np.array([rgb[scene.instances == i].mean(0) for i in range(1, 4)])
    spread = np.array([rgb[scene.instances == i].std(0).mean() for i in range(1, 4)])
    assert (spread > 2).all() and (spread < 30).all()
    assert np.linalg.norm(means[0] - means[1]) > 10  # floor and a wall differ


@pytest.mark.parametrize(
    ("kind", "n_points"),
    [("forest", 1000), ("room", 0), ("room", -5), ("room", 10**12), ("room", 2.5)],
)
def test_bad_requests_give_a_clear_error(kind: str, n_points) -> None:
    with pytest.raises(SceneParameterError) as info:
        generate_scene(kind, n_points)
    assert isinstance(info.value, ValueError)
    assert "kind" in str(info.value) or "point count" in str(info.value)


def run_generate(*args: str) -> subprocess.CompletedProcess:
    """Return the finished `regiontx generate ARGS` process (output captured)."""
    return subprocess.run(
        [sys.executable, "-m", "service.cli", "generate", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_cli_writes_cloud_and_ground_truth(tmp_path: Path) -> None:
    io = pytest.importorskip("model.io")
    if not hasattr(io, "write_point_cloud"):
        pytest.skip("model.io is not complete yet")
    out, gt = tmp_path / "scene.ply", tmp_path / "gt.npy"
    proc = run_generate(
        "--kind", "room", "--points", "5000", "--seed", "7", "-o", str(out), "--labels", str(gt)
    )
    assert proc.returncode == 0, proc.stderr
    labels = np.load(gt)
    expected = generate_scene("room", 5000, seed=7)
    assert labels.dtype == np.int64 and np.array_equal(labels, expected.instances)
    cloud = io.read_point_cloud(out)
    assert len(cloud) == 5000
    np.testing.assert_allclose(cloud.xyz, expected.xyz, atol=1e-4)
    instance_field = next(v for k, v in cloud.fields.items() if "instance" in k)
    assert np.array_equal(instance_field.astype(np.int64), expected.instances)
    # the colours are the scene's, not per-instance colours that would leak the answer
    assert np.array_equal(cloud.rgb, expected.rgb)


def test_cli_rejects_bad_arguments(tmp_path: Path) -> None:
    proc = run_generate("--kind", "room", "--points", "0", "-o", str(tmp_path / "x.ply"))
    assert proc.returncode != 0
    assert "point count" in proc.stderr and "Traceback" not in proc.stderr
    proc = run_generate("--kind", "castle", "-o", str(tmp_path / "x.ply"))
    assert proc.returncode != 0 and "Traceback" not in proc.stderr


def test_pipe_elbows_join_the_straight_runs_as_one_tube() -> None:
    from scipy.spatial import cKDTree

    from model.data.synthetic import _add_pipe, _sample_surfaces, _stack, _Surfaces

    surfaces = _Surfaces()
    corners = np.array([[0, 0, 0], [0, 0, 4], [5, 0, 4], [5, 3, 4], [5, 3, 1]], dtype=float)
    radius = 0.15
    _add_pipe(surfaces, np.random.default_rng(0), corners, radius)
    arrays = _stack(surfaces)
    counts = np.random.default_rng(1).multinomial(40_000, arrays.areas / arrays.areas.sum())
    xyz, inst = _sample_surfaces(arrays, counts, np.random.default_rng(2))
    assert (inst == 1).all() and len(surfaces.torus) == 3
    # the centreline: straight axes shortened by the bend radius, quarter arcs between
    bend = 2.5 * radius
    t = np.linspace(0, 1, 400)[:, None]
    line = []
    for i in range(len(corners) - 1):
        u = (corners[i + 1] - corners[i]) / np.linalg.norm(corners[i + 1] - corners[i])
        start = corners[i] + (bend * u if i > 0 else 0)
        end = corners[i + 1] - (bend * u if i < len(corners) - 2 else 0)
        line.append(start + t * (end - start))
    for center, b1, b2, major, _, sweep, _ in surfaces.torus:
        phi = np.linspace(0, sweep, 200)[:, None]
        line.append(center + major * (np.cos(phi) * b1 + np.sin(phi) * b2))
    dist, _ = cKDTree(np.concatenate(line)).query(xyz.astype(np.float64))
    np.testing.assert_allclose(dist, radius, atol=0.01)
    # elbow points exist near every inner corner (the tube is closed there)
    for corner in corners[1:-1]:
        assert (np.linalg.norm(xyz - corner, axis=1) < bend + radius).sum() > 50


def test_room_objects_rest_on_the_floor_or_on_a_table() -> None:
    resting, total = 0, 0
    for seed in range(4):
        scene = generate_scene("room", 60_000, seed=seed, ceiling=False)
        for inst in range(6, int(scene.instances.max()) + 1):  # after floor and four walls
            z = scene.xyz[scene.instances == inst, 2]
            if len(z) < 30:
                continue
            total += 1
            bottom = np.percentile(z, 0.5)
            resting += bool(bottom < 0.03 or 0.70 < bottom < 0.80)
    assert total >= 30 and resting >= 0.9 * total
