"""Select a method's rules by k-fold over rooms: the robustness suite once with the defaults
and once per rule toggled, then keep/remove per fold and on all rooms (model/eval/rules.py).

    python scripts/rule_selection.py --method region-transformer --split val --seeds 0 \
        --option threads=1 --json runs/rules/rt.json --markdown runs/rules/rt.md

A rule is NAME (a bool option, flipped) or NAME=VALUE (another value: seed_fragments=0 turns
a rule that is on by default off, seed_fragments=100 turns one that is off on); --rules
defaults to every bool option of the seed, grow and post stages that is on by default. Runs
go to --json as each finishes, and a second call with the same --json runs only what is
missing (--adopt takes `regiontx eval --suite robust --json` files as the runs they match;
--no-run prints the table of what is there while a run goes on). --join takes the JSONs of
runs made one seed each (say --seeds 0 and --seeds 1, as two processes) and judges the
rules over all of them: give --seeds 0,1 and the runs present in every file are joined.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from model.cli.cli_common import CommandError, parse_options  # noqa: E402
from model.eval.robust import SuiteError  # noqa: E402
from model.eval.rules import (  # noqa: E402
    DEFAULT_FOLDS,
    FAMILY_TOLERANCE,
    RuleError,
    SuiteSpec,
    adopt,
    default_rules,
    join_seeds,
    markdown_table,
    plan_runs,
    run_missing,
    select,
)
from model.growth.options import OptionError, option_methods  # noqa: E402


def parser() -> argparse.ArgumentParser:
    """Return the command's argument parser."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--method", required=True, help=", ".join(option_methods()))
    p.add_argument("--rules", default=None, help="comma-separated rules (default: see above)")
    p.add_argument("--seeds", default="0", help="comma-separated seeds (default 0)")
    p.add_argument("--split", default="val", choices=("all", "train", "val"))
    p.add_argument("--sources", default=None, help="comma-separated suite sources (default all)")
    p.add_argument("--variants", default=None, help="comma-separated variants (default all)")
    p.add_argument("--max-scans", type=int, default=None, help="at most N scans per source")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="an option given to every run, e.g. threads=1 (repeatable)")  # fmt: skip
    p.add_argument("--folds", type=int, default=DEFAULT_FOLDS, help="folds of rooms (default 3)")
    p.add_argument("--tolerance", type=float, default=FAMILY_TOLERANCE,
                   help="largest family drop a kept rule may cause (default 0.005)")  # fmt: skip
    p.add_argument("--jobs", type=int, default=1, help="runs at once, one process each")
    p.add_argument("--json", required=True, type=Path, help="results; resumed when it exists")
    p.add_argument("--markdown", type=Path, default=None, help="also write the table here")
    p.add_argument("--no-run", action="store_true",
                   help="run nothing; table of the runs in --json (others: not run)")  # fmt: skip
    p.add_argument("--adopt", nargs="*", type=Path, default=[], metavar="EVAL_JSON",
                   help="`regiontx eval --suite robust --json` files to take as runs")  # fmt: skip
    p.add_argument("--join", nargs="*", type=Path, default=[], metavar="RULES_JSON",
                   help="this command's JSONs of other seeds, joined (see above)")  # fmt: skip
    return p


def _save(path: Path, store: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_suffix(path.suffix + ".tmp")
    temporary.write_text(json.dumps(store, indent=1))
    os.replace(temporary, path)


def run(args: argparse.Namespace) -> str:
    """Run what is missing, write --json (and --markdown); return the markdown table."""
    if args.method not in option_methods():
        raise RuleError(
            f"unknown method {args.method!r}; choose from {', '.join(option_methods())}"
        )
    try:
        seeds = tuple(int(s) for s in args.seeds.split(",") if s.strip())
    except ValueError:
        raise RuleError(
            f"--seeds must be comma-separated whole numbers, got {args.seeds!r}"
        ) from None
    extra = tuple(parse_options(args.option).items())
    spec = SuiteSpec(
        args.method, seeds, args.split, args.sources, args.variants, args.max_scans, extra
    )
    rules = [r.strip() for r in args.rules.split(",")] if args.rules else default_rules(args.method)
    runs = plan_runs(spec, [r for r in rules if r])
    store: dict[str, Any] = json.loads(args.json.read_text()) if args.json.exists() else {}
    store |= {"method": spec.method, "seeds": list(seeds), "split": spec.split}
    for path in args.adopt:
        print(f"adopted {path} as run {adopt(spec, runs, store, path)}", file=sys.stderr)
    if args.join:
        joined = join_seeds(spec, runs, store, args.join)
        print(f"joined {', '.join(joined) or 'no run'} over seeds {args.seeds}", file=sys.stderr)

    def done(name: str) -> None:
        _save(args.json, store)
        print(f"run {name} done", file=sys.stderr, flush=True)

    if not args.no_run:
        _save(args.json, store)
        run_missing(spec, runs, store, args.jobs, on_done=done)
    selection = select(runs, store, args.folds, args.tolerance)
    if not args.no_run:
        store["selection"] = selection
        _save(args.json, store)
    table = markdown_table(selection)
    if args.markdown is not None:
        args.markdown.write_text(table + "\n")
    return table


def main(argv: list[str] | None = None) -> int:
    """Run the command; return its exit code (2 with a message for bad input)."""
    args = parser().parse_args(argv)
    if args.jobs < 1:
        print("rule_selection: --jobs must be at least 1", file=sys.stderr)
        return 2
    try:
        print(run(args))
    except (RuleError, OptionError, SuiteError, CommandError, ValueError, OSError) as err:
        print(f"rule_selection: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
