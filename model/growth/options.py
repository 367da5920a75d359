"""Every method's options, once: type, default, range, stage, prerequisites and a one-line doc.

This module imports neither torch nor numpy, so the API validates a job's `params.options` at
submit time with the same model the methods parse them with (`parse_options`), and
`regiontx segment --help-options METHOD` and the web console show them (`describe`,
`options_schema`).

Stages follow the learned methods' pipeline (`model.growth.grow.PIPELINE`): `run` (weights, threads,
tiles), `prepare` (working set, features, surface units), `seed`, `grow`, `post` (rules after
growth). A baseline's options are all `prepare` or `grow`.

An option whose prerequisite is off would do nothing, so naming it is an error
(`OptionError`), except a boolean set to false: turning off what is already off is harmless.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

STAGES = ("run", "prepare", "seed", "grow", "post")
# The method used when none is named, by the CLI and the API alike (REGIONTX_DEFAULT_METHOD
# overrides it for both): see model/auto.py for why it is `auto`.
DEFAULT_METHOD = "auto"
# Learned-method options named "unit.NAME" go to the unit method as its option NAME.
UNIT_OPTION_PREFIX = "unit."
UNIT_METHODS = ("region-growing", "smoothness", "fpfh")
# The units of `units` "auto" for a cloud too noisy for region growing's (model.growth.units).
NOISY_UNIT_METHOD = "smoothness"
LEARNED_METHODS = ("region-transformer", "lrgnet")
# Keyword arguments every method takes besides its options (not part of an options model).
# `intensity` (model.io.intensity) is taken by the entry points (segment_cloud, segment_file,
# the service's tiles), which turn it into the rgb the method gets: it never reaches a method.
# `coordinate_units` is the unit of the coordinates (model.geometry.coordinate_units), which
# `regiontx segment --units` and the API's `units` set; not the learned methods' `units` option.
COMMON_PARAMETERS = (
    "voxel_size",
    "min_region_points",
    "device",
    "seed",
    "progress",
    "policy",
    "intensity",
    "coordinate_units",
)
_TRUE = ("1", "true", "yes")


def own_options(kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """Return the method options among a method's keyword arguments (all but
    COMMON_PARAMETERS)."""
    return {k: v for k, v in kwargs.items() if k not in COMMON_PARAMETERS}


_FALSE = ("0", "false", "no")


class OptionError(ValueError):
    """Raised for an option that cannot be used; str(e) is a user message and `option` the
    name of the offending option (None when several or none are to blame)."""

    def __init__(self, message: str, option: str | None = None) -> None:
        super().__init__(message)
        self.option = option


@dataclass(frozen=True)
class Requirement:
    """A prerequisite: `holds(resolved options)` is true when the option has an effect."""

    holds: Callable[[Mapping[str, Any]], bool]
    text: str  # what must hold, e.g. "units is not none"


@dataclass(frozen=True)
class Option:
    """One option of a method."""

    name: str
    kind: str  # "bool" | "int" | "number" | "choice" | "text"
    default: Any
    stage: str
    doc: str
    minimum: float | None = None
    maximum: float | None = None
    exclusive: bool = False  # the minimum itself is out of range
    below: bool = False  # the maximum itself is out of range
    choices: tuple[str, ...] = ()
    nullable: bool = False  # None is a value (the doc says what it means)
    requires: tuple[Requirement, ...] = ()

    def coerce(self, value: Any) -> Any:
        """Return `value` as this option's type (strings such as "true", "8" and "none" work);
        OptionError when it is not a valid value."""
        if value is None or (isinstance(value, str) and value.strip().lower() in ("none", "null")):
            if self.nullable:
                return None
            if self.kind == "choice" and "none" in self.choices:
                return "none"
            raise OptionError(f"option {self.name} cannot be none", self.name)
        if self.kind == "bool":
            return self._bool(value)
        if self.kind == "choice":
            text = str(value)
            if text not in self.choices:
                raise OptionError(
                    f"option {self.name} must be one of {', '.join(self.choices)}, got {value!r}",
                    self.name,
                )
            return text
        if self.kind == "text":
            if not isinstance(value, str):
                raise OptionError(f"option {self.name} must be text, got {value!r}", self.name)
            return value
        return self._in_range(self._number(value))

    def _bool(self, value: Any) -> bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, int) and value in (0, 1):
            return bool(value)
        if isinstance(value, str) and value.strip().lower() in _TRUE + _FALSE:
            return value.strip().lower() in _TRUE
        raise OptionError(f"option {self.name} must be true or false, got {value!r}", self.name)

    def _number(self, value: Any) -> float | int:
        try:
            number = float(value) if not isinstance(value, bool) else math.nan
        except (TypeError, ValueError):
            number = math.nan
        if self.kind == "int":
            if not math.isfinite(number) or number != int(number):
                raise OptionError(
                    f"option {self.name} must be a whole number, got {value!r}", self.name
                )
            return int(number)
        if not math.isfinite(number):
            raise OptionError(f"option {self.name} must be a number, got {value!r}", self.name)
        return number

    def _in_range(self, number: float | int) -> float | int:
        low, high = self.minimum, self.maximum
        under = low is not None and (number <= low if self.exclusive else number < low)
        over = high is not None and (number >= high if self.below else number > high)
        if under or over:
            raise OptionError(
                f"option {self.name} must be {self.range_text()}, got {number}", self.name
            )
        return number

    def range_text(self) -> str:
        """Return the allowed values in words, e.g. ">= 1", "between 0 and 1" or ""."""
        if self.kind == "choice":
            return "one of " + ", ".join(self.choices)
        low, high = self.minimum, self.maximum
        parts = []
        if low is not None:
            parts.append(f"{'>' if self.exclusive else '>='} {_num(low)}")
        if high is not None:
            parts.append(f"{'<' if self.below else '<='} {_num(high)}")
        return " and ".join(parts)


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else str(x)


@dataclass(frozen=True)
class MethodOptions:
    """The options of one method, and the rule that turns `voxel_size` "auto" into metres."""

    method: str
    options: tuple[Option, ...]
    voxel_doc: str
    unit_options: bool = False  # takes unit.NAME options for its surface-unit method
    derive: Callable[[dict[str, Any]], None] | None = None  # fills defaults that follow others
    by_name: dict[str, Option] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "by_name", {o.name: o for o in self.options})

    def defaults(self) -> dict[str, Any]:
        """Return {name: default} of every option (derived defaults still None)."""
        return {o.name: o.default for o in self.options}

    def registry_defaults(self) -> dict[str, Any]:
        """Return the defaults the method registry shows: voxel_size "auto" and every option's."""
        return {"voxel_size": "auto", **self.defaults()}

    def parse(self, given: Mapping[str, Any]) -> dict[str, Any]:
        """Return every option of the method resolved from `given` (coerced, defaults filled,
        derived defaults worked out); OptionError for an unknown option, a bad value, or an
        option whose prerequisite is off."""
        given = dict(given)
        unit_given = {
            k: v for k, v in given.items() if self.unit_options and k.startswith(UNIT_OPTION_PREFIX)
        }
        own = {k: v for k, v in given.items() if k not in unit_given}
        unknown = sorted(set(own) - set(self.by_name))
        if unknown and not self.options:
            raise OptionError(
                f"{self.method} takes no options ({self.voxel_doc}); name a method to set "
                f"{', '.join(unknown)}",
                unknown[0] if len(unknown) == 1 else None,
            )
        if unknown:
            known = ", ".join(self.by_name)
            extra = f", and {UNIT_OPTION_PREFIX}NAME for an option of the unit method"
            raise OptionError(
                f"unknown option(s) for {self.method}: {', '.join(unknown)}; known: {known}"
                + (extra if self.unit_options else ""),
                unknown[0] if len(unknown) == 1 else None,
            )
        resolved = self.defaults()
        for name, value in own.items():
            resolved[name] = self.by_name[name].coerce(value)
        if self.derive is not None:
            self.derive(resolved)
        for name, value in own.items():
            if value is False or resolved[name] is False:
                continue  # switching off what is off is harmless
            for need in self.by_name[name].requires:
                if not need.holds(resolved):
                    raise OptionError(
                        f"option {name} has no effect here: it needs {need.text}", name
                    )
        if unit_given:
            resolved["unit_options"] = _parse_unit_options(resolved, unit_given)
        elif self.unit_options:
            resolved["unit_options"] = {}
        return resolved

    def describe(self) -> str:
        """Return the options as text, one paragraph per stage (for --help-options)."""
        lines = [f"Options of {self.method} (--option NAME=VALUE):", ""]
        lines.append(f"  voxel_size (--voxel): {self.voxel_doc}")
        for stage in STAGES:
            chosen = [o for o in self.options if o.stage == stage]
            if not chosen:
                continue
            lines += ["", f"{stage}:"]
            for o in chosen:
                detail = [o.kind, f"default {_show(o.default)}"]
                if o.range_text():
                    detail.append(o.range_text())
                lines.append(f"  {o.name} ({'; '.join(detail)}): {o.doc}")
                for need in o.requires:
                    lines.append(f"      needs {need.text}")
        if self.unit_options:
            lines += [
                "",
                f"  {UNIT_OPTION_PREFIX}NAME: option NAME of the surface-unit method "
                f"(`units`; see --help-options region-growing)",
            ]
        return "\n".join(lines)

    def schema(self) -> list[dict[str, Any]]:
        """Return the options as JSON-friendly dicts (name, kind, default, stage, doc, minimum,
        maximum, exclusive, choices, nullable, requires), in pipeline order."""
        order = {s: i for i, s in enumerate(STAGES)}
        return [
            {
                "name": o.name,
                "kind": o.kind,
                "default": o.default,
                "stage": o.stage,
                "doc": o.doc,
                "minimum": o.minimum,
                "maximum": o.maximum,
                "exclusive_minimum": o.exclusive,
                "exclusive_maximum": o.below,
                "choices": list(o.choices),
                "nullable": o.nullable,
                "requires": [r.text for r in o.requires],
            }
            for o in sorted(self.options, key=lambda o: order[o.stage])
        ]


def _show(value: Any) -> str:
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def _parse_unit_options(resolved: Mapping[str, Any], given: dict[str, Any]) -> dict[str, Any]:
    """Return the unit.NAME options as {NAME: value}, checked against the unit method."""
    source = resolved.get("unit_source")
    if source is None:
        names = ", ".join(sorted(given))
        raise OptionError(f"{names} given, but this run uses no surface units")
    bare = {k[len(UNIT_OPTION_PREFIX) :]: v for k, v in given.items()}
    try:
        parsed = method_options(source).parse(bare)
    except OptionError as e:
        text = str(e)
        if e.option is not None:
            text = text.replace(f"option {e.option} ", f"option {UNIT_OPTION_PREFIX}{e.option} ", 1)
        raise OptionError(
            f"surface units ({source}, options {UNIT_OPTION_PREFIX}NAME): {text}",
            None if e.option is None else UNIT_OPTION_PREFIX + e.option,
        ) from None
    return {k: parsed[k] for k in bare}


# ---- the learned methods ----------------------------------------------------------------


def _batched(o: Mapping[str, Any]) -> bool:
    return not o["reference"] and o["local_search"] == 0


def _has_units(o: Mapping[str, Any]) -> bool:
    return o["unit_source"] is not None


def _grows_with_units(o: Mapping[str, Any]) -> bool:
    return o["unit_source"] is not None and o["unit_votes"]


BATCHED = Requirement(_batched, "the batched loop (reference false, local_search 0)")
UNITS = Requirement(_has_units, "surface units (units is not none)")
GROW_UNITS = Requirement(_grows_with_units, "growth over surface units (units, unit_votes)")
UNIT_SEEDS = Requirement(lambda o: bool(o["unit_seeds"]), "unit_seeds true")
TILES = Requirement(lambda o: o["tile_extent"] > 0, "tile_extent > 0")
SURFACE_SNAP = Requirement(lambda o: bool(o["surface_snap"]), "surface_snap true")
DETACHED_SNAP = Requirement(lambda o: bool(o["detached_snap"]), "detached_snap true")

# With surface units K=8 is the fastest CPU setting and at least as accurate as 16
# (docs/benchmarks.md, the K sweep with surface units).
DEFAULT_BATCH_CPU = 8
DEFAULT_BATCH_GPU = 128  # not measured: no GPU was available (docs/benchmarks.md)
# Spreading decisions in (xyz, 2 voxels x |normal|) rather than xyz: with ground-truth
# decisions (oracle) batched growth went from ARI 0.853 to 0.887 on the ScanNet validation
# scans, 0.800 to 0.816 on the ScanNet training scans, 0.966 to 0.971 on mOSD training
# scans; 1 and 4 voxels were worse on ScanNet (docs/benchmarks.md, growth).
DEFAULT_SPREAD_NORMAL = 2.0
# Unit seeds keep their unit's points within this many voxels of the seed (the fast step
# rule's largest margin): a table seeded whole reaches every object on it (mOSD train 0.855
# with whole units against 0.938 with 8 voxels, seed 0, before join_shared_units).
UNIT_SEED_RADIUS = 8
# A unit seed also takes the colour units of at most this many working points on its smooth
# surface. Colour edges cut a smooth object into small colour units, and the network declines
# to join them one by one; a door or a board flush with a wall is a large unit and stays out.
# Over seeds 0-2, 100 and 200 tied for best of 32-200 (docs/accuracy.md, seed fragments), so
# 100 is the value to give when turning the rule on. It is off by default: over the robustness
# suite's room folds it raised the mean by 0.0015 ARI but lowered noise-5mm by 0.0067.
SEED_FRAGMENT_POINTS = 100
# The region-transformer's file merges columns and pipes into the floor of a 38 x 30 m
# generated plant when it grows it whole; 10 m tiles lift it from ARI 0.559 to 0.903 (200k
# points) and 0.676 to 0.918 (1M) (docs/benchmarks.md, tiles for wide scenes). lrgnet's file
# grows the plants whole (200k plant 0.960), so its default is 0.
DEFAULT_TILE_EXTENT = 10.0
# Tiles of a learned method carry a cloud with colour at this fraction of the working voxel:
# the colour file's surface units (region-growing) and features come from every point under
# a working voxel. Given one point per voxel, one tile grew ScanNet scene0005_00 at ARI 0.39
# against 0.80 whole; at a fifth of the voxel (0.02 m) at 0.84. A cloud without colour keeps
# one point per voxel: the geometry-only file was fine-tuned on such tiles, and the laser-like
# halls fell from 0.94 to 0.37 at 0.2 (docs/accuracy.md, "What tiles carry").
CARRY_FRACTION = 0.2


def _learned_options(
    unit_seeds: bool, tile_extent: float, surface_snap: bool, unit_settle: bool
) -> tuple:
    b, u, gu = (BATCHED,), (UNITS,), (GROW_UNITS,)
    return (
        Option("weights", "text", None, "run", "weights file; none: the shipped file",
               nullable=True),
        Option("colourless_weights", "text", None, "run",
               "weights file for a cloud without colour; none: the shipped geometry-only file "
               "where there is one and `weights` is not given, else `weights`", nullable=True),
        Option("threads", "int", None, "run",
               "torch threads; none: on CPU the faster of 1 and all usable cores, timed call by "
               "call (1 in tile processes), torch's own on CUDA", minimum=1, nullable=True),
        Option("tile_extent", "number", tile_extent, "run",
               "grow clouds wider than 1.5 tiles in xy tiles of this many metres; 0: whole",
               minimum=0),
        Option("tile_workers", "int", None, "run",
               "tiles grown at once, one process each; none: the local cores", minimum=1,
               nullable=True, requires=(TILES,)),
        Option("tile_carry", "number", None, "run",
               "tiles carry the cloud voxel-equalized at this fraction of the voxel size (with "
               "surface units; 1: one point per working voxel); none: 0.2 for a cloud with "
               "colour, 1 without", minimum=0.01, maximum=1, nullable=True),
        Option("units", "choice", "auto", "prepare",
               "surface units voted over and snapped to; auto: region-growing (smoothness for a "
               "cloud whose noise is as large as region-growing's voxels), none when reference",
               choices=("auto", "none", *UNIT_METHODS)),
        Option("inlier_points", "int", None, "prepare",
               "points sampled from a region per step; none: the trained size", minimum=1,
               nullable=True),
        Option("neighbour_points", "int", None, "prepare",
               "points sampled from its neighbours per step; none: the trained size", minimum=1,
               nullable=True),
        Option("unit_seeds", "bool", unit_seeds, "seed",
               "a fresh seed starts as the free points of its surface unit", requires=(*b, *gu)),
        Option("unit_seed_radius", "int", UNIT_SEED_RADIUS, "seed",
               "a unit seed keeps its unit's points within this many voxels; 0: all",
               minimum=0, requires=(UNIT_SEEDS,)),
        # Off for both learned methods (see SEED_FRAGMENT_POINTS for the value to turn it on).
        Option("seed_fragments", "int", 0, "seed",
               "a unit seed also takes the units of at most this many points on its smooth surface",
               minimum=0, requires=(UNIT_SEEDS,)),
        Option("skip_fragments", "bool", None, "seed",
               "seeds whose neighbourhood cannot reach min_region_points finish without a call; "
               "none: on in the batched loop", nullable=True, requires=b),
        Option("reference", "bool", False, "grow",
               "the faithful one-region loop (LRGNet margins, no units) instead of batched growth"),
        Option("local_search", "int", 0, "grow",
               "LRGNet's random restarts per seed (runs the reference loop)", minimum=0),
        Option("batch_regions", "int", None, "grow",
               f"regions grown per network call; none: {DEFAULT_BATCH_CPU} on CPU, "
               f"{DEFAULT_BATCH_GPU} on CUDA", minimum=1, nullable=True, requires=b),
        Option("threshold", "number", 0.5, "grow", "probability above which a point is added "
               "or removed", minimum=0, maximum=1, exclusive=True, below=True),
        Option("sampling", "choice", "threshold", "grow",
               "decisions by threshold or by Bernoulli draws", choices=("threshold", "bernoulli")),
        Option("margin", "int", None, "grow",
               "least neighbour-box margin in voxels; none: 2 batched, 1 reference", minimum=1,
               nullable=True),
        Option("margin_ratio", "number", None, "grow",
               "margin as a share of the region's extent; none: 0.5 batched, 0 reference",
               minimum=0, nullable=True),
        Option("max_margin", "int", None, "grow",
               "largest margin in voxels; none: 8 batched, unbounded reference", minimum=1,
               nullable=True),
        Option("patience", "int", 2, "grow", "finish after this many steps without expansion",
               minimum=1),
        Option("step_cap", "int", 500, "grow", "at most this many steps per region", minimum=1),
        Option("spread_normal", "number", DEFAULT_SPREAD_NORMAL, "grow",
               "decisions spread in (xyz, this many voxels x |normal|); 0: xyz only", minimum=0),
        Option("unit_votes", "bool", True, "grow", "decisions are averaged over surface units",
               requires=u),
        Option("unit_settle", "bool", unit_settle, "grow",
               "a unit mostly held by one finished region is settled: its points are no seeds",
               requires=gu),
        Option("single_seed_inliers", "bool", None, "grow", "a one-point seed is evaluated "
               "with a one-point inlier set (CPU only); none: without unit seeds", nullable=True),
        Option("skip_declined", "bool", True, "grow",
               "a region whose next neighbours are only units it declined finishes",
               requires=(*b, *gu)),
        Option("stall_on_best", "bool", None, "grow",
               "a step expands a region only past its largest size; none: as unit_seeds",
               nullable=True, requires=b),
        Option("join_shared_units", "bool", None, "grow",
               "growing regions merge only when they share a unit; none: as unit_seeds",
               nullable=True, requires=(*b, *gu)),
        Option("unit_snap", "bool", True, "post", "every surface unit ends with one label",
               requires=u),
        Option("surface_snap", "bool", surface_snap, "post",
               "stray pieces of a smooth surface join the region holding most of it", requires=u),
        Option("guest_surfaces", "bool", True, "post",
               "in that snap, a surface no region is built on goes to the smallest region "
               "sharing it", requires=(*u, SURFACE_SNAP)),
        Option("detached_snap", "bool", True, "post",
               "a piece of another surface touching nothing else of its region joins its "
               "smaller neighbour", requires=u),
        Option("small_guests", "bool", True, "post",
               "in that step, small guest pieces of much larger regions move too",
               requires=(*u, DETACHED_SNAP)),
    )  # fmt: skip


def _derive_learned(o: dict[str, Any]) -> None:
    """Fill the learned methods' derived values: unit_source, skip_fragments, the margins'
    loop defaults, stall_on_best, join_shared_units and single_seed_inliers."""
    reference = bool(o["reference"])
    units = o["units"]
    if units == "auto":
        units = "none" if reference else "region-growing"
    o["unit_source"] = None if units == "none" else units
    if o["skip_fragments"] is None:
        o["skip_fragments"] = not reference
    loop_rule = (1, 0.0, 1_000_000) if reference else (2, 0.5, 8)
    for name, value in zip(("margin", "margin_ratio", "max_margin"), loop_rule, strict=True):
        if o[name] is None:
            o[name] = value
    for name in ("stall_on_best", "join_shared_units"):
        if o[name] is None:
            o[name] = bool(o["unit_seeds"])
    if o["single_seed_inliers"] is None:
        # The same labels either way; beside unit seeds its extra calls made it no faster in
        # one run each (docs/benchmarks.md, "What the rules that bound the work save").
        o["single_seed_inliers"] = not o["unit_seeds"]


LEARNED_VOXEL_DOC = "metres, or auto: 1/40 of the largest extent, 0.025..0.1 m"


# ---- the baselines ----------------------------------------------------------------------

BASELINE_VOXEL_DOC = "metres, or auto: 1% of the largest extent, 5 mm..10 cm"


def _baseline(method: str, *options: Option) -> MethodOptions:
    return MethodOptions(method, options, BASELINE_VOXEL_DOC)


_METHODS: dict[str, MethodOptions] = {
    "auto": MethodOptions(
        "auto",
        (),
        "as the chosen method: region-transformer for clouds with colour, region-growing "
        "without",
    ),
    "region-transformer": MethodOptions(
        "region-transformer",
        # surface_snap off: it lowered the robustness suite's mean on the held-out rooms, all
        # three folds agreeing; seed_fragments off: it lowered two families by more than 0.005;
        # unit_settle off: it lowered families by more than 0.005 and saves 3% of the network
        # evaluations beside the unit seeds (docs/accuracy.md, "Rule selection")
        _learned_options(True, DEFAULT_TILE_EXTENT, surface_snap=False, unit_settle=False),
        LEARNED_VOXEL_DOC,
        unit_options=True,
        derive=_derive_learned,
    ),
    "lrgnet": MethodOptions(
        "lrgnet",
        _learned_options(False, 0.0, surface_snap=True, unit_settle=True),
        LEARNED_VOXEL_DOC,
        True,
        _derive_learned,
    ),
    "region-growing": _baseline(
        "region-growing",
        Option("graph", "choice", "knn", "prepare",
               "knn: k nearest working points (PCL); voxel: 26-neighbourhood (LRGNet)",
               choices=("voxel", "knn")),
        Option("k", "int", 16, "prepare", "neighbours per point when graph is knn", minimum=1),
        Option("normal_threshold", "number", 0.98, "grow",
               "join neighbours whose |n_i . n_j| is above this", minimum=0, maximum=1,
               exclusive=True),
        Option("curvature_threshold", "number", 0.07, "grow",
               "only points with curvature below this keep growing; none: every point",
               minimum=0, exclusive=True, nullable=True),
        Option("color_threshold", "number", None, "grow",
               "neighbours also need mean voxel colours (0..1) closer than this; none: no colour "
               "test", minimum=0, exclusive=True, nullable=True),
    ),
    "smoothness": _baseline(
        "smoothness",
        Option("k", "int", 16, "prepare", "k-NN neighbourhood (Rabbani et al.)", minimum=1),
        Option("angle_threshold", "number", 12.0, "grow",
               "degrees between a point's and a neighbour's normal", minimum=0, exclusive=True),
        Option("residual_percentile", "number", 65.0, "seed",
               "seeds: plane-fit residual below this percentile", minimum=0, exclusive=True),
    ),
    "fpfh": _baseline(
        "fpfh",
        Option("radius", "number", 3.0, "prepare", "FPFH support radius in voxel sizes",
               minimum=0, exclusive=True),
        Option("max_nn", "int", 100, "prepare", "at most this many neighbours per support",
               minimum=1),
        Option("distance_threshold", "number", 0.2, "grow",
               "join neighbours whose normalized FPFH L1 distance is below this", minimum=0,
               exclusive=True),
    ),
    "dbscan": _baseline(
        "dbscan",
        Option("eps", "number", 1.5, "grow", "neighbourhood radius in voxel sizes", minimum=0,
               exclusive=True),
        Option("min_points", "int", 8, "grow",
               "working points within eps (itself included) to be a core point", minimum=1),
    ),
}  # fmt: skip


def option_methods() -> list[str]:
    """Return the names of the methods that have an options model here."""
    return list(_METHODS)


def method_options(method: str) -> MethodOptions:
    """Return the options model of `method`; OptionError for a method without one."""
    try:
        return _METHODS[method]
    except KeyError:
        raise OptionError(
            f"no options model for method {method!r}; known: {', '.join(_METHODS)}"
        ) from None


def parse_options(method: str, given: Mapping[str, Any]) -> dict[str, Any]:
    """Return `method`'s options resolved from `given` (see `MethodOptions.parse`)."""
    return method_options(method).parse(given)


def carry_of(resolved: Mapping[str, Any], colour: bool) -> float:
    """Return the fraction of the working voxel at which tiles carry a cloud (with colour or
    not) under a learned method's resolved options: `tile_carry`, or when it is none
    CARRY_FRACTION with colour and 1 without; always 1 without surface units."""
    if not resolved["unit_source"]:
        return 1.0
    if resolved["tile_carry"] is not None:
        return float(resolved["tile_carry"])
    return CARRY_FRACTION if colour else 1.0


def carry_fraction(method: str, options: Mapping[str, Any], colour: bool) -> float:
    """Return `carry_of` learned method `method` under `options` (common parameters
    ignored) for a cloud with colour or not. OptionError as `parse_options`."""
    given = {k: v for k, v in options.items() if k not in COMMON_PARAMETERS}
    return carry_of(parse_options(method, given), colour)


def tiles_by_itself(method: str, given: Mapping[str, Any]) -> bool:
    """Return whether `method` under the options `given` grows wide clouds in tiles of its own
    (a learned method with `tile_extent` > 0); False for options that do not parse (the
    method reports those itself)."""
    if method not in _METHODS or "tile_extent" not in _METHODS[method].by_name:
        return False
    try:
        return parse_options(method, own_options(given))["tile_extent"] > 0
    except OptionError:
        return False


def default_method() -> str:
    """Return the method used when none is named: REGIONTX_DEFAULT_METHOD, else DEFAULT_METHOD."""
    return os.environ.get("REGIONTX_DEFAULT_METHOD", "").strip() or DEFAULT_METHOD
