"""The pictures of a finished job: the display sample and the two preview PNGs.

Written beside the job's other results under `jobs/{id}/`, so they expire and are deleted
with them. A failure here is logged and leaves the job without pictures; it never costs
the job its labels.
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from service.storage import Storage

if TYPE_CHECKING:
    from model.display import DisplaySample

logger = logging.getLogger("regiontx.worker")

DISPLAY_KEY = "display"  # results member of the display sample (GET /v1/jobs/{id}/points)


def preview_result_name(view: str) -> str:
    """Return the `results` member of the stored preview of `view` ("preview_top", ...)."""
    return f"preview_{view}"


def store_previews(
    storage: Storage, job_id: str, make_sample: Callable[[], DisplaySample], tmp_dir: Path
) -> dict[str, str]:
    """Store the display sample and a default-size PNG per view; returns their result keys.

    `make_sample` returns the job's `model.display.DisplaySample`. Returns {} (and logs why)
    when the pictures cannot be made.
    """
    from model.display import encode_sample
    from model.preview import VIEWS, render_preview

    results: dict[str, str] = {}
    try:
        sample = make_sample()
        tmp_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix=f"preview-{job_id}-", dir=tmp_dir) as tmp:
            path = Path(tmp) / "display.bin"
            path.write_bytes(encode_sample(sample))
            key = f"jobs/{job_id}/display.bin"
            storage.put_file(key, path, move=True)
            results[DISPLAY_KEY] = key
            for view in VIEWS:
                path = Path(tmp) / f"preview-{view}.png"
                path.write_bytes(render_preview(sample, view))
                key = f"jobs/{job_id}/preview-{view}.png"
                storage.put_file(key, path, move=True)
                results[preview_result_name(view)] = key
    except Exception:
        logger.exception("job %s: the preview pictures could not be made", job_id)
    return results
