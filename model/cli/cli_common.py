"""Argument helpers shared by `regiontx segment` and `regiontx eval`."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from tqdm import tqdm

from model.geometry.coordinate_units import (
    DEFAULT_UNITS,
    MM_SPACING_THRESHOLD,
    UNIT_CHOICES,
    CoordinateUnitsError,
    check_units,
)
from model.growth.options import OptionError, method_options, option_methods, own_options
from model.methods import ProgressFn, method_names


class CommandError(ValueError):
    """Bad command-line input; main() prints the message and exits non-zero."""


def add_method_arguments(parser: argparse.ArgumentParser, default_method: str) -> None:
    """Add --method, --voxel, --units, --option, --device, --weights, --seed to `parser`."""
    parser.add_argument(
        "--method",
        default=default_method,
        help=f"segmentation method (default {default_method}): {', '.join(method_names())}",
    )
    parser.add_argument(
        "--voxel",
        default=None,
        help="working voxel size in metres, or 'auto' (default: the method's own default)",
    )
    parser.add_argument(
        "--units",
        default=DEFAULT_UNITS,
        metavar="UNIT",
        help=f"unit of the input coordinates: {', '.join(UNIT_CHOICES)} (default "
        f"{DEFAULT_UNITS}: millimetres when the median point spacing is above "
        f"{MM_SPACING_THRESHOLD:g} units, else metres); --voxel and options stay in metres",
    )
    parser.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a method option, e.g. --option normal_threshold=0.98 (repeatable)",
    )
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    parser.add_argument("--weights", default=None, help="weights file for learned methods")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument(
        "--help-options",
        metavar="METHOD",
        action=_HelpOptions,
        help="print the options of METHOD (type, default, range, stage, prerequisites) and exit",
    )


class _HelpOptions(argparse.Action):
    """--help-options METHOD: print the method's options model and exit, like --help."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        try:
            print(method_options(str(values)).describe())
        except OptionError as e:
            parser.error(str(e))
        parser.exit()


def parse_voxel(value: str | None) -> float | str | None:
    """Return the --voxel value as a float, "auto" or None; CommandError if neither."""
    if value is None or value.lower() == "auto":
        return value
    try:
        size = float(value)
    except ValueError:
        raise CommandError(f"--voxel must be a number of metres or 'auto', got {value!r}") from None
    if not size > 0:
        raise CommandError(f"--voxel must be positive, got {value}")
    return size


def parse_units(value: str | None) -> str:
    """Return the --units value as a unit name; CommandError for an unknown unit."""
    try:
        return check_units(value)
    except CoordinateUnitsError as err:
        raise CommandError(f"--units: {err}") from None


def parse_options(items: list[str]) -> dict[str, Any]:
    """Return {key: value} from KEY=VALUE strings; values parse as JSON when they can."""
    options: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise CommandError(f"--option expects KEY=VALUE, got {item!r}")
        try:
            value: Any = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        options[key.strip()] = value
    return options


def method_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """Return the keyword arguments for a method from the parsed common arguments."""
    kwargs = parse_options(args.option)
    voxel = parse_voxel(args.voxel)
    if voxel is not None:
        kwargs["voxel_size"] = voxel
    if args.weights is not None:
        kwargs["weights"] = args.weights
    kwargs["device"] = args.device
    kwargs["seed"] = args.seed
    kwargs["coordinate_units"] = parse_units(getattr(args, "units", DEFAULT_UNITS))
    check_options(getattr(args, "method", None), kwargs)
    return kwargs


def check_options(method: str | None, kwargs: dict[str, Any]) -> None:
    """Raise CommandError when the options in `kwargs` do not parse for `method` (unknown
    option, bad value, an option that would do nothing); methods without an options model
    (plugins) check their own."""
    if method not in option_methods():
        return
    try:
        method_options(str(method)).parse(own_options(kwargs))
    except OptionError as e:
        raise CommandError(str(e)) from None


def progress_bar(description: str, enabled: bool) -> tuple[ProgressFn | None, tqdm | None]:
    """Return (progress callback, bar) drawing the labelled fraction on stderr, or (None, None)."""
    if not enabled:
        return None, None
    bar = tqdm(total=1000, desc=description, file=sys.stderr, leave=False, unit="‰")

    def update(fraction: float, info: dict) -> bool:
        bar.n = int(max(0.0, min(1.0, fraction)) * 1000)
        bar.set_postfix({k: v for k, v in info.items() if isinstance(v, int | float)}, False)
        bar.refresh()
        return False

    return update, bar


def fail(message: str) -> int:
    """Print `message` on stderr as the command's error and return exit code 2."""
    print(f"error: {message}", file=sys.stderr)
    return 2
