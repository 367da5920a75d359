"""`regiontx eval`: run one method on every scene of a labelled dataset and score it.

Labels are scored on every loaded input point (the method's working-set labels propagated
through its voxel map), with unannotated points (ground truth 0) left out. Prints a table
with one row per scene and the mean row; --json writes the same numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from tqdm import tqdm

from model.cli.cli_common import CommandError, add_method_arguments, fail, method_kwargs
from model.data.datasets import DATASETS, SPLITS, list_scenes, load_scene, shared_data_dir
from model.eval.metrics import evaluate, mean_metrics
from model.eval.robust import SOURCES, VARIANTS, format_summary, pick, run_suite, summarize
from model.growth.options import default_method
from model.methods import SegmentationCancelled, get_method

ROW_KEYS = (
    "scene",
    "points",
    "instances_true",
    "instances_pred",
    "ari",
    "ami",
    "nmi",
    "precision",
    "recall",
    "miou",
    "seconds",
)
_HEADERS = ("scene", "points", "true", "pred", "ARI", "AMI", "NMI", "prec", "rec", "mIoU", "sec")


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Add the arguments of `regiontx eval` to `parser`."""
    parser.add_argument("--dataset", default=None, help=f"one of: {', '.join(DATASETS)}")
    parser.add_argument(
        "--data-dir",
        default=None,
        help="folder of the dataset's files (default: its folder under ../shared/data/raw)",
    )
    parser.add_argument("--scenes", default=None, help="comma-separated scene names")
    parser.add_argument(
        "--split",
        default="all",
        choices=("all", "train", "val"),
        help="all scenes in the folder (default), or the train/val split of model.data.datasets",
    )
    parser.add_argument("--json", default=None, metavar="PATH", help="write results as JSON")
    parser.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    add_method_arguments(parser, default_method())
    suite = parser.add_argument_group("robustness suite (--suite robust; model/eval/robust.py)")
    suite.add_argument(
        "--suite",
        choices=("robust",),
        default=None,
        help="every real labelled scan and generated scene under every variant, "
        "instead of one --dataset",
    )
    suite.add_argument(
        "--sources", default=None, help=f"comma-separated; default all of: {', '.join(SOURCES)}"
    )
    suite.add_argument(
        "--variants", default=None, help=f"comma-separated; default all of: {', '.join(VARIANTS)}"
    )
    suite.add_argument("--seeds", default=None, help="comma-separated seeds (default: --seed)")
    suite.add_argument(
        "--max-scans", type=int, default=None, help="at most this many scans per source"
    )


def choose_scenes(dataset: str, data_dir: Path, scenes: str | None, split: str) -> list[str]:
    """Return the scene names to evaluate, in order; CommandError when there are none."""
    available = list_scenes(dataset, data_dir)
    if not available:
        raise CommandError(f"no {dataset} scenes found in {data_dir}")
    if scenes:
        wanted = [s.strip() for s in scenes.split(",") if s.strip()]
    elif split != "all":
        if dataset not in SPLITS:
            raise CommandError(f"dataset {dataset!r} has no predefined split; use --scenes")
        wanted = list(SPLITS[dataset][split])
    else:
        return available
    missing = [s for s in wanted if s not in available]
    if missing:
        raise CommandError(
            f"scene(s) not found in {data_dir}: {', '.join(missing)} "
            f"(available: {', '.join(available[:10])}{' ...' if len(available) > 10 else ''})"
        )
    if not wanted:
        raise CommandError("--scenes names no scene")
    return wanted


def evaluate_scene(
    dataset: str, data_dir: Path, name: str, method: str, kwargs: dict[str, Any]
) -> dict[str, Any]:
    """Return the row (ROW_KEYS) of one scene: load it, segment every point, score it."""
    scene = load_scene(dataset, data_dir, name)
    started = time.perf_counter()
    result = get_method(method)(scene.xyz, scene.rgb, **kwargs)
    seconds = time.perf_counter() - started
    if result.labels.shape != (len(scene),):
        raise RuntimeError(f"{method} returned {result.labels.shape} labels for {len(scene)}")
    metrics = evaluate(result.labels, scene.instances)
    row: dict[str, Any] = {"scene": name, "points": len(scene), **metrics, "seconds": seconds}
    row["instances_true"] = int(metrics["instances_true"])
    row["instances_pred"] = int(metrics["instances_pred"])
    return {k: row[k] for k in ROW_KEYS}


def format_table(rows: list[dict[str, Any]], mean: dict[str, Any]) -> str:
    """Return the per-scene table with a final mean row, as aligned text."""

    def cells(row: dict[str, Any], label: str) -> list[str]:
        out = [label, f"{row['points']:.0f}", f"{row['instances_true']:.1f}"]
        out[2] = out[2].removesuffix(".0")
        out.append(f"{row['instances_pred']:.1f}".removesuffix(".0"))
        out += [f"{row[k]:.3f}" for k in ("ari", "ami", "nmi", "precision", "recall", "miou")]
        out.append(f"{row['seconds']:.2f}")
        return out

    table = [list(_HEADERS)] + [cells(r, r["scene"]) for r in rows] + [cells(mean, "mean")]
    widths = [max(len(line[c]) for line in table) for c in range(len(_HEADERS))]
    lines = [
        "  ".join(
            v.ljust(w) if c == 0 else v.rjust(w)
            for c, (v, w) in enumerate(zip(line, widths, strict=True))
        )
        for line in table
    ]
    lines.insert(1, "-" * len(lines[0]))
    lines.insert(len(lines) - 1, "-" * len(lines[0]))
    return "\n".join(lines)


def run_robust(args: argparse.Namespace) -> dict[str, Any]:
    """Run the robustness suite for args.method; return the JSON-able result dict."""
    fn = get_method(args.method)
    kwargs = method_kwargs(args)
    try:
        sources = pick(args.sources, SOURCES, "source")
        variants = pick(args.variants, VARIANTS, "variant")
        seeds = [int(s) for s in args.seeds.split(",")] if args.seeds else [args.seed]
    except ValueError as err:
        raise CommandError(
            f"--seeds: {err}" if "invalid literal" in str(err) else str(err)
        ) from None
    if args.max_scans is not None and args.max_scans < 1:
        raise CommandError("--max-scans must be at least 1")

    def segment(xyz: Any, rgb: Any, seed: int) -> Any:
        return fn(xyz, rgb, **(kwargs | {"seed": seed})).labels

    def report(row: dict[str, Any]) -> None:
        if not args.quiet:
            extra = f" agreement={row['agreement']:.3f}" if "agreement" in row else ""
            extra += f" refused: {row['error']}" if "error" in row else ""
            print(
                f"{row['source']} {row['scan']} {row['variant']} seed {row['seed']}: "
                f"ari={row['ari']:.3f} miou={row['miou']:.3f}{extra}",
                file=sys.stderr,
                flush=True,
            )

    rows = run_suite(
        segment, sources, variants, seeds, args.max_scans, on_row=report, split=args.split
    )
    return {
        "method": args.method,
        "suite": "robust",
        "options": {k: v for k, v in kwargs.items() if k not in ("device", "seed")},
        "seeds": seeds,
        "split": args.split,
        "rows": rows,
        "summary": summarize(rows),
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Evaluate args.method on the chosen scenes; return the JSON-able result dict."""
    if getattr(args, "suite", None) == "robust":
        return run_robust(args)
    if args.dataset is None:
        raise CommandError("give --dataset (or --suite robust)")
    if args.dataset not in DATASETS:
        raise CommandError(
            f"unknown dataset {args.dataset!r}; choose one of: {', '.join(DATASETS)}"
        )
    get_method(args.method)
    kwargs = method_kwargs(args)
    data_dir = Path(args.data_dir) if args.data_dir else shared_data_dir(args.dataset)
    if not data_dir.is_dir():
        raise CommandError(f"data directory {data_dir} does not exist")
    names = choose_scenes(args.dataset, data_dir, args.scenes, args.split)
    rows = []
    interactive = sys.stderr.isatty()
    bar = tqdm(names, desc=f"{args.method} on {args.dataset}", unit="scene", file=sys.stderr,
               disable=args.quiet or not interactive, leave=False)  # fmt: skip
    for index, name in enumerate(bar, start=1):
        bar.set_postfix_str(name)
        scene_kwargs = dict(kwargs)
        if not bar.disable:  # learned methods take minutes per scene: show their progress

            def within(fraction: float, info: dict, name: str = name) -> bool:
                bar.set_postfix_str(f"{name} {fraction:.0%}")
                return False

            scene_kwargs["progress"] = within
        row = evaluate_scene(args.dataset, data_dir, name, args.method, scene_kwargs)
        rows.append(row)
        if not args.quiet and not interactive:  # logs get one line per scene instead
            print(
                f"[{index}/{len(names)}] {name}: ari={row['ari']:.3f} miou={row['miou']:.3f} "
                f"{row['seconds']:.2f}s",
                file=sys.stderr,
                flush=True,
            )
    bar.close()
    mean = mean_metrics(rows)
    return {
        "method": args.method,
        "dataset": args.dataset,
        "options": {k: v for k, v in kwargs.items() if k not in ("device", "seed")},
        "scenes": rows,
        "mean": mean,
    }


def main(args: argparse.Namespace) -> int:
    """Run `regiontx eval`; returns the exit code (2 on bad input)."""
    try:
        result = run(args)
        if args.json:
            Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    except SegmentationCancelled:
        return fail("cancelled")
    except (ValueError, OSError) as err:  # DatasetError, PointCloudError, unknown method...
        return fail(str(err))
    if "summary" in result:
        print(format_summary(result["method"], result["summary"]))
    else:
        print(format_table(result["scenes"], result["mean"]))
    return 0
