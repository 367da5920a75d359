"""`regiontx segment`: segment one point cloud file and write its instance labels.

The output format follows OUTPUT's extension (or --output-format): ply, las, laz and npz
write the cloud with its instance field; npy, csv, txt and json write the labels alone
(int32, -1 for points with non-finite coordinates). `--instances FILE` also writes one
record per instance (model.results.instances: .json, .geojson or .csv). One JSON line on stdout
summarizes the run: points, instances, seconds, and the metrics when ground truth is given.
(int32, -1 for points with non-finite coordinates). One JSON line on stdout summarizes the
run: points, instances, seconds, and the metrics when ground truth is given. `--preview
PNG` also draws the labelled cloud in instance colours (`model.results.preview`, the picture the
service renders for a job).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from model.cli.cli_common import (
    CommandError,
    add_method_arguments,
    fail,
    method_kwargs,
    progress_bar,
)
from model.growth.options import default_method, tiles_by_itself
from model.io import (
    PointCloud,
    inspect_point_cloud,
    read_labels,
    read_point_cloud,
    write_labels,
    write_point_cloud,
)
from model.io.intensity import DEFAULT_INTENSITY, INTENSITY_MODES
from model.methods import (
    SegmentationCancelled,
    Tiling,
    get_method,
    segment_cloud,
)
from model.results.instances import (
    InstanceTable,
    instance_file_format,
    instance_table,
    instance_table_from_file,
    write_instances,
)

DEFAULT_CHUNK_POINTS = 500_000
LABEL_ONLY_FORMATS = ("npy", "csv", "txt", "json")
CLOUD_FORMATS = ("ply", "las", "laz", "npz")


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Add the arguments of `regiontx segment` to `parser`."""
    parser.add_argument("input", help="point cloud file (ply, las, laz, pcd, xyz, npy, npz, e57)")
    parser.add_argument("-o", "--output", required=True, help="output file (format by extension)")
    parser.add_argument("--format", default=None, help="input format when the extension lies")
    parser.add_argument(
        "--output-format",
        default=None,
        choices=(*CLOUD_FORMATS, *LABEL_ONLY_FORMATS),
        help="output format (default: OUTPUT's extension)",
    )
    truth = parser.add_mutually_exclusive_group()
    truth.add_argument("--ground-truth", default=None, help="instance labels file (0 = none)")
    truth.add_argument(
        "--ground-truth-field", default=None, help="per-point field of INPUT holding the truth"
    )
    parser.add_argument(
        "--instances",
        default=None,
        metavar="FILE",
        help="also write one record per instance (boxes, axes, shape, colour, floor height): "
        ".json records, .geojson footprints or .csv table",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    pictures = parser.add_argument_group("preview picture")
    pictures.add_argument(
        "--preview", default=None, metavar="PNG", help="also write a preview picture (.png)"
    )
    pictures.add_argument(
        "--preview-view", default="top", choices=("top", "perspective"), help="default top"
    )
    pictures.add_argument("--preview-width", type=int, default=960, metavar="PX")
    pictures.add_argument("--preview-height", type=int, default=720, metavar="PX")
    add_method_arguments(parser, default_method())
    parser.add_argument(
        "--intensity",
        default=DEFAULT_INTENSITY,
        choices=INTENSITY_MODES,
        help="grey: a cloud with an intensity field and no colour gets the grey of its "
        "intensity (1st..99th percentile stretched to 0..255) as its colour; opt-in, not "
        f"measured on labelled intensity scans (default {DEFAULT_INTENSITY})",
    )
    tiles = parser.add_argument_group("large scenes")
    default = Tiling()
    tiles.add_argument(
        "--tile-above",
        type=int,
        default=default.above_points,
        metavar="N",
        help=f"cut clouds of more than N points into tiles (default {default.above_points:,};"
        " 0 = never)",
    )
    tiles.add_argument("--tile-size", type=float, default=default.tile_size, metavar="M")
    tiles.add_argument("--tile-overlap", type=float, default=default.overlap, metavar="M")
    tiles.add_argument(
        "--chunk-points",
        type=int,
        default=DEFAULT_CHUNK_POINTS,
        metavar="N",
        help="points read at a time when a cloud above --tile-above is streamed "
        f"(default {DEFAULT_CHUNK_POINTS:,})",
    )
    tiles.add_argument(
        "--workers",
        type=int,
        default=os.cpu_count() or 1,
        help="tiles segmented in parallel, also the learned methods' own tiles of wide "
        "clouds at any size (default: the number of cores)",
    )


def tiling_policy(args: argparse.Namespace) -> Tiling:
    """Return the Tiling given by the --tile-* and --workers arguments."""
    if args.workers < 1:
        raise CommandError(f"--workers must be at least 1, got {args.workers}")
    if args.chunk_points < 1:
        raise CommandError(f"--chunk-points must be at least 1, got {args.chunk_points}")
    if args.tile_above < 0:
        raise CommandError(f"--tile-above must be 0 (never) or positive, got {args.tile_above}")
    return Tiling(
        above_points=args.tile_above or None,
        tile_size=args.tile_size,
        overlap=args.tile_overlap,
        workers=args.workers,
    )


def output_format(path: str, explicit: str | None) -> str:
    """Return the output format for `path`: `explicit`, else the extension's."""
    if explicit:
        return explicit
    suffix = Path(path).suffix.lower().lstrip(".")
    if suffix in (*CLOUD_FORMATS, *LABEL_ONLY_FORMATS):
        return suffix
    known = ", ".join(f".{f}" for f in (*CLOUD_FORMATS, *LABEL_ONLY_FORMATS))
    raise CommandError(f"cannot tell the output format of {path!r}; use one of {known}")


def ground_truth(args: argparse.Namespace, cloud: PointCloud) -> np.ndarray | None:
    """Return int64 ground-truth instance ids (0 = unannotated) or None when none was given.

    Negative ids and points with non-finite coordinates count as unannotated.
    """
    if args.ground_truth is not None:
        gt = read_labels(args.ground_truth, n_points=len(cloud))
    elif args.ground_truth_field is not None:
        if args.ground_truth_field not in cloud.fields:
            have = ", ".join(sorted(cloud.fields)) or "none"
            raise CommandError(
                f"{args.input} has no field {args.ground_truth_field!r} (fields: {have})"
            )
        values = np.asarray(cloud.fields[args.ground_truth_field])
        if not np.all(np.isfinite(values)) or np.any(values != np.round(values)):
            raise CommandError(f"field {args.ground_truth_field!r} does not hold integer ids")
        gt = values.astype(np.int64)
    else:
        return None
    gt = np.where(gt > 0, gt, 0)
    gt[~cloud.finite_mask()] = 0
    return gt


def write_output(path: str, fmt: str, cloud: PointCloud, labels: np.ndarray) -> None:
    """Write `labels` (and the cloud for cloud formats) to `path` in format `fmt`."""
    if fmt in LABEL_ONLY_FORMATS:
        write_labels(path, labels, format="csv" if fmt == "txt" else fmt)
    else:
        write_point_cloud(path, cloud, labels, format=fmt)


def check_preview(args: argparse.Namespace) -> None:
    """Raise CommandError when the --preview arguments cannot make a picture."""
    if args.preview is None:
        return
    from model.results.preview import PreviewError, check_request

    if Path(args.preview).suffix.lower() != ".png":
        raise CommandError(f"--preview writes a PNG: {args.preview!r} must end in .png")
    try:
        check_request(args.preview_view, args.preview_width, args.preview_height)
    except PreviewError as err:
        raise CommandError(f"--preview: {err}") from err


def write_preview_file(args: argparse.Namespace, sample: Any) -> None:
    """Render `sample` (a model.results.display.DisplaySample) to args.preview."""
    from model.results.preview import render_preview

    png = render_preview(sample, args.preview_view, args.preview_width, args.preview_height)
    Path(args.preview).write_bytes(png)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Segment args.input, write args.output; return the summary dict that main prints."""
    fmt = output_format(args.output, args.output_format)
    if args.instances is not None:
        instance_file_format(args.instances)  # a bad name fails before segmenting
    check_preview(args)
    get_method(args.method)  # unknown method: fail before reading a large file
    kwargs = method_kwargs(args)
    kwargs["intensity"] = args.intensity
    tiling = tiling_policy(args)
    if tiles_by_itself(args.method, kwargs):  # the learned methods' own tiles
        kwargs.setdefault("tile_workers", tiling.workers)
    if tiling.above_points is not None:
        points = inspect_point_cloud(args.input, format=args.format).points
        if points > tiling.above_points:
            return run_streamed(args, fmt, kwargs, tiling)
    cloud = read_point_cloud(args.input, format=args.format)
    gt = ground_truth(args, cloud)
    progress, bar = progress_bar(args.method, not args.quiet and sys.stderr.isatty())
    try:
        result = segment_cloud(cloud, args.method, tiling=tiling, progress=progress, **kwargs)
    finally:
        if bar is not None:
            bar.close()
    write_output(args.output, fmt, cloud, result.labels)
    if args.preview is not None:
        from model.results.display import sample_cloud
        from model.results.preview import PREVIEW_POINTS

        write_preview_file(args, sample_cloud(cloud.xyz, None, result.labels, PREVIEW_POINTS))
    summary = run_summary(args, result.stats)
    if args.instances is not None:
        table = instance_table(cloud.xyz, result.labels, cloud.rgb)
        summary.update(instances_written(args.instances, table))
    if gt is not None:
        summary.update(rounded_metrics(result.labels, gt))
    return summary


def run_summary(args: argparse.Namespace, stats: dict[str, Any]) -> dict[str, Any]:
    """Return the summary line's fields (input, output, counts, seconds) from run stats."""
    summary: dict[str, Any] = {
        "input": args.input,
        "output": args.output,
        "method": stats.get("method", args.method),  # auto names the method it chose
        "points": int(stats["points"]),
        "invalid_points": int(stats["invalid_points"]),
        "working_points": stats.get("working_points"),
        "voxel_size": stats.get("voxel_size"),
        "units": stats.get("units"),
        "unit_factor": stats.get("unit_factor"),
        "instances": int(stats["instances"]),
        "seconds": round(float(stats["seconds"]), 3),
    }
    if "tiles" in stats:
        summary["tiles"] = int(stats["tiles"])
    if "tile_seconds" in stats:  # where the tiled time went: the slowest tile bounds a pool
        summary["tile_seconds"] = [round(float(t), 3) for t in stats["tile_seconds"]]
    if stats.get("intensity_as_grey"):
        summary["intensity_as_grey"] = True
    return summary


def instances_written(path: str, table: InstanceTable) -> dict[str, Any]:
    """Write `table` to `path` (format by extension); returns the summary line's fields."""
    write_instances(path, table)
    shapes = table.summary()["shapes"]
    return {"instances_file": path, "shapes": shapes}


def rounded_metrics(labels: np.ndarray, gt: np.ndarray) -> dict[str, Any]:
    """Return model.eval.metrics.evaluate(labels, gt) with counts as ints and scores rounded."""
    from model.eval.metrics import evaluate  # scipy: only when there is ground truth

    metrics = evaluate(labels, gt)
    return {k: int(v) if k.startswith("instances_") else round(v, 4) for k, v in metrics.items()}


def run_streamed(
    args: argparse.Namespace, fmt: str, kwargs: dict[str, Any], tiling: Tiling
) -> dict[str, Any]:
    """Segment a file above the tiling threshold without loading it; returns the summary.

    The working set is streamed from the file, tiled, and the labels streamed back out
    (model.large.streaming), so memory is bounded by the working set and one chunk. Ground truth,
    when given, costs one integer per point more (for the metrics).
    """
    import tempfile

    from model.large.streaming import segment_file

    if fmt == "npz":
        raise CommandError(
            f"{args.input} is above the tiling threshold (--tile-above) and is streamed; "
            "npz output needs the whole cloud in memory: write ply, las, laz or npy instead"
        )
    progress, bar = progress_bar(args.method, not args.quiet and sys.stderr.isatty())
    with tempfile.TemporaryDirectory(prefix="regiontx-segment-") as tmp:
        want_metrics = args.ground_truth is not None or args.ground_truth_field is not None
        want_labels = want_metrics or args.instances is not None
        also = {"npy": Path(tmp) / "labels.npy"} if want_labels and fmt != "npy" else None
        sampler = None
        if args.preview is not None:
            from model.results.display import ChunkSampler
            from model.results.preview import PREVIEW_POINTS

            total = inspect_point_cloud(args.input, format=args.format).points
            sampler = ChunkSampler(total, PREVIEW_POINTS)
        try:
            stats, written = segment_file(
                args.input,
                args.method,
                args.output,
                "csv" if fmt == "txt" else fmt,
                tile_size=tiling.tile_size,
                overlap=tiling.overlap,
                workers=tiling.workers,
                also=also,
                collect_field=args.ground_truth_field,
                progress=progress,
                chunk_points=args.chunk_points,
                format=args.format,
                on_chunk=None if sampler is None else sampler.add,
                **kwargs,
            )
        finally:
            if bar is not None:
                bar.close()
        summary = {**run_summary(args, stats), "streamed": True}
        if sampler is not None:
            write_preview_file(args, sampler.sample(written.instance_sizes))
        if want_labels:
            labels = np.load(also["npy"] if also else args.output, mmap_mode="r")
        if args.instances is not None:
            table = instance_table_from_file(
                args.input, labels, chunk_points=args.chunk_points, format=args.format
            )
            summary.update(instances_written(args.instances, table))
        if want_metrics:
            if args.ground_truth is not None:
                gt = read_labels(args.ground_truth, n_points=written.points)
            else:
                gt = written.field
            gt = np.where(gt > 0, gt, 0)
            gt[written.invalid_index] = 0
            summary.update(rounded_metrics(np.asarray(labels), gt))
        if want_labels:
            del labels
    return summary


def main(args: argparse.Namespace) -> int:
    """Run `regiontx segment`; returns the exit code (2 on bad input)."""
    try:
        summary = run(args)
    except SegmentationCancelled:
        return fail("cancelled")
    except (ValueError, OSError) as err:  # PointCloudError, unknown method/option, I/O
        return fail(str(err))
    print(json.dumps(summary))
    return 0
