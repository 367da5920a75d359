"""The `auto` method, the default of the CLI and the API alike."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from model.auto import chosen_method, has_colour
from model.data.synthetic import generate_scene
from model.growth.options import DEFAULT_METHOD, OptionError
from model.io import PointCloud, write_point_cloud
from model.methods import get_method
from service.settings import Settings


def test_auto_picks_by_colour_and_runs_the_chosen_method_unchanged() -> None:
    scene = generate_scene("room", 12_000, seed=5)
    assert has_colour(scene.rgb) and chosen_method(scene.rgb) == "region-transformer"
    assert not has_colour(None) and chosen_method(None) == "region-growing"
    flat = np.full_like(scene.rgb, 128)  # an RGB field that holds one colour is no colour
    assert not has_colour(flat)
    auto = get_method("auto")
    for rgb, method in ((scene.rgb, "region-transformer"), (None, "region-growing")):
        kw = {"seed": 0, "threads": 1} if method == "region-transformer" else {}
        got = auto(scene.xyz, rgb, seed=0)
        direct = get_method(method)(scene.xyz, rgb, **kw)
        assert got.stats["method"] == method
        assert np.array_equal(got.labels, direct.labels)
    with pytest.raises(OptionError, match="auto takes no options"):
        auto(scene.xyz, scene.rgb, k=8)


def test_cli_and_api_share_one_default_method(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "REGIONTX_DEFAULT_METHOD"}
    code = "from service.settings import Settings; print(Settings().default_method)"
    api_default = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    ).stdout.strip()
    assert api_default == DEFAULT_METHOD == "auto"
    assert Settings(default_method="lrgnet").default_method == "lrgnet"
    scene = generate_scene("room", 8_000, seed=6)
    cli = [sys.executable, "-c", "from service.cli import main; raise SystemExit(main())"]
    for rgb, method in ((None, "region-growing"), (scene.rgb, "region-transformer")):
        path = tmp_path / f"{method}-input.npy"
        write_point_cloud(path, PointCloud(xyz=scene.xyz, rgb=rgb), None)
        done = subprocess.run(
            [*cli, "segment", str(path), "-o", str(tmp_path / f"{method}.npy"), "--quiet"],
            env=env,
            capture_output=True,
            text=True,
        )
        assert done.returncode == 0, done.stderr
        summary = json.loads(done.stdout.strip().splitlines()[-1])
        assert summary["method"] == method  # the CLI default (auto) names its choice
