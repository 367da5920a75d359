"""Rule selection: does each rule of a method (a bool option, or an option with an "off"
value) earn its place in the robustness suite, judged by k-fold over rooms?

A rule stays on only if it raises the suite mean (ARI, mean over the variant families,
`model.eval.robust.summarize`) and lowers no variant family by more than FAMILY_TOLERANCE.
The suite runs once with the method's defaults and once per rule with that rule toggled;
scans that share a room (ScanNet `sceneRRRR_*`) are one room, every other scan (an mOSD
scene, a generated scene) is its own room. The rooms are dealt into folds; for each fold
the decision is taken on the other folds and the held-out fold's delta is reported. The
final decision is the one taken on all rooms.

`scripts/rule_selection.py` is the command line; runs are kept in its JSON so that a run
that stops resumes where it stopped.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from model.eval.robust import SOURCES, summarize
from model.growth.options import OptionError, method_options, own_options

FAMILY_TOLERANCE = 0.005
DEFAULT_FOLDS = 3
RULE_STAGES = ("seed", "grow", "post")
DEFAULT_RUN = "default"


class RuleError(ValueError):
    """Raised for a rule selection that cannot run; str(e) is a message for a user."""


@dataclass(frozen=True)
class Toggle:
    """How one rule is switched: `options` are given to the method for the toggled run;
    `implied` are options switched off with it because they need it; `pinned` are derived
    options held at their default value so that only the rule changes."""

    rule: str
    options: dict[str, Any]
    on_by_default: bool
    implied: tuple[str, ...] = ()
    pinned: tuple[str, ...] = ()


def default_rules(method: str) -> list[str]:
    """Return the method's bool options of the seed, grow and post stages that are on by
    default (derived defaults resolved) and have an effect there (their prerequisites hold
    under the defaults), in the options model's order."""
    model = method_options(method)
    base = model.parse({})
    return [
        o.name
        for o in model.options
        if o.kind == "bool" and o.stage in RULE_STAGES and base[o.name] is True
        if all(r.holds(base) for r in o.requires)
    ]


def plan_toggle(method: str, rule: str) -> Toggle:
    """Return how `rule` is toggled for `method`: NAME flips a bool option; NAME=VALUE sets
    another value (seed_fragments=0 turns a rule that is on by default off; seed_fragments=100
    turns one that is off by default on).
    Dependants whose prerequisite the toggle turns off are turned off with it; derived
    options that would follow the rule are pinned at their defaults. RuleError if the rule
    is unknown or cannot be toggled."""
    model = method_options(method)
    base = model.parse({})
    name, sep, raw = rule.partition("=")
    option = model.by_name.get(name.strip())
    if option is None:
        raise RuleError(f"{method} has no option {name!r}; known: {', '.join(model.by_name)}")
    try:
        value = option.coerce(raw.strip()) if sep else None
    except OptionError as err:
        raise RuleError(f"rule {rule}: {err}") from None
    if sep and value == base[option.name]:
        raise RuleError(f"rule {rule}: {value!r} is already the default of {option.name}")
    idle = [r.text for r in option.requires if not r.holds(base)]
    if idle:
        # Toggling it would run the defaults again under another name.
        raise RuleError(
            f"rule {rule}: {option.name} has no effect under the defaults "
            f"(it needs {', '.join(idle)})"
        )
    if not sep and option.kind != "bool":
        raise RuleError(f"rule {rule}: not a bool option; give {option.name}=VALUE (its off value)")
    if not sep:
        value = not bool(base[option.name])
    given: dict[str, Any] = {option.name: value}
    implied = _switch_off_dependants(model, given, base)
    resolved = model.parse(given)
    pinned = [
        o.name
        for o in model.options
        if o.kind == "bool" and o.default is None and o.name not in given
        if resolved[o.name] != base[o.name] and all(r.holds(resolved) for r in o.requires)
    ]
    given |= {n: base[n] for n in pinned}
    try:
        model.parse(given)
    except OptionError as err:
        raise RuleError(f"rule {rule} cannot be toggled: {err}") from None
    # A rule is on where its option is true or non-zero: seed_fragments=0 turns one off,
    # seed_fragments=100 turns one on when the default is 0.
    return Toggle(rule, given, bool(base[option.name]), tuple(implied), tuple(pinned))


def _switch_off_dependants(model: Any, given: dict[str, Any], base: dict[str, Any]) -> list[str]:
    """Add False to `given` for every bool option left on whose prerequisite held under the
    defaults `base` and does not hold now; return their names. (One whose prerequisite is
    off by default does nothing either way and is left alone.)"""
    implied: list[str] = []
    while True:
        try:
            resolved = model.parse(given)
        except OptionError as err:
            raise RuleError(str(err)) from None
        newly = [
            o.name
            for o in model.options
            if o.kind == "bool" and o.name not in given and resolved[o.name] is True
            if all(r.holds(base) for r in o.requires)
            if not all(r.holds(resolved) for r in o.requires)
        ]
        if not newly:
            return implied
        given |= dict.fromkeys(newly, False)
        implied += newly


# --- rooms and folds -----------------------------------------------------------------------


def room_of(source: str, scan: str) -> str:
    """Return the room a scan belongs to: "scannet:sceneRRRR" for every ScanNet scan of room
    RRRR (whichever source), "DATASET:SCAN" for any other scan."""
    dataset = SOURCES[source].dataset if source in SOURCES else source
    if dataset.startswith("scannet") and scan.startswith("scene"):
        return f"scannet:{scan.split('_')[0]}"
    if dataset == "generated":
        return f"{source}:{scan}"
    return f"{dataset}:{scan}"


def make_folds(rooms: list[str], folds: int = DEFAULT_FOLDS) -> list[list[str]]:
    """Return the distinct `rooms` dealt round-robin (in the given order) into `folds` folds;
    RuleError when there are fewer rooms than folds or fewer than 2 folds."""
    distinct = list(dict.fromkeys(rooms))
    if folds < 2 or len(distinct) < folds:
        raise RuleError(f"need at least 2 folds and one room per fold: {len(distinct)} "
                        f"room(s) for {folds} fold(s)")  # fmt: skip
    return [distinct[i::folds] for i in range(folds)]


def rooms_of_rows(rows: list[dict[str, Any]]) -> list[str]:
    """Return the rooms of suite rows in the order they first appear."""
    return list(dict.fromkeys(room_of(r["source"], r["scan"]) for r in rows))


# --- the decision ----------------------------------------------------------------------------


def passes(mean_delta: float, family_deltas: Mapping[str, float], tolerance: float) -> bool:
    """Return True when a rule raises the suite mean and lowers no family by more than
    `tolerance` (deltas are with the rule minus without it)."""
    return mean_delta > 0 and min(family_deltas.values(), default=0.0) >= -tolerance


def compare(
    with_rule: list[dict[str, Any]],
    without_rule: list[dict[str, Any]],
    rooms: set[str] | None = None,
    tolerance: float = FAMILY_TOLERANCE,
) -> dict[str, Any]:
    """Return the rule's effect on the rows of `rooms` (all when None): `mean` (ARI suite
    mean delta), `miou` (mIoU suite mean delta), `families` (ARI delta per variant family),
    `worst_family`, `worst` and `keep` (the criterion)."""

    def chosen(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
        return [r for r in rows if rooms is None or room_of(r["source"], r["scan"]) in rooms]

    a, b = summarize(chosen(with_rule)), summarize(chosen(without_rule))
    families = {
        v: a["variants"][v]["ari"][0] - b["variants"][v]["ari"][0]
        for v in a["variants"]
        if v in b["variants"] and a["variants"][v]["ari"][2]
    }
    worst = min(families, key=lambda v: families[v])
    mean = a["mean"]["ari"] - b["mean"]["ari"]
    return {
        "mean": mean,
        "miou": a["mean"]["miou"] - b["mean"]["miou"],
        "families": families,
        "worst_family": worst,
        "worst": families[worst],
        "keep": passes(mean, families, tolerance),
    }


def _row_keys(rows: list[dict[str, Any]]) -> set[tuple[Any, ...]]:
    return {(r["source"], r["scan"], r["variant"], r["seed"]) for r in rows}


def assess(
    default_rows: list[dict[str, Any]],
    toggled_rows: list[dict[str, Any]],
    on_by_default: bool,
    folds: list[list[str]],
    tolerance: float = FAMILY_TOLERANCE,
) -> dict[str, Any]:
    """Return one rule's assessment: `all` (compare over every room), `folds` (per fold: the
    decision taken on the other folds, `keep`, and the held-out fold's `held_out` compare),
    `keep` (the decision on all rooms) and `agree` (every fold took that decision)."""
    if _row_keys(default_rows) != _row_keys(toggled_rows):
        raise RuleError("the default and toggled runs cover different scans or variants")
    with_rule, without = (
        (default_rows, toggled_rows) if on_by_default else (toggled_rows, default_rows)
    )
    every = {room for fold in folds for room in fold}
    per_fold = []
    for fold in folds:
        held = set(fold)
        decided = compare(with_rule, without, every - held, tolerance)
        per_fold.append(
            {"keep": decided["keep"], "held_out": compare(with_rule, without, held, tolerance)}
        )
    overall = compare(with_rule, without, every, tolerance)
    agree = all(f["keep"] == overall["keep"] for f in per_fold)
    return {"all": overall, "folds": per_fold, "keep": overall["keep"], "agree": agree}


# --- running -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class SuiteSpec:
    """What every run of one selection shares."""

    method: str
    seeds: tuple[int, ...]
    split: str
    sources: str | None = None
    variants: str | None = None
    max_scans: int | None = None  # at most this many scans per source
    extra: tuple[tuple[str, Any], ...] = ()  # options given to every run (e.g. threads=1)


def run_options(spec: SuiteSpec, options: Mapping[str, Any]) -> dict[str, Any]:
    """Return the options a run gives the method: the spec's extra options, then `options`."""
    return dict(spec.extra) | dict(options)


def suite_rows(spec: SuiteSpec, options: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Return the rows of one robustness-suite run of spec.method with `options`, run by
    `regiontx eval --suite robust` itself (model.eval.evaluate.run_robust)."""
    import argparse

    from model.eval.evaluate import configure_parser, run_robust

    argv = ["--suite", "robust", "--method", spec.method, "--split", spec.split, "--quiet"]
    argv += ["--seeds", ",".join(str(s) for s in spec.seeds), "--device", "cpu"]
    argv += ["--sources", spec.sources] if spec.sources else []
    argv += ["--variants", spec.variants] if spec.variants else []
    argv += ["--max-scans", str(spec.max_scans)] if spec.max_scans else []
    for key, value in run_options(spec, options).items():
        argv += ["--option", f"{key}={json.dumps(value)}"]
    parser = argparse.ArgumentParser()
    configure_parser(parser)
    return run_robust(parser.parse_args(argv))["rows"]


def same_options(method: str, a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    """Return True when two option sets resolve to the same options of `method`."""
    model = method_options(method)
    try:
        return model.parse(own_options(a)) == model.parse(own_options(b))
    except OptionError:
        return False


def reusable(spec: SuiteSpec, stored: Mapping[str, Any] | None, options: Mapping[str, Any]) -> bool:
    """Return True when a stored run (from this module's JSON or `regiontx eval --suite robust
    --json`) was made with this spec and these options."""
    if not stored or "rows" not in stored:
        return False
    same_suite = stored.get("method") == spec.method and all(
        stored.get(key, mine) == mine for key, mine in _suite_fields(spec).items()
    )
    return same_suite and same_options(spec.method, stored["options"], run_options(spec, options))


def _suite_fields(spec: SuiteSpec) -> dict[str, Any]:
    return {
        "seeds": list(spec.seeds),
        "split": spec.split,
        "sources": spec.sources,
        "variants": spec.variants,
        "max_scans": spec.max_scans,
    }


def record(spec: SuiteSpec, toggle: Toggle | None, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Return a run as the JSON keeps it: its options, toggle, suite fields and rows."""
    options = run_options(spec, toggle.options if toggle else {})
    found = {"method": spec.method, "options": options} | _suite_fields(spec)
    return found | {"toggle": asdict(toggle) if toggle else None, "rows": rows}


def plan_runs(spec: SuiteSpec, rules: list[str]) -> dict[str, Toggle | None]:
    """Return {run name: toggle}: "default" (None) and one per rule, in the given order."""
    runs: dict[str, Toggle | None] = {DEFAULT_RUN: None}
    for rule in rules:
        runs[rule] = plan_toggle(spec.method, rule)
    return runs


def run_missing(
    spec: SuiteSpec,
    runs: dict[str, Toggle | None],
    store: dict[str, Any],
    jobs: int = 1,
    on_done: Callable[[str], None] | None = None,
) -> None:
    """Run every run of `runs` that `store` ("runs": {name: {...}}) has no reusable result
    for, `jobs` at a time (in this process when 1); store each as it finishes and call
    `on_done(name)`."""
    stored = store.setdefault("runs", {})
    todo = {
        name: (t.options if t else {})
        for name, t in runs.items()
        if not reusable(spec, stored.get(name), t.options if t else {})
    }

    def keep(name: str, rows: list[dict[str, Any]]) -> None:
        stored[name] = record(spec, runs[name], rows)
        if on_done is not None:
            on_done(name)

    if jobs <= 1:
        for name, options in todo.items():
            keep(name, suite_rows(spec, options))
        return
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = {pool.submit(suite_rows, spec, opts): name for name, opts in todo.items()}
        for future in as_completed(futures):
            keep(futures[future], future.result())


def adopt(
    spec: SuiteSpec, runs: dict[str, Toggle | None], store: dict[str, Any], path: Path
) -> str:
    """Take a `regiontx eval --suite robust --json` file as the run it matches (same method,
    seeds, split and options); return that run's name. RuleError when it matches none."""
    result = json.loads(Path(path).read_text())
    for name, toggle in runs.items():
        if reusable(spec, result, toggle.options if toggle else {}):
            found = record(spec, toggle, result["rows"]) | {"adopted_from": str(path)}
            store.setdefault("runs", {})[name] = found
            return name
    raise RuleError(f"{path}: its method, seeds, split or options match no planned run")


def join_seeds(
    spec: SuiteSpec, runs: dict[str, Toggle | None], store: dict[str, Any], paths: list[Path]
) -> list[str]:
    """Put into `store` each planned run that the selection JSONs at `paths` hold once per
    seed (the same method, split, sources and options, each file other seeds, together
    spec.seeds): its rows are the files' rows together. Return the names of the runs joined.
    RuleError when the files' seeds overlap or do not make up spec.seeds."""
    files = [json.loads(Path(p).read_text()) for p in paths]
    seeds = [s for f in files for s in f.get("seeds", [])]
    if len(set(seeds)) != len(seeds) or set(seeds) != set(spec.seeds):
        raise RuleError(
            f"the files' seeds {sorted(seeds)} must be {sorted(spec.seeds)}, each seed once"
        )
    per_seed = [(replace(spec, seeds=tuple(f["seeds"])), f.get("runs", {})) for f in files]
    joined = []
    for name, toggle in runs.items():
        options = toggle.options if toggle else {}
        parts = [found.get(name) for _, found in per_seed]
        pairs = zip(per_seed, parts, strict=True)
        if all(reusable(one, part, options) for (one, _), part in pairs):
            rows = [row for part in parts for row in part["rows"]]
            store.setdefault("runs", {})[name] = record(spec, toggle, rows) | {
                "joined_from": [str(p) for p in paths]
            }
            joined.append(name)
    return joined


# --- the report ----------------------------------------------------------------------------------


def select(
    runs: dict[str, Toggle | None],
    store: Mapping[str, Any],
    folds: int = DEFAULT_FOLDS,
    tolerance: float = FAMILY_TOLERANCE,
) -> dict[str, Any]:
    """Return {"folds": [[room, ...], ...], "rules": {rule: assessment | None}}: the rooms
    of the default run dealt into folds, and each planned rule's `assess` result with its
    toggle (None for a rule not run yet). RuleError when the default run is missing."""
    stored = store.get("runs", {})
    if DEFAULT_RUN not in stored:
        raise RuleError("the default run has not been run yet")
    default_rows = stored[DEFAULT_RUN]["rows"]
    dealt = make_folds(rooms_of_rows(default_rows), folds)
    rules: dict[str, Any] = {}
    for name, toggle in runs.items():
        if toggle is None:
            continue
        if name not in stored:
            rules[name] = None
            continue
        found = assess(default_rows, stored[name]["rows"], toggle.on_by_default, dealt, tolerance)
        rules[name] = found | {"toggle": asdict(toggle)}
    return {"folds": dealt, "rules": rules}


def _signed(x: float) -> str:
    return f"{x:+.4f}"


def markdown_table(selection: Mapping[str, Any]) -> str:
    """Return the selection as markdown: the folds' rooms, then one row per rule (mean
    delta, mIoU delta, worst family, each fold's decision with its held-out delta, the
    decision on all rooms and whether every fold agreed)."""
    folds = selection["folds"]
    lines = [f"Fold {i + 1}: {', '.join(fold)}  " for i, fold in enumerate(folds)]
    lines += ["", "Deltas are with the rule minus without it (ARI unless marked mIoU)."]
    fold_heads = "".join(f" fold {i + 1}: decision (held-out Δ) |" for i in range(len(folds)))
    lines += [
        "",
        "| rule | toggled with it | Δ suite mean | Δ mIoU mean | worst family Δ |"
        + fold_heads
        + " decision | folds agree |",
        "|---|---|---|---|---|" + "---|" * len(folds) + "---|---|",
    ]
    for rule, found in selection["rules"].items():
        if found is None:
            lines.append(f"| `{rule}` | | not run |" + " |" * (len(folds) + 4))
            continue
        lines.append(_table_row(rule, found))
    return "\n".join(lines)


def _table_row(rule: str, found: Mapping[str, Any]) -> str:
    toggle, overall = found["toggle"], found["all"]
    also = [f"{n} off (needs it)" for n in toggle["implied"]]
    also += [f"{n} held at default" for n in toggle["pinned"]]
    cells = [
        f"`{rule}`" + ("" if toggle["on_by_default"] else " (off by default)"),
        ", ".join(also) or "-",
        _signed(overall["mean"]),
        _signed(overall["miou"]),
        f"{_signed(overall['worst'])} ({overall['worst_family']})",
    ]
    for fold in found["folds"]:
        word = "keep" if fold["keep"] else "remove"
        cells.append(f"{word} ({_signed(fold['held_out']['mean'])})")
    decision = "**keep**" if found["keep"] else "**remove**"
    if not any(overall["families"].values()):
        decision += " (no effect)"
    cells += [decision, "yes" if found["agree"] else "no"]
    return "| " + " | ".join(cells) + " |"
