"""Make the README's pictures: a screenshot of the web console and a job's preview PNG.

    PYTHONPATH=. .venv/bin/python scripts/console_screenshots.py docs/images

Starts the test stack (tests/stack.py: embedded Redis, one worker, the API with a key),
submits a generated 50,000-point room without ceiling through the console in headless
Chromium (/usr/bin/chromium, driven by Playwright), waits for the result and saves
`console.png` and `preview-perspective.png` (palette PNGs, to stay small) under OUTDIR.
"""

from __future__ import annotations

import io
import sys
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from stack import API_KEYS, start_stack  # noqa: E402

import model.io as mio  # noqa: E402
from model.data.synthetic import generate_scene  # noqa: E402

ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-sync"]


def small_png(png: bytes, path: Path) -> None:
    """Save `png` as a 256-colour palette PNG at `path`."""
    image = Image.open(io.BytesIO(png)).convert("RGB")
    image.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)


def main(out: Path) -> int:
    """Write the pictures under `out`; returns the exit code."""
    from playwright.sync_api import sync_playwright

    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        scene = generate_scene("room", 50_000, seed=3, ceiling=False)
        cloud = Path(tmp) / "room.ply"
        mio.write_point_cloud(cloud, mio.PointCloud(xyz=scene.xyz, rgb=scene.rgb), None)
        gt = Path(tmp) / "room-gt.npy"
        np.save(gt, scene.instances.astype(np.int64))
        stack = start_stack(Path(tmp) / "stack", workers=1)
        try:
            with sync_playwright() as playwright:
                browser = playwright.chromium.launch(executable_path="/usr/bin/chromium", args=ARGS)
                page = browser.new_page(viewport={"width": 1360, "height": 900})
                page.goto(f"{stack.api_url}/")
                page.fill("#api-key", API_KEYS["alice"])
                page.click("#key-form button")
                page.wait_for_selector("#method option[value=region-transformer]", state="attached")
                page.set_input_files("#file", str(cloud))
                page.set_input_files("#gt-file", str(gt))
                page.select_option("#method", "region-transformer")
                page.click("#submit")
                page.wait_for_selector("#job-state[data-status=succeeded]", timeout=600_000)
                page.wait_for_selector("#viewer-state[data-points]", timeout=60_000)
                page.wait_for_function("document.querySelectorAll('#previews img').length === 2")
                page.wait_for_selector("#metrics td:text-is('ari')")
                box = page.locator("#viewer").bounding_box()
                page.mouse.click(box["x"] + box["width"] * 0.45, box["y"] + box["height"] * 0.6)
                page.wait_for_timeout(500)
                small_png(page.screenshot(full_page=True), out / "console.png")
                job_id = page.inner_text("#job-id").strip()
                key = f"jobs/{job_id}/preview-perspective.png"
                small_png(stack.storage().path(key).read_bytes(), out / "preview-perspective.png")
                browser.close()
        finally:
            stack.stop()
    print(f"wrote {out / 'console.png'} and {out / 'preview-perspective.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1] if len(sys.argv) > 1 else "docs/images")))
