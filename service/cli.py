"""The `regiontx` console script.

Each sub-command lives in the module that owns it, which provides
`configure_parser(parser)` and `main(args) -> int`. Only the chosen command's module is
imported, so `regiontx submit` or `regiontx serve` never pay for importing torch.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import warnings
from typing import TextIO

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "segment": ("model.cli.segment", "segment one point cloud file and write labels"),
    "eval": ("model.eval.evaluate", "evaluate a method on a dataset and print metrics"),
    "generate": ("model.data.synthetic", "generate an instance-labelled synthetic scene"),
    "simulate": ("model.training.simulate", "simulate growth trajectories into training shards"),
    "train": ("model.training.train", "train a region-growing network"),
    "serve": ("service.server", "run the whole stack: Redis, API and workers"),
    "worker": ("worker.main", "run a Celery worker (for other machines)"),
    "submit": ("service.client", "submit a file to a running service"),
    "demo": ("service.demo", "end-to-end demo: serve, submit a sample scene, fetch results"),
}


def _top_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="regiontx",
        description="Class-agnostic point cloud instance segmentation (Region-Transformer).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="commands:\n"
        + "\n".join(f"  {name:<10} {help_}" for name, (_, help_) in COMMANDS.items())
        + "\n\nRun `regiontx COMMAND --help` for a command's options.",
    )
    parser.add_argument("command", choices=sorted(COMMANDS), metavar="COMMAND")
    return parser


def _one_line_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: TextIO | None = None,
    line: str | None = None,
) -> None:
    """Print a warning (such as model.io's ReadWarning) as one `warning: ...` line on stderr."""
    print(f"warning: {message}", file=sys.stderr if file is None else file)


def main(argv: list[str] | None = None) -> int:
    """Run the command named in argv; returns the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    top = _top_parser()
    if not argv or argv[0] in ("-h", "--help"):
        top.print_help()
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        top.error(f"unknown command {name!r} (choose from {', '.join(COMMANDS)})")
    module_name, help_ = COMMANDS[name]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"regiontx {name}", description=help_)
    module.configure_parser(parser)
    args = parser.parse_args(rest)
    warnings.showwarning = _one_line_warning
    try:
        return int(module.main(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
