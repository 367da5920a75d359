"""The options model (model/growth/options.py): every method's options once, parsed the same way by
the methods, the CLI and the API."""

from __future__ import annotations

import subprocess
import sys

import pytest

from model.growth.options import (
    STAGES,
    OptionError,
    method_options,
    option_methods,
    parse_options,
    tiles_by_itself,
)
from model.methods import method_defaults, method_names


def test_every_registered_method_has_an_options_model_matching_its_registry_defaults() -> None:
    assert sorted(option_methods()) == sorted(method_names())
    for method in method_names():
        model = method_options(method)
        shown = method_defaults(method)
        assert {k: v for k, v in shown.items() if k != "voxel_size"} == model.defaults()
        for option in model.options:
            assert option.stage in STAGES and option.doc, option
            if option.default is not None:  # every default is itself a valid value
                assert option.coerce(option.default) == option.default, option


def test_values_are_coerced_from_cli_and_json_forms() -> None:
    parsed = parse_options(
        "region-transformer",
        {"threshold": "0.6", "patience": "3", "unit_snap": "false", "units": "region-growing"},
    )
    assert parsed["threshold"] == 0.6 and parsed["patience"] == 3
    assert parsed["unit_snap"] is False and parsed["unit_source"] == "region-growing"
    assert parse_options("region-growing", {"color_threshold": "none"})["color_threshold"] is None
    assert parse_options("dbscan", {"min_points": 4.0})["min_points"] == 4


def test_derived_defaults_follow_the_loop() -> None:
    batched = parse_options("region-transformer", {})
    assert batched["unit_source"] == "region-growing" and batched["skip_fragments"]
    assert (batched["margin"], batched["margin_ratio"], batched["max_margin"]) == (2, 0.5, 8)
    assert batched["stall_on_best"] and batched["join_shared_units"]  # follow unit_seeds
    reference = parse_options("lrgnet", {"reference": True})
    assert reference["unit_source"] is None and not reference["skip_fragments"]
    assert (reference["margin"], reference["max_margin"]) == (1, 1_000_000)
    assert not parse_options("lrgnet", {})["stall_on_best"]


@pytest.mark.parametrize(
    ("method", "options", "option", "message"),
    [
        ("dbscan", {"epz": 1}, "epz", "unknown option"),
        ("region-growing", {"k": "many"}, "k", "whole number"),
        ("region-growing", {"k": 0}, "k", ">= 1"),
        ("region-growing", {"graph": "grid"}, "graph", "one of voxel, knn"),
        ("smoothness", {"angle_threshold": 0}, "angle_threshold", "> 0"),
        ("region-transformer", {"threshold": 1.0}, "threshold", "< 1"),
        ("region-transformer", {"unit_snap": "maybe"}, "unit_snap", "true or false"),
        ("region-transformer", {"patience": None}, "patience", "cannot be none"),
        ("region-transformer", {"weights": 3}, "weights", "text"),
        # prerequisites: an option that would do nothing is an error
        ("lrgnet", {"seed_fragments": 50}, "seed_fragments", "unit_seeds true"),
        ("lrgnet", {"unit_seed_radius": 4}, "unit_seed_radius", "unit_seeds true"),
        ("lrgnet", {"reference": True, "batch_regions": 4}, "batch_regions", "batched loop"),
        ("lrgnet", {"local_search": 2, "skip_fragments": True}, "skip_fragments", "batched loop"),
        ("region-transformer", {"units": "none", "surface_snap": True}, "surface_snap", "units"),
        ("region-transformer", {"unit_votes": False, "unit_settle": True}, "unit_settle", "units"),
        (
            "region-transformer",
            {"surface_snap": False, "guest_surfaces": True},
            "guest_surfaces",
            "surface_snap true",
        ),
        (
            "region-transformer",
            {"detached_snap": False, "small_guests": True},
            "small_guests",
            "detached_snap true",
        ),
        ("lrgnet", {"tile_workers": 2}, "tile_workers", "tile_extent > 0"),
        ("region-transformer", {"unit.k": 0}, "unit.k", "option unit.k must be >= 1"),
        ("region-transformer", {"unit.bogus": 1}, "unit.bogus", "unknown option"),
        ("region-transformer", {"units": "none", "unit.k": 8}, None, "no surface units"),
    ],
)
def test_bad_options_name_the_option(
    method: str, options: dict, option: str | None, message: str
) -> None:
    with pytest.raises(OptionError, match=message) as caught:
        parse_options(method, options)
    assert caught.value.option == option


def test_switching_off_what_is_off_is_not_an_error() -> None:
    parsed = parse_options("region-transformer", {"units": "none", "unit_snap": False})
    assert parsed["unit_source"] is None and parsed["unit_snap"] is False
    assert not parse_options("lrgnet", {"unit_seeds": False})["unit_seeds"]


def test_tiles_by_itself_reads_the_resolved_tile_extent() -> None:
    assert tiles_by_itself("region-transformer", {"voxel_size": 0.1, "seed": 0})
    assert not tiles_by_itself("region-transformer", {"tile_extent": 0})
    assert not tiles_by_itself("lrgnet", {})
    assert tiles_by_itself("lrgnet", {"tile_extent": 12})
    assert not tiles_by_itself("region-growing", {})
    assert not tiles_by_itself("test-plugin", {})


def test_describe_and_schema_list_every_option_in_pipeline_order() -> None:
    for method in option_methods():
        model = method_options(method)
        text = model.describe()
        assert all(o.name in text for o in model.options)
        stages = [entry["stage"] for entry in model.schema()]
        assert stages == sorted(stages, key=STAGES.index)
    text = method_options("region-transformer").describe()
    assert "needs unit_seeds true" in text and "unit.NAME" in text


def test_the_options_model_imports_neither_torch_nor_numpy() -> None:
    code = (
        "import sys, model.growth.options; "
        "assert 'torch' not in sys.modules and 'numpy' not in sys.modules, sorted(sys.modules)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_cli_help_options_prints_the_model_and_refuses_unknown_methods() -> None:
    cli = [sys.executable, "-c", "from service.cli import main; raise SystemExit(main())"]
    done = subprocess.run([*cli, "segment", "--help-options", "lrgnet"], capture_output=True,
                          text=True)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "Options of lrgnet" in done.stdout and "seed_fragments" in done.stdout
    done = subprocess.run([*cli, "segment", "--help-options", "magic"], capture_output=True,
                          text=True)  # fmt: skip
    assert done.returncode == 2 and "no options model for method 'magic'" in done.stderr
