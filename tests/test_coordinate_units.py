"""Coordinate units: the factor into metres, the m/mm rule on real and generated scans, one
decision per cloud (tiled and streamed too), `regiontx segment --units`."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from model.data.synthetic import generate_scene
from model.eval.robust import SOURCES, VARIANTS
from model.geometry.coordinate_units import (
    MM_SPACING_THRESHOLD,
    UNIT_FACTORS,
    CoordinateUnitsError,
    check_units,
    detect_units,
    median_spacing,
    resolve_units,
    unit_factor,
)
from model.io import PointCloud, write_point_cloud
from model.methods import Tiling, get_method, method_in_given_frame, segment_cloud
from service.cli import main as cli_main


def test_every_explicit_unit_has_its_factor_into_metres() -> None:
    assert UNIT_FACTORS == {
        "m": 1.0,
        "cm": 0.01,
        "mm": 0.001,
        "ft": 0.3048,
        "us-ft": 1200 / 3937,
        "in": 0.0254,
    }
    assert unit_factor("MM") == 0.001 and unit_factor(" us-ft ") == pytest.approx(0.30480061)
    for name, factor in UNIT_FACTORS.items():
        assert resolve_units(name, np.zeros((1, 3))).factor == factor


@pytest.mark.parametrize("bad", ["km", "", "metres", 1000, 1.0])
def test_an_unknown_unit_is_a_clear_error(bad: object) -> None:
    with pytest.raises(CoordinateUnitsError, match="units must be one of auto, m, cm, mm"):
        check_units(bad)


def test_auto_has_no_fixed_factor() -> None:
    assert check_units(None) == "auto"
    with pytest.raises(CoordinateUnitsError, match="resolve them on a cloud"):
        unit_factor("auto")


@pytest.mark.parametrize(
    ("kind", "points"),
    [("room", 5_000), ("room", 50_000), ("room", 400_000), ("industrial", 20_000),
     ("industrial", 200_000)],
)  # fmt: skip
def test_generated_scenes_at_every_density_are_read_as_m_and_their_mm_copy_as_mm(
    kind: str, points: int
) -> None:
    xyz = generate_scene(kind, points, seed=11).xyz
    assert detect_units(xyz) == "m"
    assert detect_units(xyz * 1000.0) == "mm"
    assert resolve_units("auto", xyz * 1000.0).stats() == {
        "units": "mm",
        "unit_factor": 0.001,
        "units_source": "spacing",
    }


def test_a_strided_sample_estimates_the_whole_clouds_spacing() -> None:
    xyz = generate_scene("room", 400_000, seed=2).xyz
    whole = median_spacing(xyz)
    sampled = median_spacing(xyz[::20], points_in_cloud=len(xyz))
    assert sampled == pytest.approx(whole, rel=0.3)
    assert median_spacing(xyz[::20]) > 3 * whole  # without the count: the sample's own spacing


def _real_sources() -> list[str]:
    return [name for name, source in SOURCES.items() if source.dataset != "generated"]


NO_SCANS = "real scans not available (../shared/data, or $REGIONTX_SHARED_DATA, is absent)"


def test_every_real_source_under_every_variant_is_read_in_its_units() -> None:
    """One scan of each real source (the full run over every scan: docs/accuracy.md)."""
    checked = 0
    for name in _real_sources():
        source = SOURCES[name]
        scans = source.scans()
        if not scans:
            continue
        scene = source.load(scans[0])
        for index, (variant_name, variant) in enumerate(VARIANTS.items()):
            if variant.full_resolution_only and not source.full_resolution:
                continue
            moved = variant.apply(scene, np.random.default_rng([0, index, len(scene)]))
            if moved.xyz is scene.xyz and variant_name != "as-is":
                continue  # a colour variant: the points of as-is, checked there
            spacing = median_spacing(moved.xyz)
            expected = "mm" if variant_name == "mm-units" else "m"
            assert detect_units(moved.xyz) == expected, (name, variant_name, spacing)
            # at least 3x away from the threshold on either side
            low, high = sorted((spacing, MM_SPACING_THRESHOLD))
            assert high >= 3 * low, (name, variant_name, spacing)
            checked += 1
    if not checked:
        pytest.skip(NO_SCANS)


@pytest.fixture(scope="module")
def real_scan():
    source = SOURCES["scannet-full"]
    scans = source.scans()
    if not scans:
        pytest.skip(NO_SCANS)
    return source.load(scans[0])


def test_a_real_scan_in_mm_gets_the_labels_it_gets_in_metres(real_scan) -> None:
    run = get_method("region-growing")
    metres = run(real_scan.xyz, real_scan.rgb)
    millimetres = run(real_scan.xyz * 1000.0, real_scan.rgb)
    assert metres.stats["units"] == "m" and metres.stats["unit_factor"] == 1.0
    assert millimetres.stats["units"] == "mm" and millimetres.stats["units_source"] == "spacing"
    np.testing.assert_array_equal(millimetres.labels, metres.labels)
    explicit = run(real_scan.xyz * 1000.0, real_scan.rgb, coordinate_units="mm")
    np.testing.assert_array_equal(explicit.labels, metres.labels)


@pytest.fixture(scope="module")
def room():
    return generate_scene("room", 20_000, seed=4)


def test_tiled_clouds_decide_their_units_once_and_tile_in_metres(room) -> None:
    tiling = Tiling(above_points=5_000, tile_size=3.0, overlap=0.5)
    metres = segment_cloud(PointCloud(room.xyz, room.rgb), "region-growing", tiling=tiling)
    mm = PointCloud(room.xyz * 1000.0, room.rgb)
    millimetres = segment_cloud(mm, "region-growing", tiling=tiling)
    assert metres.stats["tiles"] > 1 and millimetres.stats["tiles"] == metres.stats["tiles"]
    assert millimetres.stats["units"] == "mm" and metres.stats["units"] == "m"
    # Tiles lie where the cloud lies (no own frame), so x * 1000 * 0.001 can round across a
    # voxel boundary of the grid anchored at the origin: agreement, not identity.
    assert adjusted_rand_score(metres.labels, millimetres.labels) >= 0.999


def test_a_method_in_a_given_frame_takes_explicit_units_only(room) -> None:
    run = method_in_given_frame("region-growing")
    with pytest.raises(CoordinateUnitsError, match="resolve them once on the whole cloud"):
        run(room.xyz, room.rgb, coordinate_units="auto")
    metres = run(room.xyz, room.rgb, voxel_size=0.05)
    in_mm = run(room.xyz * 1000.0, room.rgb, voxel_size=0.05, coordinate_units="mm")
    assert in_mm.stats["units"] == "mm" and "units" not in metres.stats
    decided = resolve_units("auto", room.xyz * 1000.0)  # a caller's decision, passed down
    again = run(room.xyz * 1000.0, room.rgb, voxel_size=0.05, coordinate_units=decided)
    np.testing.assert_array_equal(again.labels, in_mm.labels)
    assert np.mean(in_mm.labels == metres.labels) > 0.999


def _segment(capsys, *args: str) -> subprocess.CompletedProcess:
    code = cli_main(["segment", "--quiet", *args])
    out = capsys.readouterr()
    return subprocess.CompletedProcess(list(args), code, out.out, out.err)


@pytest.fixture(scope="module")
def mm_file(room, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("mm") / "room-mm.ply"
    write_point_cloud(path, PointCloud(room.xyz * 1000.0, room.rgb), None)
    return path


@pytest.mark.parametrize("tile_above", ["0", "5000"])  # in memory, and streamed
def test_segment_units_auto_and_mm_on_a_file_in_millimetres(
    capsys, mm_file: Path, tmp_path: Path, room, tile_above: str
) -> None:
    summaries, labels = {}, {}
    for units in ("auto", "mm", "m"):
        out = tmp_path / f"{units}.npy"
        proc = _segment(
            capsys, str(mm_file), "-o", str(out), "--method", "region-growing",
            "--units", units, "--tile-above", tile_above, "--workers", "1",
        )  # fmt: skip
        if units == "m" and tile_above != "0":
            # read as metres, a room in millimetres is a 7 km hall: far too many 20 m tiles
            assert proc.returncode != 0 and "tiles" in proc.stderr
            assert "Traceback" not in proc.stderr
            continue
        assert proc.returncode == 0, proc.stderr
        summaries[units], labels[units] = json.loads(proc.stdout), np.load(out)
    assert summaries["auto"]["units"] == "mm" and summaries["auto"]["unit_factor"] == 0.001
    assert summaries["mm"]["units"] == "mm"
    assert summaries["auto"].get("streamed", False) == (tile_above != "0")
    np.testing.assert_array_equal(labels["auto"], labels["mm"])
    assert summaries["auto"]["instances"] > 5
    if "m" in summaries:  # read as metres: another voxel size, other labels
        assert summaries["m"]["units"] == "m"
        assert summaries["m"]["voxel_size"] != summaries["mm"]["voxel_size"]
        assert not np.array_equal(labels["m"], labels["mm"])


def test_segment_refuses_an_unknown_unit(capsys, mm_file: Path, tmp_path: Path) -> None:
    proc = _segment(capsys, str(mm_file), "-o", str(tmp_path / "x.npy"), "--units", "km")
    assert proc.returncode != 0
    assert "--units: units must be one of auto, m, cm, mm, ft, us-ft, in, got 'km'" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "x.npy").exists()
