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
    import numpy as np

    from model.io import PointCloud
    from model.results.display import DisplaySample

logger = logging.getLogger("regiontx.worker")

DISPLAY_KEY = "display"  # results member of the display sample (GET /v1/jobs/{id}/points)


def preview_result_name(view: str) -> str:
    """Return the `results` member of the stored preview of `view` ("preview_top", ...)."""
    return f"preview_{view}"


def store_previews(
    storage: Storage,
    job_id: str,
    make_sample: Callable[[], DisplaySample],
    tmp_dir: Path,
    prefix: str | None = None,
) -> dict[str, str]:
    """Store the display sample and a default-size PNG per view under `prefix` (default
    jobs/<id>); returns their result keys.

    `make_sample` returns the job's `model.results.display.DisplaySample`. Returns {} (and logs why)
    when the pictures cannot be made.
    """
    from model.results.display import encode_sample
    from model.results.preview import VIEWS, render_preview

    results: dict[str, str] = {}
    prefix = prefix or f"jobs/{job_id}"
    try:
        sample = make_sample()
        tmp_dir.mkdir(parents=True, exist_ok=True)
        # A job-<id>- name, so worker/tmp_cleanup.py removes what a killed render leaves.
        with tempfile.TemporaryDirectory(prefix=f"job-{job_id}-preview-", dir=tmp_dir) as tmp:
            path = Path(tmp) / "display.bin"
            path.write_bytes(encode_sample(sample))
            key = f"{prefix}/display.bin"
            storage.put_file(key, path, move=True)
            results[DISPLAY_KEY] = key
            for view in VIEWS:
                path = Path(tmp) / f"preview-{view}.png"
                path.write_bytes(render_preview(sample, view))
                key = f"{prefix}/preview-{view}.png"
                storage.put_file(key, path, move=True)
                results[preview_result_name(view)] = key
    except Exception:
        logger.exception("job %s: the preview pictures could not be made", job_id)
    return results


class SampleTap:
    """`stream_labels`' on_chunk for a job: feeds a ChunkSampler while the labels stream out.

    An error while sampling is logged and switches the tap off (the job keeps its labels);
    `sample` then raises it, which `store_previews` turns into "no pictures".
    """

    def __init__(self, job_id: str, total_points: int) -> None:
        from model.results.display import ChunkSampler

        self.job_id = job_id
        self.sampler = ChunkSampler(total_points)
        self.error: Exception | None = None

    def __call__(self, chunk: PointCloud, labels: np.ndarray) -> None:
        """Add one chunk and its labels to the sample (nothing once an error happened)."""
        if self.error is not None:
            return
        try:
            self.sampler.add(chunk, labels)
        except Exception as exc:
            logger.warning("job %s: display sampling stopped: %s", self.job_id, exc)
            self.error = exc

    def sample(self, instance_sizes: np.ndarray) -> DisplaySample:
        """Return the display sample (raises the sampling error, if any)."""
        if self.error is not None:
            raise self.error
        return self.sampler.sample(instance_sizes)
