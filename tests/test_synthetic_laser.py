"""Laser-scanned generated scenes: no colour, intensity, range falloff, shadows, exact sizes,
determinism, the CLI, simulate and the robustness suite; the uniform default is unchanged."""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from test_synthetic import run_generate

from model.data.scene import Scene
from model.data.synthetic import (
    _laser_points,
    _LaserSpec,
    _Scan,
    _stack,
    _Surfaces,
    generate_scene,
    laser_stations,
)

REPO = Path(__file__).resolve().parents[1]
ROOM_SEED = 2


def _digest(scene: Scene) -> str:
    h = hashlib.sha256()
    for array in (scene.xyz, scene.rgb, scene.instances):
        h.update(np.ascontiguousarray(array).tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def laser_room() -> Scene:
    return generate_scene("room", 6_000, seed=ROOM_SEED, ceiling=False, sensor="laser")


@pytest.mark.parametrize(
    ("kind", "digest"),
    [
        ("room", "33f9aee2f50f6a2df89394a5649e131cc77f450ee83bcd833f210d4258be18f3"),
        ("industrial", "b109820861f1f286332e3396700f904905b33af073bac81c2c8411d3700ce2df"),
    ],
)
def test_uniform_default_is_byte_identical_to_before_the_laser_sensor(
    kind: str, digest: str
) -> None:
    # digests of generate_scene(kind, 3000, seed=7) taken before `sensor` existed
    assert _digest(generate_scene(kind, 3000, seed=7)) == digest
    assert _digest(generate_scene(kind, 3000, seed=7, sensor="uniform")) == digest


def test_laser_scene_has_no_colour_an_intensity_and_consecutive_ids(laser_room: Scene) -> None:
    scene = laser_room
    assert len(scene) == 6_000 and scene.rgb is None
    assert scene.name == f"room-{ROOM_SEED}-laser"
    assert scene.xyz.dtype == np.float64 and np.isfinite(scene.xyz).all()
    intensity = scene.fields["intensity"]
    assert intensity.dtype == np.uint16 and intensity.shape == (6_000,)
    assert intensity.std() > 1000  # reflectance, incidence and range vary it
    ids = np.unique(scene.instances)
    assert scene.instances.dtype == np.int64
    assert np.array_equal(ids, np.arange(1, len(ids) + 1)) and len(ids) >= 9


@pytest.mark.parametrize("n_points", [100, 40_000])
def test_laser_scene_has_exactly_the_requested_points(n_points: int) -> None:
    scene = generate_scene("room", n_points, seed=5, sensor="laser")
    assert len(scene) == len(scene.instances) == len(scene.fields["intensity"]) == n_points


def test_laser_scene_is_deterministic_per_seed(laser_room: Scene) -> None:
    again = generate_scene("room", 6_000, seed=ROOM_SEED, ceiling=False, sensor="laser")
    assert np.array_equal(again.xyz, laser_room.xyz)
    assert np.array_equal(again.instances, laser_room.instances)
    assert np.array_equal(again.fields["intensity"], laser_room.fields["intensity"])
    other = generate_scene("room", 6_000, seed=ROOM_SEED + 1, ceiling=False, sensor="laser")
    assert not np.allclose(np.ptp(other.xyz, axis=0), np.ptp(laser_room.xyz, axis=0))


def test_laser_points_lie_on_their_own_instance(laser_room: Scene) -> None:
    # the same seed's uniform scene has the same layout: a laser point's nearest uniform
    # point belongs to the same instance (ids match: every instance is in both scenes)
    dense = generate_scene("room", 150_000, seed=ROOM_SEED, ceiling=False)
    assert dense.instances.max() == laser_room.instances.max()
    dist, index = cKDTree(dense.xyz).query(laser_room.xyz, workers=-1)
    assert np.median(dist) < 0.02
    assert (dense.instances[index] == laser_room.instances).mean() > 0.95


def test_density_falls_with_range_from_the_stations(laser_room: Scene) -> None:
    stations = laser_stations("room", ROOM_SEED, ceiling=False)
    assert 1 <= len(stations) <= 2
    assert (stations[:, 2] > 1.35).all() and (stations[:, 2] < 1.75).all()
    floor = laser_room.xyz[laser_room.instances == 1]
    # floor points per m^2 on a 0.5 m grid, by the cell centre's distance to a station
    counts, xe, ye = np.histogram2d(floor[:, 0], floor[:, 1], bins=(np.arange(0, 8.5, 0.5),) * 2)
    cx, cy = np.meshgrid((xe[:-1] + xe[1:]) / 2, (ye[:-1] + ye[1:]) / 2, indexing="ij")
    centres = np.column_stack([cx.ravel(), cy.ravel()])
    inside = (centres < floor[:, :2].max(0)).all(1)  # cells on the floor
    dist = np.linalg.norm(centres[:, None] - stations[None, :, :2], axis=2).min(1)
    near = counts.ravel()[inside & (dist < 1.5)].mean()
    far = counts.ravel()[inside & (dist > 3.0)].mean()
    assert near > 3 * far > 0


def _box_behind_floor(reference: int = 300_000) -> tuple[np.ndarray, np.ndarray]:
    """Scan a 10 m floor with a 3 m tall box at (5, 5) from one station at (3, 5, 1.5)."""
    surfaces = _Surfaces()
    floor = surfaces.new_instance(np.array([100, 100, 100]))
    surfaces.add_rect((0, 0, 0), (10, 0, 0), (0, 10, 0), floor)
    box = surfaces.new_instance(np.array([200, 50, 50]))
    surfaces.add_box((5, 5, 1.5), (0.5, 0.5, 1.5), 0.0, box)
    scan = _Scan(
        stations=np.array([[3.0, 5.0, 1.5]]),
        reflectance=np.array([0.5, 0.8]),
        noise_sigma=0.003,
        spec=_LaserSpec((1, 1), 1.5, reference, 15.0),
    )
    xyz, inst, intensity = _laser_points(_stack(surfaces), scan, 30_000, np.random.default_rng(0))
    assert len(xyz) == 30_000 and intensity.dtype == np.uint16
    return xyz, inst


def test_a_tall_box_casts_a_shadow_on_the_floor_and_hides_its_back() -> None:
    xyz, inst = _box_behind_floor()
    floor = xyz[inst == 1]
    behind = (floor[:, 0] > 6.5) & (floor[:, 0] < 9.5) & (np.abs(floor[:, 1] - 5) < 0.3)
    beside = (np.abs(floor[:, 0] - 3) < 0.3) & (floor[:, 1] > 7.5) & (floor[:, 1] < 10.0)
    assert behind.sum() == 0 and beside.sum() > 50
    box = xyz[inst == 2]
    front = np.abs(box[:, 0] - 4.5) < 0.02  # the face towards the station
    back = np.abs(box[:, 0] - 5.5) < 0.02
    assert front.sum() > 500 and back.sum() == 0
    # the floor keeps its plane (range noise is a few mm along the rays)
    assert np.abs(floor[:, 2]).max() < 0.03 and floor[:, 2].std() < 0.004


@pytest.mark.parametrize("suffix", [".ply", ".las"])
def test_cli_writes_a_laser_scene_with_intensity(tmp_path: Path, suffix: str) -> None:
    from model.io import read_point_cloud

    out, gt = tmp_path / f"scan{suffix}", tmp_path / "gt.npy"
    proc = run_generate(
        *("--kind", "room", "--points", "3000", "--seed", "4", "--sensor", "laser"),
        *("-o", str(out), "--labels", str(gt)),
    )
    assert proc.returncode == 0, proc.stderr
    expected = generate_scene("room", 3000, seed=4, sensor="laser")
    cloud = read_point_cloud(out)
    assert len(cloud) == 3000 and cloud.rgb is None
    np.testing.assert_allclose(cloud.xyz, expected.xyz, atol=1e-3)
    assert cloud.fields["intensity"].dtype == np.uint16
    assert np.array_equal(cloud.fields["intensity"], expected.fields["intensity"])
    assert np.array_equal(cloud.fields["instance"].astype(np.int64), expected.instances)
    assert np.array_equal(np.load(gt), expected.instances)


def test_cli_and_api_reject_an_unknown_sensor(tmp_path: Path) -> None:
    proc = run_generate("--sensor", "sonar", "-o", str(tmp_path / "x.ply"))
    assert proc.returncode != 0 and "sonar" in proc.stderr and "Traceback" not in proc.stderr
    from model.data.synthetic import SceneParameterError

    with pytest.raises(SceneParameterError, match="unknown sensor"):
        generate_scene("room", 1000, sensor="sonar")


def test_simulate_names_laser_datasets() -> None:
    from model.training.simulate import _scene_sources

    args = argparse.Namespace(
        dataset="synthetic-room-laser", split="val", scenes=1, scene_points=2000
    )
    names, load = _scene_sources(args)
    assert names == ["room-laser-2000-seed100000"]
    scene = load(names[0])
    assert len(scene) == 2000 and scene.rgb is None and "intensity" in scene.fields


def test_robust_suite_has_a_laser_hall_source(monkeypatch: pytest.MonkeyPatch) -> None:
    from model.eval import robust

    source = robust.SOURCES["generated-hall-laser"]
    names = source.scans()
    assert names == [f"industrial-laser-{seed}" for seed in robust.LASER_SEEDS]
    assert not set(robust.LASER_SEEDS) & set(robust.GENERATED_SEEDS)
    monkeypatch.setitem(robust.GENERATED_POINTS, "industrial", 3000)
    scene = source.load(names[0])
    assert len(scene) == 3000 and scene.rgb is None
    assert scene.xyz.dtype == np.float64 and np.array_equal(scene.xyz, scene.xyz.astype(np.float32))
