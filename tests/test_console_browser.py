"""The web console in headless Chromium (Debian's `chromium`, driven by Playwright) against
the real stack: drop a generated room on the page, submit it with ground truth, wait for the
result, check that the 3D canvas drew instance colours, pick an instance, read the metrics,
and download labels and results through the page's links."""

from __future__ import annotations

import base64
import io
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from matplotlib.image import imread
from stack import API_KEYS, Stack

import model.io as mio
from model.data.synthetic import generate_scene
from model.io import instance_colors

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
N_POINTS = 6000

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
if not CHROMIUM.exists():
    pytest.skip(
        "Debian's chromium is absent (/usr/bin/chromium; `make setup` installs it)",
        allow_module_level=True,
    )


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """A headless Chromium (never a downloaded one: `playwright install` is not used)."""
    with sync_api.sync_playwright() as playwright:
        instance = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield instance
        instance.close()


def _pixels(png: bytes) -> np.ndarray:
    image = imread(io.BytesIO(png), format="png")
    return np.round(image[..., :3] * 255).astype(np.uint8)


def _colours(pixels: np.ndarray) -> set[tuple[int, int, int]]:
    return {tuple(int(v) for v in p) for p in pixels.reshape(-1, 3)}


def test_console_end_to_end(
    service_stack: Stack, browser: Any, tmp_path: Path, scene_files: dict[str, Path]
) -> None:
    page = browser.new_page(viewport={"width": 1400, "height": 1000}, accept_downloads=True)
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(f"{service_stack.api_url}/")
    page.fill("#api-key", API_KEYS["alice"])
    page.click("#key-form button")
    page.wait_for_selector("#method option[value=region-growing]", state="attached")
    assert page.evaluate("sessionStorage.getItem('regiontx-api-key')") == API_KEYS["alice"]

    # drag and drop the cloud onto the page, choose the ground truth file, submit
    data = base64.b64encode(scene_files["cloud"].read_bytes()).decode()
    transfer = page.evaluate_handle(
        """(data) => {
            const bytes = Uint8Array.from(atob(data), (c) => c.charCodeAt(0));
            const transfer = new DataTransfer();
            transfer.items.add(new File([bytes], "room.ply"));
            return transfer;
        }""",
        data,
    )
    page.dispatch_event("#drop", "drop", {"dataTransfer": transfer})
    assert "room.ply" in page.inner_text("#file-name")
    page.set_input_files("#gt-file", str(scene_files["gt"]))
    page.select_option("#method", "region-growing")
    # the option fields come from the method's options model, grouped by pipeline stage
    page.click("#option-panel summary")  # the option fields are folded away until asked for
    page.wait_for_selector("#option-fields fieldset[data-stage=grow] #opt-normal_threshold")
    assert page.get_attribute("#opt-k", "placeholder") == "default 16"
    page.fill("#opt-k", "12")
    page.click("#submit")
    page.wait_for_selector("#job-state[data-status=succeeded]", timeout=120_000)
    assert page.eval_on_selector("#upload-bar", "e => e.style.width") == "100%"
    page.wait_for_selector("#viewer-state[data-points]", timeout=30_000)
    job_id = page.inner_text("#job-id").strip()
    assert page.get_attribute("#viewer-state", "data-points") == str(N_POINTS)

    # the 3D canvas shows the instances in their colours
    page.wait_for_timeout(300)
    shot = _pixels(page.locator("#viewer").screenshot())
    seen = _colours(shot)
    record = service_stack.store().get(job_id)
    assert record is not None and record.status == "succeeded"
    assert record.params["options"] == {"k": 12}  # only the fields changed from default
    labels = np.load(service_stack.storage().path(record.results["labels_npy"]))
    palette = _colours(instance_colors(np.unique(labels)))
    assert len(seen) > 20
    assert len(seen & palette) >= min(8, len(palette)), (len(seen & palette), len(palette))
    page.click("#colour-input")
    page.wait_for_timeout(300)
    as_input = _pixels(page.locator("#viewer").screenshot())
    assert np.mean(np.any(as_input != shot, axis=2)) > 0.05  # the toggle recolours the points
    page.click("#colour-instance")

    # click the middle of the cloud: the page names an instance and its true point count
    box = page.locator("#viewer").bounding_box()
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.wait_for_selector("#pick[data-instance]", timeout=5000)
    picked = int(page.get_attribute("#pick", "data-instance"))
    assert f"{int(np.sum(labels == picked)):,} points" in page.inner_text("#pick")

    # orbit and zoom redraw the canvas
    page.mouse.move(box["x"] + 200, box["y"] + 200)
    page.mouse.down()
    page.mouse.move(box["x"] + 400, box["y"] + 260, steps=5)
    page.mouse.up()
    page.mouse.wheel(0, 300)
    page.wait_for_timeout(300)
    assert np.mean(np.any(_pixels(page.locator("#viewer").screenshot()) != shot, axis=2)) > 0.05

    # metrics with ground truth, previews, the job in the list
    page.wait_for_selector("#metrics td:text-is('ari')")
    page.wait_for_function("document.querySelectorAll('#previews img').length === 2")
    widths = page.eval_on_selector_all("#previews img", "els => els.map(e => e.naturalWidth)")
    assert widths == [960, 960]
    assert page.locator(f"#jobs tr[data-job='{job_id}']").count() == 1

    # the download links give the labels and the result files
    with page.expect_download() as download:
        page.click("a[data-download=labels_npy]")
    np.testing.assert_array_equal(np.load(download.value.path()), labels)
    with page.expect_download() as download:
        page.click("a[data-download=result_ply]")
    saved = tmp_path / download.value.suggested_filename
    download.value.save_as(saved)
    assert saved.name == f"{job_id}-instances.ply"
    np.testing.assert_array_equal(mio.read_point_cloud(saved).fields["instance"], labels)
    assert errors == []
    page.close()


def test_console_says_when_the_key_is_wrong(service_stack: Stack, browser: Any) -> None:
    page = browser.new_page()
    page.goto(f"{service_stack.api_url}/")
    page.fill("#api-key", "not-a-key")
    page.click("#key-form button")
    page.wait_for_selector("#jobs td:has-text('Invalid API key')", timeout=10_000)
    assert page.locator("#jobs tr[data-job]").count() == 0
    page.close()


def test_console_watches_cancels_and_shows_errors(
    service_stack: Stack, browser: Any, scene_files: dict[str, Path]
) -> None:
    page = browser.new_page()
    page.goto(f"{service_stack.api_url}/")
    page.fill("#api-key", API_KEYS["alice"])
    page.click("#key-form button")
    page.wait_for_selector("#method option[value=test-slow]", state="attached")
    page.set_input_files("#file", str(scene_files["cloud"]))
    page.select_option("#method", "test-slow")
    page.click("#option-panel summary")  # open the method options (folded by default)
    page.fill("#options", '{"seconds": 30, "steps": 300}')
    page.fill("#param-seed", "3")
    page.click("#submit")
    page.wait_for_selector("#job-state[data-status=running]", timeout=60_000)
    page.wait_for_function(
        "document.querySelector('#job-state').textContent.includes('segmenting')", timeout=30_000
    )
    job_id = page.inner_text("#job-id").strip()
    record = service_stack.store().get(job_id)
    assert record.params["options"] == {"seconds": 30, "steps": 300}
    assert record.params["seed"] == 3
    page.click("#cancel-job")
    page.wait_for_selector("#job-state[data-status=canceled]", timeout=60_000)

    page.select_option("#method", "test-error")
    page.fill("#options", "")
    page.click("#submit")
    page.wait_for_selector("#job-state[data-status=failed]", timeout=60_000)
    assert "Segmentation failed" in page.inner_text("#job-error")
    assert page.locator("#result").is_hidden()

    # an option whose prerequisite is off: the API's 422 names it, shown on the page
    page.select_option("#method", "lrgnet")
    page.wait_for_selector("#opt-seed_fragments")
    assert page.locator("#opt-test_seconds").count() == 0  # only lrgnet's own options
    page.fill("#opt-seed_fragments", "5")
    page.click("#submit")
    page.wait_for_function(
        "document.querySelector('#upload-state').textContent.includes('seed_fragments')"
    )
    page.fill("#opt-seed_fragments", "")
    page.fill("#options", "[1, 2]")  # not an object: refused before anything is sent
    page.click("#submit")
    page.wait_for_function(
        "document.querySelector('#upload-state').textContent.includes('JSON object')"
    )
    page.close()


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A generated room as a PLY (with its colours) and its ground truth as .npy."""
    scene = generate_scene("room", N_POINTS, seed=11)
    root = tmp_path_factory.mktemp("browser")
    cloud = root / "room.ply"
    mio.write_point_cloud(cloud, mio.PointCloud(xyz=scene.xyz, rgb=scene.rgb), None)
    gt = root / "gt.npy"
    np.save(gt, scene.instances.astype(np.int64))
    return {"cloud": cloud, "gt": gt}
