"""`regiontx demo` (what `make run` runs): the whole service end to end on this machine.

It starts `regiontx serve` in the background on a free loopback port (embedded Redis, one
worker, the API, with a generated API key), generates a synthetic room with ground truth,
submits it over HTTP with `service.client`, shows a progress bar while polling, downloads the
labelled PLY and the labels, prints the metrics and where every file is, and stops the stack.
Everything lives under `--data-dir` (default `./data/demo`).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

DEFAULT_METHOD = "region-transformer"
FALLBACK_METHOD = "region-growing"
WEIGHTS = Path(__file__).resolve().parents[1] / "model" / "weights" / "region-transformer.pt"


class DemoError(RuntimeError):
    """The demo could not complete (the message says where it stopped and why)."""


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Add the `regiontx demo` options to `parser`."""
    parser.add_argument("--points", type=int, default=100_000, help="scene size (%(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (%(default)s)")
    parser.add_argument(
        "--method",
        default=None,
        help=f"segmentation method (default {DEFAULT_METHOD} if its weights exist, "
        f"else {FALLBACK_METHOD})",
    )
    parser.add_argument(
        "--data-dir", type=Path, default=Path("data/demo"), help="where everything goes"
    )
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds to wait for the job")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def free_port() -> int:
    """Return a loopback TCP port nothing listens on right now."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def choose_method(requested: str | None) -> tuple[str, str | None]:
    """Return (method, note): the requested one, else the default if its weights exist."""
    if requested:
        return requested, None
    if WEIGHTS.exists():
        return DEFAULT_METHOD, None
    return FALLBACK_METHOD, (
        f"no trained weights at {WEIGHTS} (run `regiontx train` first); "
        f"using the {FALLBACK_METHOD} baseline instead of {DEFAULT_METHOD}"
    )


def write_sample_scene(directory: Path, n_points: int, seed: int) -> tuple[Path, Path, int]:
    """Write a synthetic room as binary PLY plus its ground truth .npy; returns paths, size."""
    import numpy as np

    from model.data.synthetic import generate_scene
    from model.io import PointCloud, write_point_cloud

    directory.mkdir(parents=True, exist_ok=True)
    scene = generate_scene("room", n_points, seed=seed)
    cloud_path = directory / f"room-{n_points}-seed{seed}.ply"
    gt_path = directory / f"room-{n_points}-seed{seed}-instances.npy"
    write_point_cloud(cloud_path, PointCloud(scene.xyz, scene.rgb), None, "ply")
    np.save(gt_path, scene.instances.astype(np.int64))
    return cloud_path, gt_path, len(scene.xyz)


def _demo_env(service_dir: Path, api_key: str) -> dict[str, str]:
    # A clean deployment: embedded Redis and local storage whatever this shell has set.
    env = {k: v for k, v in os.environ.items() if not k.startswith("REGIONTX_")}
    env.pop("REDIS_URL", None)
    env["REGIONTX_DATA_DIR"] = str(service_dir)
    env["REGIONTX_API_KEYS"] = api_key
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def _log_tail(path: Path, lines: int = 25) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


class BackgroundStack:
    """`regiontx serve` as a child process with its output in a log file."""

    def __init__(self, service_dir: Path, log_path: Path, api_key: str) -> None:
        self.service_dir = service_dir
        self.log_path = log_path
        self.api_key = api_key
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.process: subprocess.Popen[bytes] | None = None

    def start(self, timeout_s: float = 180.0) -> None:
        """Start the stack and wait until the API says it is ready (a worker is alive)."""
        self.service_dir.mkdir(parents=True, exist_ok=True)
        argv = [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1"]
        argv += ["--port", str(self.port), "--workers", "1", "--log-level", "warning"]
        with open(self.log_path, "wb") as log:
            self.process = subprocess.Popen(
                argv,
                env=_demo_env(self.service_dir, self.api_key),
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise DemoError(
                    f"`regiontx serve` exited with code {self.process.returncode}:\n"
                    + _log_tail(self.log_path)
                )
            with contextlib.suppress(httpx.HTTPError, ValueError):
                ready = httpx.get(f"{self.url}/readyz", timeout=2.0)
                if ready.status_code == 200:
                    return
            time.sleep(0.5)
        raise DemoError(f"the stack was not ready within {timeout_s:.0f} s; see {self.log_path}")

    def stop(self, timeout_s: float = 60.0) -> int | None:
        """Stop the stack as Ctrl-C would; returns its exit code."""
        if self.process is None:
            return None
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait()
        return self.process.returncode


class _Progress:
    """A tqdm bar fed with job states."""

    def __init__(self, enabled: bool) -> None:
        self.bar: Any = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=100, unit="%", file=sys.stderr, dynamic_ncols=True)

    def __call__(self, job: dict[str, Any]) -> None:
        if self.bar is None:
            return
        self.bar.set_description(f"{job['status']:>9}: {job['stage']:<10}")
        done = round(float(job.get("progress") or 0.0) * 100)
        self.bar.update(max(0, done - self.bar.n))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def format_metrics(metrics: dict[str, Any]) -> str:
    """Return the metrics as aligned `name value` lines."""
    lines = []
    for name in ("ari", "ami", "nmi", "precision", "recall", "miou"):
        if isinstance(metrics.get(name), int | float):
            lines.append(f"  {name:<18} {metrics[name]:.4f}")
    for name in ("instances", "instances_true", "instances_pred", "unlabelled_points"):
        if isinstance(metrics.get(name), int | float):
            lines.append(f"  {name:<18} {int(metrics[name])}")
    sizes = metrics.get("instance_size")
    if isinstance(sizes, dict):
        lines.append(
            f"  {'instance size':<18} min {sizes['min']} / median {sizes['median']:.0f} / "
            f"mean {sizes['mean']:.0f} / max {sizes['max']} points"
        )
    return "\n".join(lines)


def run_demo(args: argparse.Namespace) -> dict[str, Any]:
    """Run the demo; returns the finished job and the file paths. Raises DemoError."""
    from service.client import ClientError, RegionTxClient, WaitTimeoutError

    root = Path(args.data_dir).resolve()
    inputs, outputs = root / "inputs", root / "outputs"
    outputs.mkdir(parents=True, exist_ok=True)
    method, note = choose_method(args.method)
    if note:
        print(f"note: {note}", file=sys.stderr)
    print(f"generating a synthetic room with {args.points} points ...", file=sys.stderr)
    cloud_path, gt_path, n_points = write_sample_scene(inputs, args.points, args.seed)
    api_key = secrets.token_urlsafe(24)
    stack = BackgroundStack(root / "service", root / "serve.log", api_key)
    print(f"starting `regiontx serve` on {stack.url} (log: {stack.log_path}) ...", file=sys.stderr)
    try:
        stack.start()
        with RegionTxClient(stack.url, api_key=api_key) as client:
            job = client.submit(cloud_path, method=method, ground_truth=gt_path)
            print(f"submitted job {job['id']} ({method}, {n_points} points)", file=sys.stderr)
            progress = _Progress(enabled=not args.no_progress)
            try:
                job = client.wait(job["id"], timeout_s=args.timeout, on_progress=progress)
            finally:
                progress.close()
            if job["status"] != "succeeded":
                error = job.get("error") or {}
                raise DemoError(
                    f"job {job['id']} ended {job['status']}: "
                    f"{error.get('title', '')} {error.get('detail', '')}".strip()
                )
            result_path = client.download_result(job["id"], outputs / f"{cloud_path.stem}.ply")
            labels_path = client.download_labels(job["id"], outputs / f"{cloud_path.stem}.npy")
            metrics = client.metrics(job["id"])
    except (ClientError, WaitTimeoutError) as exc:
        raise DemoError(str(exc)) from exc
    finally:
        code = stack.stop()
        if code not in (0, None):
            print(f"warning: the stack exited with code {code}; see {stack.log_path}")
    return {
        "job": job,
        "metrics": metrics,
        "method": method,
        "input": cloud_path,
        "ground_truth": gt_path,
        "result": result_path,
        "labels": labels_path,
        "log": stack.log_path,
        "service_dir": root / "service",
    }


class DemoStopped(Exception):  # noqa: N818 (it is not an error: the user asked)
    """Raised in the demo when it receives SIGTERM or SIGHUP, so that it stops its stack."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_stopped(signum: int, _frame: object) -> None:
    # A second signal must not cut short the stack's shutdown the first one started.
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    raise DemoStopped(signum)


def main(args: argparse.Namespace) -> int:
    """`regiontx demo` entry point; returns 0 on success, 1 with a message otherwise
    (130 on Ctrl-C, 128 + N on signal N), the background stack stopped in every case."""
    if args.points < 100:
        print("regiontx demo: --points must be at least 100", file=sys.stderr)
        return 2
    # `timeout`, a CI runner or a closed terminal stops the demo with SIGTERM/SIGHUP; the
    # default action would end this process at once and orphan the stack it started.
    previous = {sig: signal.signal(sig, _raise_stopped) for sig in (signal.SIGTERM, signal.SIGHUP)}
    try:
        outcome = run_demo(args)
    except DemoError as exc:
        print(f"regiontx demo failed: {exc}", file=sys.stderr)
        return 1
    except DemoStopped as exc:
        print(f"regiontx demo: stopped by {exc}; the stack was shut down", file=sys.stderr)
        return 128 + exc.signum
    except KeyboardInterrupt:
        print("regiontx demo: interrupted; the stack was shut down", file=sys.stderr)
        return 130
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    job = outcome["job"]
    seconds = _duration(job)
    print(f"\njob {job['id']} succeeded with {outcome['method']}" + seconds)
    print(f"{job['instances']} instances over {job['points']} points")
    print("metrics (against the generated ground truth):")
    print(format_metrics(outcome["metrics"]))
    print("files:")
    for name in ("input", "ground_truth", "result", "labels", "log", "service_dir"):
        print(f"  {name:<13} {outcome[name]}")
    return 0


def _duration(job: dict[str, Any]) -> str:
    from service.jobs import parse_time

    started, finished = parse_time(job.get("started_at")), parse_time(job.get("finished_at"))
    if started is None or finished is None:
        return ""
    return f" in {(finished - started).total_seconds():.1f} s"
