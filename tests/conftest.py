"""Shared pytest fixtures: where the real scans are, and a skip when they are absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Tests that do not name a method exercise I/O, the CLI and the service around it, so they
# run the fast baseline (the CLI and the service read this setting alike);
# tests/test_auto.py checks the real default with the setting removed.
os.environ.setdefault("REGIONTX_DEFAULT_METHOD", "region-growing")

REPO = Path(__file__).resolve().parents[1]
SHARED_RAW = REPO.parent / "shared" / "data" / "raw"
SCANNET_DIR = SHARED_RAW / "picwoon__votenet" / "scannet" / "scannet_train_detection_data"
SCANNET_ALL_DIR = (
    SHARED_RAW
    / "open-mmlab__mmdetection3d"
    / "tests"
    / "data"
    / "scannet"
    / "scannet_train_instance_data"
)
SCANNET_RAW_DIR = SHARED_RAW / "LouYJ__Matching"
MOSD_DIR = SHARED_RAW / "PointCloudLibrary__data" / "segmentation" / "mOSD" / "test"
S3DIS_DIR = SHARED_RAW / "open-mmlab__mmdetection3d" / "tests" / "data" / "s3dis"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real scans not available: {path} is absent (a fresh clone has no ../shared)")
    return path


@pytest.fixture
def scannet_dir() -> Path:
    """Directory of the 50,000-point ScanNet npy exports (skips when absent)."""
    return _need(SCANNET_DIR)


@pytest.fixture
def scannet_all_dir() -> Path:
    """Directory of the full-resolution ScanNet *_vert_all.npy exports (skips when absent)."""
    return _need(SCANNET_ALL_DIR)


@pytest.fixture
def scannet_raw_dir() -> Path:
    """Directory of the ScanNet raw release files of scene0000_00 (skips when absent)."""
    return _need(SCANNET_RAW_DIR)


@pytest.fixture
def mosd_dir() -> Path:
    """Directory of the mOSD PCD scans (skips when absent)."""
    return _need(MOSD_DIR)


@pytest.fixture
def s3dis_dir() -> Path:
    """Directory of the 100-point S3DIS .bin fixture (skips when absent)."""
    return _need(S3DIS_DIR)


# -- real-process service stack (tests/stack.py) ----------------------------------------------


@pytest.fixture(scope="session")
def worker_stack(tmp_path_factory: pytest.TempPathFactory):
    """A session-wide embedded Redis, one `regiontx worker` process and the webhook worker
    (no API yet)."""
    from stack import start_stack

    stack = start_stack(tmp_path_factory.mktemp("stack"), workers=1, api=False, webhooks=True)
    yield stack
    stack.stop()


@pytest.fixture(scope="session")
def service_stack(worker_stack):
    """The worker stack plus the API under uvicorn on a loopback port (`.api_url`).

    The API requires a key: `stack.API_KEYS` holds two (alice, bob).
    """
    from stack import API_KEYS

    if worker_stack.api_url is None:
        worker_stack.start_api(extra_env={"REGIONTX_API_KEYS": ",".join(API_KEYS.values())})
    return worker_stack


@pytest.fixture(scope="session")
def hall(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A generated 50k-point hall (seed 5) as binary PLY with its ground truth as the `gt`
    field: the input of the tiled-job tests (test_tiled_jobs.py, test_parallel_split.py)."""
    from model.data.synthetic import generate_scene
    from model.io import PointCloud, read_point_cloud, write_point_cloud

    scene = generate_scene("industrial", 50_000, seed=5)
    path = tmp_path_factory.mktemp("hall") / "hall.ply"
    write_point_cloud(path, PointCloud(scene.xyz, scene.rgb, {"gt": scene.instances}), None)
    return {"path": path, "cloud": read_point_cloud(path), "instances": scene.instances}
