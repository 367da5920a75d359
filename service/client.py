"""A small Python client of the regiontx API (httpx), and the `regiontx submit` command.

    from service.client import RegionTxClient
    with RegionTxClient("http://127.0.0.1:8000", api_key="...") as client:
        job = client.submit("scan.laz", method="region-growing", ground_truth="gt.npy")
        job = client.wait(job["id"], on_progress=print)
        client.download_result(job["id"], "scan-instances.ply")
        print(client.metrics(job["id"]))

Files larger than `STREAM_THRESHOLD` go through `POST /v1/uploads` (a streamed raw body),
smaller ones in one multipart request; neither reads the file into memory.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx

DEFAULT_URL = "http://127.0.0.1:8000"
STREAM_THRESHOLD = 64 * 1024 * 1024
CHUNK_BYTES = 1024 * 1024
FINAL_STATUSES = frozenset({"succeeded", "failed", "canceled"})
LABEL_FORMATS = ("npy", "json", "csv")
RESULT_FORMATS = ("ply", "las", "laz")
INSTANCE_FORMATS = ("json", "geojson", "csv")

ProgressCallback = Callable[[dict[str, Any]], None]


class ClientError(Exception):
    """The service answered with an error; `problem` holds its RFC 9457 document."""

    def __init__(self, status: int, problem: dict[str, Any]) -> None:
        self.status = status
        self.problem = problem
        title = problem.get("title") or f"HTTP {status}"
        detail = problem.get("detail")
        super().__init__(f"{title} (HTTP {status})" + (f": {detail}" if detail else ""))


class ServiceUnavailableError(ClientError):
    """The service could not be reached at all (wrong URL, not running)."""


class WaitTimeoutError(TimeoutError):
    """The job did not finish within the wait timeout (it keeps running on the service)."""


def _file_chunks(path: Path) -> Iterator[bytes]:
    with open(path, "rb") as handle:
        while chunk := handle.read(CHUNK_BYTES):
            yield chunk


class RegionTxClient:
    """Talks to one regiontx service; usable as a context manager."""

    def __init__(
        self,
        url: str = DEFAULT_URL,
        api_key: str | None = None,
        timeout_s: float = 60.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        headers = {"User-Agent": "regiontx-client/1"}
        if api_key:
            headers["Authorization"] = f"Bearer {api_key}"
        self.url = url.rstrip("/")
        self.http = httpx.Client(
            base_url=self.url,
            headers=headers,
            timeout=httpx.Timeout(timeout_s, connect=10.0),
            transport=transport,
        )

    def close(self) -> None:
        """Close the connection pool."""
        self.http.close()

    def __enter__(self) -> RegionTxClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- plumbing ----------------------------------------------------------------------------

    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        try:
            response = self.http.request(method, path, **kwargs)
        except httpx.TransportError as exc:
            raise ServiceUnavailableError(
                0,
                {
                    "title": "Service unreachable",
                    "detail": f"cannot reach the regiontx service at {self.url} ({exc})",
                },
            ) from exc
        self._raise_for_problem(response)
        return response

    @staticmethod
    def _raise_for_problem(response: httpx.Response) -> None:
        if response.status_code < 400:
            return
        try:
            problem = response.json()
            if not isinstance(problem, dict):
                raise ValueError
        except ValueError:
            problem = {"title": response.reason_phrase, "detail": response.text[:500]}
        raise ClientError(response.status_code, problem)

    def _download(self, path: str, params: dict[str, str], out: Path) -> Path:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        partial = out.with_name(out.name + ".partial")
        try:
            with self.http.stream("GET", path, params=params) as response:
                if response.status_code >= 400:
                    response.read()
                    self._raise_for_problem(response)
                with open(partial, "wb") as handle:
                    for chunk in response.iter_bytes(CHUNK_BYTES):
                        handle.write(chunk)
        except httpx.TransportError as exc:
            partial.unlink(missing_ok=True)
            raise ServiceUnavailableError(
                0, {"title": "Download failed", "detail": f"{path}: {exc}"}
            ) from exc
        except BaseException:
            partial.unlink(missing_ok=True)
            raise
        os.replace(partial, out)
        return out

    # -- API ---------------------------------------------------------------------------------

    def upload(self, path: Path | str, filename: str | None = None) -> dict[str, Any]:
        """Stream a file to `POST /v1/uploads`; returns the upload (its `id` names it later)."""
        path = Path(path)
        headers = {"Content-Length": str(path.stat().st_size)}
        response = self._request(
            "POST",
            "/v1/uploads",
            params={"filename": filename or path.name},
            content=_file_chunks(path),
            headers=headers,
        )
        return response.json()

    def submit(
        self,
        path: Path | str,
        *,
        method: str | None = None,
        params: dict[str, Any] | None = None,
        ground_truth: Path | str | None = None,
        ground_truth_field: str | None = None,
        format: str | None = None,
        idempotency_key: str | None = None,
        stream: bool | None = None,
    ) -> dict[str, Any]:
        """Submit a point cloud file; returns the queued job.

        `params` may hold voxel_size, units, min_region_points, device, seed, options,
        webhook_url;
        `method` overrides params["method"]. `stream` forces (or forbids) the two-step
        upload; by default files over STREAM_THRESHOLD are streamed.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no such file: {path}")
        if ground_truth is not None and not Path(ground_truth).is_file():
            raise FileNotFoundError(f"no such ground truth file: {ground_truth}")
        job_params = dict(params or {})
        if method:
            job_params["method"] = method
        # A fixed key per call makes a retried submit (after a lost answer) the same job.
        headers = {"Idempotency-Key": idempotency_key or uuid.uuid4().hex}
        if stream is None:
            stream = path.stat().st_size > STREAM_THRESHOLD
        if stream:
            body: dict[str, Any] = {"upload_id": self.upload(path)["id"], "params": job_params}
            if format:
                body["format"] = format
            if ground_truth is not None:
                body["ground_truth_upload_id"] = self.upload(ground_truth)["id"]
            if ground_truth_field:
                body["ground_truth_field"] = ground_truth_field
            return self._request("POST", "/v1/jobs", json=body, headers=headers).json()
        data = {"params": json.dumps(job_params)}
        if format:
            data["format"] = format
        if ground_truth_field:
            data["ground_truth_field"] = ground_truth_field
        with open(path, "rb") as cloud_file:
            files: dict[str, Any] = {"file": (path.name, cloud_file)}
            gt_file = open(ground_truth, "rb") if ground_truth is not None else None  # noqa: SIM115
            try:
                if gt_file is not None:
                    files["ground_truth"] = (Path(ground_truth).name, gt_file)  # type: ignore[arg-type]
                response = self._request(
                    "POST", "/v1/jobs", files=files, data=data, headers=headers
                )
            finally:
                if gt_file is not None:
                    gt_file.close()
        return response.json()

    def job(self, job_id: str) -> dict[str, Any]:
        """Return the job's current state."""
        return self._request("GET", f"/v1/jobs/{job_id}").json()

    def jobs(self, status: str | None = None, page_size: int = 50) -> Iterator[dict[str, Any]]:
        """Yield the caller's jobs, newest first, following the pagination cursor."""
        params: dict[str, Any] = {"limit": page_size}
        if status:
            params["status"] = status
        while True:
            page = self._request("GET", "/v1/jobs", params=params).json()
            yield from page["items"]
            if not page.get("next_cursor"):
                return
            params["cursor"] = page["next_cursor"]

    def wait(
        self,
        job_id: str,
        *,
        timeout_s: float | None = None,
        on_progress: ProgressCallback | None = None,
        max_interval_s: float = 2.0,
    ) -> dict[str, Any]:
        """Poll until the job is final (honouring Retry-After, capped); returns the job.

        Raises WaitTimeoutError after `timeout_s` (the job itself keeps running).
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        interval = 0.2
        while True:
            response = self._request("GET", f"/v1/jobs/{job_id}")
            job = response.json()
            if on_progress is not None:
                on_progress(job)
            if job["status"] in FINAL_STATUSES:
                return job
            if deadline is not None and time.monotonic() > deadline:
                raise WaitTimeoutError(
                    f"job {job_id} still {job['status']} after {timeout_s:.0f} s"
                )
            hint = response.headers.get("retry-after", "")
            suggested = float(hint) if hint.isdigit() else max_interval_s
            time.sleep(min(interval, suggested, max_interval_s))
            interval = min(interval * 1.5, max_interval_s)

    def cancel(self, job_id: str) -> dict[str, Any]:
        """Cancel the job; returns its state (canceled, or running with cancel_requested)."""
        return self._request("POST", f"/v1/jobs/{job_id}/cancel").json()

    def delete(self, job_id: str) -> None:
        """Delete the job and its files."""
        self._request("DELETE", f"/v1/jobs/{job_id}")

    def metrics(self, job_id: str) -> dict[str, Any]:
        """Return the job's metrics (needs ground truth at submit time)."""
        return self._request("GET", f"/v1/jobs/{job_id}/metrics").json()

    def download_labels(self, job_id: str, out: Path | str, format: str | None = None) -> Path:
        """Save one label per input point (npy, json or csv; default from `out`'s suffix)."""
        fmt = format or Path(out).suffix.lstrip(".").lower() or "npy"
        if fmt not in LABEL_FORMATS:
            raise ValueError(f"label format must be one of {', '.join(LABEL_FORMATS)}")
        return self._download(f"/v1/jobs/{job_id}/labels", {"format": fmt}, Path(out))

    def download_result(self, job_id: str, out: Path | str, format: str | None = None) -> Path:
        """Save the labelled cloud (ply, las or laz; default from `out`'s suffix)."""
        fmt = format or Path(out).suffix.lstrip(".").lower() or "ply"
        if fmt not in RESULT_FORMATS:
            raise ValueError(f"result format must be one of {', '.join(RESULT_FORMATS)}")
        return self._download(f"/v1/jobs/{job_id}/result", {"format": fmt}, Path(out))

    def instances(
        self, job_id: str, sort: str = "points", min_points: int = 0, page_size: int = 100
    ) -> Iterator[dict[str, Any]]:
        """Yield the job's instance records (sorted by points, volume or height, largest
        first), following the pages' cursors."""
        params: dict[str, Any] = {"sort": sort, "min_points": min_points, "limit": page_size}
        while True:
            page = self._request("GET", f"/v1/jobs/{job_id}/instances", params=params).json()
            yield from page["items"]
            if not page["next_cursor"]:
                return
            params["cursor"] = page["next_cursor"]

    def download_instances(self, job_id: str, out: Path | str, format: str | None = None) -> Path:
        """Save the per-instance geometry (json, geojson or csv; default from `out`'s suffix)."""
        fmt = format or Path(out).suffix.lstrip(".").lower() or "json"
        if fmt not in INSTANCE_FORMATS:
            raise ValueError(f"instance format must be one of {', '.join(INSTANCE_FORMATS)}")
        return self._download(f"/v1/jobs/{job_id}/result", {"format": fmt}, Path(out))


# -- `regiontx submit` -------------------------------------------------------------------------


def _option(text: str) -> tuple[str, Any]:
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    try:
        return name, json.loads(value)
    except json.JSONDecodeError:
        return name, value  # a bare word is a string


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Add the `regiontx submit` arguments to `parser`."""
    parser.add_argument("file", type=Path, help="point cloud (ply las laz pcd xyz npy npz e57)")
    parser.add_argument(
        "--url",
        default=os.environ.get("REGIONTX_URL", DEFAULT_URL),
        help="service URL (env REGIONTX_URL, default %(default)s)",
    )
    parser.add_argument(
        "--api-key",
        default=os.environ.get("REGIONTX_API_KEY"),
        help="API key (env REGIONTX_API_KEY)",
    )
    parser.add_argument("--method", help="segmentation method (default: the service's)")
    parser.add_argument("--ground-truth", type=Path, help=".npy of per-point instance ids")
    parser.add_argument("--ground-truth-field", help="per-point field of FILE with instance ids")
    parser.add_argument("--format", help="input format when the extension does not say")
    parser.add_argument("--voxel-size", type=float, help="working voxel size in metres")
    parser.add_argument(
        "--units",
        help="unit of the input coordinates: auto (default), m, cm, mm, ft, us-ft, in",
    )
    parser.add_argument("--min-region-points", type=int, help="smallest instance kept")
    parser.add_argument("--device", help="auto | cpu | cuda | cuda:N")
    parser.add_argument(
        "--option",
        action="append",
        type=_option,
        default=[],
        metavar="NAME=VALUE",
        help="method option (repeatable; VALUE is JSON or a word)",
    )
    parser.add_argument("--webhook-url", help="URL POSTed the job when it finishes")
    parser.add_argument("--idempotency-key", help="same key = same job (safe retries)")
    parser.add_argument("--wait", action="store_true", help="wait with a progress bar")
    parser.add_argument("--timeout", type=float, help="give up waiting after this many seconds")
    parser.add_argument(
        "-o",
        "--output",
        type=Path,
        help="download here when done (.ply/.las/.laz result or .npy/.json/.csv labels); "
        "implies --wait",
    )
    parser.add_argument("--json", action="store_true", help="print the final job as JSON")


def _params(args: argparse.Namespace) -> dict[str, Any]:
    params: dict[str, Any] = {}
    if args.voxel_size is not None:
        params["voxel_size"] = args.voxel_size
    if args.units is not None:
        params["units"] = args.units
    if args.min_region_points is not None:
        params["min_region_points"] = args.min_region_points
    if args.device:
        params["device"] = args.device
    if args.option:
        params["options"] = dict(args.option)
    if args.webhook_url:
        params["webhook_url"] = args.webhook_url
    return params


class _ProgressBar:
    """A tqdm bar on stderr showing the job's progress and stage."""

    def __init__(self) -> None:
        from tqdm import tqdm

        self.bar = tqdm(
            total=100,
            file=sys.stderr,
            dynamic_ncols=True,
            bar_format="{desc:<22} {percentage:3.0f}%|{bar}| {elapsed}",
        )

    def __call__(self, job: dict[str, Any]) -> None:
        self.bar.set_description(f"{job['status']}: {job['stage']}")
        done = round(float(job.get("progress") or 0.0) * 100)
        self.bar.update(max(0, done - self.bar.n))

    def close(self) -> None:
        self.bar.close()


def _print_summary(job: dict[str, Any], metrics: dict[str, Any] | None) -> None:
    print(f"job {job['id']}: {job['status']}", file=sys.stderr)
    if job.get("instances") is not None:
        print(f"instances: {job['instances']} over {job.get('points')} points", file=sys.stderr)
    if metrics:
        shown = ("ari", "ami", "nmi", "precision", "recall", "miou")
        parts = [f"{k}={metrics[k]:.4f}" for k in shown if isinstance(metrics.get(k), float)]
        if parts:
            print("metrics: " + " ".join(parts), file=sys.stderr)


def main(args: argparse.Namespace) -> int:
    """Run `regiontx submit`; returns 0 when submitted (or, waiting, when it succeeded)."""
    wait = args.wait or args.output is not None
    if args.output is not None:
        suffix = args.output.suffix.lstrip(".").lower()
        if suffix not in RESULT_FORMATS + LABEL_FORMATS:
            print(
                f"error: -o must end in .{', .'.join(RESULT_FORMATS + LABEL_FORMATS)}",
                file=sys.stderr,
            )
            return 2
    try:
        with RegionTxClient(args.url, args.api_key) as client:
            job = client.submit(
                args.file,
                method=args.method,
                params=_params(args),
                ground_truth=args.ground_truth,
                ground_truth_field=args.ground_truth_field,
                format=args.format,
                idempotency_key=args.idempotency_key,
            )
            print(f"submitted job {job['id']} ({job['input']['points']} points)", file=sys.stderr)
            if not wait:
                print(json.dumps(job, indent=2) if args.json else job["id"])
                return 0
            bar = _ProgressBar()
            try:
                job = client.wait(job["id"], timeout_s=args.timeout, on_progress=bar)
            finally:
                bar.close()
            if job["status"] != "succeeded":
                error = job.get("error") or {}
                reason = error.get("detail") or error.get("title") or job["status"]
                print(f"error: job {job['id']} {job['status']}: {reason}", file=sys.stderr)
                if args.json:
                    print(json.dumps(job, indent=2))
                return 1
            metrics = client.metrics(job["id"]) if "metrics" in job["links"] else None
            _print_summary(job, metrics)
            if args.output is not None:
                if args.output.suffix.lstrip(".").lower() in RESULT_FORMATS:
                    saved = client.download_result(job["id"], args.output)
                else:
                    saved = client.download_labels(job["id"], args.output)
                print(f"saved {saved}", file=sys.stderr)
            if args.json:
                print(json.dumps({**job, "metrics": metrics}, indent=2))
            else:
                print(job["id"])
            return 0
    except (ClientError, FileNotFoundError, WaitTimeoutError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
