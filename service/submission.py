"""Submit-time checks: everything a client can get wrong is refused here with a 4xx problem.

The input is inspected at header level with `model.io.inspect_point_cloud` (never decoded in
the API process), ground truth is checked against the inspected point count, and parameters
against the method registry. Nothing here imports torch.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from service.cloud_checks import cloud_bounds
from service.problems import Problem
from service.read_problems import model_io, point_cloud_problem
from service.redact import scrub_paths
from service.schemas import JobParams
from service.settings import Settings
from service.webhook_guard import WebhookAllowList, WebhookUrlError, check_webhook_url


def inspect_input(path: Path, filename: str, format: str | None) -> dict[str, Any]:
    """Return the input summary of the cloud at `path` (format, points, fields, ...).

    Raises a 415 problem for an unknown format and a 422 problem for a file that is
    unreadable, lies in its header, or holds no points (none finite, where the header or a
    decode of a small file shows it). `bounds` is the finite points' [min xyz, max xyz] when
    known cheaply (`service.cloud_checks.cloud_bounds`), else None.
    """
    io = model_io()
    if format is not None:
        format = format.strip().lower().lstrip(".")
        if format not in io.READ_FORMATS:
            raise Problem(
                415,
                "unsupported-format",
                "Unsupported point cloud format",
                f"format {format!r} is not supported; choose one of: " + ", ".join(io.READ_FORMATS),
                supported=list(io.READ_FORMATS),
            )
    try:
        detected = io.detect_format(path, format)
        info = io.inspect_point_cloud(path, detected)
    except Exception as exc:
        raise point_cloud_problem(exc, filename, path) from exc
    if info.points <= 0:
        raise Problem(
            422, "empty-cloud", "The point cloud has no points", f"{filename} holds no points"
        )
    fmt = info.format or detected
    bounds = cloud_bounds(path, fmt, getattr(info, "bounds", None), filename)
    return {
        "filename": filename,
        "format": fmt,
        "points": int(info.points),
        "bytes": path.stat().st_size,
        "has_rgb": bool(info.has_rgb),
        "fields": [str(name) for name in info.fields],
        "bounds": None if bounds is None else [list(bounds[0]), list(bounds[1])],
    }


def check_ground_truth_file(path: Path, filename: str, n_points: int) -> None:
    """Check a ground-truth file holds one integer id per point; raises a 422 problem.

    `.npy` files are checked from their header only (memory-mapped); text files through
    `model.io.read_labels`.
    """
    title = "Ground truth does not match"
    if path.suffix.lower() == ".npy":
        try:
            ids = np.load(path, mmap_mode="r", allow_pickle=False)
        except Exception as exc:
            raise Problem(
                422,
                "unreadable-ground-truth",
                "The ground truth file cannot be read",
                f"{filename}: not a valid .npy array ({scrub_paths(str(exc), {path: filename})})",
            ) from exc
        if ids.ndim != 1 and not (ids.ndim == 2 and 1 in ids.shape):
            raise Problem(
                422,
                "invalid-ground-truth",
                "Invalid ground truth",
                f"{filename}: expected a 1-D array of instance ids, got shape {ids.shape}",
            )
        if not (np.issubdtype(ids.dtype, np.integer) or ids.dtype == np.bool_):
            raise Problem(
                422,
                "invalid-ground-truth",
                "Invalid ground truth",
                f"{filename}: instance ids must be integers, got dtype {ids.dtype}",
            )
        if ids.size != n_points:
            raise Problem(
                422,
                "label-length-mismatch",
                title,
                f"{filename} has {ids.size} ids but the point cloud has {n_points} points",
            )
        return
    try:
        model_io().read_labels(path, n_points)
    except Exception as exc:
        problem = point_cloud_problem(exc, filename, path)
        if problem.slug == "unreadable-file":
            problem.slug, problem.title = "unreadable-ground-truth", "Invalid ground truth"
        raise problem from exc


def check_ground_truth_field(summary: dict[str, Any], field: str) -> None:
    """Check `field` is a per-point field of the inspected input; raises a 422 problem."""
    if field not in summary["fields"]:
        available = ", ".join(summary["fields"]) or "none"
        raise Problem(
            422,
            "unknown-ground-truth-field",
            "Ground truth field not in the file",
            f"{summary['filename']} has no per-point field {field!r} (fields: {available})",
        )


def parse_params(text: str | None) -> JobParams:
    """Return the JobParams of a `params` form field (JSON text); raises a 422 problem."""
    if text is None or not text.strip():
        return JobParams()
    try:
        data = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise Problem(
            422, "invalid-params", "Invalid parameters", f"params is not valid JSON: {exc}"
        ) from exc
    if not isinstance(data, dict):
        raise Problem(422, "invalid-params", "Invalid parameters", "params must be a JSON object")
    try:
        return JobParams.model_validate(data)
    except ValidationError as exc:
        raise params_problem(exc) from exc


def params_problem(exc: ValidationError) -> Problem:
    """Return the 422 problem listing what is wrong in the parameters."""
    errors = [
        {"loc": [str(p) for p in err["loc"]], "msg": err["msg"]}
        for err in exc.errors(include_url=False)
    ]
    detail = "; ".join(f"{'.'.join(e['loc']) or 'params'}: {e['msg']}" for e in errors)
    return Problem(422, "invalid-params", "Invalid parameters", detail, errors=errors)


def check_method_options(method: str, options: dict[str, Any]) -> None:
    """Raise a 422 invalid-params Problem when `options` do not parse for `method`'s options
    model; methods without one (plugins) pass."""
    from model.growth.options import OptionError, option_methods, parse_options

    if method not in option_methods():
        return
    try:
        parse_options(method, options)
    except OptionError as exc:
        field = "options" if exc.option is None else f"options.{exc.option}"
        raise Problem(
            422, "invalid-params", "Invalid parameters", str(exc), field=field, option=exc.option
        ) from None


def check_units_param(units: str) -> str:
    """Return the job's coordinate unit name (`model.geometry.coordinate_units.check_units`);
    raises a 422 invalid-params Problem with `field` "units" for an unknown unit."""
    from model.geometry.coordinate_units import CoordinateUnitsError, check_units

    try:
        return check_units(units)
    except CoordinateUnitsError as exc:
        raise Problem(
            422, "invalid-params", "Invalid parameters", str(exc), field="units"
        ) from None


def resolve_params(params: JobParams, settings: Settings) -> dict[str, Any]:
    """Return the job's stored params with defaults filled; raises a 422 unknown-method.

    Method names are checked against `model.methods.method_names()` (which imports no
    provider module, so no torch) plus REGIONTX_EXTRA_METHODS (plugin methods). Options are
    parsed with the method's options model (`model.growth.options`, torch-free): an unknown option,
    a bad value or an option that would do nothing is a 422 invalid-params problem naming the
    option (`field` "options.NAME"), before anything is queued; plugin methods check their
    own options in the worker. A webhook URL must pass the SSRF guard (`service.webhook_guard`):
    a 422 invalid-params problem naming the field otherwise.
    """
    from model.methods import method_names

    method = params.method or settings.default_method
    known = method_names() + [m for m in settings.extra_methods if m not in method_names()]
    if method not in known:
        raise Problem(
            422,
            "unknown-method",
            "Unknown segmentation method",
            f"unknown method {method!r}; choose one of: {', '.join(known)}",
            methods=known,
        )
    units = check_units_param(params.units)
    check_method_options(method, dict(params.options))
    if params.webhook_url is not None:
        allow = WebhookAllowList.parse(settings.webhook_allowed_hosts)
        try:
            check_webhook_url(params.webhook_url, allow)
        except WebhookUrlError as exc:
            raise Problem(
                422, "invalid-params", "Invalid parameters", str(exc), field="webhook_url"
            ) from exc
    return {
        "method": method,
        "voxel_size": params.voxel_size,
        "units": units,
        "min_region_points": params.min_region_points,
        "device": params.device or settings.device,
        "seed": params.seed,
        "intensity": params.intensity,
        "options": dict(params.options),
        "webhook_url": params.webhook_url,
    }
